<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for the graph `birotor fly` and `birotor bench loop` start (birotor.graph.graph_env
  points FASTRTPS_DEFAULT_PROFILES_FILE here unless the environment already names a profiles file).
  rmw_fastrtps starts every DataWriter from this default profile and then applies the ROS QoS
  (reliability, durability, history, depth, deadline, lifespan, liveliness): the two timings below are
  the only change, and only for writers.

  nackSupressionDuration (Fast DDS default 0): after a reliable writer sends a sample to a reader it
  ignores that reader's NACKs for this long (the sample may still be in flight). With 0 the writer arms
  a zero-length timer for every sample and every reader, and its event thread wakes to expire it: in a
  lockstep flight the sim's event thread took 790 ms of CPU per 10 s wall (83 us a step), the PD's 290,
  the mux's 330; with 50 ms, 60, 20 and 90 ms (tests/test_dds_profile.py, README "Performance").
  On one host (shared memory) a sample is lost only when a reader's port overflows; its repair then
  waits for the next heartbeat after the window, so the periodic heartbeat is shortened from 3 s to
  100 ms to bound it (a heartbeat only goes out while a sample is unacknowledged).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_writer profile_name="birotor_default_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
        <nackSupressionDuration>
          <sec>0</sec>
          <nanosec>50000000</nanosec>
        </nackSupressionDuration>
      </times>
    </data_writer>
  </profiles>
</dds>
