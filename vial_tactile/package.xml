<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>vial_tactile</name>
  <version>0.1.0</version>
  <description>DIGIT contact tracker: reference-difference contact regions, centroid and deviation, tactile-physical calibration.</description>
  <maintainer email="dev@vial-insertion.invalid">Vial insertion developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>vial_common</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>vial_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Optional, real cell only: digit-interface 0.2.1 (pip), imported by digit_driver at
       start; the simulated default does not need it. Install it without its dependencies
       (pip's no-deps option) and pyudev alone: it declares opencv-python, whose cv2 would
       overwrite the stack's opencv-python-headless. The README has the commands. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
