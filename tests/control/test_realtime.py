"""The real-time runtime: the cascade's planner in a process of its own, on the wall clock.

The UR5e on scenario a at its 1 ms control period (and at 2 ms), the plant advancing with real
time (sim/realtime.py): tracking against the simulated-time run, and what the inner loop does when
plans come late (a 200 ms stall), run out (a stall past the plan's horizon), or never come again
(a crashed or a silent planner). No timing is asserted (deadline counts are the runs' to report,
on whatever machine runs them: docs/results/realtime); what is asserted holds however late the
periods come.
"""

from dataclasses import replace

import numpy as np
import pytest

from warp_dmpc.control.adaptive import AdaptiveDynamicInversion
from warp_dmpc.control.cascade import CascadeController
from warp_dmpc.control.planner_worker import PlanReply, PlanRequest
from warp_dmpc.control.realtime import AsyncCascadeController, RuntimeConfig
from warp_dmpc.control.registry import preset
from warp_dmpc.core.config import ConfigError
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.jobs.evaluate import EvaluateConfig, evaluate
from warp_dmpc.robots import RobotModel
from warp_dmpc.sim.episode import EpisodeSpec, run_episode, scenario_controller
from warp_dmpc.sim.metrics import episode_metrics
from warp_dmpc.sim.paths import PREVIEW, joint_reference
from warp_dmpc.sim.plant import Plant
from warp_dmpc.sim.realtime import RealtimeConfig, run_realtime_episode
from warp_dmpc.sim.scenarios import load_scenarios

DURATION = 2.0


@pytest.fixture(scope="module")
def arm():
    robot = RobotModel.from_mjcf("ur5e")
    scenario = replace(load_scenarios("a", robot)[0], duration=DURATION)
    ref = joint_reference(robot, scenario.path, DURATION, robot.timestep, preview=PREVIEW)
    return robot, ArmDynamics(robot), scenario, ref


@pytest.fixture(scope="module")
def runtime(arm):
    """One deep MPC with its planner process, reset for each episode (the process is kept)."""
    robot, dyn, scenario, _ = arm
    with AsyncCascadeController(dyn, preset("deep-mpc"), robot.timestep) as ctrl:
        yield ctrl


@pytest.fixture(scope="module")
def simulated(arm):
    """The same episode in simulated time (the planner within the step): the tracking to match."""
    robot, dyn, scenario, ref = arm
    record = run_episode(robot, dyn, ref, EpisodeSpec(scenario, 0, robot.timestep, preset("deep-mpc")))
    return episode_metrics(robot, dyn, scenario, record)


def _spec(arm, name="deep-mpc", dt=None, config=None):
    robot, _, scenario, _ = arm
    return EpisodeSpec(scenario, 0, robot.timestep if dt is None else dt, preset(name) if config is None else config)


def test_requests_and_replies_cross_the_pipe_as_they_were():
    n, horizon = 6, 30
    rng = np.random.default_rng(0)
    request = PlanRequest(40, rng.normal(size=2 * n), rng.normal(size=n), rng.normal(size=n), stall=0.2,
                          retime=(0.9, 0.8, 440), seen=rng.normal(size=4 * n), seen_time=0.01,
                          command=rng.normal(size=n))
    episode, back = PlanRequest.unpack(request.pack(7), n)
    assert episode == 7 and back.step == 40 and back.stall == 0.2 and back.retime == (0.9, 0.8, 440)
    assert back.seen_time == 0.01
    assert PlanRequest.unpack(replace(request, retime=None).pack(7), n)[1].retime is None
    for field in ("start", "speed", "torque_offset", "seen", "command"):
        np.testing.assert_array_equal(getattr(back, field), getattr(request, field))
        if field not in ("start", "speed"):
            assert getattr(PlanRequest.unpack(replace(request, **{field: None}).pack(7), n)[1], field) is None
    arrays = [rng.normal(size=shape) for shape in ((horizon + 1, 2 * n), (horizon + 1, n)) * 2]
    reply = PlanReply(50, *arrays, violation=-0.5, terminal_violation=0.1, cost=3.0, iterations=1,
                      stationarity=1e-3, seconds=0.004, retime=(0.7, 0.69, 1240), payload_mass=4.5)
    episode, back = PlanReply.unpack(reply.pack(7), n, horizon)
    assert episode == 7 and back.step == 50 and back.iterations == 1 and back.seconds == 0.004
    assert back.retime == (0.7, 0.69, 1240) and back.payload_mass == 4.5
    for field in ("plan", "knot_velocity", "stages", "reference_velocity"):
        np.testing.assert_array_equal(getattr(back, field), getattr(reply, field))
    fault = PlanReply.unpack(PlanReply(50, None, seconds=0.01, retime=(0.7, 0.69, 1240)).pack(7), n, horizon)[1]
    assert fault.plan is None and fault.seconds == 0.01 and fault.retime == (0.7, 0.69, 1240)
    assert np.isnan(fault.payload_mass)


