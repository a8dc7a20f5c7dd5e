<?xml version="1.0"?>
<robot name="ur5e_plug">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <mass value="4"/>
      <inertia ixx="0.0061" ixy="0" ixz="0" iyy="0.0061" iyz="0" izz="0.0056"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.09"/></geometry>
      <material name="rgba_0.55_0.58_0.62_1.00"><color rgba="0.55 0.58 0.62 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.09"/></geometry>
    </collision>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283" upper="6.283" effort="150.0" velocity="3.14"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="shoulder_link">
    <inertial>
      <origin xyz="0 -0.00193 0.13689" rpy="0 0 0"/>
      <mass value="3.761"/>
      <inertia ixx="0.511661" ixy="0" ixz="0" iyy="0.511661" iyz="0" izz="1.00677"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.13"/></geometry>
      <material name="rgba_0.20_0.35_0.55_1.00"><color rgba="0.2 0.35 0.55 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.08125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.051" length="0.1625"/></geometry>
      <material name="rgba_0.55_0.58_0.62_1.00"><color rgba="0.55 0.58 0.62 1"/></material>
    </visual>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0.1625" rpy="1.57079633 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283" upper="6.283" effort="150.0" velocity="3.14"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="upper_arm_link">
    <inertial>
      <origin xyz="-0.2125 0 0.11336" rpy="0 0 0"/>
      <mass value="8.058"/>
      <inertia ixx="0.627164" ixy="0" ixz="0" iyy="0.627164" iyz="0" izz="1.01175"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.054" length="0.118"/></geometry>
      <material name="rgba_0.20_0.35_0.55_1.00"><color rgba="0.2 0.35 0.55 1"/></material>
    </visual>
    <visual>
      <origin xyz="-0.2125 0 0" rpy="0 1.57079633 3.14159265"/>
      <geometry><cylinder radius="0.0459" length="0.425"/></geometry>
      <material name="rgba_0.55_0.58_0.62_1.00"><color rgba="0.55 0.58 0.62 1"/></material>
    </visual>
    <collision>
      <origin xyz="-0.2125 0 0" rpy="0 1.57079633 3.14159265"/>
      <geometry><cylinder radius="0.0459" length="0.317"/></geometry>
    </collision>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.425 0 0" rpy="0 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="150.0" velocity="3.14"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="forearm_link">
    <inertial>
      <origin xyz="-0.2422 0 0.0265" rpy="0 0 0"/>
      <mass value="2.846"/>
      <inertia ixx="0.28762" ixy="0" ixz="0" iyy="0.28762" iyz="0" izz="0.502277"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.09"/></geometry>
      <material name="rgba_0.20_0.35_0.55_1.00"><color rgba="0.2 0.35 0.55 1"/></material>
    </visual>
    <visual>
      <origin xyz="-0.1961 0 0" rpy="0 1.57079633 3.14159265"/>
      <geometry><cylinder radius="0.034" length="0.3922"/></geometry>
      <material name="rgba_0.55_0.58_0.62_1.00"><color rgba="0.55 0.58 0.62 1"/></material>
    </visual>
    <collision>
      <origin xyz="-0.1961 0 0" rpy="0 1.57079633 3.14159265"/>
      <geometry><cylinder radius="0.034" length="0.3122"/></geometry>
    </collision>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.3922 0 0" rpy="0 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283" upper="6.283" effort="28.0" velocity="6.28"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="wrist_1_link">
    <inertial>
      <origin xyz="0 -0.01634 0.1315" rpy="0 0 0"/>
      <mass value="1.37"/>
      <inertia ixx="0.0524482" ixy="0" ixz="0" iyy="0.0524482" iyz="0" izz="0.100839"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.035" length="0.08"/></geometry>
      <material name="rgba_0.20_0.35_0.55_1.00"><color rgba="0.2 0.35 0.55 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.06665" rpy="0 0 0"/>
      <geometry><cylinder radius="0.02975" length="0.1333"/></geometry>
      <material name="rgba_0.55_0.58_0.62_1.00"><color rgba="0.55 0.58 0.62 1"/></material>
    </visual>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0 0 0.1333" rpy="1.57079633 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283" upper="6.283" effort="28.0" velocity="6.28"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="wrist_2_link">
    <inertial>
      <origin xyz="0 0.01634 0.0979" rpy="0 0 0"/>
      <mass value="1.3"/>
      <inertia ixx="0.051475" ixy="0" ixz="0" iyy="0.051475" iyz="0" izz="0.100796"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.035" length="0.08"/></geometry>
      <material name="rgba_0.20_0.35_0.55_1.00"><color rgba="0.2 0.35 0.55 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.04985" rpy="0 0 0"/>
      <geometry><cylinder radius="0.02975" length="0.0997"/></geometry>
      <material name="rgba_0.55_0.58_0.62_1.00"><color rgba="0.55 0.58 0.62 1"/></material>
    </visual>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0 0 0.0997" rpy="-1.57079633 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283" upper="6.283" effort="28.0" velocity="6.28"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="wrist_3_link">
    <inertial>
      <origin xyz="0 0 0.098441" rpy="0 0 0"/>
      <mass value="0.365"/>
      <inertia ixx="0.0503952" ixy="0" ixz="0" iyy="0.0503952" iyz="0" izz="0.100187"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.032" length="0.074"/></geometry>
      <material name="rgba_0.20_0.35_0.55_1.00"><color rgba="0.2 0.35 0.55 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.0498" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0272" length="0.0996"/></geometry>
      <material name="rgba_0.55_0.58_0.62_1.00"><color rgba="0.55 0.58 0.62 1"/></material>
    </visual>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="flange"/>
    <origin xyz="0 0 0.0996" rpy="0 -0 0"/>
  </joint>
  <link name="flange">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/>
    </inertial>
  </link>
  <joint name="ft_sensor_joint" type="fixed">
    <parent link="flange"/>
    <child link="tool_mount"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="tool_mount">
    <inertial>
      <origin xyz="0 0 0.0391666667" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0002"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.035" length="0.02"/></geometry>
      <material name="rgba_0.30_0.30_0.32_1.00"><color rgba="0.3 0.3 0.32 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><box size="0.05 0.05 0.03"/></geometry>
      <material name="rgba_0.15_0.15_0.17_1.00"><color rgba="0.15 0.15 0.17 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.0725" rpy="0 0 0"/>
      <geometry><box size="0.018 0.018 0.045"/></geometry>
      <material name="rgba_0.95_0.95_0.90_1.00"><color rgba="0.95 0.95 0.9 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><box size="0.05 0.05 0.03"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.0725" rpy="0 0 0"/>
      <geometry><box size="0.018 0.018 0.045"/></geometry>
    </collision>
  </link>
  <joint name="tcp_joint" type="fixed">
    <parent link="tool_mount"/>
    <child link="tcp"/>
    <origin xyz="0 0 0.095" rpy="0 0 0"/>
  </joint>
  <link name="tcp">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
  </link>
  <joint name="wrist_camera_joint" type="fixed">
    <parent link="tool_mount"/>
    <child link="wrist_camera"/>
    <origin xyz="0.06 0 0.01" rpy="0 -0.35 0"/>
  </joint>
  <link name="wrist_camera">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-07" ixy="0" ixz="0" iyy="1e-07" iyz="0" izz="1e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.02 0.04 0.02"/></geometry>
      <material name="rgba_0.10_0.10_0.10_1.00"><color rgba="0.1 0.1 0.1 1"/></material>
    </visual>
  </link>
</robot>
