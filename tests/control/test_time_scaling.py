"""Time scaling of the reference where its torque passes a budget (control/time_scaling.py): the
retimed reference is the same path at the rate given, the rate bound is where the arm's own
inverse dynamics meets the limit (with a payload's torque, as dynamics/payload.py gives it), and on
scenario h the payload budget slows the path so that the torque the inner loop applies (its f_hat
compensation of the payload included) keeps the budget."""

from dataclasses import replace

import numpy as np
import pytest

from warp_dmpc.control.registry import preset
from warp_dmpc.control.time_scaling import TimeScalingConfig, holding_torque, next_rate, path_torque, rate_bounds
from warp_dmpc.core.config import ConfigError
from warp_dmpc.dynamics.payload import PayloadEstimator, payload_torque
from warp_dmpc.robots import SHIPPED_ROBOTS
from warp_dmpc.sim.episode import EpisodeSpec, controlled_dynamics, run_episode, scenario_controller
from warp_dmpc.sim.metrics import episode_metrics
from warp_dmpc.sim.paths import joint_reference
from warp_dmpc.sim.plant import Plant
from warp_dmpc.sim.scenarios import load_scenarios


@pytest.fixture(scope="module")
def ur5e_h(robots):
    robot = robots["ur5e"]
    s = load_scenarios("h", robot)[0]
    return robot, s, joint_reference(robot, s.path, s.duration, robot.timestep)


def test_a_retimed_reference_is_the_same_path_at_the_rate_given(ur5e_h):
    _, _, ref = ur5e_h
    dt, at, ramp = ref.dt, 1000, 100
    slow = ref.retimed(at, 1.0, 0.5, ramp)
    np.testing.assert_array_equal(slow.q[:at], ref.q[:at])
    phase, rate = slow.phases()
    assert rate[at] == 1.0 and rate[at + ramp] == 0.5 and np.all(rate[at + ramp:] == 0.5)
    # past the ramp the phase runs at half speed: ramp dt (1 + 0.5) / 2 covered during it
    m = np.arange(at + ramp, len(ref.t))
    np.testing.assert_allclose(phase[m], phase[at] + ramp * dt * 0.75 + (m - at - ramp) * dt * 0.5, atol=1e-12)
    # the derivatives are those of the positions it gives (central differences, away from the ramp's
    # end where the rate has a corner), the ramp included; as consistent as the source's own
    k = np.arange(at + 5, at + 3 * ramp)
    k = k[np.abs(k - at - ramp) > 1]
    qd_fd = (slow.q[k + 1] - slow.q[k - 1]) / (2 * dt)
    qdd_fd = (slow.qd[k + 1] - slow.qd[k - 1]) / (2 * dt)
    assert np.abs(qd_fd - slow.qd[k]).max() < 1e-4 * np.abs(slow.qd[k]).max()
    assert np.abs(qdd_fd - slow.qdd[k]).max() < 1e-3 * np.abs(slow.qdd[k]).max()
    # the same rate again changes nothing: the tail is sampled from the source, not re-interpolated
    again = slow.retimed(3000, 0.5, 0.5, 10)
    np.testing.assert_allclose(again.q, slow.q, atol=1e-12)
    assert again.source is ref and slow.retimed(3000, 0.5, 1.0, 10).qd[4000:4010].max() > slow.qd[4000:4010].max()
    # a pause holds the phase
    held = slow.paused(2000, 40)
    assert np.all(held.phases()[0][2000:2040] == phase[2000]) and not held.phases()[1][2000:2039].any()


