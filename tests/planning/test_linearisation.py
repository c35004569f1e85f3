"""The prediction model's stage Jacobians A_i = dF/dx, B_i = dF/dv (planning.prediction.
StageLinearisation) against central finite differences of the model itself, nominal and with a
learned f_hat, and against MuJoCo's own `mjd_transitionFD` of its Euler step on the same model."""

import mujoco
import numpy as np
import pytest
import torch

from warp_dmpc.core.errors import ShapeError
from warp_dmpc.jobs.check import chain_indices, transition_mjmodel
from warp_dmpc.nets.fhat import NetworkConfig, UncertaintyNet
from warp_dmpc.planning.prediction import ModelRollout, StageLinearisation

DT = 0.01


def _stages(robot, dyn, N, rng):
    n = robot.n
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    q = np.clip(robot.home_q + rng.normal(0, 0.3, (N, n)), lo + 0.05, hi - 0.05)
    x = np.concatenate([q, rng.normal(0, 1, (N, n))], 1)
    return x, dyn.bias_forces(q, np.zeros((N, n))) + rng.normal(0, 5, (N, n))


def _net(n):
    net = UncertaintyNet(n, NetworkConfig(hidden_layers=2, width=16), seed=3)
    with torch.no_grad():
        net.head.weight.normal_(0, 0.1, generator=torch.Generator().manual_seed(4))
    return net


def _central_differences(step, x, u, eps=1e-6):
    A = np.stack([(step(x + eps * e, u) - step(x - eps * e, u)) / (2 * eps) for e in np.eye(len(x))], 1)
    B = np.stack([(step(x, u + eps * e) - step(x, u - eps * e)) / (2 * eps) for e in np.eye(len(u))], 1)
    return A, B


@pytest.mark.parametrize("name, learned", [("ur5e", False), ("panda", False), ("ur5e", True)])
def test_stage_jacobians_match_central_differences(robots, cpu_dynamics, name, learned, rng):
    """Measured: at most 3e-9 relative (the differences' own error at eps = 1e-6); bound 1e-7."""
    r, dyn = robots[name], cpu_dynamics[name]
    N = 6
    net = _net(r.n) if learned else None
    x, u = _stages(r, dyn, N, rng)
    x_next, A, B = StageLinearisation(dyn, N, DT, net=net)(x, u)
    one = ModelRollout(dyn, 1, 1, DT, net, residual="exact")

    def step(xi, ui):
        return one.forward(xi[None], ui[None, None])[0, 1].copy()

    for i in range(N):
        A_fd, B_fd = _central_differences(step, x[i], u[i])
        np.testing.assert_allclose(x_next[i], step(x[i], u[i]), rtol=0, atol=1e-13)
        assert np.abs(A[i] - A_fd).max() <= 1e-7 * np.abs(A_fd).max()
        assert np.abs(B[i] - B_fd).max() <= 1e-7 * np.abs(B_fd).max()
    if learned:  # f_hat really moved the Jacobian: its dt J term is far above the tolerance
        nominal = StageLinearisation(dyn, N, DT)(x, u)[1]
        assert np.abs(A - nominal).max() > 1e-4


@pytest.mark.parametrize("name", ["ur5e", "panda"])
def test_stage_jacobians_match_mujoco_transition_fd(robots, cpu_dynamics, name, rng):
    """MuJoCo's Euler step at dt_mpc (joint damping implicit, as the MJCF leaves eulerdamp on) with
    the torques through its gear-1 motors, limits, contacts and friction loss off and the control
    ranges lifted: mjd_transitionFD's A and B (centred, eps 1e-6) are ours. Measured: at most
    2.4e-9 relative; bound 1e-7."""
    r, dyn = robots[name], cpu_dynamics[name]
    m = transition_mjmodel(r, DT)
    qadr, dofs = chain_indices(m, r)
    joints = m.body_jntadr[r.link_body_ids]
    assert m.nv == r.n and list(m.actuator_trnid[:, 0]) == list(joints) and np.all(m.actuator_gear[:, 0] == 1)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER and not m.actuator_ctrllimited.any()
    N, n = 4, r.n
    x, u = _stages(r, dyn, N, rng)
    _, A, B = StageLinearisation(dyn, N, DT)(x, u)
    d = mujoco.MjData(m)
    A_mj, B_mj = np.zeros((2 * n, 2 * n)), np.zeros((2 * n, n))
    for i in range(N):
        mujoco.mj_resetData(m, d)
        d.qpos[qadr], d.qvel[dofs], d.ctrl[:] = x[i, :n], x[i, n:], u[i]
        mujoco.mjd_transitionFD(m, d, 1e-6, True, A_mj, B_mj, None, None)
        assert np.abs(A[i] - A_mj).max() <= 1e-7 * np.abs(A_mj).max()
        assert np.abs(B[i] - B_mj).max() <= 1e-7 * np.abs(B_mj).max()


def test_bad_inputs(robots, cpu_dynamics):
    dyn = cpu_dynamics["planar2"]
    lin = StageLinearisation(dyn, 3, DT)
    with pytest.raises(ShapeError, match=r"states: expected shape \[3, 4\]"):
        lin(np.zeros((2, 4)), np.zeros((3, 2)))
    with pytest.raises(ShapeError, match="a 6-joint arm"):
        StageLinearisation(dyn, 3, DT, net=_net(6))


def test_the_jacobian_benchmark_times_every_method_on_the_same_stages(robots, cpu_dynamics):
    """`dmpc bench mpc`'s stage-Jacobian table: every method runs on the same plan (a smoke test;
    the figures are the benchmark's, not asserted)."""
    from warp_dmpc.jobs.bench import bench_stage_jacobians

    r, dyn = robots["planar2"], cpu_dynamics["planar2"]
    states = np.tile(np.concatenate([r.home_q, np.zeros(r.n)]), (4, 1))
    rows = bench_stage_jacobians(dyn, _net(r.n), states, DT, calls=3)
    assert [row["method"].split(" (")[0] for row in rows] == ["StageLinearisation", "StageLinearisation",
                                                              "central differences, nominal", "MuJoCo mjd_transitionFD, nominal"]
    assert all(row["stages"] == 3 and 0 < row["p50_ms"] <= row["p99_ms"] for row in rows)
