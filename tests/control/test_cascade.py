"""The full cascade (robust MPC every dt_mpc + self-adaptive dynamic inversion every control step)
on planar2: it learns what the model misses, beats the same MPC without adaptation, and runs as a
controller of `dmpc generate`; bad configurations are refused."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from warp_dmpc.control.adaptive import DynamicInversionConfig
from warp_dmpc.control.cascade import CascadeConfig, CascadeController
from warp_dmpc.control.plan_following import FollowedPlan, hermite, knot_velocities, midpoint_segments, stage_reference
from warp_dmpc.core.config import ConfigError
from warp_dmpc.datasets import open_dataset
from warp_dmpc.jobs.generate import GenerateConfig, generate
from warp_dmpc.nets.fhat import NetworkConfig
from warp_dmpc.planning.gradient import SolverConfig
from warp_dmpc.sim.episode import EpisodeSpec, run_episode
from warp_dmpc.sim.metrics import tracking_metrics
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.scenarios import load_scenarios


@pytest.fixture(scope="module")
def scenario_a(robots):
    r = robots["planar2"]
    s = replace(load_scenarios("a", r)[0], duration=3.0)  # its step force starts at 2 s
    return s, joint_reference(r, s.path, s.duration, r.timestep)


def _run(robots, cpu_dynamics, scenario_a, config):
    r, dyn = robots["planar2"], cpu_dynamics["planar2"]
    s, ref = scenario_a
    ctrl = CascadeController(dyn, config, dt=r.timestep)
    record = run_episode(r, dyn, ref, EpisodeSpec(s, 0, r.timestep, config), controller=ctrl)
    return tracking_metrics(record, s.onsets, r.torque_limit), ctrl


@pytest.mark.slow
def test_cascade_learns_what_the_mpc_alone_cannot(robots, cpu_dynamics, scenario_a):
    """After the force steps on at 2 s the MPC without adaptation sits 8.5 mm off; the cascade
    learns it away to about 0.44 mm over the last 0.75 s (1.4 mm before the Euler reading of the
    plan's speeds and the finer steps), with every replan on time and no fault."""
    adaptive, ctrl = _run(robots, cpu_dynamics, scenario_a, CascadeConfig())
    nominal, _ = _run(robots, cpu_dynamics, scenario_a, CascadeConfig(inner=DynamicInversionConfig(adapt=False)))
    assert nominal["final_rms_mm"] > 5.0
    assert adaptive["final_rms_mm"] < 1.0 and adaptive["final_rms_mm"] < nominal["final_rms_mm"] / 8
    stats = ctrl.stats.summary()
    assert stats["replans"] == 300 and stats["solver_faults"] == 0 and stats["plans_violating"] == 0
    assert ctrl.inner.updates > 100


def test_the_plan_starts_from_the_desired_state(robots, cpu_dynamics, scenario_a):
    """Tube MPC: after the first replan the MPC plans from the inner loop's desired state, not the
    measurement, unless the measurement left the tube."""
    r, dyn = robots["planar2"], cpu_dynamics["planar2"]
    _, ref = scenario_a
    ctrl = CascadeController(dyn, CascadeConfig(), dt=r.timestep)
    ctrl.reset(ref)
    starts = []
    solve = ctrl.planner.solve
    ctrl.planner.solve = lambda x0, reference: (starts.append(np.array(x0)), solve(x0, reference))[1]
    x = np.concatenate([ref.q[0], ref.qd[0]])
    ctrl.step(0, x[:2], x[2:])
    for k in range(1, 10):
        ctrl.step(k, x[:2] + 1e-4, x[2:])  # a measurement slightly off the plan
    q_d, qd_d, qdd_d = ctrl._plan.desired(10)
    ctrl.step(10, x[:2] + 1e-4, x[2:])
    # z, with its speed in the Euler model's sense: the mean over the step before (euler_velocities)
    h = ctrl.config.dt_mpc
    np.testing.assert_allclose(starts[1], np.concatenate([q_d, qd_d - 0.5 * h * qdd_d]), atol=1e-12)
    assert ctrl.stats.resets == 0
    ctrl.step(20, x[:2] + 0.5, x[2:])  # far outside the tube: restart from the measurement
    np.testing.assert_allclose(starts[2][:2], x[:2] + 0.5)
    assert ctrl.stats.resets == 1


def test_a_plan_that_overflows_is_a_fault_not_a_crash(robots, cpu_dynamics, scenario_a):
    """A solve that raises on a non-finite plan (an overflowed warm start) is counted as a solver
    fault; the inner loop goes on with the last good plan, and the next replan solves again."""
    from warp_dmpc.core.errors import NonFiniteError

    r, dyn = robots["planar2"], cpu_dynamics["planar2"]
    _, ref = scenario_a
    ctrl = CascadeController(dyn, CascadeConfig(), dt=r.timestep)
    ctrl.reset(ref)
    x = np.concatenate([ref.q[0], ref.qd[0]])
    ctrl.step(0, x[:2], x[2:])
    good = ctrl._plan
    solve = ctrl.planner.solve

    def overflow(x0, reference):
        raise NonFiniteError("states: non-finite value nan at index [29, 0]")

    ctrl.planner.solve = overflow
    tau, _ = ctrl.step(10, x[:2], x[2:])
    assert np.all(np.isfinite(tau)) and ctrl._plan is good and ctrl.stats.faults == 1
    ctrl.planner.solve = solve
    ctrl.step(20, x[:2], x[2:])
    assert ctrl._plan is not good and ctrl.summary()["solver_faults"] == 1


def test_plan_speeds_are_read_in_the_euler_models_sense(robots, cpu_dynamics):
    """Under q = a t^2 / 2 the semi-implicit Euler model's speeds are position differences, a (t - h/2):
    the stage reference gets those, and x_d's knot speeds, the means of the steps on either side,
    are the exact a t again (the instantaneous reading was off by a h / 2)."""
    r, dyn = robots["planar2"], cpu_dynamics["planar2"]
    ctrl = CascadeController(dyn, CascadeConfig(), dt=r.timestep)
    a, h, N = np.array([2.0, -3.0]), ctrl.config.dt_mpc, ctrl.config.horizon
    t = np.arange(0, 1.0, r.timestep)
    reference = SimpleNamespace(t=t, q=0.5 * a * t[:, None] ** 2, qd=a * t[:, None], qdd=np.tile(a, (len(t), 1)))
    k = 100  # t_k = 0.1 s
    stages = stage_reference(reference, k, ctrl.hold, N, h, euler=True)
    ts = t[k] + h * np.arange(N + 1)
    np.testing.assert_allclose(stages[:, 2:], a * (ts[:, None] - h / 2), rtol=1e-9)
    knots = knot_velocities(stages, a * ts[0], euler=True)
    np.testing.assert_allclose(knots, a * ts[:, None], rtol=1e-9)
    np.testing.assert_allclose(stage_reference(reference, k, ctrl.hold, N, h, euler=False)[:, 2:], a * ts[:, None],
                               rtol=1e-9)
    # x_d between the knots: the Hermite segments and the midpoint segments (speed linear between
    # the step means) both reproduce the parabola exactly
    for euler in (False, True):
        plan = FollowedPlan(k, np.concatenate([0.5 * a * ts[:, None] ** 2, stages[:, 2:]], 1), knots, r.timestep, h,
                            euler=euler)
        for j in (0, 3, 10, 15, 57):
            tj = t[k] + j * r.timestep
            q_d, qd_d, qdd_d = plan.desired(k + j)
            np.testing.assert_allclose(np.concatenate([q_d, qd_d, qdd_d]), np.concatenate([0.5 * a * tj**2, a * tj, a]),
                                       rtol=1e-9, atol=1e-12)


def test_midpoint_segments_keep_the_plans_speed_through_a_one_stage_stop():
    """A plan at the speed limit (1 rad/s) that stops in one stage, as a plan does at a joint range:
    the cubic through its knots runs 1/6 past the limit, a third into the stage before the stop
    (its speed 1 at both ends must average 1 with the stop's 0.5 knot speed after it); the midpoint segments stay within the step means, lag behind the knots
    by at most h/8 (the stop's step change) and come to rest on the plan's last position."""
    h, limit = 0.02, 1.0
    means = np.array([limit] * 6 + [0.0] * 6)
    knots = np.concatenate([[0.0], np.cumsum(means) * h])[:, None]
    plan = np.concatenate([knots, np.concatenate([[limit], means])[:, None]], axis=1)
    speeds = knot_velocities(plan, np.array([limit]), euler=True)
    s = np.linspace(0.0, len(means) * h, 1201)
    cubic = np.array([hermite(knots, speeds, h, x)[1][0] for x in s])
    assert cubic.max() == pytest.approx(7 / 6 * limit, abs=1e-4)
    path = np.array([np.concatenate(midpoint_segments(knots, speeds, h, x)) for x in s])
    assert path[:, 1].max() <= limit + 1e-12 and path[:, 1].min() >= -1e-12
    at_knots = np.array([midpoint_segments(knots, speeds, h, i * h)[0][0] for i in range(len(knots))])
    lag = knots[:, 0] - at_knots
    assert lag.min() >= -1e-12 and lag.max() == pytest.approx(h / 8, rel=1e-9)
    assert path[-1, 0] == pytest.approx(knots[-1, 0], abs=1e-12) and path[:, 0].max() <= knots[-1, 0] + 1e-12


@pytest.mark.slow
def test_generate_runs_the_cascade(tmp_path):
    cfg = GenerateConfig(robot="planar2", scenarios="a", episodes=1, max_duration=0.3, controller=CascadeConfig())
    generate(cfg, tmp_path / "cascade.zarr")
    with open_dataset(tmp_path / "cascade.zarr") as ds:
        e = ds.episode(0, ["q", "q_ref", "tau"])
        assert ds.attrs["config"]["generate"]["controller"]["planner"] == "sqp"
    assert np.abs(e["q"] - e["q_ref"]).max() < 0.01 and np.all(np.isfinite(e["tau"]))


@pytest.mark.slow
def test_mppi_runs_in_the_cascade(robots, cpu_dynamics, scenario_a):
    """MPPI in place of the gradient MPC, same inner loop, on planar2 (the 2-3 mm of
    docs/results/mpc are the UR5e's). Measured here: RMS 6.36 mm, max 13.8 mm, final-window RMS
    6.63 mm; over MPPI seeds 0-3 and controller seeds 0, 1, 5: RMS 6.0-8.0, max 12.2-17.9, final
    5.0-6.6 mm. Bounds: 1.3x the worst of those; every replan on time, no fault, no tube reset."""
    metrics, ctrl = _run(robots, cpu_dynamics, scenario_a, CascadeConfig(planner="mppi"))
    assert metrics["rms_mm"] < 10.5 and metrics["max_mm"] < 23.0 and metrics["final_rms_mm"] < 8.6, metrics
    stats = ctrl.stats.summary()
    assert stats["replans"] == 300 and stats["solver_faults"] == 0 and stats["plans_violating"] == 0
    assert stats["tube_resets"] == 0


def test_bad_cascade_configs(robots, cpu_dynamics):
    dyn = cpu_dynamics["planar2"]
    with pytest.raises(ConfigError, match="planner: unknown 'acados'"):
        CascadeController(dyn, CascadeConfig(planner="acados"))
    with pytest.raises(ConfigError, match="not a multiple of the control step 0.003"):
        CascadeController(dyn, CascadeConfig(), dt=0.003)
    with pytest.raises(ConfigError, match="mode: the MPC plans with a residual f_hat"):
        CascadeController(dyn, CascadeConfig(inner=DynamicInversionConfig(network=NetworkConfig(mode="full"))))
    with pytest.raises(ConfigError, match="replan_from"):
        CascadeController(dyn, CascadeConfig(replan_from="sometimes"))
    with pytest.raises(ConfigError, match="horizon and iterations must be >= 1"):
        CascadeController(dyn, CascadeConfig(solver=SolverConfig(horizon=0)))
    ctrl = CascadeController(dyn, CascadeConfig())
    with pytest.raises(ConfigError, match="call reset"):
        ctrl.step(0, np.zeros(2), np.zeros(2))


@pytest.mark.slow
def test_the_error_does_not_rise_at_the_episodes_end(robots, cpu_dynamics):
    """Scenario b's figure-eight keeps its character to the end of a 4 s episode: the cascade's
    error over its last 0.3 s (the planner's horizon) is no larger than over the 0.7 s before, with
    the path sampled past the end (the planners' preview) and without it (a straight continuation
    at the last speed). Measured: 0.84x with the preview and without."""
    from warp_dmpc.sim.metrics import flange_error
    from warp_dmpc.sim.paths import PREVIEW

    r, dyn = robots["ur5e"], cpu_dynamics["ur5e"]
    s = replace(load_scenarios("b", r)[0], duration=4.0)
    for preview in (PREVIEW, 0.0):
        ref = joint_reference(r, s.path, s.duration, r.timestep, preview=preview)
        cfg = CascadeConfig()
        record = run_episode(r, dyn, ref, EpisodeSpec(s, 0, r.timestep, cfg))
        e = flange_error(record)
        assert len(e) == 4000
        assert e[-300:].max() <= 1.0 * e[-1000:-300].max(), preview
