<?xml version="1.0"?>
<!-- A small arm with every supported joint type and tilted, off-axis joints. -->
<robot name="mixed">
  <link name="base"/><link name="slider"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="l4"/><link name="tool"/><link name="side"/>
  <joint name="lift" type="prismatic"><parent link="base"/><child link="slider"/><origin xyz="0 0 0.1" rpy="0.1 0 0"/><axis xyz="0 0 1"/><limit lower="0" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="yaw" type="continuous"><parent link="slider"/><child link="l1"/><origin xyz="0 0 0.2" rpy="0 0.2 0.3"/><axis xyz="0 0 1"/></joint>
  <joint name="pitch" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.05 0 0.1"/><axis xyz="0 1 0"/><limit lower="-2.0" upper="2.0" effort="1" velocity="1"/></joint>
  <joint name="fixed_mid" type="fixed"><parent link="l2"/><child link="l3"/><origin xyz="0.3 0 0" rpy="0.3 -0.2 0.1"/></joint>
  <joint name="elbow" type="revolute"><parent link="l3"/><child link="l4"/><origin xyz="0.05 0.02 0"/><axis xyz="0.6 0.8 0"/><limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
  <joint name="wrist" type="revolute"><parent link="l4"/><child link="tool"/><origin xyz="0.25 0 0" rpy="0 0 0.5"/><axis xyz="-1 0 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="side_joint" type="revolute"><parent link="l1"/><child link="side"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>
