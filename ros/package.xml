<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>travpro_ros</name>
  <version>0.1.0</version>
  <description>travpro's ROS 2 node: camera images in; TravPro preference and non-ground maps, an overlay
    and diagnostics out (rclpy over the travpro Python wheel).</description>
  <maintainer email="travpro@example.invalid">travpro</maintainer>
  <license>MIT OR Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <!-- the travpro wheel (pip install travpro-*.whl) is not a rosdep key -->
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
