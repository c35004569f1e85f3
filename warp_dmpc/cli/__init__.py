"""The `dmpc` command line. Each command is a thin call into the library.

Errors the library raises on purpose (`DmpcError`) become one line on stderr and exit code 2.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from warp_dmpc.core.errors import DmpcError

app = typer.Typer(
    help="Self-adaptive robust deep MPC for robot arms, on differentiable Warp dynamics.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks: each prints a table; --json FILE writes the same figures.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
experiment_app = typer.Typer(help="The experiments behind the claims: each writes tables and figures to --out.",
                             no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")
dataset_app = typer.Typer(help="Inspect, validate and pack datasets (directories, .zarr.zip, http(s)/s3 URLs).",
                          no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
console = Console(width=None if sys.stdout.isatty() else 140)


def _quiet_warp() -> None:
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING


def handle_errors(fn):
    """One-line message and exit code 2 for the errors users can cause."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except DmpcError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None

    return wrapper


def write_json(path: Path, payload) -> None:
    """Write JSON atomically: a half-written file never replaces a good one."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        tmp.write_text(json.dumps(payload, indent=2, default=float) + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        raise DmpcError(f"cannot write {path}: {exc.strerror or exc}") from None


def _fmt_limit(values) -> str:
    return ",".join("inf" if math.isinf(v) else f"{v:g}" for v in values)


@app.command()
@handle_errors
def robots() -> None:
    """List the shipped robot models: joints, limits and file paths."""
    from warp_dmpc.robots import SHIPPED_ROBOTS, RobotModel

    table = Table(title="Shipped robots")
    for column in ("name", "joints", "moving mass kg", "torque limits N m", "speed limits rad/s", "flange", "file"):
        table.add_column(column, overflow="fold")
    for name in SHIPPED_ROBOTS:
        r = RobotModel.from_mjcf(name)
        table.add_row(
            name,
            str(r.n),
            f"{r.total_mass:.2f}",
            _fmt_limit(r.torque_limit),
            _fmt_limit(r.velocity_limit),
            f"{r.flange_site} ({r.link_names[r.flange_link]})",
            str(r.mjcf_path),
        )
    console.print(table)


@app.command()
@handle_errors
def check(
    robot: str = typer.Argument(..., help="A shipped robot name or the path of a serial-arm MJCF file."),
    samples: int = typer.Option(200, min=1, help="Random states, torques and wrenches to compare."),
    seed: int = typer.Option(0, min=0, help="Seed of the random states."),
    site: str = typer.Option("flange", help="The site the controller tracks (the flange)."),
    json_path: Path = typer.Option(None, "--json", help="Also write the report as JSON to this file."),
) -> None:
    """Compare the Warp dynamics with MuJoCo; exit 1 when an error exceeds its tolerance."""
    _quiet_warp()
    from warp_dmpc.jobs.check import compare_with_mujoco
    from warp_dmpc.robots import RobotModel

    report = compare_with_mujoco(RobotModel.from_mjcf(robot, flange_site=site), samples=samples, seed=seed)
    table = Table(title=f"Warp vs MuJoCo: {report.robot}, {samples} random states")
    for column in ("quantity", "max error", "tolerance", ""):
        table.add_column(column)
    for key, value in report.errors.items():
        ok = value <= report.tolerances[key]
        table.add_row(key, f"{value:.2e}", f"{report.tolerances[key]:.0e}", "[green]ok[/]" if ok else "[red]FAIL[/]")
    console.print(table)
    for note in report.notes:
        console.print(f"note: {note}")
    if json_path is not None:
        write_json(json_path, report.to_dict())
    if not report.ok:
        typer.echo(f"error: beyond tolerance: {', '.join(report.failures)}", err=True)
        raise typer.Exit(1)


@bench_app.command("dynamics")
@handle_errors
def bench_dynamics_cmd(
    robot: str = typer.Option("ur5e", help="Robot to benchmark."),
    horizon: int = typer.Option(30, min=1, help="Steps per rollout."),
    repeats: int = typer.Option(20, min=1, help="Timed repetitions (the median is reported)."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """Warp rollout forward and forward+backward vs mujoco.rollout, K in {1, 16, 256}."""
    _quiet_warp()
    from warp_dmpc.jobs.bench import bench_dynamics

    rows = bench_dynamics(robot, horizon=horizon, repeats=repeats)
    cores = os.cpu_count() or 1
    table = Table(title=f"Rollout of {horizon} steps, {robot}: sample-steps per second (median of {repeats})")
    headers = ["K", "Warp fwd", "Warp fwd+bwd", "fwd+bwd ms", "MuJoCo 1 thread", f"MuJoCo {cores} threads",
               "Warp fwd / MuJoCo 1 thr", "bwd cost / fwd"]
    for h in headers:
        table.add_column(h, justify="right")
    for r in rows:
        table.add_row(
            str(r["K"]),
            f"{r['warp_forward_steps_per_s']:,.0f}",
            f"{r['warp_forward_backward_steps_per_s']:,.0f}",
            f"{r['warp_forward_backward_ms']:.3f}",
            f"{r['mujoco_1_thread_steps_per_s']:,.0f}",
            f"{r[f'mujoco_{cores}_threads_steps_per_s']:,.0f}",
            f"{r['warp_forward_vs_mujoco_1_thread']:.2f}x",
            f"{r['backward_cost_vs_forward']:.2f}x",
        )
    console.print(table)
    if json_path is not None:
        write_json(json_path, {"benchmark": "dynamics", "robot": robot, "cpu_count": cores, "rows": rows})


@bench_app.command("generate")
@handle_errors
def bench_generate_cmd(
    robot: str = typer.Option("ur5e", help="Robot to simulate."),
    episodes: int = typer.Option(16, min=4, help="Episodes per run (scenario a, cut to --max-duration)."),
    max_duration: float = typer.Option(4.0, help="Seconds per episode."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """Episodes and steps per second with 1 and 2 workers; the plant's step against a bare mj_step."""
    _quiet_warp()
    from warp_dmpc.jobs.bench import bench_generate, bench_plant_step

    step = bench_plant_step(robot)
    rows = bench_generate(robot, episodes=episodes, max_duration=max_duration)
    table = Table(title=f"dmpc generate, {robot}, scenario a, {episodes} episodes of {max_duration} s")
    for h in ("workers", "wall s", "start-up s", "steady episodes/s", "steady steps/s", "speed-up"):
        table.add_column(h, justify="right")
    for r in rows:
        table.add_row(str(r["workers"]), f"{r['wall_seconds']:.2f}", f"{r['startup_seconds']:.2f}",
                      f"{r['steady_episodes_per_s']:.2f}", f"{r['steady_steps_per_s']:,.0f}",
                      f"{r['speedup_vs_1_worker']:.2f}x")
    console.print(table)
    console.print(f"plant step {step['plant_step_us']:.2f} us vs bare mj_step loop {step['bare_mj_step_us']:.2f} us: "
                  f"{step['plant_overhead']:.2f}x")
    if json_path is not None:
        write_json(json_path, {"benchmark": "generate", "robot": robot, "cpu_count": os.cpu_count(),
                               "rows": rows, "plant_step": step})


