<!--
  Franka Emika Panda, 7-DoF arm with a fixed (rigid, fingerless) hand, mesh-free MJCF for
  warp_dmpc (torque control, no contacts).

  Parameters: the published manufacturer values as used by the MuJoCo Menagerie Panda model
  (BSD-3-Clause): body frames (pos/quat relative to parent), masses, centres of mass, full
  inertia tensors (fullinertia = "ixx iyy izz ixy ixz iyz"), joint axes (every joint about its
  body's z), ranges, torque limits, speed limits, armature 0.1, damping 1 and the home pose.

  Differences from Menagerie:
  - geometry is a handful of capsules/cylinders roughly following the links (no meshes); all
    geoms have contype=conaffinity=0 and never contribute mass (every body has an explicit
    inertial);
  - the hand is a single fixed body (hand mass/inertia only, no finger joints or finger bodies);
  - actuators are plain torque motors (gear 1, ctrlrange = published torque limit), not servos;
  - timestep 1 ms, Euler integrator.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>

  <asset>
    <material name="panda_white" rgba="0.95 0.95 0.95 1"/>
    <material name="panda_dark" rgba="0.25 0.25 0.25 1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 2" dir="0 0 -1" directional="true"/>
    <body name="link0" pos="0 0 0" quat="1 0 0 0">
      <inertial pos="-0.041018 -0.00014 0.049974" mass="0.629769" fullinertia="0.00315 0.00388 0.004285 8.2904e-7 0.00015 8.2299e-6"/>
      <geom name="link0_geom" type="cylinder" fromto="0 0 0 0 0 0.14" size="0.08" material="panda_white" contype="0" conaffinity="0"/>
      <geom name="link0_rear_geom" type="capsule" fromto="-0.1 0 0.05 0 0 0.05" size="0.05" material="panda_white" contype="0" conaffinity="0"/>

      <body name="link1" pos="0 0 0.333" quat="1 0 0 0">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="joint1" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" damping="1.0" frictionloss="0" actuatorfrcrange="-87 87"/>
        <geom name="link1_geom" type="capsule" fromto="0 0 -0.18 0 0 -0.03" size="0.06" material="panda_white" contype="0" conaffinity="0"/>

        <body name="link2" pos="0 0 0" quat="1 -1 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" type="hinge" axis="0 0 1" range="-1.7628 1.7628" armature="0.1" damping="1.0" frictionloss="0" actuatorfrcrange="-87 87"/>
          <geom name="link2_joint_geom" type="cylinder" fromto="0 0 -0.065 0 0 0.065" size="0.06" material="panda_white" contype="0" conaffinity="0"/>
          <geom name="link2_geom" type="capsule" fromto="0 0 0 0 -0.19 0" size="0.06" material="panda_white" contype="0" conaffinity="0"/>

          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" damping="1.0" frictionloss="0" actuatorfrcrange="-87 87"/>
            <geom name="link3_geom" type="capsule" fromto="0 0 -0.13 0 0 0" size="0.06" material="panda_white" contype="0" conaffinity="0"/>
            <geom name="link3_offset_geom" type="capsule" fromto="0 0 0 0.0825 0 0" size="0.055" material="panda_white" contype="0" conaffinity="0"/>

            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" type="hinge" axis="0 0 1" range="-3.0718 -0.0698" armature="0.1" damping="1.0" frictionloss="0" actuatorfrcrange="-87 87"/>
              <geom name="link4_joint_geom" type="cylinder" fromto="0 0 -0.06 0 0 0.06" size="0.055" material="panda_dark" contype="0" conaffinity="0"/>
              <geom name="link4_geom" type="capsule" fromto="0 0 0 0 0.1 0" size="0.055" material="panda_white" contype="0" conaffinity="0"/>

              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" damping="1.0" frictionloss="0" actuatorfrcrange="-12 12"/>
                <!-- the elbow lies at (0.0825, 0, -0.384) in this frame -->
                <geom name="link5_elbow_geom" type="capsule" fromto="0.0825 0 -0.284 0 0 -0.22" size="0.05" material="panda_white" contype="0" conaffinity="0"/>
                <geom name="link5_geom" type="capsule" fromto="0 0 -0.22 0 0 -0.04" size="0.05" material="panda_white" contype="0" conaffinity="0"/>

                <body name="link6" pos="0 0 0" quat="1 1 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" type="hinge" axis="0 0 1" range="-0.0175 3.7525" armature="0.1" damping="1.0" frictionloss="0" actuatorfrcrange="-12 12"/>
                  <geom name="link6_joint_geom" type="cylinder" fromto="0 0 -0.05 0 0 0.03" size="0.05" material="panda_dark" contype="0" conaffinity="0"/>
                  <geom name="link6_geom" type="capsule" fromto="0 0 0 0.088 0 0" size="0.045" material="panda_white" contype="0" conaffinity="0"/>

                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" damping="1.0" frictionloss="0" actuatorfrcrange="-12 12"/>
                    <geom name="link7_geom" type="cylinder" fromto="0 0 -0.04 0 0 0.09" size="0.045" material="panda_white" contype="0" conaffinity="0"/>
                    <geom name="link7_flange_geom" type="cylinder" fromto="0 0 0.09 0 0 0.107" size="0.035" material="panda_dark" contype="0" conaffinity="0"/>

                    <!-- hand: fixed to link7 (no joint, no fingers) -->
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial pos="-0.01 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand_geom" type="cylinder" fromto="0 0 0 0 0 0.05" size="0.04" material="panda_white" contype="0" conaffinity="0"/>
                      <geom name="hand_bar_geom" type="capsule" fromto="0 -0.08 0.06 0 0.08 0.06" size="0.025" material="panda_white" contype="0" conaffinity="0"/>
                      <site name="flange" pos="0 0 0" size="0.01" rgba="1 0 0 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="joint1_motor" joint="joint1" gear="1" ctrlrange="-87 87"/>
    <motor name="joint2_motor" joint="joint2" gear="1" ctrlrange="-87 87"/>
    <motor name="joint3_motor" joint="joint3" gear="1" ctrlrange="-87 87"/>
    <motor name="joint4_motor" joint="joint4" gear="1" ctrlrange="-87 87"/>
    <motor name="joint5_motor" joint="joint5" gear="1" ctrlrange="-12 12"/>
    <motor name="joint6_motor" joint="joint6" gear="1" ctrlrange="-12 12"/>
    <motor name="joint7_motor" joint="joint7" gear="1" ctrlrange="-12 12"/>
  </actuator>

  <custom>
    <!-- joint speed limits, rad/s, in joint order -->
    <numeric name="velocity_limit" data="2.175 2.175 2.175 2.175 2.61 2.61 2.61"/>
  </custom>

  <keyframe>
    <key name="home" qpos="0 0 0 -1.57079 0 1.57079 -0.7853"/>
  </keyframe>
</mujoco>