def test_the_rate_bound_is_where_the_arms_inverse_dynamics_meets_the_limit(cpu_dynamics, ur5e_h):
    """At each sample ahead the bound is the rate at which the Warp inverse dynamics of the scaled
    motion, with a learned compensation -M f_hat, reaches the budget less the margin on some joint."""
    robot, s, ref = ur5e_h
    dyn = controlled_dynamics(cpu_dynamics["ur5e"], s)
    config = TimeScalingConfig()
    f_hat = np.zeros(robot.n)
    f_hat[1] = 8.0  # rad/s^2 on the shoulder lift: about a payload's pull

    def learned(x):
        return np.tile(f_hat, (len(x), 1))

    ahead, bound = rate_bounds(dyn, ref, 3.0, 1.0, config, learned)
    assert bound.min() < 0.8 and bound.max() == 1.0
    idx = np.rint((3.0 + ahead) / ref.dt).astype(int)
    q, qd, qdd = ref.q[idx], ref.qd[idx], ref.qdd[idx]
    limit = dyn.robot.torque_limit * (1 - config.margin)

    def share(sigma):
        tau = dyn.inverse_dynamics(q, sigma[:, None] * qd, sigma[:, None] ** 2 * qdd) - dyn.mass_matrix(q) @ f_hat
        return (np.abs(tau) / limit).max(axis=1)

    bound_ = bound < 1
    np.testing.assert_allclose(share(bound)[bound_], 1.0, atol=1e-6)
    assert np.all(share(bound)[~bound_] <= 1.0) and np.all(share(bound + 1e-3)[bound_] > 1.0)
    # without the compensation the nominal model needs less than the budget here: no bound
    assert rate_bounds(dyn, ref, 3.0, 1.0, config)[1].min() == 1.0
    # a torque the inner loop is measured to apply beyond the model, held ahead, bounds the same way
    offset = -dyn.mass_matrix(q[:1])[0] @ f_hat
    _, held = rate_bounds(dyn, ref, 3.0, 1.0, config, offset=offset)
    tau = dyn.inverse_dynamics(q, held[:, None] * qd, held[:, None] ** 2 * qdd) + offset
    share = (np.abs(tau) / limit).max(axis=1)
    np.testing.assert_allclose(share[held < 1], 1.0, atol=1e-6)
    assert held.min() < 0.95 and np.all(share[held == 1] <= 1.0)
    # the next rate moves towards the bound ahead by at most rate x stage
    step = int(round(3.4 / ref.dt))  # where the bound is below 1 at the sample itself
    now, nxt = next_rate(dyn, ref, step, 0.01, config, learned)
    assert now == 1.0 and nxt == pytest.approx(1.0 - config.rate * 0.01)
    assert next_rate(dyn, ref, step, 0.01, config) == (1.0, 1.0)


def test_a_path_that_may_carry_several_payloads_keeps_the_limits_with_each(cpu_dynamics, ur5e_h):
    """With thetas [P, 4] the bound at each sample is the least of those with each payload alone, and
    the rated reserve's (5 kg, its centre of mass up to 5 cm out along each flange axis) comes where
    its torque meets the limit less the margin (the payload regressor plus the Warp inverse dynamics
    of the path at the bound), or at 0 where even holding the path still there passes it."""
    robot, s, ref = ur5e_h
    dyn = controlled_dynamics(cpu_dynamics["ur5e"], s)
    config = TimeScalingConfig()
    estimator = PayloadEstimator(dyn)
    estimator.theta = np.array([2.0, 0.0, 0.01, 0.02])  # (as if identified)
    thetas = estimator.budgeted
    assert thetas.shape == (8, 4) and np.array_equal(thetas[0], estimator.theta)
    np.testing.assert_allclose(np.abs(thetas[1:, 1:]).max(axis=1), [0.0] + [5.0 * 0.05] * 6)
    assert robot.rated_payload == 5.0 and np.all(thetas[1:, 0] == 5.0)
    ahead, bound = rate_bounds(dyn, ref, 3.0, 1.0, config, payload=thetas)
    each = np.array([rate_bounds(dyn, ref, 3.0, 1.0, config, payload=t)[1] for t in thetas])
    np.testing.assert_array_equal(bound, each.min(axis=0))
    assert bound.min() < 0.9
    idx = np.rint((3.0 + ahead) / ref.dt).astype(int)
    q, qd, qdd = ref.q[idx], bound[:, None] * ref.qd[idx], bound[:, None] ** 2 * ref.qdd[idx]
    tau = dyn.inverse_dynamics(q, qd, qdd)[None] + np.stack([payload_torque(dyn, t, q, qd, qdd) for t in thetas])
    share = (np.abs(tau) / (dyn.robot.torque_limit * (1 - config.margin))).max(axis=(0, 2))
    moving = (bound > 0) & (bound < 1)
    np.testing.assert_allclose(share[moving], 1.0, atol=1e-5)
    assert np.all(share[bound == 1] <= 1.0) and np.all(share[bound == 0] > 1.0)  # 0: not even held still there
    assert moving.sum() >= 5
    unreserved = PayloadEstimator(dyn, replace(estimator.config, reserve=0.0))
    assert len(unreserved.budgeted) == 1  # no reserve: the identified payload alone


