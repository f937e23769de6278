<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS (2.14, ROS 2 Jazzy) profile for camera-sized messages between processes on one host:
     a 32 MiB shared-memory segment instead of the default 512 KiB, so a 1280×720 rgb8 image (2.7 MB)
     goes through shared memory whole instead of as ~43 UDP fragments that a default socket buffer
     (net.core.rmem_default, 208 KiB here) loses under best-effort QoS. UDPv4 stays for other hosts.
     Use: FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/fastdds_large_frames.xml for the camera driver and
     the travpro node alike (docs/src/embedding/ros2.md). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>shm_large</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="travpro_large_frames" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>shm_large</transport_id>
          <transport_id>udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
