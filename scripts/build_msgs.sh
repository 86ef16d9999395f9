#!/usr/bin/env bash
# Build the rosidl interface packages msg_defs/ (nis_slam_msgs) and interfaces/tf2_msgs
# (tf2_msgs/TFMessage from its standard definition; skipped where the environment already has
# tf2_msgs, e.g. a full ROS install) with plain cmake against the ROS 2 Jazzy PyPI wheels in
# .venv, install them into install/, and make them importable from .venv's python with
# nothing sourced.
#
#   bash scripts/build_msgs.sh          # build if anything changed, else do nothing
#   bash scripts/build_msgs.sh --force  # rebuild even if up to date
#
# Afterwards `.venv/bin/python -c "import rclpy, nis_slam_msgs.msg"` works in an empty
# environment: .venv/.../site-packages/nis_slam_msgs_prefix.pth puts install/'s site-packages
# (via nis_slam_msgs_prefix.py) on sys.path, adds install/ to AMENT_PREFIX_PATH and
# install/lib to LD_LIBRARY_PATH before the wheels' bootstrapper
# (ros_wheels_bootstrapper.pth, which runs after it: .pth files run in name order) re-execs
# python with that environment. `source scripts/env.sh` gives a shell the same variables.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="$VENV/bin/python"
SRC="$ROOT/msg_defs"
BUILD="$ROOT/build/nis_slam_msgs"
PREFIX="$ROOT/install"
STAMP="$PREFIX/.nis_slam_msgs.stamp"
TF2_SRC="$ROOT/interfaces/tf2_msgs"
TF2_BUILD="$ROOT/build/tf2_msgs"

FORCE=0
case "${1:-}" in
  "") ;;
  --force) FORCE=1 ;;
  *) echo "usage: $0 [--force]" >&2; exit 2 ;;
esac

if [[ ! -x "$PY" ]]; then
  echo "build_msgs.sh: $PY not found; create .venv first (make setup)" >&2
  exit 1
fi

# Python's version and site-packages layout, read from pyvenv.cfg (no interpreter start).
PYVER="$(sed -n 's/^version *= *\([0-9]*\.[0-9]*\).*/\1/p' "$VENV/pyvenv.cfg")"
if [[ -z "$PYVER" ]]; then
  echo "build_msgs.sh: cannot read the python version from $VENV/pyvenv.cfg" >&2
  exit 1
fi
VENV_SITE="$VENV/lib/python$PYVER/site-packages"
PREFIX_SITE="$PREFIX/lib/python$PYVER/site-packages"
PTH="$VENV_SITE/nis_slam_msgs_prefix.pth"
HOOK="$VENV_SITE/nis_slam_msgs_prefix.py"

# One build at a time (make -j, two shells).
mkdir -p "$ROOT/build"
if command -v flock >/dev/null 2>&1; then
  exec 9>"$ROOT/build/.nis_slam_msgs.lock"
  flock 9
fi

# Everything the build result depends on: the interface sources, this script, the identity
# of the venv (a recreated venv has a new pyvenv.cfg inode/mtime) and its ROS wheel versions.
fingerprint() {
  {
    (cd "$SRC" && find . -type f ! -name '*~' -print0 | LC_ALL=C sort -z | xargs -0 sha256sum)
    (cd "$TF2_SRC" && find . -type f ! -name '*~' -print0 | LC_ALL=C sort -z | xargs -0 sha256sum)
    sha256sum "${BASH_SOURCE[0]}"
    stat -c '%i %Y' "$VENV/pyvenv.cfg"
    (cd "$VENV_SITE" && ls -d ros_*.dist-info)
    echo "$ROOT"
  } | sha256sum | cut -d' ' -f1
}
FP="$(fingerprint)"

if [[ "$FORCE" == 0 && -f "$STAMP" && "$(cat "$STAMP")" == "$FP" && -f "$PTH" \
      && -f "$HOOK" ]]; then
  echo "build_msgs.sh: nis_slam_msgs is up to date in $PREFIX"
  exit 0
fi

