<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!--
  The TFMessage layout of tf2_msgs 0.36.4 (ros2/geometry2, BSD-3-Clause), reproduced field for field
  so that the wire format and the RIHS01 type hash equal a ROS 2 Jazzy install's.
  scripts/build_interfaces.py builds this only where no tf2_msgs is importable.
-->
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>
    Subset of the tf2_msgs interfaces (TFMessage), built for rgbd_pose where ROS 2 comes from
    Python wheels that do not ship tf2_msgs.
  </description>
  <maintainer email="maintainers@rgbd-pose.invalid">rgbd_pose maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
