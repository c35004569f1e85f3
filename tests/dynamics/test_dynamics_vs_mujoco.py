"""Every Warp kernel against MuJoCo, on every shipped robot, 200 random states each."""

import mujoco
import numpy as np
import pytest

from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.jobs.check import TOLERANCES, compare_with_mujoco, random_states, reference_mjmodel
from warp_dmpc.robots import SHIPPED_ROBOTS


@pytest.mark.parametrize("name", SHIPPED_ROBOTS)
def test_kernels_match_mujoco(robots, name, device):
    report = compare_with_mujoco(robots[name], samples=200, seed=7, device=device)
    e = report.errors
    assert e["qacc_rel"] <= 1e-5  # mj_forward with qfrc_applied and xfrc_applied
    assert e["inverse_rel"] <= 1e-6  # mj_inverse
    assert e["mass_matrix_rel"] <= 1e-8  # mj_fullM
    assert e["link_pos_m"] <= 1e-6 and e["flange_pos_m"] <= 1e-6
    assert e["link_rot"] <= 1e-6 and e["flange_rot"] <= 1e-6
    assert e["flange_jac"] <= 1e-6  # mj_jacSite
    assert e["step_state"] <= 1e-9  # one mj_step (Euler)
    assert e["rollout_state"] <= 1e-6  # 100 mj_steps
    assert report.ok and set(report.errors) == set(TOLERANCES)


@pytest.mark.parametrize("name", SHIPPED_ROBOTS)
def test_inverse_dynamics_inverts_forward_dynamics_with_wrenches(robots, cpu_dynamics, name):
    dyn = cpu_dynamics[name]
    s = random_states(robots[name], 200, seed=3)
    qdd = dyn.forward_dynamics(s["q"], s["qd"], s["tau"], s["wrench"])
    tau = dyn.inverse_dynamics(s["q"], s["qd"], qdd, s["wrench"])
    np.testing.assert_allclose(tau, s["tau"], rtol=0, atol=1e-9 * np.abs(s["tau"]).max())


def test_wrench_acts_like_mujoco_jacobian_transpose(robots, cpu_dynamics):
    """A wrench at a link's centre of mass changes the torque balance by J_com^T F (mj_jac)."""
    r = robots["ur5e"]
    m = reference_mjmodel(r)
    d = mujoco.MjData(m)
    s = random_states(r, 20, seed=5)
    dyn = cpu_dynamics["ur5e"]
    link = 3
    for k in range(20):
        w = np.zeros((1, r.n, 6))
        w[0, link] = s["wrench"][k, link]
        zero = np.zeros((1, r.n))
        tau_w = dyn.inverse_dynamics(s["q"][k : k + 1], zero, zero, w)[0]
        tau_0 = dyn.inverse_dynamics(s["q"][k : k + 1], zero, zero)[0]
        d.qpos[:] = s["q"][k]
        mujoco.mj_forward(m, d)
        jacp, jacr = np.zeros((3, r.n)), np.zeros((3, r.n))
        body = r.link_body_ids[link]
        mujoco.mj_jac(m, d, jacp, jacr, d.xipos[body], body)
        expected = jacp.T @ w[0, link, :3] + jacr.T @ w[0, link, 3:]
        np.testing.assert_allclose(tau_0 - tau_w, expected, atol=1e-10)


def test_explicit_damping_rollout_matches_mujoco_without_eulerdamp(robots):
    """implicit_damping=False is MuJoCo's Euler with mjDSBL_EULERDAMP; the default is not."""
    r = robots["ur5e"]
    dyn = ArmDynamics(r)
    m = reference_mjmodel(r)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    d = mujoco.MjData(m)
    s = random_states(r, 4, seed=9)
    T = 50
    tau = np.repeat(0.1 * s["tau"][:, None], T, axis=1)
    x0 = np.concatenate([s["q"], s["qd"]], 1)
    explicit = dyn.rollout_problem(4, T, implicit_damping=False).forward(x0, tau)
    implicit = dyn.rollout_problem(4, T, implicit_damping=True).forward(x0, tau)
    for k in range(4):
        d.qpos[:], d.qvel[:] = s["q"][k], s["qd"][k]
        for t in range(T):
            d.qfrc_applied[:] = tau[k, t]
            mujoco.mj_step(m, d)
        state = np.concatenate([d.qpos, d.qvel])
        assert np.abs(explicit[k, T] - state).max() < 1e-9
        assert np.abs(implicit[k, T] - state).max() > 1e-6  # the two integrators really differ


def test_large_batches_run_in_chunks_with_the_same_results(robots):
    """K above MAX_BATCH runs in chunks (one scratch for every K): same numbers as small batches."""
    r = robots["planar2"]
    dyn = ArmDynamics(r)
    dyn.MAX_BATCH = 64
    s = random_states(r, 150, seed=31)
    whole = dyn.forward_dynamics(s["q"], s["qd"], s["tau"], s["wrench"])
    parts = np.concatenate([dyn.forward_dynamics(s["q"][i : i + 50], s["qd"][i : i + 50], s["tau"][i : i + 50],
                                                 s["wrench"][i : i + 50]) for i in range(0, 150, 50)])
    np.testing.assert_array_equal(whole, parts)
    kin = dyn.kinematics(s["q"])
    assert kin.flange_jac.shape == (150, 6, 2) and set(k for k, _ in dyn._points) == {64, 50}
