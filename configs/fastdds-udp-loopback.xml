<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Opt-in Fast DDS profile for qmlp processes (README "Graph changes"):
    export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/configs/fastdds-udp-loopback.xml
  in the shell that starts `qmlp sim`, `qmlp swap` and any other qmlp process.

  With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (every qmlp process sets it) rmw_fastrtps adds
  Fast DDS's shared-memory and UDPv4 transports itself; a profile cannot take the shared-memory
  transport away. What this profile changes is where the participant *listens*: discovery and
  data on UDP 127.0.0.1 only (rmw's own default locator stays as well; multicast stays off, the
  initial peers stay 127.0.0.1, so nothing leaves the machine). Two processes with this profile
  then never open each other's shared-memory ports, and so never pay Fast DDS's port check
  (a sleep of 333 ms under the participant's send lock when the port's listener looks idle)
  when one joins: a `qmlp swap` from the command line no longer stalls the loop. A process
  without it (ros2 topic echo, rviz, a plain rclpy node) still listens on shared memory, and
  the qmlp processes still open its port when it joins: this profile does not help there.
  Heartbeats, lease durations and every other setting stay Fast DDS's defaults.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="qmlp_udp_loopback" is_default_profile="true">
    <rtps>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
      </builtin>
      <defaultUnicastLocatorList>
        <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
      </defaultUnicastLocatorList>
    </rtps>
  </participant>
</profiles>
