"""`dmpc evaluate`: the self-adaptive deep MPC online on the CPU over the scenarios, against its
baselines on the same seeds, with a run directory of metrics, the paper's Fig. 2 and a report.

Controllers (the names of `--controllers`):
- computed-torque: on the nominal model, no adaptation;
- adaptive: the paper's sign-law adaptive dynamic inversion alone, on the reference (no MPC);
- mpc: the robust MPC without adaptation (its inner loop nominal dynamic inversion);
- gradient-law: the adaptive dynamic inversion with the plain-gradient update law;
- mppi: MPPI on the same kernels, with the adaptive inner loop;
- deep-mpc: the full self-adaptive deep MPC (robust MPC + adaptive dynamic inversion).
With a checkpoint (`dmpc train`), every adaptive network starts from the trained f_hat instead of
zero; without one, everything learns online from scratch.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import warp as wp

from warp_dmpc.control.cascade import CascadeConfig
from warp_dmpc.control.registry import EVALUATED, build_controller, configure
from warp_dmpc.core.config import ConfigError, from_dict, join_key, multiple_of, to_dict
from warp_dmpc.core.processes import start_worker
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.jobs.generate import connect_ray
from warp_dmpc.jobs.reporting import out_dir, plot_tracking_errors
from warp_dmpc.jobs.video import render_episode
from warp_dmpc.learn.checkpoint import checkpoint_flange
from warp_dmpc.learn.train import VALUE_CHECKPOINT, FHatTrainConfig, load_fhat, load_vhat
from warp_dmpc.planning.constants import stored_tube
from warp_dmpc.robots.model import RobotModel
from warp_dmpc.sim.episode import EpisodeSpec, run_episode, scenario_controller
from warp_dmpc.sim.metrics import episode_metrics, flange_error
from warp_dmpc.sim.paths import PREVIEW, joint_reference
from warp_dmpc.sim.plant import PlantDivergedError
from warp_dmpc.sim.realtime import RealtimeConfig, run_realtime_episode
from warp_dmpc.sim.scenarios import Randomization, load_scenarios

SUCCESS_MM = 10.0  # an episode succeeds when its final-window RMS stays below this (bounded error)


LIMIT_STEPS = ("position_violation_steps", "speed_violation_steps", "task_violation_steps")


def succeeded(metrics: dict, constrained: bool = False) -> bool:
    """Bounded error, no faulted step and no step past a limit: a step that held a safe torque (a
    non-finite measurement, network output or torque) is not control, whatever the error it
    left. The error is the final window's, or (`constrained`: a scenario whose reference crosses
    its limits, which no controller may follow there) the RMS where no limit binds, or the RMS
    distance from the path where that is less (a path slowed where a torque budget binds is
    followed late, not left)."""
    error = (min(metrics["free_rms_mm"], metrics.get("path_rms_mm", np.inf)) if constrained
             else metrics["final_rms_mm"])
    return bool(np.isfinite(error) and error < SUCCESS_MM and metrics.get("faults", 0) == 0
                and sum(metrics.get(k, 0) for k in LIMIT_STEPS) == 0)


@dataclass(frozen=True)
class EvaluateConfig:
    robot: str = "ur5e"  # a shipped robot, an MJCF or a URDF path
    flange: str = ""  # the tracked frame: a site or body of the MJCF, a link of the URDF ("": the checkpoint's,
    # else the model's default)
    package_path: str = ""  # folders holding a URDF's packages (os.pathsep-separated)
    scenarios: str = "a,b,c,d,e,f"  # built-in names or a scenario TOML file
    controllers: str = ",".join(EVALUATED)
    trials: int = 0  # randomised trials per scenario besides its nominal episode
    max_duration: float = float("inf")  # s, cuts every scenario short
    seed: int = 0
    value: bool = True  # with a checkpoint that has a V_hat beside it (vhat.ckpt): the deep MPC with it
    # as terminal value, on the planner and at the horizon V_hat was trained for, and the same planner
    # without it as a row. Measured on the UR5e (README, docs/results/deep_value): N = 10 with V_hat
    # keeps g-i as N = 30 without it does, replanning in 0.6x its time
    constants: bool = True  # with a checkpoint, the cascades plan with the tube `dmpc train` stored in it
    # (its rho and w_bar), and the report adds the deep MPC without tightening (w_bar = 0) as a row
    controller: dict[str, Any] = field(default_factory=dict)  # [controller.NAME] tables: a preset's
    # parameters changed, or a new named controller of a kind (control.registry.configure)
    period: float = 0.0  # s, the control period (a multiple of the plant step; 0: the plant step)
    realtime: bool = False  # the closed loop on the wall clock, the cascades' planners in processes of their
    # own (sim/realtime.py); the report adds each episode's deadlines. Off: simulated time (experiments)
    timing: RealtimeConfig = field(default_factory=RealtimeConfig)  # [timing]: the wall-clock loop's
    # injected latencies, jitter, servo lag and planner stall (with realtime)

    def validate(self, where: str = "") -> None:
        """`where`: the config's name in errors (none: the command's own options)."""
        if self.trials < 0:
            raise ConfigError(f"{join_key(where, 'trials')}: must be >= 0, got {self.trials}")
        if not self.max_duration > 0:
            raise ConfigError(f"{join_key(where, 'max_duration')}: must be positive, got {self.max_duration}")
        if self.seed < 0:
            raise ConfigError(f"{join_key(where, 'seed')}: must be >= 0, got {self.seed}")
        if not (math.isfinite(self.period) and self.period >= 0):
            raise ConfigError(f"{join_key(where, 'period')}: must be >= 0 s (0: the plant step), got {self.period}")
        if not self.realtime and self.timing != RealtimeConfig():
            raise ConfigError(f"{join_key(where, 'timing')}: latencies, jitter and stalls act on the wall clock: "
                              "give --realtime")
        known = configure(self.controller, where=join_key(where, "controller"))
        unknown = [c for c in self.names() if c not in known]
        if unknown or not self.names():
            raise ConfigError(f"{join_key(where, 'controllers')}: unknown {unknown or '(none)'}; expected some of "
                              f"{', '.join(known)}")

    def names(self) -> list[str]:
        return [c.strip() for c in self.controllers.split(",") if c.strip()]


def _controllers(config: EvaluateConfig, robot: RobotModel, checkpoint) -> tuple:
    """(the trained f_hat or None, {name: controller config}, {name: its V_hat value term}): with a
    checkpoint, every adaptive network has the checkpoint's architecture, so its weights fit; with
    `config.value` and a V_hat that `dmpc train` left next to it (vhat.ckpt), V_hat becomes the deep
    MPC's terminal value (and its ablation rows'), on the planner and at the horizon it was trained
    for. The rows without each artefact: untightened, no f_hat prior, no V_hat (the same planner)."""
    ck = None
    if checkpoint is None:
        net, network, value = None, None, None  # value: (V_hat's term, the ValueTrainConfig it was trained with)
    else:
        net, ck = load_fhat(checkpoint, expect_robot=robot.name, expect_flange=robot.flange_frame)
        network = from_dict(FHatTrainConfig, ck.meta["config"]["fhat"], "fhat").network
        vhat = Path(checkpoint).parent / VALUE_CHECKPOINT
        value = (load_vhat(vhat, expect_robot=robot.name, expect_flange=robot.flange_frame)[:2]
                 if config.value and vhat.exists() else None)
    every = configure(config.controller, network)
    # (rho, w_bar) of the tube `dmpc train` stored with f_hat (None: none, or by another procedure)
    tube = stored_tube(ck.meta.get("constants")) if checkpoint is not None and config.constants else None
    if tube is not None:  # every cascade plans in the tube the checkpoint's data measured
        every = {name: replace(c, cost=replace(c.cost, rho=tube[0], w_bar=tube[1])) if isinstance(c, CascadeConfig) else c
                 for name, c in every.items()}
    if value is not None:  # the planner V_hat learned the cost-to-go of, at the horizon it was trained at
        deep, trained = every["deep-mpc"], value[1]
        every["deep-mpc"] = (replace(deep, planner="sqp", gauss_newton=replace(deep.gauss_newton, horizon=trained.horizon))
                             if trained.planner == "sqp" else
                             replace(deep, planner="gradient", solver=replace(deep.solver, horizon=trained.horizon)))
    configs = {name: every[name] for name in config.names()}
    if tube is not None and "deep-mpc" in configs:  # the ablation: the same plans untightened
        configs[NO_TUBE] = replace(configs["deep-mpc"], cost=replace(configs["deep-mpc"].cost, w_bar=0.0))
    if checkpoint is not None and "deep-mpc" in configs:  # the ablation: the same, learning from zero
        configs[NO_PRIOR] = configs["deep-mpc"]
    if checkpoint is not None and "deep-mpc" in configs and configs["deep-mpc"].torque_budget != "nominal":
        configs[NOMINAL_BUDGET] = replace(configs["deep-mpc"], torque_budget="nominal")  # the ablation: the path
        # slowed for the nominal model's torque alone, not for f_hat's compensation
    if checkpoint is not None and "deep-mpc" in configs and configs["deep-mpc"].torque_budget == "payload":
        configs[LEARNED_BUDGET] = replace(configs["deep-mpc"], torque_budget="learned")  # the previous design
        if configs["deep-mpc"].payload.reserve > 0.0:  # the ablation: a pick unannounced, the budget learning of it after
            configs[NO_RESERVE] = replace(configs["deep-mpc"], payload=replace(configs["deep-mpc"].payload, reserve=0.0))
    if value is None or "deep-mpc" not in configs:
        return net, configs, {}
    configs[NO_VALUE] = configs["deep-mpc"]  # the ablation: the same planner and horizon without V_hat
    return net, configs, {name: value[0] for name in ("deep-mpc", NO_TUBE, NO_PRIOR, NOMINAL_BUDGET, LEARNED_BUDGET,
                                                      NO_RESERVE) if name in configs}


NO_TUBE = "deep-mpc, w_bar 0"
# what the real-time runtime answered over an episode (control/realtime.py), in a --realtime row
RUNTIME_KEYS = ("plan_latency_p50_ms", "plan_latency_p99_ms", "plan_latency_max_ms", "late_plans", "expired_plans",
                "previous_plan_steps", "holds", "hold_steps", "paused_steps", "stop_steps", "safe_stop", "tube_max",
                "tube_resets")
NO_PRIOR = "deep-mpc, no f_hat prior"  # its inner loop starts from zero, not from the checkpoint's f_hat
NO_VALUE = "deep-mpc, no V_hat"  # the deep MPC's planner and horizon without the checkpoint's V_hat
NOMINAL_BUDGET = "deep-mpc, nominal budget"  # its time scaling blind to f_hat's compensation (torque_budget)
LEARNED_BUDGET = "deep-mpc, learned budget"  # its time scaling with f_hat itself on the path, not the payload identified
NO_RESERVE = "deep-mpc, no payload reserve"  # its payload budget with the payload identified alone, not the rated reserve


@dataclass
class _Context:
    """What every episode of an evaluation is built from, once per process."""

    robot: RobotModel
    dyn: ArmDynamics
    net: Any
    configs: dict
    values: dict
    scenarios: list

    period: float

    def reference(self, s):
        key = (self.robot.mjcf_sha256, self.robot.flange_site, s.name, s.duration, repr(s.path), self.period)
        if key not in _REFERENCES:  # shared by the contexts of one robot (dmpc tune builds one per trial)
            _REFERENCES[key] = joint_reference(self.robot, s.path, s.duration, self.period, preview=PREVIEW)
        return _REFERENCES[key]


_CONTEXTS: dict = {}  # per process: (config, checkpoint) -> _Context, the last few
_REFERENCES: dict = {}  # per process: (robot, scenario) -> its joint reference
CONTEXTS_KEPT = 8


def evaluation_context(config: EvaluateConfig, checkpoint, fresh: bool = False) -> _Context:
    """The evaluation's context in this process, built once (`fresh`: built again, as each run of
    `evaluate` does in its own process: a checkpoint rewritten at the same path is read anew)."""
    key = (json.dumps(to_dict(config), sort_keys=True, default=str), None if checkpoint is None else str(checkpoint))
    if fresh or key not in _CONTEXTS:
        robot = RobotModel.from_mjcf(config.robot, flange=config.flange or checkpoint_flange(checkpoint),
                                     package_path=config.package_path)
        net, configs, values = _controllers(config, robot, checkpoint)
        scenarios = [replace(s, duration=min(s.duration, config.max_duration))
                     for s in load_scenarios(config.scenarios, robot)]
        while len(_CONTEXTS) >= CONTEXTS_KEPT:
            _CONTEXTS.pop(next(iter(_CONTEXTS)))
        period = config.period or robot.timestep
        multiple_of("period", period, robot.timestep, "plant step")
        for name, cfg in configs.items():
            if isinstance(cfg, CascadeConfig):
                multiple_of(f"controller.{name}.dt_mpc", cfg.dt_mpc, period, "control period")
        if config.realtime:
            plans = [cfg.horizon * cfg.dt_mpc for cfg in configs.values() if isinstance(cfg, CascadeConfig)]
            config.timing.validate(period, robot.timestep, min(plans) if plans else None, "timing")
        _CONTEXTS[key] = _Context(robot, ArmDynamics(robot), net, configs, values, scenarios, period)
    return _CONTEXTS[key]


def robot_controller(config: EvaluateConfig = EvaluateConfig(), checkpoint=None, name: str = "deep-mpc",
                     asynchronous: bool = True, seed: int = 0):
    """(robot, controller): the controller `dmpc evaluate --checkpoint CKPT --config FILE` runs as
    `name`, for a user's own robot loop: at the config's control period, with the checkpoint's
    f_hat to start from and its tube (V_hat with `config.value`), a cascade's planner in a process
    of its own (`asynchronous`; close() the controller when done). Drive it with
    control.timed.TimedController."""
    c = evaluation_context(config, checkpoint, fresh=True)
    if name not in c.configs:
        raise ConfigError(f"controller {name!r} is not among the config's controllers: {', '.join(c.configs)}")
    controller = build_controller(c.dyn, c.configs[name], c.period, seed, fhat=None if name == NO_PRIOR else c.net,
                                  value_term=c.values.get(name), asynchronous=asynchronous)
    return c.robot, controller


def episode_seed(seed: int, trial: int, scenario: str) -> int:
    """The seed of an evaluation's episode (its plant's disturbances and its controller's), from the
    evaluation's seed, the trial (0: the nominal episode) and the scenario's name."""
    return int(np.random.SeedSequence([seed, trial, *scenario.encode()]).generate_state(1)[0])


def _run_task(config: EvaluateConfig, checkpoint, index: int, trial: int, name: str, keep_record: bool = False):
    """One episode of the evaluation (scenario `index`, trial, controller `name`): (its row, its
    error curve for a nominal episode or None, its record when `keep_record`). A function of its
    arguments alone, so any process gives the same row."""
    c = evaluation_context(config, checkpoint)
    s = c.scenarios[index]
    seed = episode_seed(config.seed, trial, s.name)
    scenario = s if trial == 0 else Randomization().apply(s, np.random.default_rng(seed))
    cfg = c.configs[name]
    ctrl = scenario_controller(c.dyn, cfg, scenario, c.period, seed, fhat=None if name == NO_PRIOR else c.net,
                               value_term=c.values.get(name), asynchronous=config.realtime)
    start = time.perf_counter()
    spec = EpisodeSpec(scenario, seed, c.period, cfg)
    deadlines = {}
    try:
        if config.realtime:
            record, deadlines = run_realtime_episode(c.robot, c.dyn, c.reference(s), spec, config.timing, ctrl)
        else:
            record = run_episode(c.robot, c.dyn, c.reference(s), spec, controller=ctrl)
    except PlantDivergedError:  # MuJoCo diverged under this controller: a failed episode, not a crash of the run
        m = {**dict.fromkeys(("rms_mm", "max_mm", "final_rms_mm", "free_rms_mm", "worst_recovery_s"), math.inf),
             **dict.fromkeys(("position_violation_steps", "speed_violation_steps"), 0),
             **dict.fromkeys(("worst_position_excess_rad", "worst_speed_excess_rad_s", "saturation"), math.nan),
             "recovery_s": [], "faults": 1, "diverged": True}
        row = {"scenario": s.name, "trial": trial, "controller": name, **m,
               "real_time_factor": s.duration / (time.perf_counter() - start), "success": False}
        return row, None, None
    finally:
        if hasattr(ctrl, "close"):  # a planner process
            ctrl.close()
    wall = time.perf_counter() - start
    m = episode_metrics(c.robot, c.dyn, scenario, record)
    row = {"scenario": s.name, "trial": trial, "controller": name, **m,
           "real_time_factor": s.duration / wall, "success": succeeded(m, s.constrained)}
    stats = ctrl.summary()
    if "replans" in stats:  # a planner's solve times
        row.update(solve_p50_ms=stats.get("solve_p50_ms"), solve_p99_ms=stats.get("solve_p99_ms"))
    if deadlines:  # the wall clock's: every period's, and what the runtime answered
        row.update({k: v for k, v in deadlines.items() if k != "missed_steps"})
        row.update({k: stats[k] for k in RUNTIME_KEYS if k in stats})
    curve = (record["t"], flange_error(record)) if trial == 0 else None
    return row, curve, record if keep_record else None


class EpisodePool:
    """Runs evaluation episodes (`_run_task`'s (scenario index, trial, controller, keep record)
    tasks) in this process (workers = 1), in spawned worker processes kept for the pool's life,
    which die with their parent, or as tasks on a Ray cluster (`ray_address`; 'local' starts one).
    The results are in the tasks' order, the same for any of them."""

    def __init__(self, workers: int = 1, ray_address: str | None = None):
        if workers < 1:
            raise ConfigError(f"workers: must be at least 1, got {workers}")
        self.workers, self.ray_address = workers, ray_address
        self._pool = None

    def __enter__(self) -> "EpisodePool":
        if self.ray_address:
            connect_ray(self.ray_address)
        elif self.workers > 1:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                             initializer=start_worker, initargs=(os.getpid(), wp.config.log_level))
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=exc[0] is None, cancel_futures=exc[0] is not None)

    def run(self, config: "EvaluateConfig", checkpoint, tasks: list, on_done=None) -> list:
        """The (row, curve, record) of every task; on_done(task) as each finishes."""
        results: list = [None] * len(tasks)
        if self.ray_address:
            return self._run_on_ray(config, checkpoint, tasks, on_done, results)
        if self._pool is None:
            for k, task in enumerate(tasks):
                results[k] = _run_task(config, checkpoint, *task)
                if on_done:
                    on_done(task)
            return results
        futures = {self._pool.submit(_run_task, config, checkpoint, *task): k for k, task in enumerate(tasks)}
        try:
            for future in as_completed(futures):
                k = futures[future]
                results[k] = future.result()
                if on_done:
                    on_done(tasks[k])
        except BaseException:
            for future in futures:
                future.cancel()
            raise
        return results

    @staticmethod
    def _run_on_ray(config, checkpoint, tasks, on_done, results) -> list:
        import ray

        remote = ray.remote(_run_task)
        refs = {remote.remote(config, None if checkpoint is None else str(checkpoint), *task): k
                for k, task in enumerate(tasks)}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                k = refs[ready[0]]
                results[k] = ray.get(ready[0])
                if on_done:
                    on_done(tasks[k])
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            raise
        return results


