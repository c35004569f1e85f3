<!--
  Universal Robots UR5e, 6-DoF arm, mesh-free MJCF for warp_dmpc (torque control, no contacts).

  Parameters: the published manufacturer values as used by the MuJoCo Menagerie UR5e model
  (BSD-3-Clause): body frames (pos/quat relative to parent), masses, centres of mass, inertias
  (including the wrist_3 inertial quat), joint axes, ranges, torque limits, armature, flange site
  and the Menagerie "home" keyframe. Joint speed limits (pi rad/s on all joints) from the UR5e
  data sheet, stored as custom numeric "velocity_limit".

  Differences from Menagerie:
  - geometry is a handful of capsules/cylinders roughly following the links (no meshes); all
    geoms have contype=conaffinity=0 and never contribute mass (every body has an explicit
    inertial);
  - joint damping is 2.0 (shoulder pan/lift, elbow) and 0.5 (wrists), chosen for torque control,
    instead of Menagerie's 200/15 tuned for its position servos;
  - actuators are plain torque motors (gear 1, ctrlrange = published torque limit), not servos;
  - timestep 1 ms, Euler integrator.
-->
<mujoco model="ur5e">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>

  <asset>
    <material name="ur_blue" rgba="0.49 0.68 0.8 1"/>
    <material name="ur_grey" rgba="0.75 0.75 0.75 1"/>
    <material name="ur_black" rgba="0.1 0.1 0.1 1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 2" dir="0 0 -1" directional="true"/>
    <body name="base" pos="0 0 0" quat="0 0 0 -1">
      <inertial pos="0 0 0" mass="4.0" diaginertia="0.00443 0.00443 0.0072"/>
      <geom name="base_geom" type="cylinder" fromto="0 0 0 0 0 0.09" size="0.075" material="ur_black" contype="0" conaffinity="0"/>

      <body name="shoulder_link" pos="0 0 0.163" quat="1 0 0 0">
        <inertial pos="0 0 0" mass="3.7" diaginertia="0.0102675 0.0102675 0.00666"/>
        <joint name="shoulder_pan_joint" type="hinge" axis="0 0 1" range="-6.283185307179586 6.283185307179586" armature="0.1" damping="2.0" frictionloss="0" actuatorfrcrange="-150 150"/>
        <geom name="shoulder_geom" type="cylinder" fromto="0 0 -0.075 0 0 0.06" size="0.06" material="ur_blue" contype="0" conaffinity="0"/>

        <body name="upper_arm_link" pos="0 0.138 0" quat="1 0 1 0">
          <inertial pos="0 0 0.2125" mass="8.393" diaginertia="0.133886 0.133886 0.0151074"/>
          <joint name="shoulder_lift_joint" type="hinge" axis="0 1 0" range="-6.283185307179586 6.283185307179586" armature="0.1" damping="2.0" frictionloss="0" actuatorfrcrange="-150 150"/>
          <geom name="upper_arm_joint_geom" type="cylinder" fromto="0 -0.07 0 0 0.06 0" size="0.06" material="ur_blue" contype="0" conaffinity="0"/>
          <geom name="upper_arm_geom" type="capsule" fromto="0 0 0.06 0 0 0.38" size="0.05" material="ur_grey" contype="0" conaffinity="0"/>

          <body name="forearm_link" pos="0 -0.131 0.425" quat="1 0 0 0">
            <inertial pos="0 0 0.196" mass="2.275" diaginertia="0.0311796 0.0311796 0.004095"/>
            <joint name="elbow_joint" type="hinge" axis="0 1 0" range="-3.141592653589793 3.141592653589793" armature="0.1" damping="2.0" frictionloss="0" actuatorfrcrange="-150 150"/>
            <geom name="elbow_geom" type="cylinder" fromto="0 -0.05 0 0 0.17 0" size="0.055" material="ur_blue" contype="0" conaffinity="0"/>
            <geom name="forearm_geom" type="capsule" fromto="0 0 0.05 0 0 0.35" size="0.038" material="ur_grey" contype="0" conaffinity="0"/>

            <body name="wrist_1_link" pos="0 0 0.392" quat="1 0 1 0">
              <inertial pos="0 0.127 0" mass="1.219" diaginertia="0.0025599 0.0025599 0.0021942"/>
              <joint name="wrist_1_joint" type="hinge" axis="0 1 0" range="-6.283185307179586 6.283185307179586" armature="0.1" damping="0.5" frictionloss="0" actuatorfrcrange="-28 28"/>
              <geom name="wrist_1_geom" type="cylinder" fromto="0 -0.04 0 0 0.1 0" size="0.04" material="ur_blue" contype="0" conaffinity="0"/>

              <body name="wrist_2_link" pos="0 0.127 0" quat="1 0 0 0">
                <inertial pos="0 0 0.1" mass="1.219" diaginertia="0.0025599 0.0025599 0.0021942"/>
                <joint name="wrist_2_joint" type="hinge" axis="0 0 1" range="-6.283185307179586 6.283185307179586" armature="0.1" damping="0.5" frictionloss="0" actuatorfrcrange="-28 28"/>
                <geom name="wrist_2_geom" type="cylinder" fromto="0 0 -0.03 0 0 0.06" size="0.04" material="ur_blue" contype="0" conaffinity="0"/>

                <body name="wrist_3_link" pos="0 0 0.1" quat="1 0 0 0">
                  <inertial pos="0 0.0771683 0" quat="1 0 0 1" mass="0.1889" diaginertia="0.000132134 9.90863e-05 9.90863e-05"/>
                  <joint name="wrist_3_joint" type="hinge" axis="0 1 0" range="-6.283185307179586 6.283185307179586" armature="0.1" damping="0.5" frictionloss="0" actuatorfrcrange="-28 28"/>
                  <geom name="wrist_3_geom" type="cylinder" fromto="0 -0.04 0 0 0.085 0" size="0.04" material="ur_blue" contype="0" conaffinity="0"/>
                  <geom name="flange_geom" type="cylinder" fromto="0 0.085 0 0 0.1 0" size="0.032" material="ur_black" contype="0" conaffinity="0"/>
                  <site name="flange" pos="0 0.1 0" quat="-1 1 0 0" size="0.01" rgba="1 0 0 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder_pan_joint_motor" joint="shoulder_pan_joint" gear="1" ctrlrange="-150 150"/>
    <motor name="shoulder_lift_joint_motor" joint="shoulder_lift_joint" gear="1" ctrlrange="-150 150"/>
    <motor name="elbow_joint_motor" joint="elbow_joint" gear="1" ctrlrange="-150 150"/>
    <motor name="wrist_1_joint_motor" joint="wrist_1_joint" gear="1" ctrlrange="-28 28"/>
    <motor name="wrist_2_joint_motor" joint="wrist_2_joint" gear="1" ctrlrange="-28 28"/>
    <motor name="wrist_3_joint_motor" joint="wrist_3_joint" gear="1" ctrlrange="-28 28"/>
  </actuator>

  <custom>
    <!-- joint speed limits, rad/s, in joint order (UR5e data sheet: pi rad/s on every joint) -->
    <numeric name="velocity_limit" data="3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793"/>
  </custom>

  <keyframe>
    <!-- Menagerie home: q = (-pi/2, -pi/2, pi/2, -pi/2, -pi/2, 0) -->
    <key name="home" qpos="-1.5707963267948966 -1.5707963267948966 1.5707963267948966 -1.5707963267948966 -1.5707963267948966 0"/>
  </keyframe>
</mujoco>
