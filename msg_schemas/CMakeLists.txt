cmake_minimum_required(VERSION 3.16)
project(gevbev_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)

set(msg_files
  "msg/GridSpec.msg"
  "msg/EvidenceLayer.msg"
  "msg/EvidentialMap.msg"
  "msg/CellEvidence.msg"
  "msg/SecurityBlock.msg"
  "msg/CpmRequest.msg"
  "msg/CpmResponse.msg"
  "msg/BoxArray.msg"
  "msg/FusionStats.msg"
  "msg/MapEvaluation.msg"
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${msg_files}
  DEPENDENCIES builtin_interfaces geometry_msgs std_msgs
)

include(${CMAKE_CURRENT_SOURCE_DIR}/cmake/fix_pip_wheel_includes.cmake)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
