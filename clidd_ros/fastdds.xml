<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS participant settings for clidd_ros processes (clidd_ros.runtime.configure_fastdds).

     Fast DDS's default transports are shared memory (same host) and UDPv4, with a 512 KiB
     shared-memory segment per participant. A best-effort message larger than the segment
     (640x480 rgb8 is 900 KiB) is fragmented through it, and most of them are lost: measured
     with the ROS 2 Jazzy PyPI wheels, 640x480 rgb8 at 30 Hz arrived 12-36 times out of 240.
     The same transports with an 8 MiB segment carried every image of 640x480, 1280x720 and
     1920x1080 rgb8 at 30 Hz (`clidd-bench transport`, docs/bench/transport.md). Each participant
     keeps its whole segment in /dev/shm (RAM) while it runs. What decides is the
     publisher's segment: start a camera driver with this file too
     (FASTRTPS_DEFAULT_PROFILES_FILE=<this file>); for images over 8 MiB copy it with a
     larger segment_size.
     Between hosts (UDP) the subscriber's socket buffer decides: 4 MiB, which the kernel caps
     at net.core.rmem_max; over UDP alone on one host it took 640x480 rgb8 at 30 Hz from 52
     to 160 of 240 (rmem_max 4 MiB). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>clidd_shm</transport_id>
      <type>SHM</type>
      <segment_size>8388608</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>clidd_udpv4</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="clidd_ros_large_images" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>clidd_shm</transport_id>
        <transport_id>clidd_udpv4</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
