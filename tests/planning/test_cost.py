"""The MPC's rollout cost kernels: values, adjoints against finite differences, tightening."""

import numpy as np
import pytest
import warp as wp

from warp_dmpc.core.config import ConfigError
from warp_dmpc.planning.cost import CostConfig, RolloutCost, tightening


def _plan(robot, K, N, rng, speed=0.5):
    n = robot.n
    x = np.concatenate([robot.home_q + rng.normal(0, 0.05, (K, N + 1, n)), rng.uniform(-speed, speed, (K, N + 1, n))], 2)
    v = rng.normal(0, 5, (K, N, n))
    reference = x + rng.normal(0, 0.01, x.shape)
    return x, v, reference, x[:, -1] + rng.normal(0, 0.01, (K, 2 * n)), rng.normal(0, 5, (K, n))


def test_cost_inside_the_constraints_is_the_quadratic_form(robots, rng):
    r = robots["planar2"]
    cfg = CostConfig()
    x, v, ref, xz, vz = _plan(r, 3, 4, rng)
    cost = RolloutCost(r, cfg, 3, 4).evaluate(x, v, ref, xz, vz)
    n = r.n
    q_w = np.concatenate([np.full(n, cfg.q_weight), np.full(n, cfg.qd_weight)])
    expected = ((x[:, :4] - ref[:, :4]) ** 2 * q_w).sum((1, 2)) + cfg.r_weight * ((v - vz[:, None]) ** 2).sum((1, 2))
    expected += cfg.offset_weight * ((xz - ref[:, 4]) ** 2).sum(1)
    np.testing.assert_allclose(cost, expected, rtol=1e-12)