@experiment_app.command("adaptive")
@handle_errors
def experiment_adaptive(
    robot: str = typer.Option("ur5e", help="Robot."),
    scenarios: str = typer.Option("a,b,c,d,e,f", help="Built-in scenarios or a scenario TOML file."),
    law: str = typer.Option("sign", help="Update law: sign, gradient or adam."),
    rate: float = typer.Option(None, help="Update rate eta [default: 1e-3, tuned for the sign law; the plain gradient needs about 100]."),
    out: Path = typer.Option(Path("runs/adaptive"), help="Folder for results.json, results.md, tracking_error.png."),
) -> None:
    """Adaptive dynamic inversion vs the same controller without adaptation, on the scenarios."""
    _quiet_warp()
    from dataclasses import replace

    from warp_dmpc.control.adaptive import DynamicInversionConfig
    from warp_dmpc.nets.update_laws import UpdateLawConfig
    from warp_dmpc.jobs.experiments import adaptive_vs_nominal

    update = UpdateLawConfig(law=law) if rate is None else UpdateLawConfig(law=law, rate=rate)
    config = replace(DynamicInversionConfig(), update=update)
    config.validate()
    adaptive_vs_nominal(robot, scenarios, out, config, on_done=lambda s, c: console.print(f"scenario {s}: {c} done"))
    console.print((out / "results.md").read_text())
    console.print(f"figures and tables in {out}")


