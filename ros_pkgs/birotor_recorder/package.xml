<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>birotor_recorder</name>
  <version>0.1.0</version>
  <description>Recorder node writing a bi-rotor run (topics and run metadata) as one rosbag2-compatible MCAP file. The node is the birotor Python distribution's runlog.recorder_node.</description>
  <maintainer email="birotor@example.com">birotor maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- The nodes themselves come from the birotor Python distribution (pip install -e the repository);
       it has no rosdep key, see ros_pkgs/README.md. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
