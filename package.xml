<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fastadapt_ros</name>
  <version>0.1.0</version>
  <description>Meta-train fast-adapting (variBAD, HyperX, RL2) agents and run them on ROS 2: a simulation node for MuJoCo task distributions and a policy node that updates its belief and acts at every transition.</description>
  <maintainer email="maintainers@fastadapt-ros.dev">fastadapt_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- PyTorch, MuJoCo, gymnasium, safetensors and mcap come from PyPI: see requirements.txt. -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-yaml</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
