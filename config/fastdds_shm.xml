<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for large images between processes on one machine:
     a shared-memory transport with room for 1280x720 bgr8 frames (2.7 MB), plus UDPv4
     for discovery and remote peers. Use with FASTRTPS_DEFAULT_PROFILES_FILE=<this file>. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>calib_ros_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>16777216</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>calib_ros_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="calib_ros_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>calib_ros_shm</transport_id>
        <transport_id>calib_ros_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