# A clean build environment: only the wheels' prefix, never a sourced ROS install.
export AMENT_PREFIX_PATH="$VENV"
export CMAKE_PREFIX_PATH="$VENV"
export PATH="$VENV/bin:$PATH"
unset PYTHONPATH COLCON_PREFIX_PATH ROS_DISTRO _ROS_WHEELS_BOOTSTRAP_COMPLETE

# The wheels' exported *__rosidl_generator_py targets name the include dirs of the manylinux
# build machine's python (/opt/python/cpXY-cpXY/include/pythonX.Y and its numpy), which do
# not exist here, and CMake refuses to generate with a non-existent imported include dir.
# This project include (run by project()) defers a fix to the end of the configure step:
# it replaces exactly those two kinds of paths, and only when they do not exist, by this
# python's include dir and numpy's include dir found by FindPython3. Any other missing path
# still fails the build.
FIX_CMAKE="$ROOT/build/fix_manylinux_python_includes.cmake"
cat > "$FIX_CMAKE.tmp" <<'CMAKE'
function(_nis_slam_fix_manylinux_python_includes)
  set(_py_re "^/opt/python/cp[0-9]+-cp[0-9]+[a-z]*/include/python[0-9]+\\.[0-9]+[a-z]*$")
  set(_np_re "^/opt/python/cp[0-9]+-cp[0-9]+[a-z]*/lib/python[0-9]+\\.[0-9]+/site-packages/numpy/(_core|core)/include$")
  get_property(_targets DIRECTORY "${CMAKE_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  foreach(_target IN LISTS _targets)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_fixed)
    set(_changed FALSE)
    foreach(_dir IN LISTS _dirs)
      if(NOT EXISTS "${_dir}" AND _dir MATCHES "${_py_re}")
        if(NOT Python3_INCLUDE_DIRS)
          message(FATAL_ERROR "${_target}: cannot replace ${_dir}: Python3_INCLUDE_DIRS unset")
        endif()
        list(APPEND _fixed ${Python3_INCLUDE_DIRS})
        set(_changed TRUE)
      elseif(NOT EXISTS "${_dir}" AND _dir MATCHES "${_np_re}")
        if(NOT Python3_NumPy_INCLUDE_DIRS)
          message(FATAL_ERROR "${_target}: cannot replace ${_dir}: Python3_NumPy_INCLUDE_DIRS unset")
        endif()
        list(APPEND _fixed ${Python3_NumPy_INCLUDE_DIRS})
        set(_changed TRUE)
      else()
        list(APPEND _fixed "${_dir}")
      endif()
    endforeach()
    if(_changed)
      list(REMOVE_DUPLICATES _fixed)
      set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
      message(STATUS "Replaced manylinux python include dirs of ${_target}")
    endif()
  endforeach()
endfunction()
cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}"
  CALL _nis_slam_fix_manylinux_python_includes)
CMAKE
mv "$FIX_CMAKE.tmp" "$FIX_CMAKE"

# build_package SRC BUILD NAME: configure, build and install one interface package.
build_package() {
  local src="$1" build="$2" name="$3"
  # A build folder configured for another source folder (the repository moved) cannot be reused.
  if [[ -f "$build/CMakeCache.txt" ]] \
      && ! grep -qxF "CMAKE_HOME_DIRECTORY:INTERNAL=$src" "$build/CMakeCache.txt"; then
    rm -rf "$build"
  fi
  mkdir -p "$build"
  local generator=()
  if [[ ! -f "$build/CMakeCache.txt" ]] && command -v ninja >/dev/null 2>&1; then
    generator=(-G Ninja)
  fi
  echo "build_msgs.sh: building $name into $PREFIX"
  cmake -S "$src" -B "$build" "${generator[@]}" \
    -DCMAKE_BUILD_TYPE=Release \
    -DCMAKE_INSTALL_PREFIX="$PREFIX" \
    -DCMAKE_PREFIX_PATH="$PREFIX;$VENV" \
    -DCMAKE_PROJECT_INCLUDE="$FIX_CMAKE" \
    -DPython3_EXECUTABLE="$PY" \
    -DPython3_FIND_VIRTUALENV=ONLY \
    -DBUILD_TESTING=OFF \
    > "$build/configure.log" 2>&1 || { cat "$build/configure.log" >&2; exit 1; }
  cmake --build "$build" --parallel "$(nproc 2>/dev/null || echo 2)" \
    > "$build/build.log" 2>&1 || { tail -n 100 "$build/build.log" >&2; exit 1; }
  cmake --install "$build" > "$build/install.log" 2>&1 \
    || { cat "$build/install.log" >&2; exit 1; }
  if [[ ! -d "$PREFIX_SITE/$name" ]]; then
    echo "build_msgs.sh: $PREFIX_SITE/$name was not installed" >&2
    exit 1
  fi
}

