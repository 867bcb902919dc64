<?xml version="1.0"?>
<package format="2">
  <name>ambfpp_launch</name>
  <version>0.1.0</version>
  <description>
    roslaunch files and example scene of the AMBF++ plugin node (tracker poses to AMBF
    objects and cameras). A plain folder: roslaunch finds it through ROS_PACKAGE_PATH,
    no catkin build is needed. The node itself is the Python package ambf_plugin.
  </description>
  <maintainer email="ambfpp@localhost">AMBF++ maintainers</maintainer>
  <license>BSD-3-Clause</license>

  <exec_depend>rospy</exec_depend>
  <exec_depend>roslaunch</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
</package>
