<?xml version="1.0"?>
<!-- A generic small 6-DoF industrial arm (payload ~3 kg, reach ~0.54 m from the shoulder),
     standing in for the study's DH-Robotics PHI arm, whose exact geometry is not published.
     Assumed geometry (zero configuration = arm straight up, all joint frames parallel to base):
       base 0.12 m high; shoulder yaw (joint1, z) then shoulder pitch (joint2, y) 0.08 m higher;
       upper arm 0.22 m; forearm 0.20 m to the wrist roll (joint4, z); wrist pitch (joint5, y)
       0.06 m further; flange roll (joint6, z) 0.06 m further; tool0 on the flange face 0.01 m out.
     Links are aluminium-like cylinders: masses 3.0/2.0/2.2/1.4/0.6/0.5/0.1 kg, inertias those of
     solid cylinders about their centres. Joint limits ±(2.97, 2.36, 2.62, 3.05, 2.09, 6.28) rad,
     velocity limits 3.14 rad/s (joints 1-3) and 6.28 rad/s (4-6), effort limits 60/60/30/10/10/10 N·m.
     Harmonic drives: gear ratio 100, rotor inertia 2e-5/1e-5/5e-6 kg·m² (reflected 0.2/0.1/0.05). -->
<robot name="arm6" xmlns:drake="http://drake.mit.edu">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.06"/>
      <mass value="3.0"/>
      <inertia ixx="0.0063" ixy="0" ixz="0" iyy="0.0063" iyz="0" izz="0.0054"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.06"/>
      <geometry><cylinder radius="0.06" length="0.12"/></geometry>
      <material name="white"><color rgba="0.9 0.9 0.9 1"/></material>
    </visual>
  </link>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.04"/>
      <mass value="2.0"/>
      <inertia ixx="0.00231667" ixy="0" ixz="0" iyy="0.00231667" iyz="0" izz="0.0025"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.04"/>
      <geometry><cylinder radius="0.05" length="0.08"/></geometry>
      <material name="grey"><color rgba="0.5 0.5 0.55 1"/></material>
    </visual>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.12"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.97" upper="2.97" effort="60" velocity="3.14"/>
  </joint>
  <transmission type="SimpleTransmission" name="joint1_trans">
    <joint name="joint1"/>
    <actuator name="joint1_motor">
      <drake:rotor_inertia value="2e-05"/>
      <drake:gear_ratio value="100"/>
    </actuator>
  </transmission>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 0.11"/>
      <mass value="2.2"/>
      <inertia ixx="0.00975333" ixy="0" ixz="0" iyy="0.00975333" iyz="0" izz="0.00176"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.11"/>
      <geometry><cylinder radius="0.04" length="0.22"/></geometry>
      <material name="white"><color rgba="0.9 0.9 0.9 1"/></material>
    </visual>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.08"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.36" upper="2.36" effort="60" velocity="3.14"/>
  </joint>
  <transmission type="SimpleTransmission" name="joint2_trans">
    <joint name="joint2"/>
    <actuator name="joint2_motor">
      <drake:rotor_inertia value="2e-05"/>
      <drake:gear_ratio value="100"/>
    </actuator>
  </transmission>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 0.1"/>
      <mass value="1.4"/>
      <inertia ixx="0.00509542" ixy="0" ixz="0" iyy="0.00509542" iyz="0" izz="0.0008575"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1"/>
      <geometry><cylinder radius="0.035" length="0.2"/></geometry>
      <material name="grey"><color rgba="0.5 0.5 0.55 1"/></material>
    </visual>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0.22"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.62" upper="2.62" effort="30" velocity="3.14"/>
  </joint>
  <transmission type="SimpleTransmission" name="joint3_trans">
    <joint name="joint3"/>
    <actuator name="joint3_motor">
      <drake:rotor_inertia value="1e-05"/>
      <drake:gear_ratio value="100"/>
    </actuator>
  </transmission>
  <link name="link4">
    <inertial>
      <origin xyz="0 0 0.03"/>
      <mass value="0.6"/>
      <inertia ixx="0.000315" ixy="0" ixz="0" iyy="0.000315" iyz="0" izz="0.00027"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.03"/>
      <geometry><cylinder radius="0.03" length="0.06"/></geometry>
      <material name="white"><color rgba="0.9 0.9 0.9 1"/></material>
    </visual>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0 0.2"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.05" upper="3.05" effort="10" velocity="6.28"/>
  </joint>
  <transmission type="SimpleTransmission" name="joint4_trans">
    <joint name="joint4"/>
    <actuator name="joint4_motor">
      <drake:rotor_inertia value="5e-06"/>
      <drake:gear_ratio value="100"/>
    </actuator>
  </transmission>
  <link name="link5">
    <inertial>
      <origin xyz="0 0 0.03"/>
      <mass value="0.5"/>
      <inertia ixx="0.0002625" ixy="0" ixz="0" iyy="0.0002625" iyz="0" izz="0.000225"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.03"/>
      <geometry><cylinder radius="0.03" length="0.06"/></geometry>
      <material name="grey"><color rgba="0.5 0.5 0.55 1"/></material>
    </visual>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.06"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="10" velocity="6.28"/>
  </joint>
  <transmission type="SimpleTransmission" name="joint5_trans">
    <joint name="joint5"/>
    <actuator name="joint5_motor">
      <drake:rotor_inertia value="5e-06"/>
      <drake:gear_ratio value="100"/>
    </actuator>
  </transmission>
  <link name="link6">
    <inertial>
      <origin xyz="0 0 0.005"/>
      <mass value="0.1"/>
      <inertia ixx="2.33333e-05" ixy="0" ixz="0" iyy="2.33333e-05" iyz="0" izz="4.5e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.005"/>
      <geometry><cylinder radius="0.03" length="0.01"/></geometry>
      <material name="white"><color rgba="0.9 0.9 0.9 1"/></material>
    </visual>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0.06"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28" upper="6.28" effort="10" velocity="6.28"/>
  </joint>
  <transmission type="SimpleTransmission" name="joint6_trans">
    <joint name="joint6"/>
    <actuator name="joint6_motor">
      <drake:rotor_inertia value="5e-06"/>
      <drake:gear_ratio value="100"/>
    </actuator>
  </transmission>
  <link name="tool0"/>
  <joint name="tool0_joint" type="fixed">
    <parent link="link6"/>
    <child link="tool0"/>
    <origin xyz="0 0 0.01"/>
  </joint>
</robot>
