<?xml version="1.0" encoding="UTF-8"?>
<!--
  Loopback-only Fast DDS profile for rgbd_pose tests, benchmarks and the demo.
  Nothing leaves the machine: discovery and data use shared memory, with UDPv4
  restricted to 127.0.0.1 as the fallback for messages larger than the segment.
  useBuiltinTransports=false removes the stock transports, which multicast on
  every interface and, best effort, dropped ~40% of 640x480 frames at 30 Hz
  (docs/dds.md). Use together with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a
  ROS_DOMAIN_ID of the process's own.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>rgbd_pose_shm</transport_id>
      <type>SHM</type>
      <!-- 16 MB holds a 640x480 rgb8 + 16UC1 frame many times over. -->
      <segment_size>16777216</segment_size>
      <port_queue_capacity>1024</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>rgbd_pose_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="rgbd_pose_loopback" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>rgbd_pose_shm</transport_id>
        <transport_id>rgbd_pose_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
