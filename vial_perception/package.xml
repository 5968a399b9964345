<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>vial_perception</name>
  <version>0.1.0</version>
  <description>Rack detection: circular Hough transform candidates filtered by a CNN, target choice, projection to base_link and search bounds.</description>
  <maintainer email="dev@vial-insertion.invalid">Vial insertion developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>vial_common</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>vial_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- Installed from the package index by requirements.txt: torch (pip) -->
  <!-- Optional, real cell only: pyrealsense2 2.59.1.11053 (pip), imported by
       realsense_camera at start; the simulated default does not need it. On a full ROS
       install realsense2_camera can stand in for realsense_camera (README). -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
