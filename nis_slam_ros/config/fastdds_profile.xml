<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile shared by every NIS-SLAM node and test (nis_slam_ros.dds applies it through
  FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE).

  Why: with Fast DDS defaults (512 KiB shared-memory segment) 640x480 images at 30 Hz arrive
  at ~13 Hz with best-effort QoS and 8 MB MapUpdate messages are lost. A 64 MiB shared-memory
  segment per participant plus a UDPv4 fallback delivers all of them.

  Scope: single machine. UDP is bound to the loopback interface only, so no user data or
  discovery traffic leaves the machine (nis_slam_ros.dds also sets
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless already set). To run nodes across machines,
  point FASTDDS_DEFAULT_PROFILES_FILE at a copy of this file without the interfaceWhiteList.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <!-- Shared memory between processes of this machine: large samples (images, maps). -->
    <transport_descriptor>
      <transport_id>nis_slam_shm</transport_id>
      <type>SHM</type>
      <!-- Bytes of the participant's shared-memory segment in /dev/shm: 64 MiB. -->
      <segment_size>67108864</segment_size>
      <!-- Buffers a port queue holds before writers block / drop (best effort). -->
      <port_queue_capacity>512</port_queue_capacity>
    </transport_descriptor>
    <!-- UDPv4 on loopback only: discovery to 127.0.0.1 and a fallback path for data. -->
    <transport_descriptor>
      <transport_id>nis_slam_udp_localhost</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="nis_slam_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>nis_slam_shm</transport_id>
        <transport_id>nis_slam_udp_localhost</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
