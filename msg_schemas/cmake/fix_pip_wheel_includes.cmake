# The PyPI ros-jazzy-* wheels export *__rosidl_generator_py targets whose include path points
# at the wheel build machine (/opt/python/...). Replace it with this interpreter's headers.
# In a regular ROS 2 install no target matches and this block does nothing.
find_package(Python3 COMPONENTS Interpreter Development NumPy)
get_property(_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(_target IN LISTS _imported)
  get_target_property(_includes ${_target} INTERFACE_INCLUDE_DIRECTORIES)
  if(_includes AND "${_includes}" MATCHES "/opt/python/")
    set_target_properties(${_target} PROPERTIES
      INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
  endif()
endforeach()
