<?xml version="1.0"?>
<!-- A small 3-joint arm (hinge, hinge, slide) written for the test suite: asymmetric
     inertias, offset centres of mass and tilted axes, so that M, C^T qd and g are generic. -->
<robot name="arm3">
  <link name="base"/>
  <link name="l1">
    <inertial><origin xyz="0.01 0.02 0.15" rpy="0.1 0.2 0.3"/><mass value="2.0"/>
      <inertia ixx="0.03" ixy="0.001" ixz="-0.002" iyy="0.025" iyz="0.0015" izz="0.01"/></inertial>
    <collision><geometry><cylinder radius="0.04" length="0.3"/></geometry></collision>
  </link>
  <link name="l2">
    <inertial><origin xyz="0.2 -0.01 0.03" rpy="0 0.3 0"/><mass value="1.5"/>
      <inertia ixx="0.004" ixy="0.0002" ixz="0.0001" iyy="0.02" iyz="-0.0003" izz="0.021"/></inertial>
    <collision><geometry><box size="0.4 0.05 0.05"/></geometry></collision>
  </link>
  <link name="l3">
    <inertial><origin xyz="0.02 0.03 -0.05" rpy="0 0 0"/><mass value="0.7"/>
      <inertia ixx="0.002" ixy="0" ixz="0.0001" iyy="0.0025" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/><origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="100" velocity="5"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0.0 0.05 0.3" rpy="0.2 0 0.1"/>
    <axis xyz="0 0.6 0.8"/><limit lower="-2" upper="2" effort="100" velocity="5"/>
  </joint>
  <joint name="j3" type="prismatic">
    <parent link="l2"/><child link="l3"/><origin xyz="0.4 0 0" rpy="0 0.4 0"/>
    <axis xyz="1 0 0"/><limit lower="-0.2" upper="0.2" effort="100" velocity="1"/>
  </joint>
</robot>
