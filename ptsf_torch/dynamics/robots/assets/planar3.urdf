<?xml version="1.0"?>
<robot name="planar3">
  <link name="base"/>
  <link name="link1">
    <inertial><origin xyz="0.5 0 0" rpy="0 0 0"/><mass value="1.0"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.08333333333333333" iyz="0" izz="0.08333333333333333"/></inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="0.4 0 0" rpy="0 0 0"/><mass value="0.8"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.04266666666666668" iyz="0" izz="0.04266666666666668"/></inertial>
  </link>
  <link name="link3">
    <inertial><origin xyz="0.3 0 0" rpy="0 0 0"/><mass value="0.6"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="0.018" iyz="0" izz="0.018"/></inertial>
  </link>
  <link name="tip"/>
  <joint name="joint1" type="revolute"><parent link="base"/><child link="link1"/><origin xyz="0.0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="200" velocity="10"/></joint>
  <joint name="joint2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="1.0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="200" velocity="10"/></joint>
  <joint name="joint3" type="revolute"><parent link="link2"/><child link="link3"/><origin xyz="0.8 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159" upper="3.14159" effort="200" velocity="10"/></joint>
  <joint name="tip_joint" type="fixed"><parent link="link3"/><child link="tip"/><origin xyz="0.6 0 0"/></joint>
</robot>
