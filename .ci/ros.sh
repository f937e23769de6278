#!/usr/bin/env bash
# CI stage: the ROS 2 node (ros/, package travpro_ros) over a real middleware: ROS 2 Jazzy's rclpy
# and Fast DDS from PyPI in a cached prefix of their own (the shared venv is not modified), the
# travpro wheel built as .ci/python.sh builds it, and ros/tests (real node processes, each test on
# its own ROS_DOMAIN_ID, discovery on loopback) against the CLI's outputs. No rclpy: the stage fails.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
# shellcheck source=venv.sh
source .ci/venv.sh
# shellcheck source=wheel.sh
source .ci/wheel.sh ros/
# The ROS wheels, cached by the hash of their pins. --prefix, not --target: they install libraries
# beside site-packages (PREFIX/lib/lib*.so, typesupport) that --target leaves out (sensor_msgs.msg
# is then missing); their .pth bootstrapper (which re-execs Python with LD_LIBRARY_PATH) runs only
# from a site directory, so the paths are set here instead.
req=.ci/ros-requirements.txt
source .ci/cache.sh
ros="$CI_CACHE/ros-jazzy-$(sha256sum "$req" | cut -c1-16)"
install_ros() { "$VENV/bin/pip" install --quiet --disable-pip-version-check --prefix "$CACHED" -r "$req"; }
cached "$ros" "ROS 2 Jazzy's Python wheels" install_ros
pyver=$("$VENV/bin/python" -c 'import sys; print(f"python{sys.version_info[0]}.{sys.version_info[1]}")')
site="$ros/lib/$pyver/site-packages"
libs=$(find "$site" -maxdepth 1 -type d -name 'ros_*.libs' | sort | paste -sd:)
export LD_LIBRARY_PATH="$ros/lib${libs:+:$libs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export PYTHONPATH="$WHEEL_SITE:$site:$PWD/ros"
if ! "$VENV/bin/python" -c 'import rclpy, sensor_msgs.msg, nav_msgs.msg, diagnostic_msgs.msg, travpro_ros.node'; then
  echo "ci: rclpy (or the node) cannot be imported from $site ($pyver): the ROS stage fails, it does not skip" >&2
  exit 1
fi
echo "ci: ros stage ready after $((SECONDS - start)) s"
"$VENV/bin/python" -m pytest -q -p no:cacheprovider ros/tests
echo "ci: ros node stage took $((SECONDS - start)) s"