@experiment_app.command("gradients")
@handle_errors
def experiment_gradients(
    robot: str = typer.Option("ur5e", help="Robot."),
    scenario: str = typer.Option("a", help="Built-in scenario."),
    hidden_layers: int = typer.Option(6, min=1, help="Hidden layers of f_hat."),
    width: int = typer.Option(32, min=1, help="Neurons per hidden layer."),
    duration: float = typer.Option(4.0, help="Seconds."),
    out: Path = typer.Option(Path("runs/gradients"), help="Folder for gradients.json, gradients.md, gradient_flow.png."),
) -> None:
    """Per-layer gradient norms of a deep f_hat: the plain gradient law at several rates vs the sign law."""
    _quiet_warp()
    from warp_dmpc.jobs.experiments import gradient_flow

    if not duration > 0:
        raise DmpcError(f"duration: must be positive, got {duration}")
    gradient_flow(robot, scenario, hidden_layers, width, out, duration)
    console.print((out / "gradients.md").read_text())


@experiment_app.command("mpc")
@handle_errors
def experiment_mpc(
    robot: str = typer.Option("ur5e", help="Robot."),
    scenarios: str = typer.Option("a,b,c,d,e,f", help="Built-in scenarios or a scenario TOML file."),
    max_duration: float = typer.Option(float("inf"), help="Cut every scenario to at most this many seconds."),
    out: Path = typer.Option(Path("runs/mpc"), help="Folder for mpc.json, mpc.md, tracking_error.png."),
) -> None:
    """The cascade (robust MPC + adaptive inversion) vs the MPC without adaptation, MPPI, and more."""
    _quiet_warp()
    from warp_dmpc.jobs.experiments import mpc_comparison

    if not max_duration > 0:
        raise DmpcError(f"max-duration: must be positive, got {max_duration}")
    mpc_comparison(robot, scenarios, out, max_duration=max_duration,
                   on_done=lambda s, c: console.print(f"scenario {s}: {c} done"))
    console.print((out / "mpc.md").read_text())
    console.print(f"figures and tables in {out}")


@app.command()
@handle_errors
def train(
    dataset: str = typer.Argument(..., help="A dataset (directory, .zarr.zip or URL)."),
    out: Path = typer.Option(Path("runs/train"), "--out", "-o", help="Folder for the checkpoint, metrics CSV and figures."),
    epochs: int = typer.Option(30, min=1, help="Epochs of the f_hat fit."),
    batch_size: int = typer.Option(256, min=1, help="Transitions per batch."),
    law: str = typer.Option("adam", help="Update law: adam, sign (the paper's) or gradient."),
    rate: float = typer.Option(None, help="Learning rate / sign step [default: 1e-3]."),
    seed: int = typer.Option(0, help="Seed of the batch order and the network's initial weights."),
    dt_mpc: float = typer.Option(0.01, help="The MPC's stage for the constants, s."),
    horizon: int = typer.Option(30, min=1, help="The MPC's stages N for the constants."),
    constants: bool = typer.Option(True, help="Estimate the robust MPC's constants with the trained f_hat."),
    tighten_torque: bool = typer.Option(False, help="Tighten the torque limits too (the inner loop's stiff feedback "
                                        "makes c_tau large; by default the actuators saturate instead)."),
    value_rounds: int = typer.Option(3, min=0, help="Algorithm 1 rounds for V_hat after f_hat (0: none)."),
    value_horizon: int = typer.Option(10, min=1, help="The MPC's stages N while V_hat learns."),
    resume: bool = typer.Option(False, help="Continue an interrupted run of the same config and dataset."),
    overwrite: bool = typer.Option(False, help="Start over, replacing the checkpoints in --out."),
) -> None:
    """f_hat offline on a dataset's transitions (Fig. 3 and 4), the MPC's constants with it, then V_hat (Algorithm 1)."""
    _quiet_warp()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from warp_dmpc.control.adaptive import DynamicInversionConfig
    from warp_dmpc.core.config import ConfigError
    from warp_dmpc.planning.constants import constants_from_dataset
    from warp_dmpc.datasets import open_dataset
    from warp_dmpc.dynamics.arm import ArmDynamics
    from warp_dmpc.robots import RobotModel
    from warp_dmpc.learn.train import FHatTrainConfig, ValueTrainConfig, train_fhat, train_value

    if resume and overwrite:
        raise DmpcError("--resume and --overwrite exclude each other")
    cfg = FHatTrainConfig(epochs=epochs, batch_size=batch_size, law=law, seed=seed,
                          **({} if rate is None else {"rate": rate}))
    cfg.validate()
    with open_dataset(dataset) as ds:
        robot = RobotModel.from_mjcf(ds.attrs.get("robot", ""))
        dyn = ArmDynamics(robot)
        inner = DynamicInversionConfig()
        notes: list[str] = []

        def estimate(net):
            try:
                return constants_from_dataset(ds, dyn, inner.lam, inner.gamma, dt_mpc, horizon, net=net,
                                              tighten_torque=tighten_torque)
            except ConfigError as exc:  # reported, not fatal: f_hat is trained and kept
                notes.append(f"constants not estimated: {exc}")
                return None

        columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[info]}"), TimeElapsedColumn()]
        with Progress(*columns, console=console) as progress:
            task = progress.add_task("f_hat epoch", total=epochs, info="")

            def on_progress(p) -> None:
                if p.val_mae is not None:
                    progress.update(task, completed=p.epoch, info=f"loss {p.loss:.3g}, val MAE {p.val_mae:.4g} rad/s^2")

            result = train_fhat(ds, dyn, cfg, out, resume=resume, overwrite=overwrite, on_progress=on_progress,
                                constants_fn=estimate if constants else None)
            value = None
            if value_rounds:
                vtask = progress.add_task("V_hat round", total=value_rounds, info="")
                vcfg = ValueTrainConfig(rounds=value_rounds, horizon=value_horizon, seed=seed)
                value = train_value(ds, dyn, vcfg, out_dir=out, resume=resume, overwrite=overwrite,
                                    on_round=lambda r, m: progress.update(
                                        vtask, completed=r, info=f"loss {m['loss']:.3g}, held-out error {m['eval_error_rad']:.4g} rad"))
    console.print(f"f_hat: validation MAE {result.val_mae[0]:.4g} -> {result.val_mae[-1]:.4g} rad/s^2 "
                  f"(the nominal model's: {result.zero_mae:.4g}), {result.transitions_per_s:,.0f} transitions/s")
    c = result.constants
    if c is not None:
        console.print(f"constants: rho {c['rho']:.4f}, w_bar {c['w_bar']:.4g}, alpha {c['alpha']:.4g} (in the checkpoint)")
    for note in notes:
        console.print(note)
    console.print(f"checkpoint {result.checkpoint}; metrics {result.metrics_csv}; figures " +
                  ", ".join(str(f) for f in result.figures))
    if value is not None:
        e = value["eval_error_rad"]
        console.print(f"V_hat: held-out mean joint error {e[0]:.4g} rad without it, {e[-1]:.4g} rad after "
                      f"{value_rounds} rounds; checkpoint {value['checkpoint']}, figure {value['figure']}")


