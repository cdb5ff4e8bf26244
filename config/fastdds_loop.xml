<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of `gpmpc loop` (FASTRTPS_DEFAULT_PROFILES_FILE): a 16 MB shared-memory segment, so
     that 921 kB rgb8 frames travel by shared memory instead of as UDP fragments, which the default
     512 kB segment forces and which best-effort readers then lose. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="gpmpc_loop" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
