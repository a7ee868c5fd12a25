<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The Fast DDS profile of every process the project starts (sim_bridge.ros_process.ensure_local_discovery
  names it in FASTRTPS_DEFAULT_PROFILES_FILE unless you named a profiles file of your own there or in
  FASTDDS_DEFAULT_PROFILES_FILE: yours is then used instead, and this one is not loaded).

  One setting: the heartbeat period of every reliable DataWriter, 100 ms instead of Fast DDS 2.14's
  3 s. A reader acknowledges, and asks for what it missed, only in answer to a heartbeat, so:
  - a reader that missed a sample (a recorder descheduled while its shared-memory queue was full) holds
    every later sample of that topic back until the repair, now within ~0.1 s, not up to 3 s;
  - a writer's wait until every reader has acknowledged everything (the bridge and the policy node at
    exit, sim_bridge.ros_process.wait_until_acked) now ends ~0.1 s after the last sample, not 0.6-3 s.
  A writer with nothing unacknowledged sends no periodic heartbeat, so an idle topic costs nothing.

  rmw_fastrtps starts each publisher from this default DataWriter profile and then writes the ROS QoS
  over it (history, depth, reliability, durability, deadline, lifespan, liveliness); the heartbeat is
  not among them, so it stays as set here. Participants and discovery keep Fast DDS's defaults.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="qmlp_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
