<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for acv_ros: a 32 MB shared-memory segment, for camera-sized images between
  processes on one machine.

  With Fast DDS's default transports a participant's shared-memory segment is 0.5 MB, so each
  1 MB image falls back to UDP fragments; with best-effort QoS at 30 Hz most of them are lost.
  Load it in every process of the pipeline (camera driver or bag player, stereo_node and its
  subscribers):

    export FASTDDS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix acv_ros)/share/acv_ros/config/fastdds_shm.xml
    export FASTRTPS_DEFAULT_PROFILES_FILE=$FASTDDS_DEFAULT_PROFILES_FILE   # Fast DDS 2.x (Humble, Jazzy)

  UDPv4 stays enabled for discovery and for peers on other machines.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>acv_shm</transport_id>
        <type>SHM</type>
        <!-- 32 MB: room for several 1242x375 colour pairs and their 32FC1 results. -->
        <segment_size>33554432</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>acv_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="acv_ros_shm" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>acv_shm</transport_id>
          <transport_id>acv_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
