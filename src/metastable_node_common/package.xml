<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>metastable_node_common</name>
  <version>0.1.0</version>
  <description>Process runtime shared by the metastable ROS 2 nodes: SIGINT/SIGTERM handling, executor choice, the spin loop and main().</description>
  <maintainer email="metastable@example.com">metastable developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
