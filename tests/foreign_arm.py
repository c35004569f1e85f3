"""A foreign MJCF the project did not write (mesh inertia, defaults, degrees, a rotated pedestal,
welded bodies, joint anchors): the robots, dynamics and paths tests share it."""


def box_obj(path, half):
    """A closed box mesh as Wavefront OBJ (MuJoCo computes its inertia from the volume)."""
    verts = [(sx * half[0], sy * half[1], sz * half[2]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    faces = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    lines = [f"v {x} {y} {z}" for x, y, z in verts] + ["f " + " ".join(map(str, f)) for f in faces]
    path.write_text("\n".join(lines) + "\n")


FOREIGN = """
<mujoco model="foreign">
  <compiler angle="degree" meshdir="{meshdir}"/>
  <option timestep="0.002"/>
  <asset><mesh name="box" file="box.obj"/></asset>
  <default><joint damping="0.3" armature="0.02"/></default>
  <worldbody>
    <body name="pedestal" pos="0.1 -0.2 0.4" quat="0.9 0.1 0.3 0.2">
      <geom type="box" size="0.1 0.1 0.1" mass="5"/>
      <body name="l1" pos="0 0 0.1" euler="10 20 30">
        <joint name="a1" axis="0.2 0.3 1" pos="0.02 0 0.01" stiffness="3" springref="10"/>
        <geom type="mesh" mesh="box" density="800"/>
        <body name="l2" pos="0.1 0.05 0.2">
          <joint name="a2" axis="0 1 0" range="-100 100" ref="15"/>
          <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.03"/>
          <body name="bracket" pos="0.25 0 0" quat="0.7 0 0.7 0">
            <geom type="cylinder" size="0.03 0.05" mass="0.4"/>
            <body name="l3" pos="0 0 0.05">
              <joint name="a3" axis="1 0 0" pos="0 0 0.02"/>
              <inertial pos="0.01 0.02 0.05" quat="0.9 0.2 0.1 0.3" mass="0.7" diaginertia="0.003 0.002 0.001"/>
              <body name="tool" pos="0 0 0.1" euler="0 45 0">
                <geom type="box" size="0.02 0.03 0.04" mass="0.2"/>
                <site name="flange" pos="0 0 0.05" euler="0 0 90"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
