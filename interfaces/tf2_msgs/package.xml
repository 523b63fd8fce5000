<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!-- tf2_msgs/msg/TFMessage of ROS 2 Jazzy (ros2/geometry2, jazzy branch), the one message of tf2_msgs that
     bevdiffloc publishes. tf2_msgs has no wheel on PyPI: interfaces/build_tf2_msgs.py builds this package
     into the virtual environment, only where no tf2_msgs is importable already (a sourced ROS install's
     is used as it is). The definition is upstream's, so the type hash is the published Jazzy one. -->
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.0</version>
  <description>tf2_msgs/msg/TFMessage of ROS 2 Jazzy, built from its definition for a virtual environment without a ROS install.</description>
  <maintainer email="maintainers@bevdiffloc.dev">bevdiffloc maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
