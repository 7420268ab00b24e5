<?xml version="1.0" encoding="UTF-8"?>
<!--
  dnce_ros nodes' Fast DDS defaults (sim_bridge.wire.bound_message_memory loads this file when
  the user has configured no Fast DDS XML of their own). It is what rmw_fastrtps_cpp (Jazzy)
  sets by itself, with one change: endpoint histories allocate each sample's payload when it
  arrives and free it when the sample is taken (DYNAMIC) instead of keeping every payload
  buffer at the largest size it ever held (PREALLOCATED_WITH_REALLOC, rmw's choice). With
  rmw's choice, a reader that once queued megabyte messages keeps that memory for good, and a
  stream of messages of growing sizes raises it again and again.
  Because RMW_FASTRTPS_USE_QOS_FROM_XML=1 makes rmw leave all of these to this file, the rest
  restates rmw's own settings: synchronous publishing, no data sharing, and realloc histories
  for discovery (which carries messages larger than 5000 bytes).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="dnce_ros_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <readerHistoryMemoryPolicy>PREALLOCATED_WITH_REALLOC</readerHistoryMemoryPolicy>
          <writerHistoryMemoryPolicy>PREALLOCATED_WITH_REALLOC</writerHistoryMemoryPolicy>
        </builtin>
      </rtps>
    </participant>
    <data_writer profile_name="dnce_ros_writer" is_default_profile="true">
      <qos>
        <publishMode>
          <kind>SYNCHRONOUS</kind>
        </publishMode>
        <data_sharing>
          <kind>OFF</kind>
        </data_sharing>
      </qos>
      <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
    </data_writer>
    <data_reader profile_name="dnce_ros_reader" is_default_profile="true">
      <qos>
        <data_sharing>
          <kind>OFF</kind>
        </data_sharing>
      </qos>
      <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
    </data_reader>
  </profiles>
</dds>
