<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>terrain_node</name>
  <version>0.1.0</version>
  <description>Terrain node of metastable: per-step slopes drawn from N(mean, sigma^2) snapped to the slope set S (or replayed from a file), published as the true slope and the policy's lookahead. A thin adapter over the metastable Python library (src/metastable), which it needs on the Python path.</description>
  <maintainer email="metastable@example.com">metastable developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>metastable_node_common</exec_depend>
  <exec_depend>metastable_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>metastable</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-numba</exec_depend>

  <test_depend>metastable_launch</test_depend>
  <test_depend>sensor_msgs</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>ament_copyright</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
