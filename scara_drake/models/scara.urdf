<?xml version="1.0"?>
<!--
  4-DOF SCARA manipulator for scara_drake: the single source of physical parameters.

  Provenance. Rigatos et al. (Robotica 2023) take their parameters from their ref. [2],
  which is not available; these values are the project's documented assumption:
    * kinematics of an Adept Cobra 600 class robot: l1 = 0.325 m, l2 = 0.275 m,
      quill stroke 0.21 m;
    * masses m = (8.0, 5.0, 1.5, 1.0) kg for arm 1, arm 2, quill, tool;
    * centres of mass of the arms at mid-link: d1 = l1/2, d2 = l2/2; quill and tool
      centres of mass on the quill axis (the paper's model assumes this);
    * I_i = m_i kappa_i^2 about the vertical axis through the centre of mass:
      slender rods for the arms (kappa^2 = l^2/12), a solid cylinder of radius 0.02 m
      for the quill (kappa^2 = r^2/2) and a solid disk of radius 0.05 m for the tool;
    * viscous friction b = (1.0, 0.5, 2.0, 0.01) in N*m*s/rad (revolute) and
      N*s/m (prismatic), written as joint damping;
    * joint limits: theta1 +-105 deg, theta2 +-150 deg, theta3 in [0, 0.21] m,
      theta4 +-360 deg.  Effort limits are the project's assumption too.

  Joint order and signs follow the paper (eq. 1-3): shoulder theta1 (revolute, +z),
  elbow theta2 (revolute, +z), quill theta3 (prismatic, +z, positive up) and wrist
  theta4 (revolute, -z).  The wrist's -z axis gives M14 = M24 = -p5 and the upward
  prismatic axis gives the gravity term +p4*g on theta3.
  Only izz of the arm, quill and tool inertias enters the dynamics (all joint axes
  are vertical); ixx and iyy are those of the same rod, cylinder and disk.
-->
<robot name="scara">
  <material name="base_grey"><color rgba="0.35 0.35 0.38 1"/></material>
  <material name="arm_orange"><color rgba="0.95 0.45 0.10 1"/></material>
  <material name="arm_blue"><color rgba="0.15 0.40 0.85 1"/></material>
  <material name="quill_steel"><color rgba="0.80 0.80 0.82 1"/></material>
  <material name="tool_green"><color rgba="0.10 0.70 0.30 1"/></material>

  <link name="base">
    <visual>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <geometry><box size="0.24 0.24 0.04"/></geometry>
      <material name="base_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.21" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.34"/></geometry>
      <material name="base_grey"/>
    </visual>
  </link>

  <link name="arm1">
    <inertial>
      <origin xyz="0.1625 0 0" rpy="0 0 0"/>
      <mass value="8.0"/>
      <!-- rod of length l1 along x: izz = iyy = m1*l1^2/12; ixx = m1*r^2/2 with r = 0.04 -->
      <inertia ixx="0.0064" ixy="0" ixz="0" iyy="0.07041666666666667" iyz="0" izz="0.07041666666666667"/>
    </inertial>
    <visual>
      <origin xyz="0.1625 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.325 0.09 0.06"/></geometry>
      <material name="arm_orange"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.07"/></geometry>
      <material name="arm_orange"/>
    </visual>
  </link>

  <link name="arm2">
    <inertial>
      <origin xyz="0.1375 0 0" rpy="0 0 0"/>
      <mass value="5.0"/>
      <!-- rod of length l2 along x: izz = iyy = m2*l2^2/12; ixx = m2*r^2/2 with r = 0.035 -->
      <inertia ixx="0.0030625" ixy="0" ixz="0" iyy="0.031510416666666666" iyz="0" izz="0.031510416666666666"/>
    </inertial>
    <visual>
      <origin xyz="0.1375 0 0.09" rpy="0 0 0"/>
      <geometry><box size="0.275 0.08 0.05"/></geometry>
      <material name="arm_blue"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.09" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.06"/></geometry>
      <material name="arm_blue"/>
    </visual>
    <visual>
      <origin xyz="0.275 0 0.09" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.06"/></geometry>
      <material name="arm_blue"/>
    </visual>
  </link>

  <link name="quill">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <!-- solid cylinder r = 0.02 m, length 0.30 m along z: izz = m3*r^2/2 -->
      <inertia ixx="0.01140" ixy="0" ixz="0" iyy="0.01140" iyz="0" izz="0.0003"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.02" length="0.30"/></geometry>
      <material name="quill_steel"/>
    </visual>
  </link>

  <link name="tool">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <!-- solid disk r = 0.05 m, thickness 0.02 m: izz = m4*r^2/2 -->
      <inertia ixx="0.0006583333333333333" ixy="0" ixz="0" iyy="0.0006583333333333333" iyz="0" izz="0.00125"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.02"/></geometry>
      <material name="tool_green"/>
    </visual>
    <visual>
      <origin xyz="0.03 0 -0.04" rpy="0 0 0"/>
      <geometry><box size="0.012 0.03 0.06"/></geometry>
      <material name="tool_green"/>
    </visual>
    <visual>
      <origin xyz="-0.03 0 -0.04" rpy="0 0 0"/>
      <geometry><box size="0.012 0.03 0.06"/></geometry>
      <material name="tool_green"/>
    </visual>
  </link>

  <joint name="shoulder" type="revolute">
    <parent link="base"/>
    <child link="arm1"/>
    <origin xyz="0 0 0.38" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.8325957145940461" upper="1.8325957145940461" effort="150" velocity="6.5"/>
    <dynamics damping="1.0" friction="0"/>
  </joint>

  <joint name="elbow" type="revolute">
    <parent link="arm1"/>
    <child link="arm2"/>
    <origin xyz="0.325 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6179938779914944" upper="2.6179938779914944" effort="80" velocity="10"/>
    <dynamics damping="0.5" friction="0"/>
  </joint>

  <joint name="quill" type="prismatic">
    <parent link="arm2"/>
    <child link="quill"/>
    <!-- theta3 = 0: quill fully down (its lower end 0.26 m below the elbow plane) -->
    <origin xyz="0.275 0 -0.11" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="0.21" effort="300" velocity="1.1"/>
    <dynamics damping="2.0" friction="0"/>
  </joint>

  <joint name="wrist" type="revolute">
    <parent link="quill"/>
    <child link="tool"/>
    <origin xyz="0 0 -0.16" rpy="0 0 0"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="10" velocity="25"/>
    <dynamics damping="0.01" friction="0"/>
  </joint>

  <transmission type="SimpleTransmission" name="shoulder_trans">
    <actuator name="shoulder_motor"/>
    <joint name="shoulder"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission type="SimpleTransmission" name="elbow_trans">
    <actuator name="elbow_motor"/>
    <joint name="elbow"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission type="SimpleTransmission" name="quill_trans">
    <actuator name="quill_motor"/>
    <joint name="quill"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission type="SimpleTransmission" name="wrist_trans">
    <actuator name="wrist_motor"/>
    <joint name="wrist"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
</robot>
