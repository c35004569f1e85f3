"""Independent cross-checks: newton's Featherstone solver and pytorch-kinematics."""

import numpy as np
import pytest
import torch
from foreign_arm import FOREIGN, box_obj  # tests/foreign_arm.py

from warp_dmpc.dynamics.newton_reference import newton_accelerations, newton_step_grad
from warp_dmpc.jobs.check import random_states
from warp_dmpc.robots import SHIPPED_ROBOTS, pk_compat


@pytest.mark.parametrize("name", SHIPPED_ROBOTS)
def test_accelerations_match_newton_featherstone(robots, cpu_dynamics, name):
    """newton runs in float32: agreement to 2e-4 relative per sample is its precision."""
    r = robots[name]
    s = random_states(r, 200, seed=21)
    ours = cpu_dynamics[name].forward_dynamics(s["q"], s["qd"], s["tau"])
    theirs = newton_accelerations(r.mjcf_path, s["q"], s["qd"], s["tau"])
    rel = np.linalg.norm(ours - theirs, axis=1) / np.linalg.norm(ours, axis=1)
    assert rel.max() < 2e-4


@pytest.mark.parametrize("name", ["ur5e", "planar2"])
def test_step_gradients_match_newton(robots, cpu_dynamics, name, rng):
    """One explicit-damping Euler step: our adjoints vs newton's wp.Tape gradients."""
    r = robots[name]
    K, n = 8, r.n
    s = random_states(r, K, seed=22)
    w_q, w_qd = rng.normal(0, 1, (K, n)), rng.normal(0, 1, (K, n))
    ref = newton_step_grad(r.mjcf_path, s["q"], s["qd"], s["tau"], r.timestep, w_q, w_qd)
    problem = cpu_dynamics[name].rollout_problem(K, 1, implicit_damping=False)
    x = problem.forward(np.concatenate([s["q"], s["qd"]], 1), s["tau"][:, None])
    np.testing.assert_allclose(x[:, 1, n:], ref["qd_next"], rtol=1e-4, atol=1e-5)
    seed = np.zeros((K, 2, 2 * n))
    seed[:, 1] = np.concatenate([w_q, w_qd], 1)
    g_x0, g_tau, _ = problem.backward(seed)
    for ours, theirs in ((g_tau[:, 0], ref["dL_dtau"]), (g_x0[:, :n], ref["dL_dq"]), (g_x0[:, n:], ref["dL_dqd"])):
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-3 * np.abs(theirs).max())


@pytest.mark.parametrize("name", SHIPPED_ROBOTS)
def test_kinematics_match_pytorch_kinematics(robots, cpu_dynamics, name):
    r = robots[name]
    s = random_states(r, 200, seed=23)
    kin = cpu_dynamics[name].kinematics(s["q"])
    pos, rot, jac = pk_compat.flange_pose_and_jacobian(r.mjcf_path.read_text(), torch.from_numpy(s["q"]))
    np.testing.assert_allclose(kin.flange_pos, pos.numpy(), atol=1e-9)
    np.testing.assert_allclose(kin.flange_rot, rot.numpy(), atol=1e-9)
    np.testing.assert_allclose(kin.flange_jac, jac.numpy(), atol=1e-9)
    links = pk_compat.link_positions(r.mjcf_path.read_text(), torch.from_numpy(s["q"]), list(r.link_names))
    np.testing.assert_allclose(kin.link_pos, links.numpy(), atol=1e-9)


def test_pytorch_kinematics_still_needs_the_mujoco4_shim():
    """Fails the day pytorch-kinematics fixes its JOINT_TYPE_MAP keys or its joint anchors:
    then the matching part of the shim can go."""
    assert pk_compat.upstream_needs_joint_type_fix()
    assert pk_compat.upstream_needs_joint_pos_fix()


def test_pytorch_kinematics_on_a_foreign_mjcf_with_joint_anchors(tmp_path):
    """Off-origin joint anchors, welded bodies and a rotated pedestal: the anchor fix matters."""

    from warp_dmpc.dynamics.arm import ArmDynamics
    from warp_dmpc.robots import RobotModel

    box_obj(tmp_path / "box.obj", (0.05, 0.04, 0.1))
    path = tmp_path / "foreign.xml"
    path.write_text(FOREIGN.format(meshdir=tmp_path))
    robot = RobotModel.from_mjcf(path)
    s = random_states(robot, 200, seed=24)
    kin = ArmDynamics(robot).kinematics(s["q"])
    assets = {"box.obj": (tmp_path / "box.obj").read_bytes()}
    pos, rot, jac = pk_compat.flange_pose_and_jacobian(path.read_text(), torch.from_numpy(s["q"]), assets=assets)
    np.testing.assert_allclose(kin.flange_pos, pos.numpy(), atol=1e-9)
    np.testing.assert_allclose(kin.flange_rot, rot.numpy(), atol=1e-9)
    np.testing.assert_allclose(kin.flange_jac, jac.numpy(), atol=1e-9)
