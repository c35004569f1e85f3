"""The robust MPC's guarantees, measured: the tightened feasible set shrinks as w_bar grows, and
with constants estimated from data the closed loop keeps the original limits under bounded
disturbances that break them without tightening. Plus the solver's bad-input errors."""

import numpy as np
import pytest
import torch

from warp_dmpc.core.config import ConfigError
from warp_dmpc.nets.fhat import NetworkConfig, UncertaintyNet
from warp_dmpc.planning import constants as rc
from warp_dmpc.planning.cost import CostConfig, RolloutCost
from warp_dmpc.planning.gradient import GradientMPC, SolverConfig


def test_feasible_set_shrinks_as_w_bar_grows(robots, rng):
    """Random plans near planar2's limits: the share meeting every tightened stage constraint
    falls as w_bar grows; at w_bar = 0 it is the share meeting the raw limits (numpy)."""
    r = robots["planar2"]
    K, N, n = 512, 10, 2
    hi = r.joint_range[:, 1]
    x = np.concatenate([hi - rng.uniform(0.0, 0.3, (K, N + 1, n)), rng.uniform(-5.2, 5.2, (K, N + 1, n))], 2)
    v = rng.uniform(-52.0, 52.0, (K, N, n))
    raw = ((x[:, :N, :n] <= hi) & (np.abs(x[:, :N, n:]) <= r.velocity_limit) & (np.abs(v) <= r.torque_limit)).all((1, 2))
    shares = []
    for w_bar in (0.0, 0.01, 0.03, 0.1):
        cost = RolloutCost(r, CostConfig(w_bar=w_bar, rho=0.9, c_q=0.05, c_qd=1.4, c_tau=10.0, alpha=5.0), K, N)
        cost.evaluate(x, v, x, x[:, -1], v[:, 0])
        feasible = cost.violation.numpy().max(1) <= 0
        if w_bar == 0.0:
            np.testing.assert_array_equal(feasible, raw)
        shares.append(feasible.mean())
    assert all(a >= b for a, b in zip(shares, shares[1:])) and shares[-1] < 0.5 * shares[0], shares
    # Beyond some w_bar nothing is left, and the solver says so instead of planning.
    with pytest.raises(ConfigError, match="infeasible limits"):
        GradientMPC(_dyn(r), CostConfig(w_bar=2.0, rho=0.9, c_tau=10.0, alpha=50.0), SolverConfig(horizon=N))


def _dyn(robot, cache={}):
    from warp_dmpc.dynamics.arm import ArmDynamics

    if robot.name not in cache:
        cache[robot.name] = ArmDynamics(robot)
    return cache[robot.name]


def _closed_loop(dyn, cost, disturbance, steps=300, seed=0, N=20):
    """The MPC against planar2's nominal model at the 1 ms plant step, with a uniform torque
    disturbance bounded by `disturbance`, new every stage; the reference asks the elbow for
    0.1 rad beyond its upper limit. Returns the elbow's angles and the stage transitions."""
    r, n, hold = dyn.robot, dyn.n, 10
    plant = dyn.rollout_problem(1, hold)
    target = np.array([0.3, r.joint_range[1, 1] + 0.1])
    ref = np.tile(np.concatenate([target, np.zeros(n)]), (N + 1, 1))
    mpc = GradientMPC(dyn, cost, SolverConfig(horizon=N, iterations=10))
    x = np.concatenate([r.home_q, np.zeros(n)])
    rng = np.random.default_rng(seed)
    elbow, stages = [], []
    for _ in range(steps):
        u = mpc.solve(x, ref).control
        x_next = plant.forward(x[None], np.repeat((u + rng.uniform(-disturbance, disturbance, n))[None, None], hold, 1))[0, -1]
        stages.append((x, u, x_next))
        x = x_next
        elbow.append(x[1])
    return np.array(elbow), tuple(np.array(a) for a in zip(*stages))


