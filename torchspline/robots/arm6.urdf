<?xml version="1.0"?>
<!--
  arm6: a 6-DOF revolute arm with UR-like kinematics (base yaw, shoulder and elbow pitch, three wrist
  joints), written for torchspline's kinematics examples and tests. Lengths in metres, angles in
  radians, velocity limits in rad/s (the URDF has no acceleration limits).

  At q = 0 the arm points straight up (the elbow is stretched: a singular configuration). Every
  origin is a pure translation (rpy = 0) by a number exactly representable in float32: pytorch-
  kinematics parses URDF origins in float32, so these offsets stay exact in a float64 chain.
  Axes: joint 1 about z (base yaw), joints 2-4 about y (shoulder, elbow, wrist 1), joint 5 about z
  (wrist 2), joint 6 about y (wrist 3, the flange); the tool frame sits 7.8 cm past the flange
  along the flange's y axis. Reach from the shoulder: about 1 m.
-->
<robot name="arm6">
  <link name="base_link">
    <visual><geometry><cylinder radius="0.075" length="0.09375"/></geometry></visual>
  </link>
  <link name="shoulder_link"/>
  <link name="upper_arm_link"/>
  <link name="forearm_link"/>
  <link name="wrist_1_link"/>
  <link name="wrist_2_link"/>
  <link name="wrist_3_link"/>
  <link name="tool0"/>

  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0.09375" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" effort="150" velocity="1.5"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0.125 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="150" velocity="1.5"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="0 -0.09375 0.4375" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.75" upper="2.75" effort="150" velocity="2.0"/>
  </joint>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="0 0 0.390625" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.0" upper="3.0" effort="28" velocity="3.0"/>
  </joint>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0 0.09375 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" effort="28" velocity="3.0"/>
  </joint>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0 0 0.09375" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.0" upper="3.0" effort="28" velocity="3.0"/>
  </joint>
  <joint name="tool0_fixed_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="tool0"/>
    <origin xyz="0 0.078125 0" rpy="0 0 0"/>
  </joint>
</robot>
