"""Experiments behind the adaptive controller's claims: each writes a table (JSON, Markdown) and
figures into a run directory, from one call (and one `dmpc experiment` command)."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np

from warp_dmpc.control.adaptive import AdaptiveDynamicInversion, DynamicInversionConfig
from warp_dmpc.control.registry import presets
from warp_dmpc.core.config import ConfigError, to_dict
from warp_dmpc.dynamics.arm import ArmDynamics
from warp_dmpc.jobs.reporting import out_dir, plot_tracking_errors, plt
from warp_dmpc.learn.value import ValueLearner
from warp_dmpc.nets.fhat import NetworkConfig
from warp_dmpc.nets.update_laws import UpdateLawConfig
from warp_dmpc.nets.value import ValueConfig
from warp_dmpc.planning.cost import CostConfig
from warp_dmpc.planning.gradient import GradientMPC, SolverConfig
from warp_dmpc.robots.model import RobotModel, as_robot
from warp_dmpc.sim.episode import EpisodeSpec, run_episode, scenario_controller
from warp_dmpc.sim.metrics import episode_metrics, flange_error, tracking_metrics
from warp_dmpc.sim.paths import PREVIEW, joint_reference
from warp_dmpc.sim.plant import PlantDivergedError
from warp_dmpc.sim.scenarios import load_scenarios


def one_scenario(spec: str, robot: RobotModel):
    """The one scenario an experiment runs: `spec` names exactly one (a built-in or a TOML's)."""
    chosen = load_scenarios(spec, robot)
    if len(chosen) != 1:
        raise ConfigError(f"scenario: this experiment runs one scenario, got {len(chosen)} ({spec!r})")
    return chosen[0]


def adaptive_vs_nominal(robot: "str | RobotModel" = "ur5e", scenarios: str = "a,b,c,d,e,f", out="runs/adaptive",
                        config: DynamicInversionConfig = DynamicInversionConfig(), seed: int = 0,
                        on_done=None) -> dict:
    """Each scenario under the adaptive dynamic inversion and under the same controller without
    adaptation (nominal computed torque): tracking metrics, a table and Fig. 2-style plots."""
    out = out_dir(out)
    robot = as_robot(robot)
    dyn = ArmDynamics(robot)
    chosen = load_scenarios(scenarios, robot)
    controllers = {"nominal": replace(config, adapt=False), "adaptive": config}
    rows, curves = [], {}
    for s in chosen:
        ref = joint_reference(robot, s.path, s.duration, robot.timestep)  # (the inversion looks no step ahead)
        for label, ctrl in controllers.items():
            record = run_episode(robot, dyn, ref, EpisodeSpec(s, seed, robot.timestep, ctrl))
            rows.append({"scenario": s.name, "controller": label, **episode_metrics(robot, dyn, s, record)})
            curves[(s.name, label)] = (record["t"], flange_error(record))
            if on_done:
                on_done(s.name, label)
    for s in chosen:
        nominal, adaptive = (next(r for r in rows if r["scenario"] == s.name and r["controller"] == c)
                             for c in ("nominal", "adaptive"))
        adaptive["final_rms_ratio_vs_nominal"] = nominal["final_rms_mm"] / max(adaptive["final_rms_mm"], 1e-12)

    plot_tracking_errors(out / "tracking_error.png", chosen, curves, (("nominal", "--"), ("adaptive", "-")))

    result = {"robot": robot.name, "config": to_dict(config), "rows": rows}
    (out / "results.json").write_text(json.dumps(result, indent=2, default=float))
    (out / "results.md").write_text(_markdown(rows))
    return result


def _markdown(rows: list[dict]) -> str:
    head = "| scenario | controller | RMS mm | max mm | final-window RMS mm | recovery after each onset s | saturation |\n"
    head += "|---|---|---|---|---|---|---|\n"
    lines = []
    for r in rows:
        rec = ", ".join("never" if not np.isfinite(x) else f"{x:.2f}" for x in r["recovery_s"]) or "-"
        lines.append(f"| {r['scenario']} | {r['controller']} | {r['rms_mm']:.3f} | {r['max_mm']:.3f} | "
                     f"{r['final_rms_mm']:.4f} | {rec} | {r['saturation']:.3f} |")
    return head + "\n".join(lines) + "\n"


def gradient_flow(robot: "str | RobotModel" = "ur5e", scenario: str = "a", hidden_layers: int = 6, width: int = 32,
                  out="runs/gradients", duration: float = 4.0, seed: int = 0,
                  gradient_rates=(1e-2, 1e2, 1e4, 1e6)) -> dict:
    """The vanishing/exploding-gradient claim: one deep f_hat (same initial weights, same plant)
    trained online with the plain gradient law at several rates and with the sign law; per-layer
    gradient norms over time and the tracking error, plotted and tabulated."""
    robot = as_robot(robot)
    dyn = ArmDynamics(robot)
    s = replace(one_scenario(scenario, robot), duration=duration)
    out = out_dir(out)  # only once the robot and the scenario are known good
    ref = joint_reference(robot, s.path, s.duration, robot.timestep)  # (the inversion looks no step ahead)
    network = NetworkConfig(hidden_layers=hidden_layers, width=width)
    laws = {f"gradient {rate:g}": UpdateLawConfig(law="gradient", rate=rate, bound=1e12) for rate in gradient_rates}
    laws["sign"] = UpdateLawConfig(law="sign")
    runs = {}
    for name, law in laws.items():
        config = DynamicInversionConfig(network=network, update=law)
        ctrl = AdaptiveDynamicInversion(dyn, config, seed=seed)  # the same initial weights for every law
        ctrl.record_gradients = True
        diverged, error = "", np.full(ref.steps, np.nan)
        try:
            record = run_episode(robot, dyn, ref, EpisodeSpec(s, seed, robot.timestep, config), controller=ctrl)
            error = flange_error(record)
        except PlantDivergedError as exc:
            diverged = str(exc)
        norms = np.array(ctrl.gradient_norms) if ctrl.gradient_norms else np.zeros((0, hidden_layers + 1))
        runs[name] = {"error": error, "norms": norms, "diverged": diverged, "faults": ctrl.faults}

    fig, axes = plt.subplots(1, len(laws) + 1, figsize=(3.6 * (len(laws) + 1), 3.6))
    for ax, name in zip(axes[:-1], laws):
        norms = runs[name]["norms"]
        for layer in range(norms.shape[1]):
            ax.semilogy(np.maximum(norms[:, layer], 1e-30), lw=0.7, label=f"layer {layer + 1}")
        ax.set_title(f"{name}: gradient norms", fontsize=9)
        ax.set_xlabel("update")
    axes[0].legend(fontsize=6, ncol=2)
    for name in laws:
        axes[-1].semilogy(ref.t[: ref.steps], np.maximum(runs[name]["error"] * 1e3, 1e-4), lw=0.8, label=name)
    axes[-1].set_title("flange error [mm]", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    axes[-1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "gradient_flow.png", dpi=120)
    plt.close(fig)

    table = []
    for name in laws:
        norms, error = runs[name]["norms"], runs[name]["error"]
        finite = norms[np.all(np.isfinite(norms), axis=1)] if len(norms) else norms
        median = np.median(finite, axis=0) if len(finite) else np.full(hidden_layers + 1, np.nan)
        final = error[int(0.75 * len(error)):]
        table.append({
            "law": name,
            "median_grad_norm_per_layer": median.tolist(),
            "max_grad_norm": float(np.nanmax(norms)) if len(norms) else float("nan"),
            "first_to_last_layer_ratio": float(median[0] / median[-1]) if median[-1] > 0 else float("nan"),
            "final_rms_mm": float(np.sqrt(np.mean(final**2)) * 1e3),
            "max_mm": float(np.nanmax(error) * 1e3),
            "diverged": runs[name]["diverged"],
            "held_steps": runs[name]["faults"],
        })
    result = {"robot": robot.name, "scenario": s.name, "hidden_layers": hidden_layers, "width": width, "rows": table}
    (out / "gradients.json").write_text(json.dumps(result, indent=2))
    lines = ["| law | median gradient norm, layer 1 ... output | largest gradient norm | final-window RMS mm | max mm | outcome |",
             "|---|---|---|---|---|---|"]
    for r in table:
        norms = " ".join(f"{v:.1e}" for v in r["median_grad_norm_per_layer"])
        outcome = r["diverged"] or (f"held a safe torque {r['held_steps']} times" if r["held_steps"] else "ran")
        lines.append(f"| {r['law']} | {norms} | {r['max_grad_norm']:.1e} | {r['final_rms_mm']:.3f} | "
                     f"{r['max_mm']:.2f} | {outcome} |")
    (out / "gradients.md").write_text("\n".join(lines) + "\n")
    return result


def full_mode(robots=("planar2", "ur5e"), scenario: str = "a", out="runs/full_mode", duration: float = 8.0,
              seed: int = 0) -> dict:
    """The `full` ("model-free") mode: f_hat learns the whole drift, B from the nominal mass
    matrix; compared with the residual mode and with no adaptation on the same scenario."""
    if not robots:
        raise ConfigError("robots: none given")
    out = out_dir(out)
    rows = []
    for name in robots:
        robot = RobotModel.from_mjcf(name)
        dyn = ArmDynamics(robot)
        s = replace(one_scenario(scenario, robot), duration=duration)
        ref = joint_reference(robot, s.path, s.duration, robot.timestep)  # (the inversion looks no step ahead)
        for label, config in (
            ("no adaptation", DynamicInversionConfig(adapt=False)),
            ("residual", DynamicInversionConfig()),
            ("full", DynamicInversionConfig(network=NetworkConfig(mode="full"))),
        ):
            record = run_episode(robot, dyn, ref, EpisodeSpec(s, seed, robot.timestep, config))
            rows.append({"robot": name, "mode": label, **tracking_metrics(record, s.onsets, robot.torque_limit)})
    (out / "full_mode.json").write_text(json.dumps({"scenario": scenario, "rows": rows}, indent=2, default=float))
    lines = ["| robot | f_hat mode | RMS mm | max mm | final-window RMS mm | saturation |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['robot']} | {r['mode']} | {r['rms_mm']:.3f} | {r['max_mm']:.2f} | {r['final_rms_mm']:.4f} | {r['saturation']:.3f} |")
    (out / "full_mode.md").write_text("\n".join(lines) + "\n")
    return {"scenario": scenario, "rows": rows}


def mpc_comparison(robot: "str | RobotModel" = "ur5e", scenarios: str = "a,b,c,d,e,f", out="runs/mpc", seed: int = 0,
                   max_duration: float = float("inf"), controllers: dict | None = None, on_done=None) -> dict:
    """The cascade (robust MPC + self-adaptive dynamic inversion) against the same cascade planning
    with the Adam solver (the previous design), the robust MPC without adaptation, MPPI on the same
    kernels and inner loop, the cascade planning with f_hat, and the adaptive inversion alone on the
    reference: tracking, recovery, saturation, limits, solve times."""
    out = out_dir(out)
    robot = as_robot(robot)
    dyn = ArmDynamics(robot)
    chosen = [replace(s, duration=min(s.duration, max_duration)) for s in load_scenarios(scenarios, robot)]
    if controllers is None:
        every = presets()  # the baselines at the settings `dmpc evaluate` uses
        controllers = {
            "cascade": every["deep-mpc"],
            "cascade, adam planner": replace(every["deep-mpc"], planner="gradient"),  # the previous design
            "mpc, no adaptation": every["mpc"],
            "mppi + adaptive inner": every["mppi"],
            "cascade, f_hat in plan": replace(every["deep-mpc"], learned_plan=True,
                                              solver=replace(every["deep-mpc"].solver, residual="exact")),
            "adaptive inversion alone": every["deep-mpc"].inner,
        }
    rows, curves = [], {}
    for s in chosen:
        ref = joint_reference(robot, s.path, s.duration, robot.timestep, preview=PREVIEW)
        for label, cfg in controllers.items():
            ctrl = scenario_controller(dyn, cfg, s, robot.timestep, seed)
            start = time.perf_counter()
            record = run_episode(robot, dyn, ref, EpisodeSpec(s, seed, robot.timestep, cfg), controller=ctrl)
            wall = time.perf_counter() - start
            row = {"scenario": s.name, "controller": label, **episode_metrics(robot, dyn, s, record),
                   "real_time_factor": s.duration / wall}
            row.update(ctrl.summary())  # the planner's statistics, the inner loop's updates
            rows.append(row)
            curves[(s.name, label)] = (record["t"], flange_error(record))
            if on_done:
                on_done(s.name, label)
    plot_tracking_errors(out / "tracking_error.png", chosen, curves, [(label, "-") for label in controllers])
    result = {"robot": robot.name, "seed": seed, "max_duration": max_duration,
              "controllers": {k: to_dict(v) for k, v in controllers.items()}, "rows": rows}
    (out / "mpc.json").write_text(json.dumps(result, indent=2, default=str))
    keys = ("rms_mm", "max_mm", "final_rms_mm", "worst_recovery_s", "saturation", "position_violation_steps",
            "speed_violation_steps", "solve_p50_ms", "solve_p99_ms", "real_time_factor")
    lines = ["| scenario | controller | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 2)]
    for r in rows:
        cells = []
        for k in keys:
            v = r.get(k, "")
            cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
        lines.append(f"| {r['scenario']} | {r['controller']} | " + " | ".join(cells) + " |")
    (out / "mpc.md").write_text("\n".join(lines) + "\n")
    return result


def value_ablations(robot: "str | RobotModel" = "planar2", scenario: str = "a", out="runs/value", rounds: int = 4,
                    fit_steps: int = 200, seed: int = 0, variants: dict | None = None, on_done=None) -> dict:
    """The paper's value-function claims, measured (METHOD section 8): the horizon N in
    {5, 10, 20, 40} with and without V_hat; terminal-only vs running plus terminal value;
    dense vs sparse binary cost; the Sobolev term on and off. Each variant runs Algorithm 1 for
    `rounds` rounds (collect plans, fit, evaluate, then record online episodes) on the nominal
    model along the scenario's reference, from perturbed start states; the evaluation starts are
    held out. The measure is the mean joint error over the evaluation episodes (rad)."""
    robot = as_robot(robot)
    dyn = ArmDynamics(robot)
    s = one_scenario(scenario, robot)
    out = out_dir(out)  # only once the robot and the scenario are known good
    ref = joint_reference(robot, s.path, s.duration, robot.timestep)
    hold = int(round(SolverConfig().dt_mpc / robot.timestep))
    stages = np.concatenate([ref.q[::hold], ref.qd[::hold]], axis=1)
    rng = np.random.default_rng(seed)
    n, replans = robot.n, 40

    def draw(m):
        k = rng.integers(0, len(stages) - replans - 41, m)
        return stages[k] + np.concatenate([rng.normal(0, 0.1, (m, n)), rng.normal(0, 0.3, (m, n))], 1), k

    train_x, train_k = draw(16)
    eval_x, eval_k = draw(6)
    if variants is None:
        variants = {f"N={N}": (N, ValueConfig(seed=seed)) for N in (5, 10, 20, 40)}
        variants.update({"N=10, running + terminal": (10, ValueConfig(mode="running", seed=seed)),
                         "N=10, sparse cost": (10, ValueConfig(cost="sparse", seed=seed)),
                         "N=10, no Sobolev term": (10, ValueConfig(sobolev_weight=0.0, seed=seed)),
                         "N=10, unstructured MLP value": (10, ValueConfig(form="mlp", seed=seed))})
    rows, curves = [], {}
    for label, (N, vcfg) in variants.items():
        start = time.perf_counter()
        learner = ValueLearner(dyn, vcfg, CostConfig(), SolverConfig(horizon=N))
        plain_cost = learner.cost  # the same cost without V_hat (sparse: no tracking term at all)
        baseline = learner.closed_loop(stages, eval_x, eval_k, replans, mpc=GradientMPC(dyn, plain_cost, SolverConfig(horizon=N)))
        learner.collect(train_x, np.stack([stages[k : k + N + 1] for k in train_k]))
        evals, losses = [], []
        for _ in range(rounds):
            history = learner.fit(fit_steps)
            losses += [h["loss"] for h in history]
            evals.append(learner.closed_loop(stages, eval_x, eval_k, replans, record=False)["mean_error_rad"])
            learner.closed_loop(stages, train_x[:6], train_k[:6], replans, record=True)  # online episodes
        rows.append({"variant": label, "horizon": N, "mode": vcfg.mode, "cost": vcfg.cost,
                     "sobolev_weight": vcfg.sobolev_weight, "error_without_value_rad": baseline["mean_error_rad"],
                     "error_with_value_rad": evals[-1], "best_round_error_rad": min(evals),
                     "final_loss": float(np.mean(losses[-20:])), "seconds": time.perf_counter() - start})
        curves[label] = (evals, losses, baseline["mean_error_rad"])
        if on_done:
            on_done(label)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for label, (evals, losses, base) in curves.items():
        line, = ax1.semilogy(range(1, len(evals) + 1), evals, "o-", label=label)
        ax1.axhline(base, color=line.get_color(), ls=":", lw=0.8)
        ax2.semilogy(losses, lw=0.7, color=line.get_color(), label=label)
    ax1.set_xlabel("Algorithm 1 round")
    ax1.set_ylabel("mean joint error, held-out episodes [rad]")
    ax1.set_title("with V_hat (dotted: the same MPC without)", fontsize=9)
    ax2.set_xlabel("fit step")
    ax2.set_ylabel("relative value + Sobolev loss")
    ax1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "value_ablations.png", dpi=120)
    plt.close(fig)
    result = {"robot": robot.name, "scenario": s.name, "rounds": rounds, "fit_steps": fit_steps, "rows": rows}
    (out / "value_ablations.json").write_text(json.dumps(result, indent=2))
    lines = ["| variant | N | error without V_hat (rad) | with V_hat, last round | best round | final loss |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['horizon']} | {r['error_without_value_rad']:.4f} | "
                     f"{r['error_with_value_rad']:.4f} | {r['best_round_error_rad']:.4f} | {r['final_loss']:.3f} |")
    (out / "value_ablations.md").write_text("\n".join(lines) + "\n")
    return result