@pytest.mark.slow
def test_estimated_tightening_keeps_the_original_limits(robots):
    """Without tightening the plan rides the elbow's limit and the disturbance pushes it over
    (measured 2.912 > 2.9). With rho, w_bar and c_j estimated from that run (w_bar = 0.18 from
    its stage transitions against the MPC's model, rho = 0.90; torque left to saturation) no seed
    crosses it: the elbow settles at 2.868 rad, the tube's c_q w_bar margin inside the limit."""
    r = robots["planar2"]
    dyn = _dyn(r)
    limit = r.joint_range[1, 1]
    elbow, (x, u, x_next) = _closed_loop(dyn, CostConfig(), 0.5)
    assert elbow.max() > limit
    lam = 20.0
    p_q, p_qd, p_x = rc.metric_weights(lam)
    w_bar, _ = rc.estimate_w_bar(rc.model_predictor(dyn, 0.01), x, u, x_next, p_q, p_qd, p_x=p_x)
    rho, _ = rc.estimate_rho(dyn, lam, lam, 0.001, 0.01, x, p_q, p_qd, p_x=p_x)
    c_q, c_qd, _ = rc.lipschitz_constants(dyn, lam, lam, x, p_q, p_qd, p_x=p_x)
    alpha, _ = rc.estimate_alpha(r, dyn, np.array([[0.3, 2.5]]), c_q, c_qd, 0 * c_q, rho, w_bar, 20, tighten_torque=False)
    constants = rc.RobustConstants(rho, w_bar, alpha, tuple(c_q), tuple(c_qd), (0.0, 0.0), p_q, p_qd, 0.01, 20,
                                   r.name, p_x)
    assert 0.0 < w_bar < 0.2 and 0.8 < rho < 1.0
    for seed in range(3):
        elbow, _ = _closed_loop(dyn, CostConfig().with_constants(constants), 0.5, seed=seed)
        assert elbow.max() < limit, seed
        assert elbow[-50:].mean() > limit - 0.1  # and it still goes all but the margin's way


def test_solver_bad_input(robots):
    r = robots["planar2"]
    dyn = _dyn(r)
    with pytest.raises(ConfigError, match="not a multiple of the control step 0.003"):
        GradientMPC(dyn, CostConfig(), SolverConfig(dt_mpc=0.01), dt_ctrl=0.003)
    with pytest.raises(ConfigError, match="learned model is for a 6-joint arm"):
        GradientMPC(dyn, CostConfig(), SolverConfig(horizon=5), net=UncertaintyNet(6, NetworkConfig(hidden_layers=1, width=4)))
    other = rc.RobustConstants(0.9, 0.01, 1.0, (0.05,) * 6, (1.4,) * 6, (10.0,) * 6, 800.0, 1.0, 0.01, 5, "ur5e", 20.0)
    with pytest.raises(ConfigError, match="robust constants are for 'ur5e'"):
        GradientMPC(dyn, CostConfig(), SolverConfig(horizon=5), constants=other)
    with pytest.raises(ConfigError, match="residual: unknown"):
        SolverConfig(residual="quadratic").validate()
    with pytest.raises(ConfigError, match="infeasible limits: joint 0's range leaves no setpoint"):
        GradientMPC(dyn, CostConfig(alpha=100.0), SolverConfig(horizon=5))
    x0, ref = np.zeros(4), np.zeros((6, 4))
    mpc = GradientMPC(dyn, CostConfig(), SolverConfig(horizon=5))
    from warp_dmpc.core.errors import NonFiniteError, ShapeError

    with pytest.raises(ShapeError):
        mpc.solve(x0, ref[:3])
    with pytest.raises(NonFiniteError):
        mpc.solve(np.array([np.nan, 0, 0, 0]), ref)


def test_learned_model_steers_the_plan(robots):
    """With f_hat the model's steady torque changes by M f_hat: the plan that holds a posture
    under the learned model differs from the nominal one by exactly that (planar2)."""
    r = robots["planar2"]
    dyn = _dyn(r)
    net = UncertaintyNet(2, NetworkConfig(hidden_layers=2, width=16), seed=3)
    with torch.no_grad():
        net.head.bias.copy_(torch.tensor([0.3, -0.2]))  # a constant f_hat of (3, -2) rad/s^2
    x0 = np.concatenate([r.home_q, np.zeros(2)])
    ref = np.tile(x0, (11, 1))
    plans = {}
    for label, model in (("nominal", None), ("learned", net)):
        mpc = GradientMPC(dyn, CostConfig(), SolverConfig(horizon=10, iterations=30), net=model)
        for _ in range(20):
            result = mpc.solve(x0, ref)
        plans[label] = result
        assert np.abs(result.plan[:, :2] - r.home_q).max() < 2e-3
    mass = dyn.mass_matrix(r.home_q[None])[0]
    expected = -mass @ np.array([3.0, -2.0])
    np.testing.assert_allclose(plans["learned"].control - plans["nominal"].control, expected, rtol=0.05, atol=0.05)
