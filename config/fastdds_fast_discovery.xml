<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS participant profile the nodes choose unless the user configures Fast DDS (see
     use_fast_discovery_profile in fastadapt_ros/ros_interface.py), and tests and demos use.
     A participant that starts later is found at an earlier one's next announcement (see
     docs/results/loop_speed.md), so: announce every 50 ms for the first 5 s, which outlasts a
     policy node's imports, and every 1 s after that instead of Fast DDS's 3 s. It changes no
     transport: which interfaces are used stays with ROS_AUTOMATIC_DISCOVERY_RANGE. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="fastadapt_fast_discovery" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <initialAnnouncements>
              <count>100</count>
              <period>
                <sec>0</sec>
                <nanosec>50000000</nanosec>
              </period>
            </initialAnnouncements>
            <leaseAnnouncement>
              <sec>1</sec>
              <nanosec>0</nanosec>
            </leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
