#!/usr/bin/env bash
# CI step: the README's "Inside a real ROS 2 workspace" recipe, checked. Builds the two
# packages (nis_slam_msgs from msg_defs/, nis_slam_ros from the top) with colcon from the
# package index (colcon-common-extensions, into .venv), plus interfaces/tf2_msgs where the
# environment has no tf2_msgs, in a scratch workspace; then checks that the launch file and
# params are installed into share/, and that the installed console scripts start (each node
# runs until SIGINT and exits 0; nis-slam prints its help).
#
#   bash scripts/check_colcon.sh [WORKSPACE]      (default: build/colcon_ws; needs make setup)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
WS="${1:-$ROOT/build/colcon_ws}"
PY="$VENV/bin/python"
"$PY" -m pip install -q colcon-common-extensions==0.3.0
rm -rf "$WS"
mkdir -p "$WS/src"
ln -s "$ROOT" "$WS/src/nis-slam-ros"
SRC="$WS/src/nis-slam-ros"
PATHS=("$SRC" "$SRC/msg_defs")
if [[ ! -f "$VENV/share/tf2_msgs/package.xml" ]]; then
  PATHS+=("$SRC/interfaces/tf2_msgs")
fi
FIX="$ROOT/build/fix_manylinux_python_includes.cmake"  # written by scripts/build_msgs.sh
cd "$WS"
env -u PYTHONPATH AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV" PATH="$VENV/bin:$PATH" \
  colcon build --base-paths "${PATHS[@]}" --event-handlers console_cohesion+ \
  --cmake-args -DPython3_EXECUTABLE="$PY" -DPython3_FIND_VIRTUALENV=ONLY -DCMAKE_PROJECT_INCLUDE="$FIX" \
  -DBUILD_TESTING=OFF
SHARE="$WS/install/nis_slam_ros/share/nis_slam_ros"
for f in launch/nis_slam.launch.py launch/params.yaml launch/demo_params.yaml package.xml; do
  [[ -f "$SHARE/$f" ]] || { echo "check_colcon: $SHARE/$f not installed" >&2; exit 1; }
done
[[ -d "$WS/install/nis_slam_msgs/share/nis_slam_msgs" ]] || { echo "check_colcon: nis_slam_msgs not installed" >&2; exit 1; }
# the installed scripts, from the installed packages only (not the source tree)
set +u
# shellcheck disable=SC1091
source "$WS/install/setup.bash"
set -u
cd /tmp
BIN="$WS/install/nis_slam_ros/bin"
[[ -d "$BIN" ]] || BIN="$WS/install/nis_slam_ros/lib/nis_slam_ros"
"$BIN/nis-slam" --help > /dev/null
"$BIN/nis-slam-view" --help > /dev/null
for node in tracking_node mapping_node; do
  log="$WS/$node.log"
  ROS_DOMAIN_ID=$(( ($$ % 200) + 20 )) "$BIN/$node" > "$log" 2>&1 &
  pid=$!
  for _ in $(seq 1 60); do grep -q "running" "$log" && break; sleep 1; done
  kill -INT "$pid"
  wait "$pid" || { echo "check_colcon: $node exited $?" >&2; cat "$log" >&2; exit 1; }
  grep -q "running" "$log" || { echo "check_colcon: $node did not start" >&2; cat "$log" >&2; exit 1; }
  echo "check_colcon: installed $node started and stopped cleanly"
done
echo "check_colcon: ok ($WS)"
