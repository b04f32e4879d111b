<?xml version="1.0"?>
<!--
  The two-link arm of the paper (Section 4; Liu Jinkun's two-link benchmark).

  Planar arm in the world x-z plane, both joints rotating about -y, so that with
  q = 0 the arm lies along +x (horizontal) and increasing q1 lifts it (gravity
  along -z).  With these parameters Pinocchio reproduces the paper's closed forms

      p1 = I1 + m1 lc1^2 + m2 l1^2 = 2.90     p2 = I2 + m2 lc2^2 = 0.76
      p3 = m2 l1 lc2 = 0.87   p4 = m1 lc1 + m2 l1 = 3.04   p5 = m2 lc2 = 0.87

  with l1 = 1 (forced by p3 = p5 l1), lc1 = lc2 = 0.5 (mid-link COMs, our choice),
  m1 = 2.6, m2 = 1.74, I1 = 0.51, I2 = 0.325 (about the COM, around the joint axis).
  See docs/two_link_arm.md for the derivation.  l2 = 1 only places the tool frame;
  it does not enter M, C or G.
-->
<robot name="dsmc_two_link">
  <material name="base_grey"><color rgba="0.35 0.35 0.38 1"/></material>
  <material name="link_blue"><color rgba="0.20 0.45 0.80 1"/></material>
  <material name="link_orange"><color rgba="0.95 0.55 0.15 1"/></material>

  <link name="base_link">
    <visual>
      <origin xyz="0 0 -0.1" rpy="0 0 0"/>
      <geometry><box size="0.2 0.2 0.2"/></geometry>
      <material name="base_grey"/>
    </visual>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="150" velocity="15"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="2.6"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.51" iyz="0" izz="0.51"/>
    </inertial>
    <visual>
      <origin xyz="0.5 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.04" length="1.0"/></geometry>
      <material name="link_blue"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.07" length="0.1"/></geometry>
      <material name="base_grey"/>
    </visual>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="100" velocity="15"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="1.74"/>
      <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.325" iyz="0" izz="0.325"/>
    </inertial>
    <visual>
      <origin xyz="0.5 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.03" length="1.0"/></geometry>
      <material name="link_orange"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.055" length="0.09"/></geometry>
      <material name="base_grey"/>
    </visual>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="link2"/>
    <child link="tool"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="tool">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.05"/></geometry>
      <material name="base_grey"/>
    </visual>
  </link>
</robot>
