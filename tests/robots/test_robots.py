"""The shipped models and the serial-chain reader, including the models it must refuse."""

import mujoco
import numpy as np
import pytest
from foreign_arm import FOREIGN, box_obj  # tests/foreign_arm.py

from warp_dmpc.core.errors import ModelFormatError, UnknownRobotError
from warp_dmpc.jobs.check import compare_with_mujoco
from warp_dmpc.robots import MODELS_DIR, RobotModel

# Published figures (shared/robots/FACTS.md): joints, torque limits, speed limits, moving mass.
EXPECTED = {
    "ur5e": (6, [150, 150, 150, 28, 28, 28], [np.pi] * 6, 20.9949 - 4.0),
    "panda": (7, [87, 87, 87, 87, 12, 12, 12], [2.175] * 4 + [2.61] * 3, 17.421901 - 0.629769),
    "planar2": (2, [50, 50], [5, 5], 2.0),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_shipped_model_parameters(robots, name):
    r = robots[name]
    n, torque, speed, mass = EXPECTED[name]
    assert r.n == n
    np.testing.assert_allclose(r.torque_limit, torque)
    np.testing.assert_allclose(r.velocity_limit, speed)
    assert r.total_mass == pytest.approx(mass, abs=1e-6)
    assert r.flange_site == "flange" and r.flange_link == n - 1
    assert r.mjcf_path.parent == MODELS_DIR and len(r.mjcf_sha256) == 64
    assert np.all(np.isfinite(r.joint_range)) and np.all(r.joint_range[:, 0] < r.joint_range[:, 1])
    assert np.all(r.home_q >= r.joint_range[:, 0]) and np.all(r.home_q <= r.joint_range[:, 1])
    assert r.integrator == "Euler" and r.timestep == pytest.approx(1e-3)


def test_home_poses_hold_under_gravity_compensation(robots, cpu_dynamics):
    """At home the gravity torque is inside the limits for every shipped arm."""
    for name, r in robots.items():
        g = cpu_dynamics[name].bias_forces(r.home_q[None], np.zeros((1, r.n)))[0]
        assert np.all(np.abs(g) < r.torque_limit), name


def test_ur5e_home_flange_matches_published_kinematics(cpu_dynamics, robots):
    """UR5e DH: flange height 0.1625 + 0.425 - 0.0996 - ... = 0.488 m, reach 0.392 + 0.0997 m."""
    kin = cpu_dynamics["ur5e"].kinematics(robots["ur5e"].home_q[None])
    x, y, z = kin.flange_pos[0]
    assert z == pytest.approx(0.488, abs=2e-3)
    assert abs(y) == pytest.approx(0.492, abs=2e-3)


def test_panda_hand_is_merged_into_link7(robots):
    r = robots["panda"]
    assert r.link_names[-1] == "link7" and r.body_to_link["hand"][0] == 6
    assert r.mass[-1] == pytest.approx(0.735522 + 0.73)


def test_unknown_robot_name():
    with pytest.raises(UnknownRobotError, match="unknown robot 'ur10'"):
        RobotModel.from_mjcf("ur10")


def test_missing_mjcf(tmp_path):
    with pytest.raises(UnknownRobotError, match="not found"):
        RobotModel.from_mjcf(tmp_path / "nope.xml")


def test_malformed_mjcf(tmp_path):
    path = tmp_path / "bad.xml"
    path.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ModelFormatError, match="MuJoCo cannot load"):
        RobotModel.from_mjcf(path)


CHAIN = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <body name="b1"><joint name="j1" {j1}/><geom type="capsule" size="0.05" fromto="0 0 0 0 0 0.3"/>
      <body name="b2" pos="0 0 0.3"><joint name="j2" type="hinge" axis="0 1 0"/>
        <geom type="capsule" size="0.04" fromto="0 0 0 0.3 0 0"/><site name="flange" pos="0.3 0 0"/>
      </body>
      {extra}
    </body>
  </worldbody>
  {tail}
