cmake_minimum_required(VERSION 3.16)
project(metastable_msgs)
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(Python3 REQUIRED COMPONENTS Interpreter Development)
# The pip wheels' exported Python-generator targets name the include folder of the machine that
# built the wheels (/opt/python/...); point them at this interpreter's headers instead.
foreach(dep geometry_msgs std_msgs builtin_interfaces)
  if(TARGET ${dep}::${dep}__rosidl_generator_py)
    set_target_properties(${dep}::${dep}__rosidl_generator_py PROPERTIES
      INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS}")
  endif()
endforeach()
rosidl_generate_interfaces(${PROJECT_NAME} "msg/StepMotion.msg" "msg/SlopesAhead.msg" "msg/StepInfo.msg"
  "msg/StepState.msg" "msg/StepSlope.msg" "msg/PolicyChoice.msg"
  DEPENDENCIES std_msgs geometry_msgs)
ament_package()