def evaluate(config: EvaluateConfig = EvaluateConfig(), out="runs/evaluate", checkpoint=None, on_done=None,
             video: str | None = None, workers: int = 1, ray_address: str | None = None) -> dict:
    """Run every (scenario, trial, controller) episode; write metrics.json, metrics.csv,
    tracking_error.png (the nominal episodes: the paper's Fig. 2) and report.md into `out`.
    video: a scenario name: its nominal episode under the last controller (the deep MPC by
    default) is rendered to `out/video_<scenario>_<controller>.mp4` (warp_dmpc.jobs.video).
    workers: processes running the episodes (each episode is a function of its seed: the rows are
    the same for any number; only the timings differ, the workers sharing the machine)."""
    config.validate()
    if workers < 1:
        raise ConfigError(f"workers: must be at least 1, got {workers}")
    if config.realtime and (workers > 1 or ray_address):
        raise ConfigError("--realtime runs one episode at a time on this machine (the wall clock is the episode's, "
                          "the second core the planner's): no --workers or --ray-address")
    c = evaluation_context(config, checkpoint, fresh=True)  # every check of the robot, checkpoint and scenarios, here
    robot, configs, values, scenarios = c.robot, c.configs, c.values, c.scenarios
    if video is not None and video not in [s.name for s in scenarios]:
        raise ConfigError(f"--video: scenario {video!r} is not evaluated; expected one of "
                          f"{', '.join(s.name for s in scenarios)}")
    out = out_dir(out)  # only once the robot, checkpoint, scenarios and video are known good
    _remove_stale_outputs(out, checkpoint)
    last = list(configs)[-1]
    tasks = [(i, trial, name, scenarios[i].name == video and trial == 0 and name == last)
             for i in range(len(scenarios)) for trial in range(config.trials + 1) for name in configs]
    with EpisodePool(min(workers, len(tasks)), ray_address) as pool:
        results = pool.run(config, checkpoint, tasks, None if on_done is None else
                           lambda task: on_done(scenarios[task[0]].name, task[1], task[2]))
    rows, curves, videos = [], {}, []
    for (i, trial, name, keep), (row, curve, record) in zip(tasks, results):
        rows.append(row)
        if curve is not None:
            curves[(scenarios[i].name, name)] = curve
        if keep:
            videos.append(str(render_episode(robot, record, out / f"video_{scenarios[i].name}_{name}.mp4")))
    plot_tracking_errors(out / "tracking_error.png", scenarios, curves, [(name, "-") for name in configs])
    figures = _copy_training_figures(checkpoint, out)
    result = {"config": to_dict(config), "controllers": {name: to_dict(cfg) for name, cfg in configs.items()},
              "robot": robot.name, "checkpoint": None if checkpoint is None else str(checkpoint),
              "value_horizon": configs["deep-mpc"].horizon if "deep-mpc" in values else None,
              "tube": ({"rho": configs["deep-mpc"].cost.rho, "w_bar": configs["deep-mpc"].cost.w_bar}
                       if NO_TUBE in configs else None),
              "success_mm": SUCCESS_MM, "videos": videos, "training_figures": figures, "rows": rows}
    (out / "metrics.json").write_text(json.dumps(result, indent=2, default=str))
    keys = ["scenario", "trial", "controller", "rms_mm", "max_mm", "final_rms_mm", "free_rms_mm", "worst_recovery_s",
            "saturation",
            "position_violation_steps", "speed_violation_steps", "worst_position_excess_rad", "worst_speed_excess_rad_s",
            "task_violation_steps", "worst_task_excess_m", "faults", "solve_p50_ms", "solve_p99_ms",
            "real_time_factor", "success"] + (list(DEADLINE_KEYS + RUNTIME_KEYS) if config.realtime else [])
    with open(out / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    (out / "report.md").write_text(_report(result, scenarios, configs, config, out))
    return result


TRAINING_FIGURES = ("fig3_validation_mae.png", "fig4_training_loss.png", "fig_value.png")


def _remove_stale_outputs(out: Path, checkpoint) -> None:
    """A run directory used before keeps only this run's outputs: an earlier run's videos, sweep
    and training figures would otherwise sit beside tables they do not belong to. Only files of
    the names this command writes are removed; the checkpoint's own folder keeps its figures."""
    own_folder = checkpoint is not None and Path(checkpoint).parent.resolve() == out.resolve()
    stale = [*out.glob("video_*.mp4"), out / "sweep.json", out / "sweep.md"]
    stale += [] if own_folder else [out / name for name in TRAINING_FIGURES]
    for path in stale:
        if path.is_file():
            path.unlink()


def _copy_training_figures(checkpoint, out: Path) -> list[str]:
    """The figures `dmpc train` left next to the checkpoint, copied into the run directory (where
    the run directory is the checkpoint's own folder, they are already in it)."""
    if checkpoint is None:
        return []
    copied = []
    for name in TRAINING_FIGURES:
        source = Path(checkpoint).parent / name
        if source.is_file():
            if not (out / name).exists() or not (out / name).samefile(source):
                shutil.copyfile(source, out / name)
            copied.append(name)
    return copied


def _report(result: dict, scenarios, configs: dict, config: EvaluateConfig, out: Path) -> str:
    rows = result["rows"]

    def fmt(v):
        return "" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))

    lines = [f"# Evaluation: {result['robot']}", "",
             f"Scenarios {config.scenarios}, {config.trials} randomised trials each besides the nominal episode, "
             f"seed {config.seed}; f_hat {'from ' + result['checkpoint'] if result['checkpoint'] else 'learned online from zero'}"
             + (f"; the deep MPC with the checkpoint's V_hat as terminal value, horizon {result['value_horizon']}."
                if result.get("value_horizon") else "; no V_hat.")
             + (f" The cascades plan in the checkpoint's tube (rho {result['tube']['rho']:.3g}, w_bar "
                f"{result['tube']['w_bar']:.3g}); `{NO_TUBE}` is the deep MPC without tightening." if result.get("tube")
                else "")
             + (f" `{NO_PRIOR}` is the deep MPC learning f_hat online from zero." if NO_PRIOR in configs else "")
             + (f" `{NOMINAL_BUDGET}` slows the path for the nominal model's torque alone, `{LEARNED_BUDGET}` for f_hat"
                " itself evaluated on the path ahead, not for the payload identified from it." if LEARNED_BUDGET in configs
                else "")
             + (f" `{NO_RESERVE}` slows it for the payload identified alone, without the arm's rated payload in reserve"
                " before a pick it is not told of." if NO_RESERVE in configs else "")
             + (f" `{NO_VALUE}` is the deep MPC's planner at the same horizon without V_hat." if NO_VALUE in configs else ""),
             "", "## Nominal episodes", "",
             "RMS where no limit binds: over the steps 0.3 s away from where the reference itself crosses a joint range, "
             "speed limit or task-space constraint. Steps past a limit, and the worst excess: joint range (rad) / speed "
             "(rad/s) / task-space constraint (mm), against the limits the controllers were given (the scenario's "
             "work cell narrows the arm's).", "",
             "| scenario | controller | RMS mm | max mm | final RMS mm | RMS where no limit binds mm | worst recovery s "
             "| saturation | steps past a limit | worst excess | faulted steps | success | solve p50 ms | solve p99 ms "
             "| real-time factor |", "|" + "---|" * 15]
    for r in (r for r in rows if r["trial"] == 0):
        lines.append(f"| {r['scenario']} | {r['controller']} | {fmt(r['rms_mm'])} | {fmt(r['max_mm'])} | "
                     f"{fmt(r['final_rms_mm'])} | {fmt(r.get('free_rms_mm'))} | {fmt(r['worst_recovery_s'])} | "
                     f"{fmt(r['saturation'])} | "
                     f"{_limit_steps(r)} | {_worst_excess(r)} | {r['faults']} | "
                     f"{'yes' if r['success'] else 'no'} | {fmt(r.get('solve_p50_ms'))} | "
                     f"{fmt(r.get('solve_p99_ms'))} | {fmt(r['real_time_factor'])} |")
    lines += ["", "![flange tracking error](tracking_error.png)", ""]
    if config.realtime:
        lines += _deadline_report(rows, config)
    if result["training_figures"]:
        lines += ["## Training (from the checkpoint's folder)", ""]
        lines += [f"![{name}]({name})" for name in result["training_figures"]] + [""]
    if config.trials:
        lines += ["## Robustness over the randomised trials", "",
                  f"Success: final-window RMS (where a scenario's reference crosses its limits: the RMS where none "
                  f"binds) below {SUCCESS_MM:g} mm, no faulted step and no step past a limit. The interval is "
                  f"Wilson's 95 % score interval of the success rate.", "",
                  "| scenario | controller | success | 95 % interval | final RMS mm, median | min | max |",
                  "|---|---|---|---|---|---|---|"]
        for s in [*scenarios, None]:
            for name in configs:
                rs = [r for r in rows if (s is None or r["scenario"] == s.name) and r["controller"] == name]
                f = np.array([r["final_rms_mm"] for r in rs])
                k = sum(bool(r["success"]) for r in rs)
                lo, hi = success_interval(k, len(rs))
                lines.append(f"| {'all' if s is None else s.name} | {name} | {k}/{len(rs)} | {100 * lo:.1f}-{100 * hi:.1f} % "
                             f"| {np.median(f):.3g} | {f.min():.3g} | {f.max():.3g} |")
    return "\n".join(lines) + "\n"


