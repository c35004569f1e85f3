"""Benchmarks. Each returns rows of figures; the CLI prints them as a table and writes JSON."""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time

import mujoco
import numpy as np
import torch
import warp as wp
from mujoco import rollout as mj_rollout
from threadpoolctl import threadpool_limits

from warp_dmpc.control.adaptive import AdaptiveDynamicInversion
from warp_dmpc.control.cascade import CascadeConfig
from warp_dmpc.control.plan_following import stage_reference
from warp_dmpc.control.realtime import AsyncCascadeController
from warp_dmpc.core.config import check_fits, to_dict
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.jobs.check import chain_indices, transition_mjmodel
from warp_dmpc.jobs.generate import GenerateConfig, generate
from warp_dmpc.learn.train import FHatTrainConfig, FHatTrainer
from warp_dmpc.learn.value import ValueLearner
from warp_dmpc.nets.fhat import NetworkConfig, UncertaintyNet
from warp_dmpc.nets.value import ValueConfig
from warp_dmpc.planning.cost import CostConfig
from warp_dmpc.planning.gradient import GradientMPC, SolverConfig
from warp_dmpc.planning.ilqr import ConstrainedILQR, GaussNewtonConfig
from warp_dmpc.planning.mppi import MPPI, MPPIConfig
from warp_dmpc.planning.prediction import ModelRollout, StageLinearisation, torch_bridge_rollout
from warp_dmpc.planning.registry import build_planner
from warp_dmpc.planning.sqp import SQPRTI
from warp_dmpc.robots.model import RobotModel, as_robot
from warp_dmpc.sim.disturbances import Uncertainty, WrenchDisturbance
from warp_dmpc.sim.paths import PREVIEW, joint_reference
from warp_dmpc.sim.plant import Plant
from warp_dmpc.sim.scenarios import builtin_scenarios


