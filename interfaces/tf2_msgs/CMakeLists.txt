# The TFMessage layout of tf2_msgs 0.36.4 (ros2/geometry2, BSD-3-Clause), for wire and type-hash
# compatibility with a ROS 2 Jazzy graph. Built into the venv by scripts/build_interfaces.py only
# where no tf2_msgs is importable.
cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES std_msgs geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