</mujoco>
"""


def _write(tmp_path, j1='type="hinge" axis="0 0 1"', extra="", tail=""):
    path = tmp_path / "arm.xml"
    path.write_text(CHAIN.format(j1=j1, extra=extra, tail=tail))
    return path


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"j1": 'type="free"'}, "joint 'j1' is a free joint"),
        ({"j1": 'type="ball"'}, "joint 'j1' is a ball joint"),
        ({"j1": 'type="slide" axis="0 0 1"'}, "joint 'j1' is a slide joint"),
        (
            {"extra": '<body name="side" pos="0 0.2 0"><joint name="j3" axis="1 0 0"/><geom size="0.05"/></body>'},
            "body 'side' branches off 'b1'",
        ),
        (
            {"extra": '<body name="two"><joint name="ja"/><joint name="jb" axis="1 0 0"/><geom size="0.05"/></body>'},
            "body 'two' has 2 joints",
        ),
        (
            {"tail": '<tendon><fixed name="t1"><joint joint="j1" coef="1"/><joint joint="j2" coef="1"/></fixed></tendon>'},
            "tendon 't1'",
        ),
        ({"tail": '<equality><joint name="e1" joint1="j1" joint2="j2"/></equality>'}, "equality constraint 'e1'"),
    ],
)
def test_unsupported_models_are_refused_by_name(tmp_path, kwargs, message):
    with pytest.raises(ModelFormatError, match=message):
        RobotModel.from_mjcf(_write(tmp_path, **kwargs))


def test_missing_flange_site_is_refused(tmp_path):
    path = tmp_path / "arm.xml"
    path.write_text(CHAIN.format(j1='axis="0 0 1"', extra="", tail="").replace('<site name="flange"', '<site name="tcp"'))
    with pytest.raises(ModelFormatError, match=r"no site or body named 'flange' .*sites tcp; links and bodies"):
        RobotModel.from_mjcf(path)
    assert RobotModel.from_mjcf(path, flange="tcp").flange_site == "tcp"


def test_a_body_named_as_the_flange_gets_a_site_at_its_origin():
    """`--flange wrist_3_link` on the UR5e: the flange is that link's frame (a site added to a copy of
    the MJCF, named apart from the model's own `flange` site); the dynamics are the shipped model's."""
    shipped, body = RobotModel.from_mjcf("ur5e"), RobotModel.from_mjcf("ur5e", flange="wrist_3_link")
    assert body.flange_frame == "wrist_3_link" and body.flange_site == "flange_1"
    assert body.link_names[body.flange_link] == "wrist_3_link" and body.source_path == MODELS_DIR / "ur5e.xml"
    np.testing.assert_array_equal(body.flange_pos, 0.0)
    np.testing.assert_array_equal(body.flange_quat, [1, 0, 0, 0])
    for name in ("tree_pos", "tree_quat", "joint_axis", "mass", "com", "inertia", "torque_limit", "home_q"):
        np.testing.assert_array_equal(getattr(body, name), getattr(shipped, name), err_msg=name)
    assert body.point_on("wrist_3_link")[0] == body.flange_link
    with pytest.raises(ModelFormatError, match=r"no site or body named 'gripper'.*sites flange; links and bodies base"):
        RobotModel.from_mjcf("ur5e", flange="gripper")


def test_foreign_mjcf_with_meshes_matches_mujoco(tmp_path):
    """An MJCF we did not write: mesh inertia, defaults, degrees, a rotated pedestal, welded
    bodies between links, joint anchors off the body origin, springs, ref angles."""
    box_obj(tmp_path / "box.obj", (0.05, 0.04, 0.1))
    path = tmp_path / "foreign.xml"
    path.write_text(FOREIGN.format(meshdir=tmp_path))
    robot = RobotModel.from_mjcf(path)
    assert robot.n == 3 and robot.link_names == ("l1", "l2", "l3")
    assert robot.body_to_link["tool"][0] == 2 and robot.body_to_link["pedestal"][0] == -1
    m = mujoco.MjModel.from_xml_path(str(path))
    assert robot.mass.sum() == pytest.approx(m.body_mass[2:].sum())
    report = compare_with_mujoco(robot, samples=200)
    assert report.ok, report.errors
    assert report.errors["qacc_rel"] < 1e-10


def test_disable_flags_of_the_mjcf_are_honoured(tmp_path):
    """<flag gravity/damper/eulerdamp="disable"/> switch the same terms off in the Warp model."""
    tail = '<option><flag gravity="disable" damper="disable" eulerdamp="disable"/></option>'
    path = _write(tmp_path, j1='type="hinge" axis="0 0 1" damping="2"', tail=tail)
    robot = RobotModel.from_mjcf(path)
    assert np.all(robot.gravity == 0) and np.all(robot.damping == 0) and not robot.implicit_damping
    report = compare_with_mujoco(robot, samples=50)
    assert report.ok, report.errors


def test_friction_loss_is_read_and_reported(tmp_path):
    path = _write(tmp_path, j1='type="hinge" axis="0 0 1" frictionloss="0.5"')
    robot = RobotModel.from_mjcf(path)
    assert robot.frictionloss[0] == 0.5
    report = compare_with_mujoco(robot, samples=20)
    assert report.ok and any("friction loss" in note for note in report.notes)