def test_on_the_wall_clock_the_inner_loop_tracks_as_in_simulated_time(arm, runtime, simulated):
    robot, dyn, scenario, ref = arm
    record, deadlines = run_realtime_episode(robot, dyn, ref, _spec(arm), controller=runtime)
    m, stats = episode_metrics(robot, dyn, scenario, record), runtime.summary()
    assert m["final_rms_mm"] < 1.2 * simulated["final_rms_mm"] + 0.01  # (mm: within 1.2x, or 10 um)
    assert m["rms_mm"] < 1.2 * simulated["rms_mm"] + 0.01
    assert deadlines["periods"] == ref.steps and deadlines["missed_deadlines"] == len(deadlines["missed_steps"])
    assert stats["replans"] >= 0.5 * DURATION / 0.01 and stats["holds"] == 0 and stats["safe_stop"] == ""


def test_a_200_ms_planner_stall_keeps_the_arm_in_its_tube(arm, runtime, simulated):
    """The inner loop follows the previous plan (0.3 s long) through the stall: no hold, no tube
    reset, no limit crossed, the tracking as without the stall."""
    robot, dyn, scenario, ref = arm
    record, _ = run_realtime_episode(robot, dyn, ref, _spec(arm), RealtimeConfig(stall_at=0.5, stall=0.2),
                                     controller=runtime)
    m, stats = episode_metrics(robot, dyn, scenario, record), runtime.summary()
    # the stall was seen, and the previous plan followed through it (200 periods on an idle machine;
    # fewer where the machine is loaded and the loop restarts its schedule: 88 beside 2 busy processes)
    assert stats["plan_latency_max_ms"] >= 200.0 and stats["late_plans"] >= 1 and stats["previous_plan_steps"] >= 1
    assert stats["holds"] == 0 and stats["tube_resets"] == 0 and stats["safe_stop"] == ""
    assert m["position_violation_steps"] == 0 and m["speed_violation_steps"] == 0
    assert m["rms_mm"] < 1.5 * simulated["rms_mm"] + 0.01


def test_a_stall_past_the_plans_horizon_holds_then_the_planner_takes_over_again(arm):
    """A 0.6 s stall against plans of 10 stages (0.1 s, so that the stall outlasts a plan even where a
    loaded machine runs the loop at a fraction of its pace: the 30-stage plan's 300 periods outlasted
    0.6 s beside two busy processes)."""
    robot, dyn, scenario, ref = arm
    config = preset("deep-mpc")
    config = replace(config, gauss_newton=replace(config.gauss_newton, horizon=10))
    with AsyncCascadeController(dyn, config, robot.timestep) as short:
        record, _ = run_realtime_episode(robot, dyn, ref, _spec(arm, config=config),
                                         RealtimeConfig(stall_at=0.4, stall=0.6), controller=short)
        stats = short.summary()
    assert stats["holds"] >= 1 and 0 < stats["hold_steps"] < 600 and stats["safe_stop"] == ""
    assert stats["replans"] >= 0.25 * DURATION / 0.01  # plans again after the stall
    m = episode_metrics(robot, dyn, scenario, record)
    assert m["position_violation_steps"] == 0 and m["speed_violation_steps"] == 0
    assert np.all(np.abs(record["tau"]) <= robot.torque_limit + 1e-9)


def _simulated_loop(robot, scenario, ref, ctrl, steps, on_step=None):
    """A plain (unpaced) loop of ctrl on the plant: (q, qd) at its end and the torques."""
    plant = Plant(robot, scenario.uncertainty, scenario.disturbances, robot.timestep)
    plant.reset(ref.q[0], ref.qd[0])
    plant.schedule(steps)
    ctrl.reset(ref)
    torques = []
    for k in range(steps):
        if on_step is not None:
            on_step(k)
        tau, _ = ctrl.step(k, *plant.measure())
        ctrl.after_step()
        torques.append(tau)
        plant.step(tau)
    return plant.q, plant.qd, np.array(torques)


