<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.0</version>
  <description>
    tf2_msgs/msg/TFMessage only, generated at set-up (scripts/build_interfaces.sh): the pip wheels of
    ROS 2 Jazzy do not carry tf2_msgs. The definition is the standard one, so the type hash and the
    wire format are those of the real package.
  </description>
  <maintainer email="metastable@example.com">metastable developers</maintainer>
  <license>Apache-2.0</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
