<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for full-size camera images between processes (rmw_fastrtps_cpp, ROS 2 Jazzy).
  Enable it for every process of the pipeline (camera driver, disparity_node, consumers):
      export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>
      export RMW_FASTRTPS_USE_QOS_FROM_XML=0     # QoS stays what each node asks for
  Same-host peers exchange samples through shared memory (a 64 MiB segment holds many 1242x375
  pairs), so nothing is fragmented into UDP datagrams; peers on other hosts use UDPv4 with 16 MiB
  socket buffers (the kernel caps them at net.core.rmem_max / wmem_max: raise those too).
  Measured in docs/BENCHMARKS.md ("Transport of full-size images").
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>cot_stereo_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>cot_stereo_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>16777216</sendBufferSize>
      <receiveBufferSize>16777216</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="cot_stereo_large_images" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>cot_stereo_shm</transport_id>
        <transport_id>cot_stereo_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
