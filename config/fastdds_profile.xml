<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for the node processes of a piezo_flapper_ros graph: reliable writers
  send a heartbeat every 0.1 s instead of Fast DDS's default 3 s.

  Used by every node process piezo_flapper_ros.graph.Graph starts (experiment runs, the
  campaign, the tests) unless FASTDDS_DEFAULT_PROFILES_FILE is already set. With
  `ros2 run`, export it yourself:
      export FASTDDS_DEFAULT_PROFILES_FILE=<share>/piezo_flapper_ros/config/fastdds_profile.xml

  Why (docs/faults.md): a reliable reader that misses a sample asks for it again only
  when the writer's next heartbeat tells it what it missed, and it delivers nothing newer
  until the gap is filled. A pi_controller SIGKILLed and started again into a running
  500 Hz real-time graph was measured here to receive its measurements 1.4-4.7 s late,
  falling further behind, every drive it sent stale at the plant: with the default
  heartbeat the loop came back 5.1-6.1 s after the kill in 2 of 4 runs and not within
  the run (7.5 s) in the other 2; with 0.1 s, 2.1-2.4 s after the kill in 4 of 4 (the
  restarted process takes ~2 s to start). A 3 s participant lease instead (the dead
  reader forgotten sooner) did not help: 0 of 4.

  The price: one heartbeat per writer and matched reader every 0.1 s.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <data_writer profile_name="piezo_flapper_ros_writer" is_default_profile="true">
      <times>
        <heartbeat_period>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeat_period>
      </times>
    </data_writer>
  </profiles>
</dds>
