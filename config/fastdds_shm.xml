<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for large LiDAR scans (Fast DDS 2.14, ROS 2 Jazzy rmw_fastrtps_cpp).

  The default shared-memory segment of Fast DDS is 512 KB. A 2 MB PointCloud2 (120k points)
  is cut into many fragments that do not fit in it at once, and with best-effort QoS
  (rclpy qos_profile_sensor_data) most scans are dropped before they are complete. This
  profile gives every participant a 32 MB shared-memory segment (room for about 15 such
  scans) and keeps UDPv4 for other machines and for discovery.

  Use it for every process of the system (drivers, bag players and covariance_node):
    export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/dbicp_ros/config/fastdds_shm.xml
    export FASTDDS_DEFAULT_PROFILES_FILE=$FASTRTPS_DEFAULT_PROFILES_FILE   # Fast DDS 3.x name
  RMW_FASTRTPS_USE_QOS_FROM_XML is not needed: only the participant transports change.
  Shared memory is used between processes of the same user on one machine; across machines
  the traffic goes over UDPv4 as without the profile.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>dbicp_shm_32mb</transport_id>
        <type>SHM</type>
        <!-- 32 MiB: bytes of shared memory each participant allocates for outgoing data. -->
        <segment_size>33554432</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>dbicp_udpv4</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="dbicp_large_scans" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>dbicp_shm_32mb</transport_id>
          <transport_id>dbicp_udpv4</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
