<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile used by every gevbev process (FASTRTPS_DEFAULT_PROFILES_FILE).
     The default shared-memory segment (512 KB) loses most best-effort messages above 512 KB
     and slows reliable ones; point clouds and CPMs are larger. A 32 MB segment fixes both.
     UDP is limited to loopback so that discovery never leaves the machine. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>gevbev_shm</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>33554432</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>gevbev_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="gevbev_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>gevbev_shm</transport_id>
        <transport_id>gevbev_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
