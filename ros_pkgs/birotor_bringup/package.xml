<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>birotor_bringup</name>
  <version>0.1.0</version>
  <description>Launch files, parameter files and the graph description (birotor_bringup.graph, using birotor fly's parameter mapping) that start the planar bi-rotor graph: simulator, controller(s), command mux and recorder.</description>
  <maintainer email="birotor@example.com">birotor maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- The nodes themselves come from the birotor Python distribution (pip install -e the repository);
       it has no rosdep key, see ros_pkgs/README.md. -->
  <exec_depend>birotor_sim</exec_depend>
  <exec_depend>birotor_control</exec_depend>
  <exec_depend>birotor_recorder</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>robot_state_publisher</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