build_package "$SRC" "$BUILD" nis_slam_msgs
# tf2_msgs: the wheels' own when they have it, else built here (same type on the wire).
if [[ -f "$VENV/share/tf2_msgs/package.xml" || -d "$VENV_SITE/tf2_msgs" ]]; then
  echo "build_msgs.sh: tf2_msgs comes with the ROS environment in $VENV"
else
  build_package "$TF2_SRC" "$TF2_BUILD" tf2_msgs
fi


# Interpreter-start hook in .venv: a .pth line `import nis_slam_msgs_prefix` runs this module
# before ros_wheels_bootstrapper.pth (name order). It does nothing if install/ is gone.
cat > "$HOOK.tmp" <<PYTHON
"""Makes the nis_slam_msgs install prefix (written by scripts/build_msgs.sh) usable.

Run from nis_slam_msgs_prefix.pth at interpreter start, before ros_wheels_bootstrapper.pth
re-execs python with LD_LIBRARY_PATH: puts the prefix's site-packages on sys.path, adds the
prefix to AMENT_PREFIX_PATH and <prefix>/lib to LD_LIBRARY_PATH so that rosidl finds the
nis_slam_msgs typesupport libraries. If the bootstrapper already ran for an environment that
lacked <prefix>/lib, its guard is cleared so that it re-execs once more.
"""
import os
import sys

PREFIX = '$PREFIX'
SITE = '$PREFIX_SITE'


def _prepend(name, value):
    parts = [p for p in os.environ.get(name, '').split(os.pathsep) if p]
    if value in parts:
        return False
    os.environ[name] = os.pathsep.join([value] + parts)
    return True


if os.path.isdir(SITE):
    if SITE not in sys.path:
        sys.path.append(SITE)
    _prepend('AMENT_PREFIX_PATH', sys.prefix)
    _prepend('AMENT_PREFIX_PATH', PREFIX)
    if _prepend('LD_LIBRARY_PATH', os.path.join(PREFIX, 'lib')):
        os.environ.pop('_ROS_WHEELS_BOOTSTRAP_COMPLETE', None)
PYTHON
mv "$HOOK.tmp" "$HOOK"
echo 'import nis_slam_msgs_prefix' > "$PTH.tmp"
mv "$PTH.tmp" "$PTH"

# Check the result the way a user runs it: empty environment, nothing sourced.
env -i PATH=/usr/bin:/bin HOME="${HOME:-/root}" "$PY" -c '
import rclpy
from nis_slam_msgs.msg import Keyframe, KeyframePoses, MapUpdate, Segmentation, SemanticMesh
from nis_slam_msgs.srv import LoadMap, RenderView, Reset, SaveMap
from tf2_msgs.msg import TFMessage
from rclpy.type_support import check_for_type_support
for t in (Keyframe, KeyframePoses, MapUpdate, Segmentation, SemanticMesh,
          LoadMap, RenderView, Reset, SaveMap, TFMessage):
    check_for_type_support(t)
' || { echo "build_msgs.sh: nis_slam_msgs does not import from $PY" >&2; exit 1; }

echo "$FP" > "$STAMP"
echo "build_msgs.sh: nis_slam_msgs and tf2_msgs installed in $PREFIX"