def test_a_crashed_planner_brings_the_arm_to_a_safe_stop_inside_its_ranges(arm):
    robot, dyn, scenario, ref = arm
    with AsyncCascadeController(dyn, preset("deep-mpc"), robot.timestep) as ctrl:
        q, qd, torques = _simulated_loop(robot, scenario, ref, ctrl, 1800,
                                         on_step=lambda k: ctrl.kill_planner() if k == 300 else None)
        stats = ctrl.summary()
        _simulated_loop(robot, scenario, ref, ctrl, 300)  # the next episode: a new planner process
        assert ctrl.worker.alive and ctrl.summary()["safe_stop"] == ""
    assert stats["safe_stop"] == "the planner process ended" and stats["stop_steps"] >= 1400
    assert np.abs(qd).max() < 0.01  # at rest (rad/s)
    assert np.all(q > robot.joint_range[:, 0]) and np.all(q < robot.joint_range[:, 1])
    assert np.all(np.abs(torques) <= robot.torque_limit + 1e-9)


def test_a_planner_that_never_answers_is_given_up_on_at_its_timeout(arm):
    robot, dyn, scenario, ref = arm
    runtime = RuntimeConfig(planner_timeout=0.2)
    with AsyncCascadeController(dyn, preset("deep-mpc"), robot.timestep, runtime=runtime) as ctrl:
        record, _ = run_realtime_episode(robot, dyn, ref, _spec(arm), RealtimeConfig(stall_at=0.3, stall=3.0),
                                         controller=ctrl)
        stats = ctrl.summary()
        ctrl.worker.kill()  # (not to wait for its sleep at close)
    assert stats["safe_stop"] == "no plan within 0.2 s"
    stopped = record["t"] > 1.5  # a second after the stop began, the arm has come to rest
    assert np.abs(record["qd"][stopped]).max() < 0.01


def test_the_wall_clock_loop_is_the_simulated_loop_until_a_deadline_is_missed(arm):
    """The adaptive inversion alone (no planner): period by period the wall-clock record is the
    simulated-time record, up to the first period whose torque came late (if any came late)."""
    robot, dyn, scenario, ref = arm
    spec = _spec(arm, "adaptive")
    simulated = run_episode(robot, dyn, ref, spec)
    seeds = np.random.SeedSequence(spec.seed).spawn(2)
    ctrl = scenario_controller(dyn, spec.controller, scenario, robot.timestep, int(seeds[1].generate_state(1)[0]))
    record, deadlines = run_realtime_episode(robot, dyn, ref, spec, controller=ctrl)
    first = deadlines["missed_steps"][0] if deadlines["missed_steps"] else len(record["tau"])
    for field in ("q", "qd", "q_meas", "tau"):  # the late torque itself is the same; it acts a period later
        np.testing.assert_array_equal(record[field][: first + 1], simulated[field][: first + 1])
    np.testing.assert_array_equal(record["tau_applied"][:first], simulated["tau_applied"][:first])


def test_actuator_latency_delays_each_torque_by_its_plant_steps(arm):
    robot, dyn, scenario, ref = arm
    spec = _spec(arm, "adaptive")
    scenario = replace(scenario, duration=0.5)
    spec = replace(spec, scenario=scenario)
    short = joint_reference(robot, scenario.path, 0.5, robot.timestep, preview=PREVIEW)
    record, deadlines = run_realtime_episode(robot, dyn, short, spec, RealtimeConfig(actuator_latency=0.002))
    u = scenario.uncertainty
    expected = np.clip(record["tau"][:-2] * (1 + u.actuator_gain_error) + u.torque_offset, -robot.torque_limit,
                       robot.torque_limit)
    on_time = np.ones(len(expected), dtype=bool)  # (a period whose torque came late applied the one before)
    on_time[[k for k in deadlines["missed_steps"] if k < len(expected)]] = False
    np.testing.assert_allclose(record["tau_applied"][2:][on_time], expected[on_time], rtol=1e-12, atol=1e-12)


