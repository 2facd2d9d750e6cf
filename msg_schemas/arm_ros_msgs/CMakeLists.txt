cmake_minimum_required(VERSION 3.16)
project(arm_ros_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

# The ROS 2 wheels export their *__rosidl_generator_py targets with the include directories of the
# interpreter that built the wheels (/opt/python/...). Point them at this interpreter's Python and
# NumPy headers, or the generated C extension cannot compile.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
foreach(dep builtin_interfaces std_msgs service_msgs type_description_interfaces)
  if(TARGET ${dep}::${dep}__rosidl_generator_py)
    set_target_properties(${dep}::${dep}__rosidl_generator_py PROPERTIES
      INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
  endif()
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ArmReward.msg"
  "msg/InterventionEvent.msg"
  DEPENDENCIES builtin_interfaces std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