def _median_time(fn, repeats: int, device: str = "cpu") -> float:
    """Median wall time of `fn` over `repeats` calls, after one warm-up call (synchronised on a GPU)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        if device != "cpu":
            wp.synchronize_device(device)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def bench_dynamics(
    robot: "str | RobotModel" = "ur5e", batch_sizes=(1, 16, 256), horizon: int = 30, repeats: int = 20, device: str = "cpu"
) -> list[dict]:
    """Warp rollout (forward, forward + backward) against `mujoco.rollout` on the same K x T steps.

    All rollouts start at the home pose with random torques around gravity compensation; MuJoCo
    takes them as qfrc_applied (its actuators disabled), so any serial arm works. Figures are
    sample-steps per second.
    """

    robot = as_robot(robot)
    n, links = robot.n, len(robot.link_names)  # per sample-step: the state, torque, wrenches and adjoints
    check_fits("--horizon", 4 * 8 * max(batch_sizes) * (horizon + 1) * (3 * n + 6 * links),
               f"rollouts of {max(batch_sizes):,} x {horizon:,} steps")
    dyn = ArmDynamics(robot, device)
    model = robot.mjmodel()
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    data = mujoco.MjData(model)
    qadr, dofs = chain_indices(model, robot)
    n = robot.n
    cores = os.cpu_count() or 1
    rng = np.random.default_rng(0)
    runners = {1: mj_rollout.Rollout(nthread=1), cores: mj_rollout.Rollout(nthread=cores)}
    rows = []
    for K in batch_sizes:
        x0 = np.tile(np.concatenate([robot.home_q, np.zeros(n)]), (K, 1))
        gravity = dyn.bias_forces(x0[:, :n], x0[:, n:])
        tau = gravity[:, None, :] + rng.normal(0.0, 1.0, (K, horizon, n))
        problem = dyn.rollout_problem(K, horizon)
        problem.forward(x0, tau)
        seed = np.ones((K, horizon + 1, 2 * n))
        t_fwd = _median_time(problem.launch, repeats, device)
        t_fwd_bwd = _median_time(lambda: (problem.launch(), problem.backward(seed)), repeats, device)

        mujoco.mj_resetData(model, data)
        data.qpos[qadr] = robot.home_q
        state0 = np.zeros(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(model, data, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        states = np.tile(state0, (K, 1))
        qfrc = np.zeros((K, horizon, model.nv))
        qfrc[:, :, dofs] = tau
        spec = int(mujoco.mjtState.mjSTATE_QFRC_APPLIED)
        t_mj = {
            threads: _median_time(
                lambda r=runner, d=datas: r.rollout(model, d, states, qfrc, control_spec=spec), repeats)
            for threads, runner in runners.items()
            for datas in [[mujoco.MjData(model) for _ in range(threads)]]
        }
        steps = K * horizon
        rows.append(
            {
                "K": K,
                "horizon": horizon,
                "warp_forward_steps_per_s": steps / t_fwd,
                "warp_forward_backward_steps_per_s": steps / t_fwd_bwd,
                "warp_forward_ms": t_fwd * 1e3,
                "warp_forward_backward_ms": t_fwd_bwd * 1e3,
                "mujoco_1_thread_steps_per_s": steps / t_mj[1],
                f"mujoco_{cores}_threads_steps_per_s": steps / t_mj[cores],
                "warp_forward_vs_mujoco_1_thread": t_mj[1] / t_fwd,
                "backward_cost_vs_forward": (t_fwd_bwd - t_fwd) / t_fwd,
            }
        )
    return rows


def bench_plant_step(robot: "str | RobotModel" = "ur5e", steps: int = 4000) -> dict:
    """The plant's control step (scenario a's disturbance, payload, noise) against a bare Python
    loop of mj_step that sets the same torques and wrenches, in this process."""

    robot = as_robot(robot)
    disturbance = (WrenchDisturbance(robot.link_names[min(2, robot.n - 1)], "step", force=(0.0, 0.0, -40.0)),)
    plant = Plant(robot, Uncertainty(payload_mass=1.0, q_noise_std=1e-4), disturbance)
    tau = np.zeros(robot.n)

    def plant_loop():
        plant.reset(robot.home_q)
        plant.schedule(steps)
        for _ in range(steps):
            plant.measure()
            plant.step(tau)

    model = plant.model  # the same model (payload body, actuation off): only the loop differs
    data = mujoco.MjData(model)
    wrench = np.zeros(6)
    wrench[2] = -40.0
    body = robot.link_body_ids[min(2, robot.n - 1)]

    def bare_loop():
        mujoco.mj_resetData(model, data)
        for _ in range(steps):
            data.qfrc_applied[:] = tau
            data.xfrc_applied[body] = wrench
            mujoco.mj_step(model, data)

    # Interleaved rounds, medians: this machine's speed drifts more than the difference we measure.
    plant_times, bare_times = [], []
    for _ in range(11):
        plant_times.append(_median_time(plant_loop, 1))
        bare_times.append(_median_time(bare_loop, 1))
    t_plant, t_bare = float(np.median(plant_times)) / steps, float(np.median(bare_times)) / steps
    return {"plant_step_us": t_plant * 1e6, "bare_mj_step_us": t_bare * 1e6, "plant_overhead": t_plant / t_bare}


def bench_generate(robot: str = "ur5e", scenarios: str = "a", episodes: int = 16, max_duration: float = 4.0,
                   worker_counts=(1, 2), flange: str = "", package_path: str = "") -> list[dict]:
    """Throughput of `generate` with 1 and 2 workers on fresh datasets in a temporary folder.

    Reported per run: the wall time (worker start-up, imports and planning included) and the
    steady rate, counted from the moment the first `workers` episodes have finished (by then
    every worker is running), which is what a long generation job sees."""

    config = GenerateConfig(robot=robot, flange=flange, package_path=package_path, scenarios=scenarios,
                            episodes=episodes, max_duration=max_duration)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for workers in worker_counts:
            stamps: list[float] = []
            start = time.perf_counter()
            summary = generate(config, f"{tmp}/w{workers}.zarr", workers=workers,
                               on_done=lambda index: stamps.append(time.perf_counter()))
            steps_per_episode = summary["steps"] / summary["ran"]
            warm = stamps[workers - 1]
            steady = (len(stamps) - workers) / (stamps[-1] - warm)
            rows.append({
                "workers": workers, "episodes": summary["ran"], "wall_seconds": time.perf_counter() - start,
                "startup_seconds": stamps[0] - start, "steady_episodes_per_s": steady,
                "steady_steps_per_s": steady * steps_per_episode, "wall_episodes_per_s": summary["episodes_per_s"],
            })
    for row in rows:
        row["speedup_vs_1_worker"] = row["steady_episodes_per_s"] / rows[0]["steady_episodes_per_s"]
    return rows


def bench_control(robot: "str | RobotModel" = "ur5e", steps: int = 6000) -> list[dict]:
    """Latency of one adaptive control step (observer, f_hat update, torque) on one core, in the
    closed loop of scenario a (the plant's step is not timed), against the same step with the
    network's forward, backward and update through torch autograd. Steps inside the dead zone
    skip the backward pass and the update: the figures over the update steps alone are given too."""

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        robot = as_robot(robot)
        dyn = ArmDynamics(robot)
        scenario = builtin_scenarios(robot)["a"]
        ref = joint_reference(robot, scenario.path, min(scenario.duration, steps * robot.timestep), robot.timestep)
        rows = []
        for learning in ("numpy", "torch"):
            ctrl = AdaptiveDynamicInversion(dyn, learning=learning)
            plant = Plant(robot, scenario.uncertainty, scenario.disturbances)
            plant.reset(ref.q[0], ref.qd[0])
            plant.schedule(len(ref.t))
            latency = np.zeros(len(ref.t))
            updated = np.zeros(len(ref.t), dtype=bool)
            for k in range(len(ref.t)):
                q, qd = plant.measure()
                before = ctrl.updates
                start = time.perf_counter()
                tau, _ = ctrl.track(q, qd, ref.q[k], ref.qd[k], ref.qdd[k])
                latency[k] = time.perf_counter() - start
                updated[k] = ctrl.updates > before
                plant.step(tau)
            us, upd = latency[10:] * 1e6, updated[10:]  # the first steps load and warm everything
            rows.append({"learning": learning, "steps": len(us), "p50_us": float(np.percentile(us, 50)),
                         "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
                         "update_fraction": float(upd.mean()),
                         "update_p50_us": float(np.percentile(us[upd], 50)) if upd.any() else float("nan"),
                         "update_p99_us": float(np.percentile(us[upd], 99)) if upd.any() else float("nan")})
    finally:
        torch.set_num_threads(threads)
    for row in rows:
        row["p99_vs_torch"] = row["p99_us"] / rows[-1]["p99_us"]
    return rows


def _planner_replans(robot: RobotModel, stage_refs: list, stop, period: float, counts: dict) -> None:
    """Replan along `stage_refs` every `period` seconds of wall time (the cascade's SQP planner at its
    defaults, on its own ArmDynamics) until `stop` is set; counts["replans"] and ["late"] (a solve
    that overran its period) are updated. Runs in a thread or in a process of its own."""
    config = CascadeConfig()
    planner = build_planner(config.planner, ArmDynamics(robot), config.cost, config.planner_settings,
                            dt_ctrl=robot.timestep)
    x = stage_refs[0][0].copy()
    planner.reset(x[: robot.n])
    tick = time.perf_counter()
    k = 0
    while not stop.is_set():
        res = planner.solve(x, stage_refs[k % len(stage_refs)])
        x = res.state if np.all(np.isfinite(res.state)) else stage_refs[(k + 1) % len(stage_refs)][0].copy()
        k += 1
        counts["replans"] = k
        tick += period
        wait = tick - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        else:
            counts["late"] = counts.get("late", 0) + 1
            tick = time.perf_counter()


def bench_control_concurrent(robot: "str | RobotModel" = "ur5e", steps: int = 6000, period: float = 0.001,
                             replan_period: float = 0.01) -> list[dict]:
    """The inner step's latency at a paced control period (1 ms) along scenario a: the adaptive
    inversion alone, then beside the cascade's planner replanning every 10 ms in a thread of this
    process (Python's GIL: at its default switch interval of 5 ms, and at 0.1 ms), and the deep MPC
    of the real-time runtime (control/realtime.py: its planner in a process of its own), whose step
    is the plan's x_d plus the same inversion, the plan hand-over timed apart (after the torque).
    The question the runtime's design rested on (issue 16): which keeps the inner loop's p99
    within 1.2x of the step alone. Every BLAS runs on one thread (measured: numpy's default of a
    thread per core let the planner's BLAS take the inner loop's core, 7.6x at p99). Each row: p50,
    p99, max in us, the periods the step overran, the planner's replans and its late ones."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    robot = as_robot(robot)
    dyn = ArmDynamics(robot)
    scenario = builtin_scenarios(robot)["a"]
    duration = min(scenario.duration, steps * robot.timestep)
    ref = joint_reference(robot, scenario.path, duration, robot.timestep, preview=PREVIEW)
    hold = int(round(replan_period / robot.timestep))
    stage_refs = [stage_reference(ref, k, hold, CascadeConfig().horizon, replan_period, euler=True)
                  for k in range(0, max(1, ref.steps - 31 * hold), hold)]
    switch = sys.getswitchinterval()
    rows = []
    blas = threadpool_limits(limits=1)
    try:
        for mode in ("alone", "thread", "thread, switch 0.1 ms", "runtime: planner process"):
            counts: dict = {}
            worker = None
            if mode.startswith("thread"):
                stop = threading.Event()
                worker = threading.Thread(target=_planner_replans, daemon=True,
                                          args=(robot, stage_refs, stop, replan_period, counts))
                if "0.1 ms" in mode:
                    sys.setswitchinterval(1e-4)
                worker.start()
                ready = time.perf_counter() + 120.0
                while counts.get("replans", 0) < 5 and time.perf_counter() < ready:  # its first solves
                    time.sleep(0.05)
            runtime = AsyncCascadeController(dyn, CascadeConfig(), robot.timestep) if mode.startswith("runtime") else None
            ctrl = AdaptiveDynamicInversion(dyn) if runtime is None else runtime
            if runtime is not None:
                runtime.reset(ref)
            plant = Plant(robot, scenario.uncertainty, scenario.disturbances)
            plant.reset(ref.q[0], ref.qd[0])
            plant.schedule(ref.steps)
            latency, after = np.zeros(ref.steps), np.zeros(ref.steps)
            tick = time.perf_counter()
            replans_before, late_before = counts.get("replans", 0), counts.get("late", 0)
            for k in range(ref.steps):
                q, qd = plant.measure()
                start = time.perf_counter()
                tau, _ = ctrl.track(q, qd, ref.q[k], ref.qd[k], ref.qdd[k]) if runtime is None else runtime.step(k, q, qd)
                latency[k] = time.perf_counter() - start
                if runtime is not None:  # the plan hand-over, once the torque is out
                    runtime.after_step()
                    after[k] = time.perf_counter() - start - latency[k]
                plant.step(tau)
                tick += period
                while time.perf_counter() < tick:  # the control period: wait for its start
                    pass
            if runtime is not None:
                stats = runtime.summary()
                replans, late = stats["replans"], stats["late_plans"]
                runtime.close()
            else:
                replans = counts.get("replans", 0) - replans_before
                late = counts.get("late", 0) - late_before
            if worker is not None:
                stop.set()
                worker.join(timeout=10)
            sys.setswitchinterval(switch)
            us = latency[10:] * 1e6
            rows.append({"mode": mode, "steps": len(us), "p50_us": float(np.percentile(us, 50)),
                         "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
                         "overruns": int(np.sum((latency[10:] + after[10:]) > period)),
                         "after_step_p99_us": float(np.percentile(after[10:], 99) * 1e6),
                         "replans": int(replans), "late_replans": int(late)})
    finally:
        blas.restore_original_limits()
        torch.set_num_threads(threads)
        sys.setswitchinterval(switch)
    for row in rows:
        row["p99_vs_alone"] = row["p99_us"] / rows[0]["p99_us"]
    return rows


def bench_mpc(robot: "str | RobotModel" = "ur5e", horizon: int = 30, iterations: int = 10, replans: int = 1000) -> dict:
    """Replan latency of the MPC planners, one core, along scenario a's reference at 100 Hz, each
    replan from the previous plan's first stage; broken into its phases. The Gauss-Newton planners
    (sqp, ilqr) with one warm-started iteration (measured against a converged twin solving from the
    same states) and converged to 1e-6, on the nominal model and with f_hat linearised; the gradient
    MPC with a learned f_hat (a 4 x 64 tanh network with a non-zero head, as after training). MPPI runs next to it
    with the sample count that gives it the same median time per replan (the same budget). And
    the rollout's forward plus backward pass three ways: f_hat linearised in the Warp kernel,
    f_hat's MLP in the Warp kernel, and through the torch bridge (one Warp step per stage)."""

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        robot = as_robot(robot)
        dyn, n = ArmDynamics(robot), robot.n
        net = UncertaintyNet(n, NetworkConfig(), seed=0)
        with torch.no_grad():
            net.head.weight.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(1))
        dt = 0.01
        hold = int(round(dt / robot.timestep))
        scenario = builtin_scenarios(robot)["a"]
        duration = (replans + horizon + 2) * dt
        path_ref = joint_reference(robot, scenario.path, min(scenario.duration, duration), robot.timestep)
        # every replan's stage reference as the cascade asks for it (speeds in the Euler model's sense)
        stage_refs = [stage_reference(path_ref, k * hold, hold, horizon, dt, euler=True) for k in range(replans)]
        stages = np.stack([r[0] for r in stage_refs] + list(stage_refs[-1][1:]))  # stage k's state, for the start

        def run(planner, before=None, twin=None):
            """Replan along the stages from each plan's next state, moved by a seeded offset of
            1e-4 rad and 1e-3 rad/s RMS (the inner loop's tracking error: from the plan's own next
            state a feasible reference needs no step at all). twin: a converged planner solving
            from the same states (untimed), whose plans the timed one's are measured against."""
            x, seconds, phases, quality = stage_refs[0][0].copy(), [], {}, []
            offsets = np.random.default_rng(0).normal(0.0, 1.0, (replans, 2 * n)) * np.repeat([1e-4, 1e-3], n)
            for k in range(replans):
                x = x + offsets[k]
                ref = stage_refs[k]
                start = time.perf_counter()
                if before is not None:
                    before(x)
                res = planner.solve(x, ref)
                seconds.append(time.perf_counter() - start)
                for name, value in res.timing.items():
                    phases[name] = phases.get(name, 0.0) + value
                gap = np.nan if twin is None else np.abs(twin.solve(x, ref).plan[:, :n] - res.plan[:, :n]).max()
                quality.append((np.abs(res.plan[:, :n] - ref[:, :n]).max(), res.stationarity, max(res.violation, 0.0),
                                res.iterations, gap))
                x = res.state
            ms = np.asarray(seconds[5:]) * 1e3  # the first replans warm the caches
            q = np.asarray(quality[5:], dtype=np.float64)
            row = {"replans": len(ms), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                   "max_ms": float(ms.max()), "phases_ms": {k: v / replans * 1e3 for k, v in phases.items()},
                   "max_rad_from_reference": float(q[:, 0].max())}
            if np.isfinite(q[:, 1]).any():  # the Gauss-Newton planners measure their KKT conditions
                row.update(stationarity_max=float(np.nanmax(q[:, 1])), violation_max=float(q[:, 2].max()),
                           iterations_mean=float(q[:, 3].mean()))
            if twin is not None:
                row["max_rad_from_converged"] = float(np.nanmax(q[:, 4]))
            return row

        rows = []
        for label, residual, model in (("gradient, f_hat linearised", "linear", net),
                                       ("gradient, f_hat MLP in kernel", "exact", net),
                                       ("gradient, nominal model", "linear", None)):
            mpc = GradientMPC(dyn, CostConfig(), SolverConfig(horizon=horizon, iterations=iterations, residual=residual),
                              net=model)
            rows.append({"planner": label, "iterations": iterations, **run(mpc)})
        target = rows[0]["p50_ms"]

        def mppi(samples):
            planner = MPPI.on_model(dyn, CostConfig(), MPPIConfig(samples=samples, horizon=horizon, dt_mpc=dt), net=net)

            def expand(x):  # f_hat about the last mean plan's states
                planner.expand_about(planner.plan_rollout.x_view[0])
            return planner, expand

        probe = run(*mppi(64))
        samples = int(np.clip(round(64 * target / probe["p50_ms"] / 8) * 8, 8, 1024))
        rows.append({"planner": f"MPPI, same budget ({samples} samples)", "samples": samples, **run(*mppi(samples))})
        tube = CascadeConfig().cost  # the Gauss-Newton planners as the cascade runs them, tightened by its tube
        for name, cls in (("sqp", SQPRTI), ("ilqr", ConstrainedILQR)):
            for model_label, model in (("nominal model", None), ("f_hat linearised", net)):
                one = cls(dyn, tube, GaussNewtonConfig(horizon=horizon, iterations=1), net=model)
                full = cls(dyn, tube, GaussNewtonConfig(horizon=horizon, iterations=50), net=model)
                twin = cls(dyn, tube, GaussNewtonConfig(horizon=horizon, iterations=50), net=model)
                rows.append({"planner": f"{name}, one warm-started iteration, {model_label}", "iterations": 1,
                             **run(one, twin=twin)})
                rows.append({"planner": f"{name}, converged (1e-6), {model_label}", "iterations": 50, **run(full)})


        passes = []
        x0 = stages[:1]
        tau = np.repeat(dyn.bias_forces(stages[:1, :n], np.zeros((1, n)))[:, None], horizon, axis=1)
        seed = np.ones((1, horizon + 1, 2 * n))
        for label, residual in (("Warp kernel, f_hat linearised", "linear"), ("Warp kernel, f_hat MLP", "exact")):
            roll = ModelRollout(dyn, 1, horizon, dt, net, residual=residual)
            roll.linearise(np.tile(x0[0], (horizon + 1, 1)))
            roll.forward(x0, tau)
            roll.backward(seed)
            start = time.perf_counter()
            for _ in range(100):
                roll.forward(x0, tau)
                roll.backward(seed)
            passes.append({"rollout": label, "forward_backward_us": (time.perf_counter() - start) / 100 * 1e6})
        x0_t, tau_t = torch.tensor(x0, requires_grad=True), torch.tensor(tau, requires_grad=True)
        torch_bridge_rollout(dyn, net, x0_t, tau_t, dt).sum().backward()
        start = time.perf_counter()
        for _ in range(10):
            torch_bridge_rollout(dyn, net, x0_t, tau_t, dt).sum().backward()
        passes.append({"rollout": "torch bridge (baseline)", "forward_backward_us": (time.perf_counter() - start) / 10 * 1e6})
        for p in passes:
            p["speedup_vs_torch_bridge"] = passes[-1]["forward_backward_us"] / p["forward_backward_us"]
        linearisations = bench_stage_jacobians(dyn, net, stages[: horizon + 1], dt)
    finally:
        torch.set_num_threads(threads)
    return {"robot": robot.name, "horizon": horizon, "dt_mpc": dt, "rows": rows, "rollout_passes": passes,
            "stage_jacobians": linearisations}


def bench_stage_jacobians(dyn, net, states: np.ndarray, dt: float, calls: int = 200) -> list[dict]:
    """A_i, B_i of all N stages of a plan (states [N+1, 2n], the steady torques as controls):
    `StageLinearisation` (one batched forward and one adjoint launch, f_hat's Jacobian in numpy)
    nominal and with f_hat, against central finite differences of the nominal model in one batched
    forward launch of all 2 (2n + n) perturbations of every stage (the baseline; the same model as
    the first row)."""
    N, n = len(states) - 1, dyn.n
    x = states[:N]
    u = dyn.bias_forces(x[:, :n], np.zeros((N, n)))
    rows = []

    def timed(label, fn):
        fn()
        seconds = []
        for _ in range(calls):
            start = time.perf_counter()
            fn()
            seconds.append(time.perf_counter() - start)
        ms = np.asarray(seconds) * 1e3
        rows.append({"method": label, "stages": N, "p50_ms": float(np.percentile(ms, 50)),
                     "p99_ms": float(np.percentile(ms, 99))})

    for label, model in (("adjoint, nominal", None), ("adjoint, f_hat", net)):
        lin = StageLinearisation(dyn, N, dt, net=model)
        timed(f"StageLinearisation ({label})", lambda lin=lin: lin(x, u))
    eps, m = 1e-6, 3 * n  # central differences in x (2n) and u (n)
    fd = ModelRollout(dyn, N * 2 * m, 1, dt)
    dx = np.concatenate([np.eye(m), -np.eye(m)])  # [2m, m] the perturbations of (x, u)
    x0 = np.repeat(x, 2 * m, axis=0) + eps * np.tile(dx[:, : 2 * n], (N, 1))
    tau = (np.repeat(u, 2 * m, axis=0) + eps * np.tile(dx[:, 2 * n:], (N, 1)))[:, None]
    timed("central differences, nominal (baseline)", lambda: fd.forward(x0, tau))
    mj_rows = _mujoco_transition_fd(dyn.robot, x, u, dt)
    timed("MuJoCo mjd_transitionFD, nominal (C, centred)", mj_rows)
    for row in rows:
        row["speedup_vs_differences"] = rows[2]["p50_ms"] / row["p50_ms"]
    return rows


def _mujoco_transition_fd(robot: RobotModel, x: np.ndarray, u: np.ndarray, dt: float):
    """A call that runs MuJoCo's mjd_transitionFD at every stage of (x [N, 2n], u [N, n]) on the
    model the prediction model is (`check.transition_mjmodel`)."""
    m = transition_mjmodel(robot, dt)
    d = mujoco.MjData(m)
    (qadr, dofs), n = chain_indices(m, robot), robot.n
    A, B = np.zeros((2 * m.nv, 2 * m.nv)), np.zeros((2 * m.nv, m.nu))

    def run():
        for xi, ui in zip(x, u):
            d.qpos[qadr], d.qvel[dofs], d.ctrl[:] = xi[:n], xi[n:], ui
            mujoco.mjd_transitionFD(m, d, 1e-6, True, A, B, None, None)
    return run


def bench_train(n: int = 6, batch_size: int = 256, transitions: int = 16384, epochs: int = 3, law: str = "adam",
                network: NetworkConfig = NetworkConfig(), seed: int = 0, threads: int | None = None) -> dict:
    """f_hat training throughput on this machine: transitions per second through the real
    training step (forward, backward, update law) on synthetic data of an n-joint arm; the first
    epoch is a warm-up and not timed. threads: torch's intra-op threads for the run (default: as is)."""
    config = FHatTrainConfig(epochs=epochs, batch_size=batch_size, law=law, seed=seed, network=network)
    config.validate()
    width = network.width  # the data (x, f and their copies) and the network's first and last layers, with Adam's moments
    check_fits("--n", 8 * (4 * transitions * 3 * n + 4 * 3 * width * 3 * n), f"{transitions:,} transitions of a {n:,}-joint arm")
    rng = np.random.default_rng(seed)
    x = np.concatenate([rng.uniform(-np.pi, np.pi, (transitions, n)), rng.normal(0, 1, (transitions, n))], 1)
    f = np.sin(x[:, :n]) + 0.1 * x[:, n:]
    trainer = FHatTrainer(n, config, x, f)
    before = torch.get_num_threads()
    try:
        if threads:
            torch.set_num_threads(threads)
        trainer.epoch(0)
        trainer.seconds = 0.0
        for e in range(1, epochs + 1):
            trainer.epoch(e)
        used = torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
    seen = epochs * transitions
    return {"stage": "fhat", "n": n, "batch_size": batch_size, "law": law, "transitions": seen,
            "seconds": trainer.seconds, "transitions_per_s": seen / trainer.seconds,
            "parameters": sum(p.numel() for p in trainer.params), "torch_threads": used,
            "network": to_dict(network)}


def bench_value_fit(n: int = 6, horizon: int = 30, plans: int = 512, steps: int = 50, batch_size: int = 256,
                    sobolev_weight: float = 1.0, seed: int = 0) -> dict:
    """V_hat's fit throughput on this machine: (state, target) samples per second through
    Algorithm 1's fit step (targets from the target network, value and Sobolev loss, Adam, Polyak
    step) on a synthetic buffer of an n-joint arm; one torch thread, the first 5 steps untimed."""

    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = ValueConfig(batch_size=batch_size, sobolev_weight=sobolev_weight, value_scale=10.0, seed=seed)
        learner = ValueLearner.fit_only(n, config, horizon, plans)  # the fit alone: no MPC needed
        rng = np.random.default_rng(seed)
        for _ in range(plans):
            states = rng.normal(size=(horizon + 1, 2 * n))
            learner.buffer.add(states, states + 0.01, rng.uniform(0, 1, horizon), rng.normal(size=states.shape))
        learner.fit(5)
        start = time.perf_counter()
        learner.fit(steps)
        seconds = time.perf_counter() - start
    finally:
        torch.set_num_threads(torch_threads)
    return {"stage": "vhat", "n": n, "batch_size": batch_size, "sobolev_weight": sobolev_weight,
            "samples": steps * batch_size, "seconds": seconds, "samples_per_s": steps * batch_size / seconds}
