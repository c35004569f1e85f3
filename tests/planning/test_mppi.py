"""The MPPI baseline on the gradient MPC's rollout and cost kernels (planar2, nominal model)."""


import numpy as np
import pytest

from warp_dmpc.core.config import ConfigError
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.planning.cost import CostConfig, RolloutCost
from warp_dmpc.planning.mppi import MPPI, MPPIConfig
from warp_dmpc.robots import RobotModel


@pytest.fixture(scope="module")
def dyn():
    return ArmDynamics(RobotModel.from_mjcf("planar2"))


def _rest(q, n, N):
    return np.tile(np.concatenate([q, np.zeros(n)]), (N + 1, 1))


def _gravity(dyn, q):
    return dyn.bias_forces(np.asarray(q)[None], np.zeros((1, dyn.n)))[0]


def _track(dyn, config, replans, offset=0.2):
    """Closed loop on the nominal model: each first control held over dt_mpc on the plant step."""
    r, n = dyn.robot, dyn.n
    hold = int(round(config.dt_mpc / r.timestep))
    plant = dyn.rollout_problem(1, hold)
    mppi = MPPI(dyn, CostConfig(), config)
    target = r.home_q + offset
    ref = _rest(target, n, config.horizon)
    x = np.concatenate([r.home_q, np.zeros(n)])
    errors = []
    for _ in range(replans):
        u = mppi.solve(x, ref).control
        x = plant.forward(x[None], np.repeat(u[None, None], hold, axis=1))[0, -1]
        errors.append(np.abs(x[:n] - target).max())
    return np.array(errors)


def test_holding_still_stays_at_gravity_compensation(dyn):
    r, n = dyn.robot, dyn.n
    mppi = MPPI(dyn, CostConfig(), MPPIConfig(seed=0))
    x0 = np.concatenate([r.home_q, np.zeros(n)])
    res = mppi.solve(x0, _rest(r.home_q, n, mppi.N))
    g = _gravity(dyn, r.home_q)
    # The weighted mean of the noise of the best few samples is a fraction of sigma:
    # 1 N m is 2% of the limit.
    assert np.abs(res.control - g).max() < 0.02 * r.torque_limit.max()
    assert np.linalg.norm(res.control - g) < 0.06 * np.linalg.norm(g)
    assert np.abs(res.plan[:, :n] - r.home_q).max() < 0.02  # measured <= 0.009 rad
    assert res.violation < 0 and res.terminal_violation < 0
    assert set(mppi.last_timing) == {"rollout", "cost", "update"} and res.seconds >= sum(mppi.last_timing.values())


@pytest.mark.slow
def test_tracking_a_nearby_posture_needs_the_sampling(dyn):
    """0.2 rad away: after 0.5 s the error stays below 0.02 rad (seeds 0-4: at most 0.009 over
    0.5-0.8 s; the residue is the noise left in the weighted mean). Zero noise leaves the plan
    its first guess, the reference's feedforward (gravity at the target, applied from home):
    with no correction the arm falls away (1.6 rad off after 0.5 s)."""
    errors = _track(dyn, MPPIConfig(seed=0), 80)
    assert errors[50:].max() < 0.02
    frozen = _track(dyn, MPPIConfig(noise=0.0), 60)
    assert frozen[50:].min() > 1.0


def test_deterministic_given_the_seed(dyn):
    r, n = dyn.robot, dyn.n
    x0 = np.concatenate([r.home_q + 0.05, np.zeros(n)])
    ref = _rest(r.home_q + 0.1, n, 30)

    def controls(mppi):
        return np.array([mppi.solve(x0, ref).controls for _ in range(3)])

    a, b = MPPI(dyn, CostConfig(), MPPIConfig(seed=7)), MPPI(dyn, CostConfig(), MPPIConfig(seed=7))
    first = controls(a)
    np.testing.assert_array_equal(first, controls(b))
    a.reset(r.home_q)  # re-seeds too
    np.testing.assert_array_equal(first, controls(a))
    assert not np.allclose(first, controls(MPPI(dyn, CostConfig(), MPPIConfig(seed=8))))


class _Wrapped:
    """A rollout handed in, as a learned model will be: only .K and forward."""

    def __init__(self, inner):
        self.inner, self.K = inner, inner.K

    def forward(self, x0, tau):
        return self.inner.forward(x0, tau)


def test_returned_plan_is_the_rollout_of_its_controls_and_its_cost(dyn):
    r, n = dyn.robot, dyn.n
    cfg = MPPIConfig(samples=16, horizon=12, iterations=2, seed=3)
    cost = CostConfig(w_bar=0.01)
    x0 = np.concatenate([r.home_q, 0.1 * np.ones(n)])
    ref = _rest(r.home_q + np.array([0.15, -0.1]), n, cfg.horizon)
    res = MPPI(dyn, cost, cfg).solve(x0, ref)
    x = dyn.rollout_problem(1, cfg.horizon, dt=cfg.dt_mpc).forward(x0[None], res.controls[None])[0]
    np.testing.assert_allclose(res.plan, x, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.state, res.plan[1])
    np.testing.assert_array_equal(res.control, res.controls[0])
    q_end = ref[-1, :n]
    np.testing.assert_array_equal(res.setpoint, np.concatenate([q_end, np.zeros(n)]))
    c = RolloutCost(r, cost, 1, cfg.horizon)
    value = c.evaluate(res.plan[None], res.controls[None], ref[None], res.setpoint[None], _gravity(dyn, q_end)[None])
    assert res.cost == pytest.approx(value[0], rel=1e-12)
    assert res.violation == pytest.approx(c.violation.numpy().max(), abs=1e-12)
    assert np.all(np.abs(res.controls) <= r.torque_limit)
    # A rollout passed in (its K rows also roll out the mean plan) gives the same answer.
    wrapped = _Wrapped(dyn.rollout_problem(cfg.samples, cfg.horizon, dt=cfg.dt_mpc))
    other = MPPI(dyn, cost, cfg, rollout=wrapped).solve(x0, ref)
    np.testing.assert_allclose(other.controls, res.controls, atol=1e-12)
    assert other.cost == pytest.approx(res.cost, rel=1e-12)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(samples=1), "samples: must be >= 2"),
        (dict(horizon=0), "horizon and iterations must be >= 1"),
        (dict(iterations=0), "horizon and iterations must be >= 1"),
        (dict(dt_mpc=0.0105), "not a multiple of the plant step"),
        (dict(dt_mpc=-0.01), "dt_mpc: must be positive"),
        (dict(noise=-0.1), "noise: must be >= 0"),
        (dict(temperature=0.0), "temperature: must be positive"),
    ],
)
def test_config_validation(dyn, change, message):
    with pytest.raises(ConfigError, match=message):
        MPPIConfig(**change).validate()
        MPPIConfig(**change).check_steps(dyn.robot)
    with pytest.raises(ConfigError, match=message):
        MPPI(dyn, CostConfig(), MPPIConfig(**change))


def test_a_rollout_of_another_sample_count_is_refused(dyn):
    with pytest.raises(ConfigError, match="the rollout has K = 8"):
        MPPI(dyn, CostConfig(), MPPIConfig(samples=16), rollout=dyn.rollout_problem(8, 30, dt=0.01))