def test_the_path_torque_now_is_the_inverse_dynamics_of_the_retimed_motion(cpu_dynamics, ur5e_h):
    """Where the rate is steady, the torque path_torque says the retimed path needs at a step is
    the Warp inverse dynamics of the reference's own sample there (q, sigma q', sigma^2 q''), with
    the compensation -M f_hat of f_hat at (q, sigma q') or a payload's torque; holding_torque is its
    part at rest."""
    robot, s, ref = ur5e_h
    dyn = controlled_dynamics(cpu_dynamics["ur5e"], s)
    slow = ref.retimed(1000, 1.0, 0.6, 100)
    k = 2500

    def learned(x):
        return 0.1 * x[:, robot.n:] + 1.0  # a compensation that depends on the speed it is passed at

    x = np.concatenate([slow.q[k], slow.qd[k]])[None]
    want = (dyn.inverse_dynamics(slow.q[k][None], slow.qd[k][None], slow.qdd[k][None])[0]
            - dyn.mass_matrix(slow.q[k][None])[0] @ learned(x)[0])
    np.testing.assert_allclose(path_torque(dyn, slow, k, learned), want, atol=1e-3 * np.abs(want).max())
    np.testing.assert_allclose(path_torque(dyn, slow, k), dyn.inverse_dynamics(slow.q[k][None], slow.qd[k][None],
                                                                               slow.qdd[k][None])[0], rtol=1e-3, atol=1e-6)
    # what no rate removes: holding the path still there, gravity and the compensation at (q, sigma q')
    rest = np.zeros((1, robot.n))
    gravity = dyn.inverse_dynamics(slow.q[k][None], rest, rest)[0]
    np.testing.assert_allclose(holding_torque(dyn, slow, k), gravity, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(holding_torque(dyn, slow, k, learned), gravity - dyn.mass_matrix(slow.q[k][None])[0]
                               @ learned(x)[0], atol=1e-3 * np.abs(want).max())
    # a payload on the flange: its torque at the retimed motion, and its weight alone held still
    theta = np.array([5.0, 0.0, 0.0, 0.25])
    carried = payload_torque(dyn, theta, slow.q[k], slow.qd[k], slow.qdd[k])[0]
    np.testing.assert_allclose(path_torque(dyn, slow, k, payload=theta), path_torque(dyn, slow, k) + carried,
                               atol=1e-3 * np.abs(carried).max())
    np.testing.assert_allclose(holding_torque(dyn, slow, k, payload=theta),
                               gravity + payload_torque(dyn, theta, slow.q[k], rest[0], rest[0])[0],
                               rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name", SHIPPED_ROBOTS)
def test_time_scaling_leaves_a_path_alone_that_the_arm_has_the_torque_for(cpu_dynamics, robots, name):
    """Every built-in scenario but h (whose budget is set to bind) keeps every limit less the margin at
    full rate, at the nominal model's torque and with the arm's rated payload in reserve alike: the
    reserve slows no path but h's."""
    robot, dyn = robots[name], cpu_dynamics[name]
    budgeted = PayloadEstimator(dyn).budgeted  # none identified (the nominal torque) and the rated payload in reserve
    for s in load_scenarios("a,b,c,d,e,f,g,i", robot):
        ref = joint_reference(robot, s.path, s.duration, robot.timestep)
        assert min(rate_bounds(controlled_dynamics(dyn, s), ref, p, 1.0, TimeScalingConfig(), payload=budgeted)[1].min()
                   for p in np.arange(0, s.duration, 0.5)) == 1.0, s.name


def test_bad_time_scaling_is_refused():
    for bad in ({"margin": 1.0}, {"floor": 0.0}, {"rate": 0.0}, {"lookahead": -1.0}, {"measured": -0.1}):
        with pytest.raises(ConfigError, match="time_scaling"):
            replace(preset("deep-mpc"), time_scaling=replace(TimeScalingConfig(), **bad)).validate()


def test_a_bad_payload_reserve_is_refused():
    for bad in ({"reserve": -0.5}, {"reserve_offset": -0.01}, {"reserve": float("nan")}):
        config = preset("deep-mpc")
        with pytest.raises(ConfigError, match=r"controller\.payload"):
            replace(config, payload=replace(config.payload, **bad)).validate()


def _episode(robot, dyn, s, budget, measured=0.0, reserve=1.0):
    """(metrics, the rate at each step, the payload identified) of one deep-MPC episode learning from zero."""
    config = replace(preset("deep-mpc"), torque_budget=budget)
    config = replace(config, time_scaling=replace(config.time_scaling, measured=measured),
                     payload=replace(config.payload, reserve=reserve))
    ctrl = scenario_controller(dyn, config, s, robot.timestep, 0)
    ref = joint_reference(robot, s.path, s.duration, robot.timestep)
    record = run_episode(robot, dyn, ref, EpisodeSpec(s, 0, robot.timestep, config), controller=ctrl)
    rate = ctrl.reference.phases()[1][: len(record["t"])]
    return episode_metrics(robot, dyn, s, record), rate, ctrl.summary()["payload_kg"]


def test_the_payload_budget_slows_the_path_so_the_torque_keeps_the_budget(cpu_dynamics, ur5e_h):
    """Scenario h on the UR5e (5 kg picked at 2 s, the shoulder lift held to 85 % of what the
    reference needs), learning from zero. The payload budget keeps every limit both with the payload
    the inner loop's f_hat compensation is seen to carry (identified within 2 % of the plant's 5 kg)
    and with the arm's rated payload in reserve (5 kg up to 5 cm from the flange): no step saturates,
    the flange keeps within 0.48 mm of the path, and the path is slowed before the pick too (mean rate
    0.81 there, 0.44 over the episode). Without the reserve the pick comes unannounced: 3.1 % of the
    steps saturate, mostly in its first 0.25 s before f_hat knows the payload, and the flange keeps
    within 1.7 mm (rate 1.0 before the pick, 0.71 over the episode). With f_hat itself on the path
    (`learned`) 0.94 % and 1.1 mm; with the nominal model's torque alone the path is never slowed, 29 %
    saturate and the flange strays 11 mm from the path. Counting the torque the inner loop is measured
    to ask beyond the model too (`measured`, off by default) keeps it (0 %, 0.46 mm)."""
    robot, s, _ = ur5e_h
    dyn = cpu_dynamics["ur5e"]
    payload, rate, kg = _episode(robot, dyn, s, "payload")
    unreserved, unreserved_rate, _ = _episode(robot, dyn, s, "payload", reserve=0.0)
    learned, _, learned_kg = _episode(robot, dyn, s, "learned")
    nominal, nominal_rate, _ = _episode(robot, dyn, s, "nominal")
    measured, measured_rate, _ = _episode(robot, dyn, s, "payload", 0.05)
    assert kg == pytest.approx(5.0, rel=0.02) and np.isnan(learned_kg)
    before = slice(0, int(2.0 / robot.timestep))  # the steps before the pick
    assert rate[before].mean() < 0.9 and unreserved_rate[before].min() == 1.0 and nominal_rate.min() == 1.0
    assert rate.min() < 0.5 and measured_rate.min() < 0.5 and unreserved_rate.min() < 0.5
    assert payload["saturation"] == measured["saturation"] == 0.0
    assert 0.01 < unreserved["saturation"] < 0.04 and learned["saturation"] < 0.04 < 0.25 < nominal["saturation"]
    assert max(payload["path_rms_mm"], measured["path_rms_mm"]) < 0.8 < unreserved["path_rms_mm"]
    assert max(unreserved["path_rms_mm"], learned["path_rms_mm"]) < 2.5 < 8.0 < nominal["path_rms_mm"]
    for m in (payload, unreserved, learned, measured):
        assert m["position_violation_steps"] == m["speed_violation_steps"] == 0


def test_the_payload_budget_leaves_alone_a_path_the_arm_has_the_torque_for(cpu_dynamics, robots):
    """Scenario e on the Panda (3 kg picked at the second via point, 20 N on wrist 1 from 1 s),
    learning from zero: the payload identified (2.9 kg, its offset held within reach) never slows
    the path, which the arm has the torque for (the nominal budget saturates no step), and it tracks
    as the nominal budget does; f_hat itself on the path ahead (`learned`), evaluated at states it
    was not fit on, slows it and ends 4x farther from the reference (0.025 against 0.0063 mm).
    Unbounded, the fit put the pick's torque step in a centre of mass 63 m out and slowed to 0.74."""
    robot, dyn = robots["panda"], cpu_dynamics["panda"]
    s = load_scenarios("e", robot)[0]
    payload, rate, kg = _episode(robot, dyn, s, "payload")
    learned, learned_rate, _ = _episode(robot, dyn, s, "learned")
    nominal, _, _ = _episode(robot, dyn, s, "nominal")
    assert 2.5 < kg < 3.3 and nominal["saturation"] == 0.0
    assert rate.min() == 1.0 and learned_rate.min() < 1.0
    assert payload["final_rms_mm"] == pytest.approx(nominal["final_rms_mm"], rel=0.1)
    assert learned["final_rms_mm"] > 2.0 * payload["final_rms_mm"]


def test_a_lost_measurement_is_no_sample_of_the_payload(cpu_dynamics, ur5e_h):
    """20 non-finite measurements (20 ms) after h's pick: the inner loop holds its torque through
    them, the payload's least squares passes them over (before, M(q) of their stage mean raised),
    and the path goes on slowed for the payload identified."""
    robot, s, _ = ur5e_h
    dyn = cpu_dynamics["ur5e"]
    ref = joint_reference(robot, s.path, 3.0, robot.timestep)
    ctrl = scenario_controller(dyn, preset("deep-mpc"), s, robot.timestep, 0)
    arm = Plant(robot, s.uncertainty, s.disturbances, robot.timestep, seed=0)
    arm.reset(ref.q[0], ref.qd[0])
    ctrl.reset(ref)
    for k in range(ref.steps):
        q, qd = arm.measure()
        tau, _ = ctrl.step(k, q * np.nan if 2300 <= k < 2320 else q, qd)
        assert np.isfinite(tau).all()
        arm.step(tau)
    assert np.isfinite(ctrl.retimer.budget()[1]).all() and ctrl.summary()["payload_kg"] > 3.0
    assert ctrl.reference.phases()[1].min() < 1.0


@pytest.mark.parametrize("budget, where", [("payload", "worker"), ("nominal", "worker"), ("learned", "controller"),
                                           ("off", None)])
def test_the_time_scaling_runs_beside_the_planner_unless_it_needs_f_hat(cpu_dynamics, budget, where):
    """The payload and the nominal budgets' time scaling is the planner worker's (in its own process under
    the real-time runtime: none of it in the inner loop's period); the learned budget evaluates the inner
    loop's f_hat on the path, so it is the controller's, and its requests carry the retime."""
    base = preset("deep-mpc")
    config = (replace(base, time_scaling=replace(base.time_scaling, enabled=False)) if budget == "off"
              else replace(base, torque_budget=budget))
    ctrl = scenario_controller(cpu_dynamics["ur5e"], config, load_scenarios("h", cpu_dynamics["ur5e"].robot)[0],
                               0.001, 0)
    owner = {"worker": ctrl.worker.retimer, "controller": ctrl._retimer, None: None}[where]
    assert ctrl.retimer is owner and (ctrl.worker.retimer is None or ctrl._retimer is None)
    if owner is not None:
        assert (owner.payload is not None) == (budget == "payload") and (owner.learned is not None) == (budget == "learned")