@app.command()
@handle_errors
def evaluate(
    checkpoint: Path = typer.Option(None, help="An f_hat checkpoint (dmpc train's fhat.ckpt) to start from [default: learn from zero]."),
    scenarios: str = typer.Option("a,b,c,d,e,f", help="Built-in scenarios or a scenario TOML file."),
    robot: str = typer.Option("ur5e", help="Shipped robot name or MJCF path."),
    controllers: str = typer.Option("computed-torque,mpc,gradient-law,mppi,deep-mpc", help="Controllers to compare."),
    trials: int = typer.Option(0, min=0, help="Randomised trials per scenario besides the nominal one."),
    max_duration: float = typer.Option(float("inf"), help="Cut every scenario to at most this many seconds."),
    seed: int = typer.Option(0, help="Seed of the trials' randomisation and the controllers."),
    value: bool = typer.Option(False, "--value", help="The deep MPC with the checkpoint's V_hat (vhat.ckpt beside it), at its training horizon."),
    sweep: str = typer.Option(None, help="Also the disturbance-magnitude sweep over these factors, e.g. 1,2,4,8,16."),
    video: str = typer.Option(None, help="Render this scenario's nominal episode (the last controller) to an MP4."),
    out: Path = typer.Option(Path("runs/evaluate"), "--out", "-o", help="Run directory for metrics, figures, report.md."),
) -> None:
    """Online adaptation on the CPU over the scenarios against the baselines: metrics, Fig. 2, report."""
    if video is not None:
        from warp_dmpc.jobs.video import ensure_gl

        ensure_gl()  # before mujoco's first import
    _quiet_warp()
    from warp_dmpc.jobs.evaluate import EvaluateConfig, disturbance_sweep, evaluate as run

    cfg = EvaluateConfig(robot=robot, scenarios=scenarios, controllers=controllers, trials=trials,
                         max_duration=max_duration, seed=seed, value=value)
    factors = None
    if sweep is not None:
        try:
            factors = tuple(float(f) for f in sweep.split(",") if f.strip())
        except ValueError:
            raise DmpcError(f"--sweep: expected comma-separated numbers, got {sweep!r}") from None
        if not factors or min(factors) <= 0:
            raise DmpcError(f"--sweep: expected positive factors, got {sweep!r}")
    result = run(cfg, out, checkpoint, on_done=lambda s, t, c: console.print(f"scenario {s} trial {t}: {c} done"),
                 video=video)
    console.print((out / "report.md").read_text())
    for path in result["videos"]:
        console.print(f"video {path}")
    if factors:
        disturbance_sweep(cfg, out, factors, checkpoint,
                          on_done=lambda s, c, f: console.print(f"sweep: scenario {s}, {c} at {f:g}x done"))
        console.print((out / "sweep.md").read_text())
    slowest = min(r["real_time_factor"] for r in result["rows"])
    console.print(f"run directory {out}; slowest episode ran {slowest:.2f}x real time")


