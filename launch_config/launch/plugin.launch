<?xml version="1.0"?>
<!-- The AMBF++ plugin node: tracker poses in, AMBF body and camera commands out.

     ROS_PACKAGE_PATH=$PWD/launch_config:$ROS_PACKAGE_PATH roslaunch ambfpp_launch plugin.launch [config:=my_scene.yaml]

     config      the scene YAML (keys: launch_config/README.md); default: the example scene
     node_name   ROS node name; its status is published on /<node_name>/status
     python      interpreter for the node (default: $AMBFPP_PYTHON, else the checkout's .venv, else python3)
-->
<launch>
  <arg name="config" default="$(find ambfpp_launch)/config/scene.yaml"/>
  <arg name="node_name" default="ambfpp_plugin"/>
  <arg name="python" default="$(optenv AMBFPP_PYTHON)"/>

  <node pkg="ambfpp_launch" type="ambfpp_plugin_node" name="$(arg node_name)"
        args="--config $(arg config)" output="screen" required="true">
    <env name="AMBFPP_PYTHON" value="$(arg python)"/>
  </node>
</launch>
