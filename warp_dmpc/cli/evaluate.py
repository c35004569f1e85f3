"""`dmpc evaluate`: the deep MPC and its baselines online over the scenarios."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import typer

from warp_dmpc.cli.app import Flange, PackagePath, app, console, handle_errors, quiet_warp
from warp_dmpc.core.errors import DmpcError


@app.command()
@handle_errors
def evaluate(
    checkpoint: Path = typer.Option(None, help="An f_hat checkpoint (dmpc train's fhat.ckpt) to start from [default: learn from zero]."),
    scenarios: str = typer.Option(None, help="Built-in scenarios or a scenario TOML file [default: a,b,c,d,e,f]."),
    robot: str = typer.Option(None, help="Shipped robot name, MJCF or URDF path [default: ur5e]."),
    flange: Flange = None,
    package_path: PackagePath = None,
    controllers: str = typer.Option(None, help="Controllers to compare [default: computed-torque,adaptive,mpc,gradient-law,mppi,deep-mpc], or names of --config's [controller.NAME] tables."),
    trials: int = typer.Option(None, min=0, help="Randomised trials per scenario besides the nominal one [default: 0]."),
    max_duration: float = typer.Option(None, help="Cut every scenario to at most this many seconds."),
    seed: int = typer.Option(None, help="Seed of the trials' randomisation and the controllers [default: 0]."),
    value: bool = typer.Option(None, "--value/--no-value", help="With --checkpoint and a V_hat beside it (vhat.ckpt): the deep MPC with it at its training horizon, and the same planner without it as a row [default: on]."),
    constants: bool = typer.Option(None, "--constants/--no-constants", help="With --checkpoint: the cascades plan in the tube (rho, w_bar) dmpc train stored in it, and the deep MPC without it is a row [default: on]."),
    config: Path = typer.Option(None, help="An evaluate config TOML: top-level keys as the options above (which override it); [controller.NAME] tables set any controller's parameters."),
    sweep: str = typer.Option(None, help="Also the disturbance-magnitude sweep over these factors, e.g. 1,2,4,8,16."),
    video: str = typer.Option(None, help="Render this scenario's nominal episode (the last controller) to an MP4."),
    out: Path = typer.Option(Path("runs/evaluate"), "--out", "-o", help="Run directory for metrics, figures, report.md."),
    workers: int = typer.Option(1, min=1, help="Processes running the episodes (the same rows for any number; the timings share the machine)."),
    ray_address: str = typer.Option(None, help="Run the episodes on this Ray cluster ('local' starts one): the same rows."),
    period: float = typer.Option(None, help="The control period in seconds, a multiple of the plant step [default: the plant step]."),
    realtime: bool = typer.Option(None, "--realtime/--simulated-time", help="The closed loop on the wall clock, each planner in a process of its own; the report adds the deadlines [default: simulated time]."),
    sensor_latency: float = typer.Option(None, help="With --realtime: the measurement's age in seconds (whole plant steps)."),
    actuator_latency: float = typer.Option(None, help="With --realtime: seconds from a torque's return to the motors (whole plant steps)."),
    jitter: float = typer.Option(None, help="With --realtime: each period's wake-up late by up to this many seconds."),
    servo_delay: float = typer.Option(None, help="With --realtime: the actuators' first-order time constant in seconds."),
    stall: str = typer.Option(None, help="With --realtime: a planner stall AT:SECONDS, e.g. 3:0.2 (200 ms from t = 3 s)."),
) -> None:
    """Online adaptation on the CPU over the scenarios against the baselines: metrics, Fig. 2, report."""
    if video is not None:
        from warp_dmpc.jobs.video import ensure_gl

        ensure_gl()  # before mujoco's first import
    quiet_warp()
    from warp_dmpc.core.config import from_dict, load_toml
    from warp_dmpc.jobs.evaluate import EvaluateConfig, disturbance_sweep
    from warp_dmpc.jobs.evaluate import evaluate as run
    from warp_dmpc.learn.train import VALUE_CHECKPOINT

    if value and checkpoint is None:
        raise DmpcError("--value: the deep MPC's V_hat comes from a checkpoint: give --checkpoint")
    if value and not (checkpoint.parent / VALUE_CHECKPOINT).exists():
        raise DmpcError(f"--value: no V_hat beside the checkpoint: {checkpoint.parent / VALUE_CHECKPOINT} not found "
                        "(dmpc train --value-rounds)")
    cfg = from_dict(EvaluateConfig, load_toml(config), str(config)) if config else EvaluateConfig()
    overrides = {"robot": robot, "flange": flange, "package_path": package_path, "scenarios": scenarios, "controllers": controllers, "trials": trials,
                 "max_duration": max_duration, "seed": seed, "value": value, "constants": constants}
    cfg = replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    timing = {"sensor_latency": sensor_latency, "actuator_latency": actuator_latency, "jitter": jitter,
              "servo_delay": servo_delay, **_stall(stall)}
    cfg = replace(cfg, period=cfg.period if period is None else period,
                  realtime=cfg.realtime if realtime is None else realtime,
                  timing=replace(cfg.timing, **{k: v for k, v in timing.items() if v is not None}))
    factors = None
    if sweep is not None:
        try:
            factors = tuple(float(f) for f in sweep.split(",") if f.strip())
        except ValueError:
            raise DmpcError(f"--sweep: expected comma-separated numbers, got {sweep!r}") from None
        if not factors or not all(math.isfinite(f) and f > 0 for f in factors):
            raise DmpcError(f"--sweep: expected positive finite factors, got {sweep!r}")
        if cfg.realtime:
            raise DmpcError("--sweep runs in simulated time: run it without --realtime")
    result = run(cfg, out, checkpoint, on_done=lambda s, t, c: console.print(f"scenario {s} trial {t}: {c} done"),
                 video=video, workers=workers, ray_address=ray_address)
    console.print((out / "report.md").read_text())
    for path in result["videos"]:
        console.print(f"video {path}")
    if factors:
        disturbance_sweep(cfg, out, factors, checkpoint,
                          on_done=lambda s, c, f: console.print(f"sweep: scenario {s}, {c} at {f:g}x done"))
        console.print((out / "sweep.md").read_text())
    slowest = min(r["real_time_factor"] for r in result["rows"])
    console.print(f"run directory {out}; slowest episode ran {slowest:.2f}x real time")


def _stall(text: str | None) -> dict:
    """--stall AT:SECONDS as the timing's stall_at and stall."""
    if text is None:
        return {}
    try:
        at, seconds = (float(v) for v in text.split(":"))
    except ValueError:
        raise DmpcError(f"--stall: expected AT:SECONDS (e.g. 3:0.2), got {text!r}") from None
    return {"stall_at": at, "stall": seconds}