DEADLINE_KEYS = ("period_ms", "periods", "missed_deadlines", "step_p50_us", "step_p99_us", "step_max_us",
                 "after_step_p99_us", "late_starts")


def _deadline_report(rows: list, config: EvaluateConfig) -> list[str]:
    """The --realtime section: each nominal episode's deadlines and what the runtime answered."""
    t = config.timing
    lines = ["## Deadlines (wall clock)", "",
             f"Control period {max(r.get('period_ms', 0) for r in rows):g} ms; injected: sensor latency {1e3 * t.sensor_latency:g} ms, "
             f"actuator latency {1e3 * t.actuator_latency:g} ms, jitter up to {1e3 * t.jitter:g} ms, servo lag "
             f"{1e3 * t.servo_delay:g} ms" + (f", a planner stall of {1e3 * t.stall:g} ms at {t.stall_at:g} s" if t.stall
                                               else "") + ". "
             "A missed deadline: a torque not out by its period's end (the plant went on with the last one); a period "
             "started late: its step began over a quarter period late (the plant's computation or the OS). The "
             "step: measurement to torque; after-step: the plan hand-over done after the torque is out. Late plans "
             "came after the step they start at (the previous plan went on meanwhile); a hold brakes to rest "
             "when a plan runs out, pausing the task (paused steps); a safe stop is latched.", "",
             "| scenario | controller | missed / periods | periods started late | step p50 us | step p99 us | step max us "
             "| after-step p99 us | plan latency p50 / p99 / max ms | late plans | steps on the previous plan "
             "| holds (steps) | paused steps | safe stop |", "|" + "---|" * 14]

    def ms(r, key):
        v = r.get(key)
        return "" if v is None else f"{v:.3g}"

    for r in (r for r in rows if r["trial"] == 0):
        plans = "holds" in r
        lines.append(f"| {r['scenario']} | {r['controller']} | {r.get('missed_deadlines', '')} / {r.get('periods', '')} | "
                     f"{r.get('late_starts', '')} | "
                     f"{ms(r, 'step_p50_us')} | {ms(r, 'step_p99_us')} | {ms(r, 'step_max_us')} | "
                     f"{ms(r, 'after_step_p99_us')} | "
                     + (f"{ms(r, 'plan_latency_p50_ms')} / {ms(r, 'plan_latency_p99_ms')} / {ms(r, 'plan_latency_max_ms')} | "
                        f"{r['late_plans']} | {r['previous_plan_steps']} | {r['holds']} ({r['hold_steps']}) | "
                        f"{r['paused_steps']} | {r['safe_stop'] or 'none'} |" if plans else "| | | | | |"))
    return lines + [""]


