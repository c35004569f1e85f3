"""The robust MPC's constants: rho against the linear loop, w_bar, c_tau against finite
differences, alpha's monotonicity, and the JSON file."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from warp_dmpc.core.config import ConfigError
from warp_dmpc.core.errors import NonFiniteError, ShapeError
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.planning import constants as rc

SMALL = (0.005, 0.02)  # perturbations that nothing saturates on planar2


def _states(robot, rng, k=32, speed=0.3):
    return np.concatenate([robot.home_q + rng.normal(0, 0.3, (k, robot.n)), rng.normal(0, speed, (k, robot.n))], 1)


def _linear_rate(lam, gamma, dt):
    """The P-induced norm of the exact transition matrix of e' = -lam e + s, s' = -gamma s."""
    a = torch.tensor([[0.0, 1.0], [-lam * gamma, -(lam + gamma)]], dtype=torch.float64)
    phi = torch.linalg.matrix_exp(a * dt).numpy()
    p_q, p_qd, p_x = rc.metric_weights(lam)
    s = np.linalg.cholesky(np.array([[p_q, p_x], [p_x, p_qd]])).T  # ||d||_P = ||s d||
    return np.linalg.norm(s @ phi @ np.linalg.inv(s), 2), phi


def _metric(lam):
    p_q, p_qd, p_x = rc.metric_weights(lam)
    return dict(p_q=p_q, p_qd=p_qd, p_x=p_x)


@pytest.mark.parametrize("lam, gamma", [(20.0, 20.0), (10.0, 10.0), (15.0, 25.0)])
def test_rho_matches_the_linear_rate_when_nothing_saturates(robots, cpu_dynamics, rng, lam, gamma):
    r = robots["planar2"]
    rate, phi = _linear_rate(lam, gamma, 0.05)
    np.testing.assert_allclose(rc.linear_transition(lam, gamma, 0.05), phi, atol=1e-12)
    rho, info = rc.estimate_rho(cpu_dynamics["planar2"], lam, gamma, 0.002, 0.05, _states(r, rng),
                                **_metric(lam), perturbation=SMALL)
    assert info["saturated_fraction"] == 0.0
    # within 4%: the loop is discrete (torques held over dt_ctrl), the analysis continuous
    assert rho == pytest.approx(rate, rel=0.04) and info["linear_rate"] == pytest.approx(rate, rel=1e-12)


def test_rho_grows_with_smaller_gains_and_counts_saturation(robots, cpu_dynamics, rng):
    r, dyn = robots["planar2"], cpu_dynamics["planar2"]
    states = _states(r, rng)

    def rho(gain, d=SMALL, dynamics=dyn):
        return rc.estimate_rho(dynamics, gain, gain, 0.002, 0.05, states, **_metric(gain), perturbation=d)

    values = [rho(g)[0] for g in (20.0, 10.0, 5.0)]
    assert values[0] < values[1] < values[2] < 1.0
    # Tighter torque limits: the loop saturates and contracts less, then not at all.
    free, _ = rho(10.0, (0.02, 0.1))
    limited, info = rho(10.0, (0.02, 0.1), ArmDynamics(dataclasses.replace(r, torque_limit=np.array([30.0, 10.0]))))
    assert info["saturated_fraction"] > 0 and free < limited < 1.0
    with pytest.raises(ConfigError, match="does not contract over dt_mpc"):
        rho(10.0, (0.02, 0.1), ArmDynamics(dataclasses.replace(r, torque_limit=np.array([21.0, 6.0]))))


def test_w_bar_of_exact_and_biased_predictors(rng):
    n, dt, p_q, p_qd = 2, 0.05, 400.0, 1.0

    def step(x, v):  # a stand-in one-step model
        return np.concatenate([x[:, :n] + dt * x[:, n:], x[:, n:] + dt * v], 1)

    x, v = rng.normal(size=(50, 2 * n)), rng.normal(size=(50, n))
    w, info = rc.estimate_w_bar(step, x, v, step(x, v), p_q, p_qd)
    assert w == pytest.approx(0.0, abs=1e-12) and info["transitions"] == 50
    b = np.array([0.01, -0.02, 0.3, 0.1])
    expected = np.sqrt(p_q * (b[:n] ** 2).sum() + p_qd * (b[n:] ** 2).sum())
    for quantile in (1.0, 0.5):
        w, _ = rc.estimate_w_bar(lambda x, v: step(x, v) - b, x, v, step(x, v), p_q, p_qd, quantile)
        assert w == pytest.approx(expected, rel=1e-12)


def test_stage_transitions_cut_an_episode_into_stages(rng):
    x, u = rng.normal(size=(23, 4)), rng.normal(size=(23, 2))
    xi, vi, xn = rc.stage_transitions(x, u, 5)  # 22 steps: 4 whole stages
    np.testing.assert_array_equal(xi, x[[0, 5, 10, 15]])
    np.testing.assert_array_equal(xn, x[[5, 10, 15, 20]])
    np.testing.assert_allclose(vi[1], u[5:10].mean(0))
    x[7, 1] = np.nan
    with pytest.raises(NonFiniteError, match=r"x: non-finite value nan at index \[7, 1\]"):
        rc.stage_transitions(x, u, 5)
    with pytest.raises(ShapeError):
        rc.stage_transitions(x[:, :3], u, 5)
    with pytest.raises(ShapeError, match="no stage"):
        rc.stage_transitions(x[:4], u[:4], 5)


def test_c_tau_matches_the_finite_difference_of_the_inner_loop_torque(robots, cpu_dynamics):
    dyn, lam, gamma = cpu_dynamics["planar2"], 20.0, 15.0
    p_q, p_qd, p_x = rc.metric_weights(lam)
    x_d = np.array([0.4, 1.3, 0.7, -0.5])  # the plan's state; qdd_d = 0
    n = 2

    def torque(x):  # the dynamic inversion's torque with f_hat = 0
        e, ed = x[:n] - x_d[:n], x[n:] - x_d[n:]
        return dyn.inverse_dynamics(x[None, :n], x[None, n:], (-(lam + gamma) * ed - lam * gamma * e)[None])[0]

    h = 1e-5
    jac = np.stack([(torque(x_d + h * d) - torque(x_d - h * d)) / (2 * h) for d in np.eye(2 * n)], 1)
    block = np.array([[p_q, p_x], [p_x, p_qd]])
    P = np.kron(block, np.eye(n))  # (q, qd) ordering: joint j's block at (j, n + j)
    expected = np.sqrt(np.einsum("ji,ik,jk->j", jac, np.linalg.inv(P), jac))
    c_q, c_qd, c_tau = rc.lipschitz_constants(dyn, lam, gamma, x_d[None], p_q, p_qd, p_x=p_x)
    np.testing.assert_allclose(c_tau, expected, rtol=1e-6)
    # P^-1's diagonal blocks: [[1/lam^2, -1/lam], [-1/lam, 2]], so c_q = 1/lam and c_qd = sqrt(2)
    # on every joint (closed form: measured equal to the last bit)
    np.testing.assert_allclose(c_q, np.full(n, 1 / lam), rtol=1e-12)
    np.testing.assert_allclose(c_qd, np.full(n, np.sqrt(2.0)), rtol=1e-12)
    # The feedback term alone (the docstring's closed form) is most of it; gravity's gradient the rest.
    mass = dyn.mass_matrix(x_d[None, :n])[0]
    r = np.array([lam * gamma, lam + gamma])
    feedback = np.sqrt((mass**2).sum(1) * (r @ np.linalg.inv(block) @ r))
    np.testing.assert_allclose(c_tau, feedback, rtol=0.1)


def test_alpha_shrinks_as_w_bar_grows_and_runs_out(robots, cpu_dynamics):
    r, dyn = robots["planar2"], cpu_dynamics["planar2"]
    setpoints = np.array([r.home_q, [2.5, 2.89]])  # the second 0.01 rad from joint 2's limit
    c_q, c_qd, c_tau = np.full(2, 0.05), np.ones(2), np.array([100.0, 30.0])
    alphas = [rc.estimate_alpha(r, dyn, setpoints, c_q, c_qd, c_tau, 0.9, w, 10)[0] for w in (0.0, 0.002, 0.01, 0.015)]
    assert np.all(np.diff(alphas) < 0)
    # w_bar = 0: the nearest limit over c, here joint 2's upper range at the second setpoint
    g = np.abs(dyn.bias_forces(setpoints, np.zeros_like(setpoints)))
    expected = min(((r.joint_range[:, 1] - setpoints) / c_q).min(), ((setpoints - r.joint_range[:, 0]) / c_q).min(),
                   (r.velocity_limit / c_qd).min(), ((r.torque_limit - g) / c_tau).min())
    assert alphas[0] == pytest.approx(expected, rel=1e-12) and expected == pytest.approx(0.01 / 0.05, rel=1e-9)
    info = rc.estimate_alpha(r, dyn, setpoints, c_q, c_qd, c_tau, 0.9, 0.0, 10)[1]
    assert info["limiting"] == "upper position of joint 1 at setpoint 1"
    t_n = (1 - 0.9**10) / 0.1 * 0.01
    assert alphas[2] == pytest.approx(expected - t_n, rel=1e-12)
    with pytest.raises(ConfigError, match="joint .* the tightened constraints leave no terminal set"):
        rc.estimate_alpha(r, dyn, setpoints, c_q, c_qd, c_tau, 0.9, 0.5, 10)
    # An unlimited joint range imposes nothing.
    free = dataclasses.replace(r, joint_range=np.full((2, 2), [-np.inf, np.inf]))
    assert rc.estimate_alpha(free, dyn, setpoints, c_q, c_qd, c_tau, 0.9, 0.0, 10)[0] > alphas[0]


def test_estimated_constants_round_trip_through_json(robots, cpu_dynamics, rng, tmp_path):
    r, dyn = robots["planar2"], cpu_dynamics["planar2"]
    states, dt = _states(r, rng), 0.05

    def predict(x, v):  # the nominal model over one stage, semi-implicit Euler
        qd = x[:, 2:] + dt * dyn.forward_dynamics(x[:, :2], x[:, 2:], v)
        return np.concatenate([x[:, :2] + dt * qd, qd], 1)

    x, v = states[:16], dyn.bias_forces(states[:16, :2], states[:16, 2:])
    held_out = (x, v, predict(x, v) + rng.normal(0, 1e-3, (16, 4)))
    c = rc.estimate_constants(dyn, 10.0, 10.0, 0.002, dt, 10, states, predict, held_out, r.home_q[None])
    assert 0 < c.rho < 1 and 0 < c.w_bar < 0.1 and c.alpha > c.tightening(10) and c.robot == "planar2"
    path = c.save(tmp_path / "model" / "robust_constants.json")
    assert rc.RobustConstants.load(path) == c and [p.name for p in path.parent.iterdir()] == [path.name]
    json.loads(path.read_text(), parse_constant=lambda s: pytest.fail(f"non-standard JSON {s}"))
    path.write_text(path.read_text()[:-20])
    with pytest.raises(ConfigError, match="robust_constants.json: not a robust constants file") as exc:
        rc.RobustConstants.load(path)
    assert "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match="not found"):
        rc.RobustConstants.load(tmp_path / "missing.json")
    for key, value, match in (("rho", 1.0, "rho: must be in"), ("c_tau", [1.0], "c_tau: expected a list"),
                              ("alpha", float("nan"), "alpha: expected a finite"), ("extra", 1, "extra: unknown")):
        with pytest.raises(ConfigError, match=f"robust_constants.{match}"):
            rc.RobustConstants.from_dict({**c.to_dict(), key: value})
