cmake_minimum_required(VERSION 3.8)
project(nis_slam_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Keyframe.msg"
  "msg/KeyframePoses.msg"
  "msg/MapUpdate.msg"
  "msg/Segmentation.msg"
  "msg/SemanticMesh.msg"
  "srv/RenderView.srv"
  "srv/LoadMap.srv"
  "srv/Reset.srv"
  "srv/SaveMap.srv"
  DEPENDENCIES geometry_msgs sensor_msgs std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
