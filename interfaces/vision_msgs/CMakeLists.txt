# The message layouts of vision_msgs 4.1.1 (ros-perception/vision_msgs, Apache-2.0) that rgbd_pose
# publishes, for wire and type-hash compatibility with a ROS 2 Jazzy graph. Built into the venv by
# scripts/build_interfaces.py only where no vision_msgs is importable.
cmake_minimum_required(VERSION 3.8)
project(vision_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ObjectHypothesis.msg"
  "msg/ObjectHypothesisWithPose.msg"
  "msg/BoundingBox3D.msg"
  "msg/Detection3D.msg"
  "msg/Detection3DArray.msg"
  "msg/VisionInfo.msg"
  DEPENDENCIES std_msgs geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