@app.command()
@handle_errors
def tune(
    robot: str = typer.Option("ur5e", help="Shipped robot name, MJCF or URDF path."),
    flange: Flange = None,
    package_path: PackagePath = None,
    scenarios: str = typer.Option("a,b,c,d,e,f", help="Built-in scenarios or a scenario TOML file."),
    controller: str = typer.Option("deep-mpc", help="The preset whose gains are tuned (deep-mpc, adaptive, ...)."),
    budget: int = typer.Option(30, min=1, help="Trials of the search."),
    episodes: int = typer.Option(1, min=1, help="Randomised episodes per scenario in each trial (as many held out)."),
    max_duration: float = typer.Option(6.0, help="Cut every scenario to at most this many seconds."),
    seed: int = typer.Option(0, min=0, help="Seed of the search and of its episodes."),
    workers: int = typer.Option(1, min=1, help="Processes running each trial's episodes."),
    ray_address: str = typer.Option(None, help="Run the episodes on this Ray cluster ('local' starts one)."),
    resume: bool = typer.Option(False, help="Continue the interrupted search in --out."),
    overwrite: bool = typer.Option(False, help="Start the search in --out over."),
    out: Path = typer.Option(Path("runs/tune"), "--out", "-o", help="Folder for study.db, tuned.toml, tune.json, tune.md."),
) -> None:
    """Tune a controller's gains to an arm (Optuna's TPE on randomised episodes): tuned.toml for
    `dmpc evaluate --config`, and a before/after table on held-out episodes."""
    quiet_warp()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from warp_dmpc.jobs.tune import TuneConfig
    from warp_dmpc.jobs.tune import tune as run

    if resume and overwrite:
        raise DmpcError("--resume and --overwrite exclude each other")
    cfg = TuneConfig(robot=robot, flange=flange or "", package_path=package_path or "", scenarios=scenarios,
                     controller=controller, budget=budget, episodes=episodes, max_duration=max_duration, seed=seed)
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[best]}"),
               TimeElapsedColumn()]
    with Progress(*columns, console=console, transient=False) as progress:
        search = progress.add_task("trials", total=budget, best="")
        held = progress.add_task("held-out episodes", total=None, best="", visible=False)

        def on_trial(done, total, best):
            progress.update(search, completed=done, best=f"best {best:.3f} (mean log10 mm)")

        def on_episode(done, total):
            progress.update(held, completed=done, total=total, visible=True)

        run(cfg, out, workers=workers, resume=resume, overwrite=overwrite, on_trial=on_trial, on_episode=on_episode,
            ray_address=ray_address)
    console.print((out / "tune.md").read_text())
    console.print(f"tuned gains: dmpc evaluate --config {out / 'tuned.toml'}")