@experiment_app.command("value")
@handle_errors
def experiment_value(
    robot: str = typer.Option("planar2", help="Robot."),
    scenario: str = typer.Option("a", help="Built-in scenario whose reference the episodes follow."),
    rounds: int = typer.Option(4, min=1, help="Algorithm 1 rounds (collect, fit, evaluate, online episodes)."),
    fit_steps: int = typer.Option(200, min=1, help="Adam steps per round."),
    out: Path = typer.Option(Path("runs/value"), help="Folder for value_ablations.json/.md/.png."),
) -> None:
    """Value-function ablations: horizon with and without V_hat, terminal vs running, dense vs sparse, Sobolev."""
    _quiet_warp()
    from warp_dmpc.jobs.experiments import value_ablations

    value_ablations(robot, scenario, out, rounds, fit_steps, on_done=lambda v: console.print(f"{v} done"))
    console.print((out / "value_ablations.md").read_text())


@app.command()
@handle_errors
def constants(
    dataset: str = typer.Argument(..., help="A dataset (directory, .zarr.zip or URL) of the robot."),
    out: Path = typer.Option(Path("runs/constants.json"), "--out", "-o", help="JSON file to write."),
    robot: str = typer.Option(None, help="Shipped robot name or MJCF path [default: the dataset's]."),
    dt_mpc: float = typer.Option(0.01, help="The MPC's stage, s."),
    horizon: int = typer.Option(30, min=1, help="Stages N."),
    holdout: float = typer.Option(0.25, help="Share of the episodes held out for w_bar."),
    quantile: float = typer.Option(1.0, help="w_bar is this quantile of the held-out one-stage errors (1: the max)."),
    tighten_torque: bool = typer.Option(True, help="Tighten the torque limits too (else the actuators saturate)."),
) -> None:
    """Estimate the robust MPC's rho, w_bar, c_j and alpha from a dataset (nominal model)."""
    _quiet_warp()
    from warp_dmpc.control.adaptive import DynamicInversionConfig
    from warp_dmpc.planning.constants import constants_from_dataset
    from warp_dmpc.datasets import open_dataset
    from warp_dmpc.dynamics.arm import ArmDynamics
    from warp_dmpc.robots import RobotModel

    with open_dataset(dataset) as ds:
        model = RobotModel.from_mjcf(robot or ds.attrs.get("robot", ""))
        inner = DynamicInversionConfig()
        result = constants_from_dataset(ds, ArmDynamics(model), inner.lam, inner.gamma, dt_mpc, horizon,
                                        holdout=holdout, quantile=quantile, tighten_torque=tighten_torque)
    path = result.save(out)
    table = Table(title=f"Robust MPC constants, {model.name}, dt_mpc = {dt_mpc} s, N = {horizon}")
    for h in ("constant", "value", "from"):
        table.add_column(h)
    proc = result.procedure
    table.add_row("rho", f"{result.rho:.4f}", f"worst contraction over {proc['rho']['samples']} perturbed states")
    table.add_row("w_bar", f"{result.w_bar:.4g}", f"quantile {quantile} of {proc['stages_held_out']} held-out stages")
    table.add_row("alpha", f"{result.alpha:.4g}", proc["alpha"]["limiting"])
    table.add_row("c_q", ", ".join(f"{c:.3g}" for c in result.c_q), "position limits' Lipschitz constant in P")
    table.add_row("c_qd", ", ".join(f"{c:.3g}" for c in result.c_qd), "speed limits'")
    table.add_row("c_tau", ", ".join(f"{c:.3g}" for c in result.c_tau), "torque limits' under the inner loop")
    console.print(table)
    console.print(f"written to {path}")


