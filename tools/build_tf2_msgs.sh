#!/usr/bin/env bash
# Build tf2_msgs/msg/TFMessage into a venv (there is no tf2_msgs wheel on PyPI).
#   tools/build_tf2_msgs.sh [VENV]      (default .venv; ./dev setup runs it)
# Uses the rosidl generators and ament_cmake from PyPI wheels (pinned in
# requirements/tf2_msgs-build.txt), cmake and a C/C++ compiler. The message is the
# real tf2_msgs definition, so its DDS type name and type hash are tf2_msgs's: a
# subscriber of tf2_msgs/msg/TFMessage on a ROS install receives what we publish.
# ROS installs (apt, rosdep, colcon) do not need this: rosdep installs tf2_msgs.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=$(cd "${1:-.venv}" && pwd)
for tool in cmake c++ cc; do
  command -v "$tool" >/dev/null || { echo "build_tf2_msgs: $tool not found; install cmake and a C/C++ compiler (apt-get install cmake g++) or run without /tf" >&2; exit 1; }
done
"$VENV/bin/python" -m pip install -q -c requirements/constraints.txt -r requirements/tf2_msgs-build.txt >&2
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
gen=()
command -v ninja >/dev/null && gen=(-G Ninja)
export AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export PATH="$VENV/bin:$PATH"
cmake -S tools/tf2_msgs -B "$work/build" "${gen[@]}" -DCMAKE_PREFIX_PATH="$VENV" \
  -DCMAKE_INSTALL_PREFIX="$VENV" -DPython3_EXECUTABLE="$VENV/bin/python" \
  -DBUILD_TESTING=OFF > "$work/log" 2>&1 || { cat "$work/log" >&2; exit 1; }
cmake --build "$work/build" >> "$work/log" 2>&1 || { cat "$work/log" >&2; exit 1; }
cmake --install "$work/build" >> "$work/log" 2>&1 || { cat "$work/log" >&2; exit 1; }
"$VENV/bin/python" -c "from tf2_msgs.msg import TFMessage" || { echo "build_tf2_msgs: built but 'from tf2_msgs.msg import TFMessage' fails" >&2; exit 1; }
echo "build_tf2_msgs: tf2_msgs installed into $VENV" >&2
