<!--
  A user's arm for the tests: a made-up 6-DoF serial arm about half the UR5e's size (upper arm
  0.22 m, forearm 0.19 m, wrist offsets 0.05-0.06 m), not one of the shipped models. Torque motors
  (ctrlrange = the joint's torque limit), hinge joints with ranges, explicit inertials (slender
  rods: m L^2 / 12 across, small along), a `flange` site, a `home` keyframe and joint speed limits
  as custom numeric `velocity_limit`, as the shipped models have. Armature 0.02 stands for a small
  arm's reflected motor inertia; it keeps the wrists' effective inertia far above their links'.
-->
<mujoco model="arm6">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>

  <default>
    <geom contype="0" conaffinity="0" rgba="0.6 0.65 0.7 1"/>
    <joint type="hinge" armature="0.02" frictionloss="0"/>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0">
      <inertial pos="0 0 0.04" mass="1.5" diaginertia="0.002 0.002 0.002"/>
      <geom type="cylinder" fromto="0 0 0 0 0 0.06" size="0.05"/>

      <body name="shoulder" pos="0 0 0.1">
        <inertial pos="0 0 0" mass="1.0" diaginertia="0.0015 0.0015 0.001"/>
        <joint name="j1" axis="0 0 1" range="-6.283185307179586 6.283185307179586" damping="0.5" actuatorfrcrange="-30 30"/>
        <geom type="cylinder" fromto="0 0 -0.04 0 0 0.04" size="0.04"/>

        <body name="upper_arm" pos="0 0.07 0" quat="1 0 1 0">
          <inertial pos="0 0 0.11" mass="1.2" diaginertia="0.0050 0.0050 0.0006"/>
          <joint name="j2" axis="0 1 0" range="-3.141592653589793 3.141592653589793" damping="0.5" actuatorfrcrange="-30 30"/>
          <geom type="capsule" fromto="0 0 0.03 0 0 0.2" size="0.03"/>

          <body name="forearm" pos="0 -0.06 0.22">
            <inertial pos="0 0 0.095" mass="0.6" diaginertia="0.0019 0.0019 0.0002"/>
            <joint name="j3" axis="0 1 0" range="-2.9 2.9" damping="0.5" actuatorfrcrange="-15 15"/>
            <geom type="capsule" fromto="0 0 0.03 0 0 0.17" size="0.022"/>

            <body name="wrist_1" pos="0 0 0.19" quat="1 0 1 0">
              <inertial pos="0 0.06 0" mass="0.3" diaginertia="0.0002 0.0002 0.00015"/>
              <joint name="j4" axis="0 1 0" range="-6.283185307179586 6.283185307179586" damping="0.1" actuatorfrcrange="-5 5"/>
              <geom type="cylinder" fromto="0 -0.02 0 0 0.05 0" size="0.022"/>

              <body name="wrist_2" pos="0 0.06 0">
                <inertial pos="0 0 0.05" mass="0.3" diaginertia="0.0002 0.0002 0.00015"/>
                <joint name="j5" axis="0 0 1" range="-6.283185307179586 6.283185307179586" damping="0.1" actuatorfrcrange="-5 5"/>
                <geom type="cylinder" fromto="0 0 -0.015 0 0 0.035" size="0.022"/>

                <body name="wrist_3" pos="0 0 0.05">
                  <inertial pos="0 0.035 0" mass="0.1" diaginertia="0.00004 0.00003 0.00003"/>
                  <joint name="j6" axis="0 1 0" range="-6.283185307179586 6.283185307179586" damping="0.1" actuatorfrcrange="-5 5"/>
                  <geom type="cylinder" fromto="0 -0.02 0 0 0.045 0" size="0.02"/>
                  <site name="flange" pos="0 0.05 0" quat="-1 1 0 0" size="0.008" rgba="1 0 0 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="j1_motor" joint="j1" gear="1" ctrlrange="-30 30"/>
    <motor name="j2_motor" joint="j2" gear="1" ctrlrange="-30 30"/>
    <motor name="j3_motor" joint="j3" gear="1" ctrlrange="-15 15"/>
    <motor name="j4_motor" joint="j4" gear="1" ctrlrange="-5 5"/>
    <motor name="j5_motor" joint="j5" gear="1" ctrlrange="-5 5"/>
    <motor name="j6_motor" joint="j6" gear="1" ctrlrange="-5 5"/>
  </actuator>

  <custom>
    <!-- joint speed limits, rad/s, in joint order -->
    <numeric name="velocity_limit" data="3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793"/>
  </custom>

  <keyframe>
    <!-- upper arm up, forearm forward, flange pointing down -->
    <key name="home" qpos="0 -1.5707963267948966 1.5707963267948966 -1.5707963267948966 -1.5707963267948966 0"/>
  </keyframe>
</mujoco>
