# Source this file (bash or zsh) to get, in a shell, the environment that .venv's python sets
# up for itself (see scripts/build_msgs.sh) plus the project's DDS settings
# (nis_slam_ros/dds.py):
#
#   source scripts/env.sh
#
# - PATH: .venv/bin first
# - AMENT_PREFIX_PATH: install/ (nis_slam_msgs) and .venv (the ROS 2 Jazzy wheels)
# - LD_LIBRARY_PATH: install/lib, .venv/lib and the wheels' ros_*.libs folders
# - PYTHONPATH: install/'s site-packages (for a python other than .venv's)
# - RMW_IMPLEMENTATION=rmw_fastrtps_cpp, FASTRTPS_/FASTDDS_DEFAULT_PROFILES_FILE = the shipped
#   Fast DDS profile, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless already set.
# Safe to source more than once: nothing is added twice.

if [ -n "${BASH_SOURCE:-}" ]; then
  _nis_slam_env_file="${BASH_SOURCE[0]}"
elif [ -n "${ZSH_VERSION:-}" ]; then
  _nis_slam_env_file="${(%):-%x}"
else
  echo "scripts/env.sh: source it from bash or zsh" >&2
  return 1 2>/dev/null || exit 1
fi
_nis_slam_root="$(cd "$(dirname "$_nis_slam_env_file")/.." && pwd)"
_nis_slam_venv="$_nis_slam_root/.venv"
_nis_slam_prefix="$_nis_slam_root/install"

if [ ! -f "$_nis_slam_venv/pyvenv.cfg" ]; then
  echo "scripts/env.sh: $_nis_slam_venv not found; create it first (make setup)" >&2
  unset _nis_slam_env_file _nis_slam_root _nis_slam_venv _nis_slam_prefix
  return 1 2>/dev/null || exit 1
fi
_nis_slam_pyver="$(sed -n 's/^version *= *\([0-9]*\.[0-9]*\).*/\1/p' "$_nis_slam_venv/pyvenv.cfg")"
_nis_slam_site="$_nis_slam_venv/lib/python$_nis_slam_pyver/site-packages"

# _nis_slam_prepend VAR DIR: put DIR in front of the colon list VAR unless it is there.
_nis_slam_prepend() {
  eval "_nis_slam_current=\"\${$1:-}\""
  case ":$_nis_slam_current:" in
    *":$2:"*) ;;
    *) if [ -n "$_nis_slam_current" ]; then
         export "$1=$2:$_nis_slam_current"
       else
         export "$1=$2"
       fi ;;
  esac
  unset _nis_slam_current
}

_nis_slam_prepend PATH "$_nis_slam_venv/bin"
_nis_slam_prepend AMENT_PREFIX_PATH "$_nis_slam_venv"
_nis_slam_prepend LD_LIBRARY_PATH "$_nis_slam_venv/lib"
for _nis_slam_libs in "$_nis_slam_site"/ros_*.libs; do
  if [ -d "$_nis_slam_libs" ]; then
    _nis_slam_prepend LD_LIBRARY_PATH "$_nis_slam_libs"
  fi
done
if [ -d "$_nis_slam_prefix/lib" ]; then
  _nis_slam_prepend AMENT_PREFIX_PATH "$_nis_slam_prefix"
  _nis_slam_prepend LD_LIBRARY_PATH "$_nis_slam_prefix/lib"
  _nis_slam_prepend PYTHONPATH "$_nis_slam_prefix/lib/python$_nis_slam_pyver/site-packages"
else
  echo "scripts/env.sh: $_nis_slam_prefix not built yet; run: bash scripts/build_msgs.sh" >&2
fi

export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export FASTRTPS_DEFAULT_PROFILES_FILE="$_nis_slam_root/nis_slam_ros/config/fastdds_profile.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="$FASTRTPS_DEFAULT_PROFILES_FILE"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"

unset -f _nis_slam_prepend
unset _nis_slam_env_file _nis_slam_root _nis_slam_venv _nis_slam_prefix _nis_slam_pyver \
  _nis_slam_site _nis_slam_libs
