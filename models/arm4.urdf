<?xml version="1.0"?>
<!-- A small 4-dof arm for ptsf_drake (the second robot of the reuse tests).
     Not a real product: a vertical base column, a yaw joint "j1" (z) and
     three pitch joints "j2".."j4" (y), links along their z axes, solid-
     cylinder inertias. Frames: "base" welded to the world, "tool" at the
     end of link4. Joint damping 0.3 N m s/rad; torque limits in <limit>. -->
<robot name="arm4">
  <material name="arm4_blue"><color rgba="0.15 0.3 0.6 1"/></material>
  <link name="world"/>
  <link name="base">
    <visual><origin xyz="0 0 0.05"/><geometry><cylinder length="0.1" radius="0.08"/></geometry><material name="arm4_blue"/></visual>
  </link>
  <joint name="world_to_base" type="fixed"><parent link="world"/><child link="base"/><origin xyz="0 0 0"/></joint>
  <link name="link1">
    <inertial><origin xyz="0 0 0.1"/><mass value="3"/><inertia ixx="0.011875" ixy="0" ixz="0" iyy="0.011875" iyz="0" izz="0.00375"/></inertial>
    <visual><origin xyz="0 0 0.1"/><geometry><cylinder length="0.2" radius="0.05"/></geometry><material name="arm4_blue"/></visual>
  </link>
  <link name="link2">
    <inertial><origin xyz="0 0 0.2"/><mass value="2"/><inertia ixx="0.0274667" ixy="0" ixz="0" iyy="0.0274667" iyz="0" izz="0.0016"/></inertial>
    <visual><origin xyz="0 0 0.2"/><geometry><cylinder length="0.4" radius="0.04"/></geometry><material name="arm4_blue"/></visual>
  </link>
  <link name="link3">
    <inertial><origin xyz="0 0 0.175"/><mass value="1.2"/><inertia ixx="0.0126175" ixy="0" ixz="0" iyy="0.0126175" iyz="0" izz="0.000735"/></inertial>
    <visual><origin xyz="0 0 0.175"/><geometry><cylinder length="0.35" radius="0.035"/></geometry><material name="arm4_blue"/></visual>
  </link>
  <link name="link4">
    <inertial><origin xyz="0 0 0.06"/><mass value="0.4"/><inertia ixx="0.00057" ixy="0" ixz="0" iyy="0.00057" iyz="0" izz="0.00018"/></inertial>
    <visual><origin xyz="0 0 0.06"/><geometry><cylinder length="0.12" radius="0.03"/></geometry><material name="arm4_blue"/></visual>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" effort="80" velocity="3.0"/>
    <dynamics damping="0.3" friction="0.0"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.9" upper="1.9" effort="80" velocity="3.0"/>
    <dynamics damping="0.3" friction="0.0"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="40" velocity="3.0"/>
    <dynamics damping="0.3" friction="0.0"/>
  </joint>
  <joint name="j4" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="0 0 0.35" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="10" velocity="3.0"/>
    <dynamics damping="0.3" friction="0.0"/>
  </joint>
  <link name="tool"/>
  <joint name="tool_fixed" type="fixed"><parent link="link4"/><child link="tool"/><origin xyz="0 0 0.12"/></joint>
  <transmission name="j1_transmission" type="SimpleTransmission">
    <actuator name="j1_motor"/><joint name="j1"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission name="j2_transmission" type="SimpleTransmission">
    <actuator name="j2_motor"/><joint name="j2"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission name="j3_transmission" type="SimpleTransmission">
    <actuator name="j3_motor"/><joint name="j3"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission name="j4_transmission" type="SimpleTransmission">
    <actuator name="j4_motor"/><joint name="j4"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
</robot>
