<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS participant profile for local runs, tests and demos: the default profile sends
     its first participant announcements every 20 ms instead of 100 ms, so a node that starts
     later is discovered in a fraction of a second on loopback. It changes no transport: which
     interfaces are used stays with ROS_AUTOMATIC_DISCOVERY_RANGE (LOCALHOST in tests). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="fastadapt_fast_discovery" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <initialAnnouncements>
              <count>20</count>
              <period>
                <sec>0</sec>
                <nanosec>20000000</nanosec>
              </period>
            </initialAnnouncements>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
