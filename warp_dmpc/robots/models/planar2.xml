<!--
  Planar two-link arm (the test plant of Lutes et al.), MJCF for warp_dmpc (torque control,
  no contacts).

  Parameters (a simple, documented choice; FACTS leaves them open):
  - two links of length 1 m and mass 1 kg, each mass centred on its link (com at 0.5 m);
    thin-rod inertia: m l^2 / 12 = 1/12 kg m^2 about the two axes perpendicular to the link,
    1e-4 kg m^2 about the link's long (x) axis;
  - both hinges turn about the y axis (axis "0 -1 0"), so the arm moves in the vertical x-z plane
    with gravity (0 0 -9.81) in the plane;
  - link1's origin (joint1) is at the world origin, not raised (there is no floor and no contacts,
    so the arm may swing below z = 0);
  - zero angles = arm stretched out horizontally along +x; positive angles turn counter-clockwise
    in the x-z plane (from +x towards +z, i.e. lifting the arm), so the tip is at
    x = cos(q1) + cos(q1 + q2), z = sin(q1) + sin(q1 + q2);
  - torque limit 50 N m and speed limit 5 rad/s on both joints, ranges +-pi (joint1) and +-2.9
    (joint2), armature 0.01, damping 0.05 (chosen for torque control);
  - home q = (0.5, 1.0): q1 measured from +x, q2 relative to link1 (elbow bent, non-singular).
  Geometry: capsules/cylinders only, contype=conaffinity=0, no geom mass (explicit inertials).
  Timestep 1 ms, Euler integrator.
-->
<mujoco model="planar2">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>

  <asset>
    <material name="link_blue" rgba="0.3 0.5 0.8 1"/>
    <material name="joint_dark" rgba="0.2 0.2 0.2 1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 -2 3" dir="0 0.5 -1" directional="true"/>
    <!-- fixed pivot housing at the world origin -->
    <geom name="base_geom" type="cylinder" fromto="0 0.06 0 0 0.12 0" size="0.06" material="joint_dark" contype="0" conaffinity="0"/>

    <body name="link1" pos="0 0 0">
      <inertial pos="0.5 0 0" mass="1" diaginertia="1e-4 0.08333333333333333 0.08333333333333333"/>
      <joint name="joint1" type="hinge" axis="0 -1 0" range="-3.141592653589793 3.141592653589793" armature="0.01" damping="0.05" frictionloss="0" actuatorfrcrange="-50 50"/>
      <geom name="joint1_geom" type="cylinder" fromto="0 -0.05 0 0 0.05 0" size="0.05" material="joint_dark" contype="0" conaffinity="0"/>
      <geom name="link1_geom" type="capsule" fromto="0 0 0 1 0 0" size="0.03" material="link_blue" contype="0" conaffinity="0"/>

      <body name="link2" pos="1 0 0">
        <inertial pos="0.5 0 0" mass="1" diaginertia="1e-4 0.08333333333333333 0.08333333333333333"/>
        <joint name="joint2" type="hinge" axis="0 -1 0" range="-2.9 2.9" armature="0.01" damping="0.05" frictionloss="0" actuatorfrcrange="-50 50"/>
        <geom name="joint2_geom" type="cylinder" fromto="0 -0.045 0 0 0.045 0" size="0.045" material="joint_dark" contype="0" conaffinity="0"/>
        <geom name="link2_geom" type="capsule" fromto="0 0 0 1 0 0" size="0.025" material="link_blue" contype="0" conaffinity="0"/>
        <site name="flange" pos="1 0 0" size="0.02" rgba="1 0 0 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="joint1_motor" joint="joint1" gear="1" ctrlrange="-50 50"/>
    <motor name="joint2_motor" joint="joint2" gear="1" ctrlrange="-50 50"/>
  </actuator>

  <custom>
    <!-- joint speed limits, rad/s, in joint order -->
    <numeric name="velocity_limit" data="5 5"/>
  </custom>

  <keyframe>
    <key name="home" qpos="0.5 1.0"/>
  </keyframe>
</mujoco>