def test_cost_adjoints_match_finite_differences(robots, rng):
    """With the position, speed, torque and terminal-set penalties all active."""
    r = robots["ur5e"]
    cfg = CostConfig(q_weight=1e4, w_bar=0.05, alpha=0.01, mu=50.0)
    K, N = 2, 5
    x, v, ref, xz, vz = _plan(r, K, N, rng, speed=3.3)  # beyond pi rad/s on some joints
    v[0, 1, 0] = 160.0  # beyond the 150 N m limit
    x[1, 2, 2] = 3.2  # beyond the elbow's pi
    c = RolloutCost(r, cfg, K, N)
    c.set_inputs(x, v, ref, xz, vz)
    tape = wp.Tape()
    with tape:
        c.launch()
    assert np.all(c.terminal_violation.numpy() > 0) and c.violation.numpy().max() > 0
    tape.backward(grads={c.cost: wp.array(np.ones(K), dtype=wp.float64)})
    grads = [a.grad.numpy().copy() for a in (c.x, c.v, c.x_zeta, c.v_zeta)]
    inputs = [x, v, xz, vz]

    def total(args):
        return c.evaluate(args[0], args[1], ref, args[2], args[3]).sum()

    for which, (arr, grad) in enumerate(zip(inputs, grads)):
        for idx in list(np.ndindex(arr.shape))[:: max(1, arr.size // 40)]:
            plus = [a.copy() for a in inputs]
            minus = [a.copy() for a in inputs]
            plus[which][idx] += 1e-6
            minus[which][idx] -= 1e-6
            fd = (total(plus) - total(minus)) / 2e-6
            assert grad[idx] == pytest.approx(fd, rel=1e-5, abs=1e-4), (which, idx)


def test_constraints_tighten_along_the_horizon_and_with_w_bar(robots):
    """A plan at 97% of the speed limit: feasible without tightening; with w_bar the stage
    margin (1 - rho^i)/(1 - rho) w_bar grows along the horizon and cuts it off from the stage
    the formula says."""
    r = robots["ur5e"]
    K, N, n = 1, 10, r.n
    x = np.zeros((K, N + 1, 2 * n))
    x[..., :n] = r.home_q
    x[..., n:] = 0.97 * r.velocity_limit
    args = (x, np.zeros((K, N, n)), x.copy(), x[:, -1], np.zeros((K, n)))
    slack = 0.03 * np.pi
    for w_bar in (0.0, 0.02, 0.05):
        cfg = CostConfig(w_bar=w_bar)
        c = RolloutCost(r, cfg, K, N)
        c.evaluate(*args)
        violation = c.violation.numpy()[0]
        np.testing.assert_allclose(violation, -slack + cfg.c_qd * tightening(cfg, np.arange(N)), atol=1e-12)
        expected_first = np.argmax(cfg.c_qd * tightening(cfg, np.arange(N)) > slack) if w_bar else None
        violated = np.flatnonzero(violation > 0)
        assert (violated[0] if len(violated) else None) == (expected_first if expected_first else None)


def test_bad_cost_config():
    with pytest.raises(ConfigError, match="rho: must be in \\(0, 1\\)"):
        CostConfig(rho=1.0).validate()
    with pytest.raises(ConfigError, match="alpha: must be positive"):
        CostConfig(alpha=0.0).validate()


def test_gradient_mpc_objective_gradients_and_a_solve(robots):
    """The solver's gradients (rollout adjoint + cost Tape + setpoint Jacobian) against central
    differences, and a solve that lowers the objective, respects the torque bounds and shifts."""
    from warp_dmpc.dynamics.arm import ArmDynamics
    from warp_dmpc.planning.gradient import GradientMPC, SolverConfig

    r = robots["planar2"]
    mpc = GradientMPC(ArmDynamics(r), CostConfig(), SolverConfig(horizon=10, dt_mpc=0.01, iterations=25))
    n = r.n
    x0 = np.concatenate([r.home_q, np.zeros(n)])
    ref = np.tile(np.concatenate([r.home_q + np.array([0.1, -0.05]), np.zeros(n)]), (11, 1))
    v, qz = mpc.v + 1.0, mpc.q_zeta + 0.01
    _, gv, gq = mpc.objective(x0, ref, v, qz)
    for idx in [(0, 0), (4, 1), (8, 0)]:
        e = np.zeros_like(v)
        e[idx] = 1e-4
        fd = (mpc.objective(x0, ref, v + e, qz, False)[0] - mpc.objective(x0, ref, v - e, qz, False)[0]) / 2e-4
        assert gv[idx] == pytest.approx(fd, rel=1e-5, abs=1e-6)
    for j in range(n):
        e = np.zeros(n)
        e[j] = 1e-5
        fd = (mpc.objective(x0, ref, v, qz + e, False)[0] - mpc.objective(x0, ref, v, qz - e, False)[0]) / 2e-5
        assert gq[j] == pytest.approx(fd, rel=1e-5)
    before = mpc.objective(x0, ref, mpc.v, mpc.q_zeta, False)[0]
    result = mpc.solve(x0, ref)
    assert result.cost < 0.7 * before and result.violation < 0
    assert np.all(np.abs(result.controls) <= r.torque_limit + 1e-12)
    np.testing.assert_array_equal(mpc.v[:-1], result.controls[1:])  # warm start for the next solve


def test_solver_refuses_a_step_that_does_not_fit_the_plant(robots):
    from warp_dmpc.planning.gradient import SolverConfig

    with pytest.raises(ConfigError, match="dt_mpc: 0.0025 s is not a multiple of the plant step"):
        SolverConfig(dt_mpc=0.0025).check_steps(robots["ur5e"])


def test_numpy_twins_equal_the_kernels(robots, rng):
    """The numpy definitions the constants, the cascade's tube and the value targets use are the
    kernels' terms: the tracking stage costs (with R = 0 and no setpoint offset, the whole cost of
    a plan inside the limits is their sum plus the terminal set's zero penalty), the terminal metric
    (||x_N - x_zeta||_P^2 is the kernel's energy) and the tube radius (the terminal set's
    margin)."""
    from warp_dmpc.planning.cost import p_norm, terminal_metric, tracking_stage_costs

    r, K, N = robots["ur5e"], 4, 6
    cfg = CostConfig(r_weight=0.0, offset_weight=0.0, w_bar=0.01)
    x, v, ref, xz, vz = _plan(r, K, N, rng)
    xz = x[:, -1] + rng.normal(0, 1e-3, (K, 2 * r.n))  # the plan ends inside the terminal set
    rc = RolloutCost(r, cfg, K, N)
    cost = rc.evaluate(x, v, ref, xz, vz)
    assert np.all(rc.violation.numpy() < 0) and np.all(rc.terminal_violation.numpy() < 0)  # inside: no penalty
    np.testing.assert_allclose(cost, tracking_stage_costs(x, ref, cfg).sum(-1), rtol=1e-12)
    np.testing.assert_allclose(rc.energy.numpy(), p_norm(x[:, -1] - xz, terminal_metric(cfg)) ** 2, rtol=1e-12)
    margin = rc.terminal_violation.numpy() - np.sqrt(rc.energy.numpy() + 1e-12) + cfg.alpha
    np.testing.assert_allclose(margin, tightening(cfg, N), rtol=1e-12)
