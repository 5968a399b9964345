<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>vial_insertion</name>
  <version>0.1.0</version>
  <description>Force monitor, search planner and orchestrator of the vial insertion workflow; system runner, campaign and evaluation tools.</description>
  <maintainer email="dev@vial-insertion.invalid">Vial insertion developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>vial_common</exec_depend>
  <exec_depend>ur5_driver_sim</exec_depend>  <!-- vial_campaign only: the simulated cell's scenarios -->
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>vial_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Installed from the package index by requirements.txt: rosbags (pip) -->
  <!-- Installed from the package index by requirements.txt: matplotlib (pip) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
