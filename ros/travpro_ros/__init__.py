"""travpro's ROS 2 node (rclpy over the travpro wheel): `python -m travpro_ros --ros-args ...`."""
