<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile used by every arm_ros process (set through FASTRTPS_DEFAULT_PROFILES_FILE unless
  the user already set one). Fast DDS's default shared-memory segment is 512 KB, smaller than one
  640x480 RGB image (921,600 bytes): best-effort camera topics then lose most frames. A 64 MB
  segment holds a few seconds of three such cameras. UDP stays enabled for other hosts.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>arm_ros_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <maxMessageSize>4194304</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>arm_ros_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="arm_ros_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>arm_ros_shm</transport_id>
        <transport_id>arm_ros_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
