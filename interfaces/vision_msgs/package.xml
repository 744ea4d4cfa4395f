<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!--
  The message layouts of vision_msgs 4.1.1 (ros-perception/vision_msgs, Apache-2.0) that rgbd_pose
  publishes, reproduced field for field so that the wire format and the RIHS01 type hashes equal a
  ROS 2 Jazzy install's. scripts/build_interfaces.py builds this only where no vision_msgs is importable.
-->
<package format="3">
  <name>vision_msgs</name>
  <version>4.1.1</version>
  <description>
    Subset of the vision_msgs interfaces (Detection3DArray and what it uses, VisionInfo), built for
    rgbd_pose where ROS 2 comes from Python wheels that do not ship vision_msgs.
  </description>
  <maintainer email="maintainers@rgbd-pose.invalid">rgbd_pose maintainers</maintainer>
  <license>Apache-2.0</license>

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
