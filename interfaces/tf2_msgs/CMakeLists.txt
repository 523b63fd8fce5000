# tf2_msgs/msg/TFMessage of ROS 2 Jazzy, built from its definition (see package.xml and ../README.md).
# Only TFMessage: the one message of tf2_msgs that bevdiffloc uses. interfaces/build_tf2_msgs.py configures
# this with the virtual environment as CMAKE_INSTALL_PREFIX and CMAKE_PREFIX_PATH.
cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
