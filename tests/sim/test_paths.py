"""Cartesian paths and their joint references (warp_dmpc.paths).

The IK runs on pytorch-kinematics; every check of its result here uses the Warp kinematics
(ArmDynamics.kinematics), which match MuJoCo to round-off, so the two are independent.
"""

import dataclasses
import re

import numpy as np
import pytest
from foreign_arm import FOREIGN, box_obj  # tests/foreign_arm.py

from warp_dmpc.core.errors import DmpcError
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.robots import RobotModel
from warp_dmpc.sim.paths import (
    DEFAULT_DURATIONS,
    KINDS,
    PathError,
    PathSpec,
    cartesian_path,
    default_paths,
    joint_reference,
    via_duration,
)

ORIGIN = np.array([0.3, -0.2, 0.5])
SPECS = {
    "circle": PathSpec(kind="circle", plane="xz", center=(0.01, 0.02, -0.03), radius=0.15, period=4.0),
    "figure_eight": PathSpec(kind="figure_eight", plane="xy", amplitude=0.15, period=6.0, ramp_time=0.7),
    "square": PathSpec(kind="square", plane="yz", side=0.2, period=8.0),
    "helix": PathSpec(kind="helix", plane="xy", radius=0.1, rise=0.2, turns=1.75, period=4.0),
    "helix_in_plane": PathSpec(kind="helix", plane="xz", radius=0.1, rise=0.2, rise_along="in_plane"),
    "via_points": PathSpec(kind="via_points", points=((0.1, 0, 0), (0.1, 0.1, -0.1), (0, 0, 0.05)),
                           segment_time=1.2, start_time=0.3),
    "line": PathSpec(kind="line", plane="yz", length=0.4, period=4.0, start_time=0.0),
}


@pytest.fixture(scope="module")
def robots():
    return {name: RobotModel.from_mjcf(name) for name in ("ur5e", "panda", "planar2")}


@pytest.fixture(scope="module")
def dyn(robots):
    return {name: ArmDynamics(r) for name, r in robots.items()}