@experiment_app.command("full-mode")
@handle_errors
def experiment_full_mode(
    robots: str = typer.Option("planar2,ur5e", help="Robots, comma-separated."),
    scenario: str = typer.Option("a", help="Built-in scenario."),
    out: Path = typer.Option(Path("runs/full_mode"), help="Folder for full_mode.json and full_mode.md."),
) -> None:
    """The model-free ("full") mode of f_hat against the residual mode and no adaptation."""
    _quiet_warp()
    from warp_dmpc.jobs.experiments import full_mode

    full_mode(tuple(r.strip() for r in robots.split(",") if r.strip()), scenario, out)
    console.print((out / "full_mode.md").read_text())


@bench_app.command("control")
@handle_errors
def bench_control_cmd(
    robot: str = typer.Option("ur5e", help="Robot to control."),
    steps: int = typer.Option(6000, min=100, help="Control steps of scenario a to time (its force starts at 2 s)."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """p50 and p99 latency of the adaptive control step on one core, vs the same step in plain torch."""
    _quiet_warp()
    from warp_dmpc.jobs.bench import bench_control

    rows = bench_control(robot, steps)
    table = Table(title=f"Adaptive dynamic inversion step, {robot}, scenario a, one core")
    for h in ("network pass", "steps", "p50 us", "p99 us", "max us", "p99 / torch", "update steps",
              "p50 us (updates)", "p99 us (updates)"):
        table.add_column(h, justify="right")
    for r in rows:
        label = "numpy on torch's weights" if r["learning"] == "numpy" else "torch autograd (baseline)"
        table.add_row(label, str(r["steps"]), f"{r['p50_us']:.0f}", f"{r['p99_us']:.0f}", f"{r['max_us']:.0f}",
                      f"{r['p99_vs_torch']:.2f}x", f"{r['update_fraction']:.0%}", f"{r['update_p50_us']:.0f}",
                      f"{r['update_p99_us']:.0f}")
    console.print(table)
    if json_path is not None:
        write_json(json_path, {"benchmark": "control", "robot": robot, "rows": rows})


@bench_app.command("train")
@handle_errors
def bench_train_cmd(
    n: int = typer.Option(6, min=1, help="Joints of the synthetic arm."),
    batch_size: int = typer.Option(256, min=1, help="Samples per batch."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """Training throughput on this machine: f_hat (Adam, sign law) and V_hat (with and without the Sobolev term)."""
    from warp_dmpc.learn.train import bench_train
    from warp_dmpc.learn.value import bench_value_fit

    rows = [bench_train(n=n, batch_size=batch_size, law=law, threads=1) for law in ("adam", "sign")]
    rows += [bench_value_fit(n=n, batch_size=batch_size, sobolev_weight=w) for w in (1.0, 0.0)]
    table = Table(title=f"Training throughput, {n} joints, batch {batch_size}, one torch thread")
    for h in ("network", "update", "samples / s"):
        table.add_column(h, justify="right")
    for r in rows:
        if r["stage"] == "fhat":
            table.add_row("f_hat (4 x 64)", r["law"], f"{r['transitions_per_s']:,.0f}")
        else:
            table.add_row("V_hat (3 x 64)", "Adam + Sobolev" if r["sobolev_weight"] else "Adam, values only",
                          f"{r['samples_per_s']:,.0f}")
    console.print(table)
    if json_path is not None:
        write_json(json_path, {"benchmark": "train", "rows": rows})


@bench_app.command("mpc")
@handle_errors
def bench_mpc_cmd(
    robot: str = typer.Option("ur5e", help="Robot to plan for."),
    horizon: int = typer.Option(30, min=1, help="Stages N."),
    iterations: int = typer.Option(10, min=1, help="Gradient steps per replan."),
    replans: int = typer.Option(1000, min=10, help="Replans to time (p99 needs many: the machine adds outliers)."),
    json_path: Path = typer.Option(None, "--json", help="Also write the figures as JSON to this file."),
) -> None:
    """Replan latency of the gradient MPC with a learned f_hat, by phase, next to MPPI at the same budget."""
    _quiet_warp()
    from warp_dmpc.jobs.bench import bench_mpc

    result = bench_mpc(robot, horizon, iterations, replans)
    table = Table(title=f"MPC replan, {robot}, N = {horizon}, dt_mpc = {result['dt_mpc']} s, one core")
    phases = ("expand", "rollout", "cost", "adjoint", "update")
    for h in ("planner", "p50 ms", "p99 ms", "max ms", *[f"{p} ms" for p in phases]):
        table.add_column(h, justify="right")
    for r in result["rows"]:
        ph = r["phases_ms"]
        table.add_row(r["planner"], f"{r['p50_ms']:.2f}", f"{r['p99_ms']:.2f}", f"{r['max_ms']:.2f}",
                      *[f"{ph[p]:.2f}" if p in ph else "" for p in phases])
    console.print(table)
    passes = Table(title=f"Rollout forward + backward, N = {horizon}, one sample")
    for h in ("implementation", "us", "vs torch bridge"):
        passes.add_column(h, justify="right")
    for p in result["rollout_passes"]:
        passes.add_row(p["rollout"], f"{p['forward_backward_us']:.0f}", f"{p['speedup_vs_torch_bridge']:.1f}x")
    console.print(passes)
    if json_path is not None:
        write_json(json_path, {"benchmark": "mpc", **result})


@app.command()
@handle_errors
def generate(
    out: Path = typer.Option(Path("runs/data/dataset.zarr"), "--out", "-o", help="Dataset directory to write."),
    robot: str = typer.Option(None, help="Shipped robot name or MJCF path [default: ur5e]."),
    scenarios: str = typer.Option(None, help="Built-in scenarios 'a,b,...' or a scenario TOML file [default: a,b,c,d,e,f]."),
    episodes: int = typer.Option(None, help="Episodes per scenario [default: 4]."),
    seed: int = typer.Option(None, help="Seed of every random choice [default: 0]."),
    max_duration: float = typer.Option(None, help="Cut every scenario to at most this many seconds."),
    controller: str = typer.Option(None, help="Behaviour controller: computed-torque, adaptive, or cascade (robust MPC + adaptive inversion) [default: computed-torque]."),
    exploration: float = typer.Option(None, help="Exploration noise of computed torque, fraction of the torque limit [default: 0.02]."),
    config: Path = typer.Option(None, help="A generate config TOML; the options above override it."),
    workers: int = typer.Option(1, min=1, help="Processes running episodes."),
    ray_address: str = typer.Option(None, help="Run the episodes on this Ray cluster ('local' starts one)."),
    resume: bool = typer.Option(False, help="Continue an interrupted run of the same config."),
    overwrite: bool = typer.Option(False, help="Replace an existing dataset."),
) -> None:
    """Run seeded disturbed episodes of the scenarios and write them to a zarr dataset."""
    _quiet_warp()
    from dataclasses import replace

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from warp_dmpc.core.config import from_dict, load_toml
    from warp_dmpc.jobs.generate import GenerateConfig, generate as run

    cfg = from_dict(GenerateConfig, load_toml(config), str(config)) if config else GenerateConfig()
    overrides = {"robot": robot, "scenarios": scenarios, "episodes": episodes, "seed": seed, "max_duration": max_duration}
    cfg = replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    from warp_dmpc.control.adaptive import DynamicInversionConfig
    from warp_dmpc.control.cascade import CascadeConfig
    from warp_dmpc.control.computed_torque import ComputedTorqueConfig

    if controller is not None:
        choices = {"computed-torque": ComputedTorqueConfig(exploration=0.02), "adaptive": DynamicInversionConfig(),
                   "cascade": CascadeConfig()}
        if controller not in choices:
            raise DmpcError(f"unknown controller {controller!r}: expected one of {', '.join(choices)}")
        cfg = replace(cfg, controller=choices[controller])
    if exploration is not None:
        if not isinstance(cfg.controller, ComputedTorqueConfig):
            raise DmpcError("--exploration applies to the computed-torque controller only")
        cfg = replace(cfg, controller=replace(cfg.controller, exploration=exploration))
    if resume and overwrite:
        raise DmpcError("--resume and --overwrite exclude each other")
    columns = [TextColumn("episodes"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
               TimeElapsedColumn()]
    import time

    done = {"n": 0, "total": 0, "ran": 0, "start": time.perf_counter()}
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task("generate", total=None, rate="")

        def on_start(total: int, pending: int) -> None:
            done.update(total=total, n=total - pending, start=time.perf_counter())
            progress.update(task, total=total, completed=done["n"])

        def on_done(index: int) -> None:
            done["n"] += 1
            done["ran"] += 1
            rate = done["ran"] / max(time.perf_counter() - done["start"], 1e-9)
            progress.update(task, completed=done["n"], rate=f"{rate:.2f} episodes/s")
            if stop["requested"] and done["n"] < done["total"]:
                raise KeyboardInterrupt  # here, between episodes: everything written is whole

        # Ctrl-C stops between episodes: a KeyboardInterrupt raised inside the store's I/O can be
        # swallowed there (the run then goes on to the end); a second Ctrl-C stops at once.
        import signal

        stop = {"requested": False}

        def request_stop(signum, frame) -> None:
            if stop["requested"]:
                raise KeyboardInterrupt
            stop["requested"] = True

        previous = signal.signal(signal.SIGINT, request_stop)
        try:
            summary = run(cfg, out, workers=workers, resume=resume, overwrite=overwrite, ray_address=ray_address,
                          on_start=on_start, on_done=on_done)
        except KeyboardInterrupt:
            progress.stop()
            typer.echo(f"interrupted after {done['n']} of {done['total']} episodes; rerun the same command with --resume",
                       err=True)
            raise typer.Exit(130) from None
        finally:
            signal.signal(signal.SIGINT, previous)
    console.print(
        f"{out}: {summary['episodes']} episodes ({summary['ran']} run now) in {summary['seconds']:.1f} s, "
        f"{summary['episodes_per_s']:.2f} episodes/s, {summary['steps_per_s']:,.0f} steps/s"
    )
    for index, reason in summary["failed"].items():
        typer.echo(f"error: episode {index} failed: {reason}", err=True)
    if summary["failed"]:
        raise typer.Exit(1)


@dataset_app.command("info")
@handle_errors
def dataset_info(
    url: str = typer.Argument(..., help="Dataset directory, .zarr.zip file or URL."),
    json_path: Path = typer.Option(None, "--json", help="Also write the info as JSON to this file."),
) -> None:
    """Schema, robot, episodes per scenario and sizes."""
    from warp_dmpc.datasets import open_dataset

    with open_dataset(url) as ds:
        info = ds.info()
    table = Table(title=f"{url}")
    table.add_column("key")
    table.add_column("value", overflow="fold")
    for key, value in info.items():
        table.add_row(key, json.dumps(value, default=str) if isinstance(value, (dict, list)) else str(value))
    console.print(table)
    if json_path is not None:
        write_json(json_path, info)


@dataset_app.command("validate")
@handle_errors
def dataset_validate(url: str = typer.Argument(..., help="Dataset directory, .zarr.zip file or URL.")) -> None:
    """Check schema version, shapes, episode ends, finiteness and the MJCF hash; exit 1 on a problem."""
    from warp_dmpc.datasets import open_dataset

    with open_dataset(url) as ds:
        problems = ds.validate()
    if problems:
        for problem in problems:
            typer.echo(f"error: {problem}", err=True)
        raise typer.Exit(1)
    console.print(f"{url}: valid")


@dataset_app.command("pack")
@handle_errors
def dataset_pack(
    directory: Path = typer.Argument(..., help="A complete dataset directory."),
    out: Path = typer.Argument(..., help="The .zarr.zip file to write."),
    overwrite: bool = typer.Option(False, help="Replace an existing file."),
) -> None:
    """Pack a dataset directory into one .zarr.zip file to share."""
    from warp_dmpc.datasets import pack

    pack(directory, out, overwrite=overwrite)
    console.print(f"{out}: {out.stat().st_size:,} bytes")


def main() -> None:
    """The console script: like `app()`, but a usage error (a bad option value, an unknown
    command) is one line on stderr and exit code 2, not a box."""
    # typer ships its own copy of click; its usage errors live here.
    from typer._click.exceptions import ClickException, NoArgsIsHelpError

    try:
        code = app(standalone_mode=False)  # returns the code of a typer.Exit
    except typer.Exit as exc:
        code = exc.exit_code
    except NoArgsIsHelpError as exc:
        exc.show()
        code = 0
    except ClickException as exc:
        typer.echo(f"error: {exc.format_message()}", err=True)
        code = exc.exit_code
    except (typer.Abort, KeyboardInterrupt):
        typer.echo("interrupted", err=True)
        code = 130
    sys.exit(code if isinstance(code, int) else 0)