def test_a_2_ms_control_period_on_the_1_ms_plant(arm):
    robot, dyn, scenario, ref = arm
    scenario = replace(scenario, duration=1.0)
    slow = joint_reference(robot, scenario.path, 1.0, 0.002, preview=PREVIEW)
    spec = replace(_spec(arm, dt=0.002), scenario=scenario)
    simulated = episode_metrics(robot, dyn, scenario, run_episode(robot, dyn, slow, spec))
    record, deadlines = run_realtime_episode(robot, dyn, slow, spec)
    m = episode_metrics(robot, dyn, scenario, record)
    assert deadlines["periods"] == 500 and deadlines["period_ms"] == 2.0
    assert m["rms_mm"] < 1.2 * simulated["rms_mm"] + 0.01


@pytest.mark.parametrize("timing, message", [
    (RealtimeConfig(jitter=-0.001), "jitter: must be >= 0"),
    (RealtimeConfig(actuator_latency=0.3), "not shorter than the plan"),
    (RealtimeConfig(sensor_latency=0.0005), "not a multiple of the plant step"),
    (RealtimeConfig(jitter=0.001), "not less than the control period"),
    (RealtimeConfig(servo_delay=float("nan")), "servo_delay: must be >= 0"),
])
def test_timing_that_cannot_be_run_is_refused(timing, message):
    with pytest.raises(ConfigError, match=message):
        timing.validate(0.001, 0.001, plan_length=0.3)


def test_a_control_period_that_is_no_multiple_of_the_plant_step_is_refused():
    with pytest.raises(ConfigError, match="control period: 0.0015 s is not a multiple of the plant step"):
        RealtimeConfig().validate(0.0015, 0.001)


def test_the_planner_process_cannot_share_the_inner_loops_network_nor_plan_from_the_measurement(arm):
    robot, dyn, _, _ = arm
    with pytest.raises(ConfigError, match="learned_plan"):
        AsyncCascadeController(dyn, replace(preset("deep-mpc"), learned_plan=True), robot.timestep)
    with pytest.raises(ConfigError, match="replan_from"):
        AsyncCascadeController(dyn, replace(preset("deep-mpc"), replan_from="measured"), robot.timestep)


def test_a_paused_reference_holds_its_point_and_keeps_the_episodes_length(arm):
    _, _, _, ref = arm
    paused = ref.paused(500, 40)
    assert paused.steps == ref.steps and len(paused.t) == len(ref.t) + 40
    np.testing.assert_array_equal(paused.q[500:540], np.repeat(ref.q[500:501], 40, axis=0))
    assert not paused.qd[500:540].any() and not paused.qdd[500:540].any()
    np.testing.assert_array_equal(paused.q[540:], ref.q[500:])
    np.testing.assert_array_equal(paused.t, ref.t[0] + 0.001 * np.arange(len(ref.t) + 40))


def test_evaluate_realtime_reports_the_deadlines_beside_the_tracking(tmp_path):
    config = EvaluateConfig(robot="planar2", scenarios="a", controllers="adaptive,deep-mpc", max_duration=0.6,
                            realtime=True, period=0.002, timing=RealtimeConfig(actuator_latency=0.002))
    result = evaluate(config, tmp_path / "rt")
    rows = {r["controller"]: r for r in result["rows"]}
    assert rows["deep-mpc"]["periods"] == 300 and rows["deep-mpc"]["period_ms"] == 2.0
    assert rows["deep-mpc"]["actuator_latency_ms"] == 2.0 and rows["deep-mpc"]["safe_stop"] == ""
    assert rows["deep-mpc"]["missed_deadlines"] <= rows["deep-mpc"]["periods"] and rows["deep-mpc"]["success"]
    assert "late_plans" not in rows["adaptive"] and rows["adaptive"]["periods"] == 300
    report = (tmp_path / "rt" / "report.md").read_text()
    assert "## Deadlines (wall clock)" in report and "actuator latency 2 ms" in report
    assert "missed_deadlines" in (tmp_path / "rt" / "metrics.csv").read_text().splitlines()[0]