def _rot_error(R_target, R):
    """Rotation angle between R_target [3,3] and R [T,3,3], accurate near zero (from the skew part)."""
    E = R_target @ np.swapaxes(R, 1, 2)
    skew = 0.5 * (E - np.swapaxes(E, 1, 2))
    return np.arctan2(np.linalg.norm([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=0),
                      0.5 * (np.trace(E, axis1=1, axis2=2) - 1))


def _d4(x, dt):
    """Fourth-order central difference along axis 0 (interior samples 2 .. T-3)."""
    return (x[:-4] - 8 * x[1:-3] + 8 * x[3:-1] - x[4:]) / (12 * dt)


# ---- Cartesian paths --------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SPECS))
def test_cartesian_derivatives_match_finite_differences(name):
    spec = SPECS[name]
    t = np.random.default_rng(0).uniform(0.0, 10.0, 400)
    h = 1e-5
    p, v, a = cartesian_path(spec, t, ORIGIN)
    pp, vp, _ = cartesian_path(spec, t + h, ORIGIN)
    pm, vm, _ = cartesian_path(spec, t - h, ORIGIN)
    scale_v, scale_a = np.abs(v).max(), np.abs(a).max()
    assert scale_v > 0.05 and scale_a > 0.01  # the path really moves
    np.testing.assert_allclose((pp - pm) / (2 * h), v, rtol=0, atol=1e-8 * scale_v)
    np.testing.assert_allclose((vp - vm) / (2 * h), a, rtol=0, atol=1e-6 * scale_a)


@pytest.mark.parametrize("name", list(SPECS))
def test_paths_start_at_rest_at_the_reference_point(name):
    spec = SPECS[name]
    p, v, a = cartesian_path(spec, np.array([0.0, spec.start_time]), ORIGIN)
    np.testing.assert_allclose(p, np.tile(ORIGIN + spec.center, (2, 1)), atol=1e-15)
    np.testing.assert_allclose(v, 0, atol=1e-15)
    np.testing.assert_allclose(a, 0, atol=1e-15)


def test_shapes_have_the_documented_size():
    t = np.linspace(0, 20, 20001)
    pos = lambda spec: cartesian_path(spec, t, np.zeros(3))[0]  # noqa: E731
    circle = pos(PathSpec(kind="circle", plane="xz", radius=0.15))
    np.testing.assert_allclose(np.linalg.norm(circle - [-0.15, 0, 0], axis=1), 0.15, atol=1e-12)
    assert np.all(circle[:, 1] == 0)
    eight = pos(PathSpec(kind="figure_eight", plane="xy", amplitude=0.15))
    assert np.ptp(eight[:, 0]) == pytest.approx(0.3, abs=1e-6) and np.ptp(eight[:, 1]) == pytest.approx(0.15, abs=1e-6)
    square = pos(PathSpec(kind="square", plane="xz", side=0.2))
    assert np.ptp(square[:, 0]) == pytest.approx(0.2) and np.ptp(square[:, 2]) == pytest.approx(0.2)
    helix = pos(PathSpec(kind="helix", plane="xy", radius=0.1, rise=0.2, turns=1.75, period=4.0))
    top = cartesian_path(PathSpec(kind="helix", plane="xy", radius=0.1, rise=0.2, turns=1.75), np.array([8.0]),
                         np.zeros(3))
    assert top[0][0, 2] == pytest.approx(0.2) and abs(top[1][0, 2]) < 1e-12  # risen 0.2 at t = 8 s
    assert helix[:, 2].max() == pytest.approx(0.2)
    line = pos(PathSpec(kind="line", plane="xz", length=0.4))
    assert np.ptp(line[:, 0]) == pytest.approx(0.4) and np.all(line[:, 1:] == 0)


# ---- the spec -----------------------------------------------------------------------------------


def test_spec_round_trips_through_plain_data():
    for spec in list(SPECS.values()) + [p for r in ("ur5e", "panda", "planar2")
                                        for p in default_paths(RobotModel.from_mjcf(r)).values()]:
        data = spec.to_dict()
        assert all(isinstance(v, (str, float, int, list)) for v in data.values())
        assert PathSpec.from_dict(data) == spec
    assert PathSpec.from_dict({"kind": "line", "center": [0, 0, 0.1]}).center == (0.0, 0.0, 0.1)


@pytest.mark.parametrize("changes, field", [
    ({"kind": "spiral"}, "kind"),
    ({"plane": "xx"}, "plane"),
    ({"radius": 0.0}, "radius"),
    ({"radius": -1.0}, "radius"),
    ({"period": 0.0}, "period"),
    ({"kind": "via_points"}, "points"),
    ({"kind": "via_points", "points": ((0.1, 0.0),)}, "points[0]"),
    ({"kind": "via_points", "points": ((0.1, 0, 0),), "segment_time": 0.0}, "segment_time"),
    ({"kind": "square", "side": -0.2}, "side"),
    ({"kind": "line", "length": 0.0}, "length"),
    ({"kind": "figure_eight", "amplitude": 0.0}, "amplitude"),
    ({"kind": "helix", "turns": 0.0}, "turns"),
    ({"start_time": -1.0}, "start_time"),
    ({"ramp_time": 0.0}, "ramp_time"),
    ({"center": (0.0, float("nan"), 0.0)}, "center"),
    ({"rise_along": "up"}, "rise_along"),
])
def test_bad_spec_values_are_named(changes, field):
    with pytest.raises(PathError, match="path." + re.escape(field)):
        dataclasses.replace(PathSpec(), **changes).validate()


def test_unknown_key_is_named():
    with pytest.raises(PathError, match=r"path\.radus: unknown key"):
        PathSpec.from_dict({"kind": "circle", "radus": 0.1})
    assert issubclass(PathError, DmpcError)


# ---- joint references ---------------------------------------------------------------------------

CASES = [(r, k) for r in ("ur5e", "panda", "planar2") for k in "abcdef"]


@pytest.mark.parametrize("robot_name, key", CASES)
def test_default_paths_become_exact_joint_references(robots, dyn, robot_name, key):
    robot = robots[robot_name]
    spec = default_paths(robot)[key]
    duration = DEFAULT_DURATIONS.get(key) or via_duration(spec)
    dt = 1e-3
    ref = joint_reference(robot, spec, duration, dt)
    N = int(round(duration / dt))
    assert ref.q.shape == (N, robot.n) and ref.t.shape == (N,) and ref.flange_pos.shape == (N, 3)
    np.testing.assert_array_equal(ref.t, np.arange(N) * dt)
    for a in (ref.q, ref.qd, ref.qdd, ref.flange_pos, ref.flange_rot):
        assert a.dtype == np.float64 and np.all(np.isfinite(a))

    kin = dyn[robot_name].kinematics(ref.q)
    err = kin.flange_pos - ref.flange_pos
    if robot_name == "planar2":  # position in the x-z plane; the path lies in it
        assert np.all(ref.flange_pos[:, 1] == kin.flange_pos[0, 1])
        err[:, 1] = 0
    assert np.linalg.norm(err, axis=1).max() < 1e-6
    if robot.n >= 6:
        assert ref.task == "pose" and ref.flange_rot.shape == (3, 3)
        assert _rot_error(ref.flange_rot, kin.flange_rot).max() < 1e-5
        np.testing.assert_allclose(ref.flange_rot, kin.flange_rot[0], atol=1e-12)  # the home orientation

    # The first sample is home when the path starts there; the reference starts at rest.
    if spec.center == (0.0, 0.0, 0.0):
        np.testing.assert_allclose(ref.q[0], robot.home_q, atol=1e-12)
    np.testing.assert_allclose(ref.qd[0], 0, atol=1e-9)
    # Limits.
    assert np.all(ref.q >= robot.joint_range[:, 0]) and np.all(ref.q <= robot.joint_range[:, 1])
    assert np.all(np.abs(ref.qd) <= robot.velocity_limit)
    # qd, qdd are the derivatives of q (4th-order differences; qdd away from the C^2 joints of
    # square and via-point segments, where the difference of qd is only first order).
    qd_fd = _d4(ref.q, dt)
    assert np.abs(qd_fd - ref.qd[2:-2]).max() < 1e-6 * np.abs(ref.qd).max()
    qdd_fd = _d4(ref.qd, dt)
    near = np.zeros(N, bool)
    for b in spec.breakpoints(duration):
        near |= np.abs(ref.t - b) < 3 * dt
    keep = ~near[2:-2]
    assert np.abs(qdd_fd - ref.qdd[2:-2])[keep].max() < 1e-5 * np.abs(ref.qdd).max()


def test_reference_of_a_foreign_mjcf_with_a_relative_mesh_folder(tmp_path):
    """A user arm whose meshes sit in a folder next to its MJCF: pytorch-kinematics, which
    compiles from a string, still finds them."""

    from warp_dmpc.dynamics.arm import ArmDynamics
    from warp_dmpc.robots import RobotModel

    (tmp_path / "meshes").mkdir()
    box_obj(tmp_path / "meshes" / "box.obj", (0.05, 0.04, 0.1))
    path = tmp_path / "arm.xml"
    path.write_text(FOREIGN.format(meshdir="meshes"))
    robot = RobotModel.from_mjcf(path)
    spec = PathSpec(kind="circle", plane="xz", radius=0.02, period=4.0)
    ref = joint_reference(robot, spec, 2.0, 1e-3)
    pos, _, _ = cartesian_path(spec, ref.t, ArmDynamics(robot).kinematics(robot.home_q[None]).flange_pos[0])
    np.testing.assert_allclose(ArmDynamics(robot).kinematics(ref.q).flange_pos, pos, atol=1e-6)


def test_panda_stays_closest_to_home_in_the_null_space(robots, dyn):
    robot = robots["panda"]
    spec = default_paths(robot)["a"]
    ref = joint_reference(robot, spec, 12.0, 2e-3)
    J = dyn["panda"].kinematics(ref.q).flange_jac  # [T, 6, 7]
    z = np.linalg.svd(J)[2][:, -1]  # null-space direction of each sample
    d = ref.q - robot.home_q
    # First-order optimality of min |q - home|: no component of q - home along the null space.
    assert np.abs(np.einsum("tn,tn->t", z, d)).max() < 1e-9
    # So the configuration is a function of the flange pose: no drift from loop to loop.
    k = int(round(spec.period / 2e-3))
    late = ref.t > spec.start_time + spec.ramp_time
    np.testing.assert_allclose(ref.q[late][k:], ref.q[late][:-k], atol=1e-9)
    assert np.linalg.norm(d, axis=1).max() < 1.5


def test_nonzero_center_starts_away_from_home(robots, dyn):
    robot = robots["ur5e"]
    spec = PathSpec(kind="line", plane="xy", center=(0.05, -0.03, 0.02), length=0.2, period=3.0)
    ref = joint_reference(robot, spec, 2.0, 1e-3)
    home = dyn["ur5e"].kinematics(robot.home_q[None]).flange_pos[0]
    np.testing.assert_allclose(dyn["ur5e"].kinematics(ref.q[:1]).flange_pos[0], home + spec.center, atol=1e-9)
    assert np.abs(ref.q[0] - robot.home_q).max() > 0.01


def test_unreachable_path_names_the_time(robots):
    with pytest.raises(PathError, match=r"unreachable at t = \d+\.\d+ s: flange error"):
        joint_reference(robots["ur5e"], PathSpec(kind="circle", radius=5.0), 3.0, 1e-3)


def test_speed_limit_names_joint_and_speed(robots):
    robot = robots["ur5e"]
    spec = PathSpec(kind="circle", plane="xz", radius=0.15, period=0.2, start_time=0.1, ramp_time=0.5)
    with pytest.raises(PathError, match=r"joint \w+ speed [\d.]+ rad/s exceeds its limit 3\.142 rad/s at t ="):
        joint_reference(robot, spec, 1.0, 1e-3)


def test_joint_range_names_joint_and_range(robots):
    # The planar arm's tip pulled to 0.2 m from its shoulder folds joint2 past its 2.9 rad limit.
    robot = robots["planar2"]
    home = np.array([np.cos(0.5) + np.cos(1.5), 0.0, np.sin(0.5) + np.sin(1.5)])
    spec = PathSpec(kind="via_points", points=(tuple(np.array([0.098, 0.0, 0.177]) - home),), segment_time=1.5)
    with pytest.raises(PathError, match=r"joint joint2 leaves its range at t = [\d.]+ s: q = [\d.]+ rad, range \[-2\.9000, 2\.9000\]"):
        joint_reference(robot, spec, 2.5, 1e-3)


def test_planar_arm_refuses_a_path_outside_its_plane(robots):
    with pytest.raises(PathError, match=r"path plane 'xy' is not the plane of motion 'xz'"):
        joint_reference(robots["planar2"], PathSpec(kind="circle", plane="xy"), 2.0, 1e-3)
    with pytest.raises(PathError, match=r"plane 'yz'"):
        joint_reference(robots["planar2"], PathSpec(kind="line", plane="yz"), 2.0, 1e-3)


def test_bad_grid_is_refused(robots):
    for duration, dt in ((0.0, 1e-3), (-1.0, 1e-3), (1.0, 0.0), (1e-3, 1e-3)):
        with pytest.raises(PathError):
            joint_reference(robots["planar2"], PathSpec(), duration, dt)


def test_jump_in_a_reference_is_a_discontinuity(robots):
    from warp_dmpc.sim.paths import _check_limits

    robot = robots["planar2"]
    t = np.arange(100) * 1e-3
    q = np.tile(robot.home_q, (100, 1)) + 0.1 * t[:, None]
    qd = np.full((100, 2), 0.1)
    _check_limits(robot, t, q, qd, 1e-3)  # smooth: fine
    q[60:, 1] += 0.05
    with pytest.raises(PathError, match=r"discontinuous joint reference at t = 0\.059 s: joint joint2 jumps"):
        _check_limits(robot, t, q, qd, 1e-3)


def test_every_kind_has_a_spec_here():
    assert {s.kind for s in SPECS.values()} == set(KINDS)
