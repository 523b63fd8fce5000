<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for large point clouds between processes on one machine.

  Use it by exporting, in every process of the graph (the LiDAR driver or bag player, the localizer
  and any subscriber):
      export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
      export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/fastdds_shm.xml   (Fast DDS 2.x)
      export FASTDDS_DEFAULT_PROFILES_FILE=/path/to/fastdds_shm.xml    (Fast DDS 3.x name)

  Why: Fast DDS's default shared-memory segment is 512 KB, so a 1-2 MB PointCloud2 does not fit and
  goes over UDP in 64 KB fragments; with best-effort (sensor-data) QoS a single lost fragment drops the
  whole cloud (60-65 % of 1.6 MB clouds lost at 10 Hz on loopback). A 16 MB segment carries each cloud
  in one piece. UDPv4 stays enabled so that nodes on other machines are still discovered and served.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>bevdiffloc_shm</transport_id>
      <type>SHM</type>
      <!-- 16 MiB: room for several multi-megabyte clouds in flight. -->
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>bevdiffloc_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="bevdiffloc_shm_participant" is_default_profile="true">
    <rtps>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>bevdiffloc_shm</transport_id>
        <transport_id>bevdiffloc_udp</transport_id>
      </userTransports>
    </rtps>
  </participant>
</profiles>