def test_a_plan_after_a_tube_reset_starts_where_the_inner_loop_will_have_brought_the_arm(arm):
    """The error dynamics of the inversion, e'' = -(lam + gamma) e' - lam gamma e, against their
    closed form for lam = gamma (a double root): e(t) = (e0 + (e0' + lam e0) t) exp(-lam t)."""
    robot, dyn, _, _ = arm
    ctrl = CascadeController(dyn, preset("deep-mpc"), robot.timestep)
    lam = ctrl.config.inner.lam
    assert ctrl.config.inner.gamma == lam
    e0, e0_dot, t = np.array([0.1, -0.02]), np.array([-1.0, 0.5]), 0.01
    e, e_dot, e_ddot = ctrl._error_after(e0, e0_dot, t)
    decay = np.exp(-lam * t)
    c = e0_dot + lam * e0
    np.testing.assert_allclose(e, (e0 + c * t) * decay, rtol=1e-12)
    np.testing.assert_allclose(e_dot, (c - lam * (e0 + c * t)) * decay, rtol=1e-12)
    np.testing.assert_allclose(e_ddot, -2 * lam * e_dot - lam**2 * e, rtol=1e-12)


def test_an_observer_told_the_actuator_latency_tracks_through_it(arm):
    """2 ms from torque to motor: the observer that integrates the torque returned now learns the
    mismatch as model error and the inversion alone diverges (docs/results/realtime); told the
    latency, it integrates the torque acting now and tracks as without it."""
    robot, dyn, scenario, _ = arm
    scenario = replace(scenario, duration=1.0)
    ref = joint_reference(robot, scenario.path, 1.0, robot.timestep, preview=PREVIEW)
    told = replace(preset("adaptive"), actuator_delay=0.002)
    record, _ = run_realtime_episode(robot, dyn, ref, EpisodeSpec(scenario, 0, robot.timestep, told),
                                     RealtimeConfig(actuator_latency=0.002))
    simulated = run_episode(robot, dyn, ref, EpisodeSpec(scenario, 0, robot.timestep, preset("adaptive")))
    told_rms = episode_metrics(robot, dyn, scenario, record)["rms_mm"]
    assert told_rms < 2.0 * episode_metrics(robot, dyn, scenario, simulated)["rms_mm"] + 0.01
    with pytest.raises(ConfigError, match="actuator_delay: 0.0015 s is not a multiple of the control step"):
        AdaptiveDynamicInversion(dyn, replace(told, actuator_delay=0.0015), dt=robot.timestep)


def test_on_the_wall_clock_the_planner_process_retimes_its_reference_as_the_controller_does():
    """Scenario h's budget (UR5e, 5 s: the 5 kg payload picked at 2 s): the time scaling runs in the
    planner process (the payload identified there from the stage means each request carries, none of
    it in the inner loop's period), which retimes its reference and says how in its reply; the
    controller retimes its own copy the same. Were they to differ, every plan after the first retime
    would start off x_d and the arm would leave its tube at every replan (some 300 after the pick).
    It slows the path and keeps the torque within the budget as in simulated time. On the wall clock
    a late plan can still reset the tube a few times (measured: 0 and 4 in two runs of the suite;
    none in simulated time)."""
    robot = RobotModel.from_mjcf("ur5e")
    dyn = ArmDynamics(robot)
    scenario = replace(load_scenarios("h", robot)[0], duration=5.0)
    ref = joint_reference(robot, scenario.path, scenario.duration, robot.timestep, preview=PREVIEW)
    spec = EpisodeSpec(scenario, 0, robot.timestep, preset("deep-mpc"))
    with scenario_controller(dyn, preset("deep-mpc"), scenario, robot.timestep, 0, asynchronous=True) as ctrl:
        record, _ = run_realtime_episode(robot, dyn, ref, spec, controller=ctrl)
        stats, slowest = ctrl.summary(), ctrl.reference.phases()[1].min()
        assert ctrl.retimer is None  # (not in this process)
    m = episode_metrics(robot, dyn, scenario, record)
    assert 4.0 < stats["payload_kg"] < 6.0  # identified in the planner process, of the 5 kg picked
    seen = {"slowest": slowest, "saturation": m["saturation"], "path_rms_mm": m["path_rms_mm"],
            **{k: stats[k] for k in ("tube_resets", "holds", "safe_stop", "late_plans", "plan_latency_max_ms")}}
    # (the figures in the message: a wall-clock run's failure says which one went and by how much)
    assert slowest < 0.8 and stats["tube_resets"] <= 10 and stats["holds"] == 0 and stats["safe_stop"] == "", seen
    assert m["saturation"] < 0.1 and m["path_rms_mm"] < 3.0, seen