def success_interval(successes: int, episodes: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson's score interval (95 % for the default z) of a success rate of `successes` in
    `episodes`: unlike the normal approximation it stays within [0, 1] and is not empty at 0 or all."""
    if episodes <= 0:
        return 0.0, 1.0
    p = successes / episodes
    centre = (p + z * z / (2 * episodes)) / (1 + z * z / episodes)
    half = z / (1 + z * z / episodes) * np.sqrt(p * (1 - p) / episodes + z * z / (4 * episodes * episodes))
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def _limit_steps(row: dict) -> str:
    """Steps past a joint range, a speed limit and a task-space constraint (when the scenario has one)."""
    cells = [row["position_violation_steps"], row["speed_violation_steps"]] + (
        [row["task_violation_steps"]] if "task_violation_steps" in row else [])
    return " / ".join(str(c) for c in cells)


def _worst_excess(row: dict) -> str:
    cells = [f"{row['worst_position_excess_rad']:.3g}", f"{row['worst_speed_excess_rad_s']:.3g}"] + (
        [f"{1e3 * row['worst_task_excess_m']:.3g}"] if "worst_task_excess_m" in row else [])
    return " / ".join(cells)


def scale_disturbances(scenario, factor: float):
    """The scenario with every wrench's force and torque times `factor` (payloads and the model
    errors unchanged)."""
    return replace(scenario, disturbances=tuple(
        replace(d, force=tuple(factor * f for f in d.force), torque=tuple(factor * t for t in d.torque))
        for d in scenario.disturbances))


def disturbance_sweep(config: EvaluateConfig = EvaluateConfig(), out="runs/evaluate",
                      factors=(1.0, 2.0, 4.0, 8.0, 16.0), checkpoint=None, on_done=None) -> dict:
    """The largest force each controller survives: every scenario's wrenches scaled by each
    factor in turn (nominal episodes), until the episode fails (final-window RMS above
    SUCCESS_MM, or the plant diverges); writes sweep.json and sweep.md into `out`."""
    config.validate()
    c = evaluation_context(config, checkpoint, fresh=True)
    robot, dyn, net, configs, values, scenarios = c.robot, c.dyn, c.net, c.configs, c.values, c.scenarios
    out = out_dir(out)
    rows = []
    for s in scenarios:
        ref = c.reference(s)
        for name, cfg in configs.items():
            survived, finals = 0.0, {}
            for factor in sorted(factors):
                ctrl = scenario_controller(dyn, cfg, s, c.period, config.seed, fhat=None if name == NO_PRIOR else net,
                                           value_term=values.get(name))
                scaled = scale_disturbances(s, factor)
                try:
                    record = run_episode(robot, dyn, ref, EpisodeSpec(scaled, config.seed, c.period, cfg), controller=ctrl)
                    metrics = episode_metrics(robot, dyn, scaled, record)
                except PlantDivergedError:
                    metrics = {"final_rms_mm": float("inf")}
                finals[factor] = metrics["final_rms_mm"]
                if on_done:
                    on_done(s.name, name, factor)
                if not succeeded(metrics, s.constrained):
                    break
                survived = factor
            rows.append({"scenario": s.name, "controller": name, "largest_factor_survived": survived,
                         "final_rms_mm": {str(k): v for k, v in finals.items()}})
    result = {"config": to_dict(config), "robot": robot.name, "factors": list(factors), "success_mm": SUCCESS_MM,
              "rows": rows}
    (out / "sweep.json").write_text(json.dumps(result, indent=2, default=str))
    lines = [f"Largest disturbance factor survived (final-window RMS below {SUCCESS_MM:g} mm, no faulted step), "
             f"{robot.name}:", "",
             "| scenario | " + " | ".join(configs) + " |", "|---|" + "---|" * len(configs)]
    for s in scenarios:
        cells = [f"{next(r for r in rows if r['scenario'] == s.name and r['controller'] == c)['largest_factor_survived']:g}x"
                 for c in configs]
        lines.append(f"| {s.name} | " + " | ".join(cells) + " |")
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    return result
