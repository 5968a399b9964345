<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of every process of the vial insertion stack (rmw_fastrtps_cpp, the RMW of
  ROS 2 Jazzy), loaded through FASTRTPS_DEFAULT_PROFILES_FILE (tools/env.sh, vial_system, the
  tests' conftest.py set it; set it yourself for processes started otherwise).

  Why: with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST the RMW sends everything over UDP on the
  loopback, shared memory off. A 230 kB DIGIT frame is many fragments; under load a fragment is
  sometimes dropped, and a reliable reader asks for it again only when the writer's next
  heartbeat (or its next sample) arrives. Fast DDS's default heartbeat period is 3 s (its
  WriterTimes documentation); in lockstep the bridge publishes nothing more until the frame is
  acknowledged, so the repair waited up to 3 s and the bridge, after its 2 s lockstep_timeout,
  dropped the tracker (measured: a tactile trial failed "monitor 'digit_tracker' went silent
  while armed"). A 50 ms heartbeat bounds the repair near 50 ms, for a few hundred small
  messages a second across the graph.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="vial_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>50000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
