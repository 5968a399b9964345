cmake_minimum_required(VERSION 3.8)
project(vial_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(action_msgs REQUIRED)

set(msg_files
  "msg/ContactEvent.msg"
  "msg/MonitorHeartbeat.msg"
  "msg/RackDetection.msg"
  "msg/SceneTruth.msg"
  "msg/SlotCandidate.msg"
  "msg/TactileContact.msg"
  "msg/TrialResult.msg"
)
set(srv_files
  "srv/AdvanceTime.srv"
  "srv/CalibrateTactile.srv"
  "srv/DetectRack.srv"
  "srv/Gripper.srv"
  "srv/PlanSearch.srv"
  "srv/GetScene.srv"
  "srv/ResetScene.srv"
  "srv/TriggerInsertion.srv"
)
set(action_files
  "action/InsertVial.action"
  "action/MoveLinear.action"
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${msg_files}
  ${srv_files}
  ${action_files}
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
