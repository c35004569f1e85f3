"""`dmpc generate` and `dmpc dataset ...`: disturbed-trajectory datasets."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from warp_dmpc.cli.app import Flange, PackagePath, app, console, dataset_app, handle_errors, quiet_warp, write_json
from warp_dmpc.core.errors import DmpcError


@app.command()
@handle_errors
def generate(
    out: Path = typer.Option(Path("runs/data/dataset.zarr"), "--out", "-o", help="Dataset directory to write."),
    robot: str = typer.Option(None, help="Shipped robot name, MJCF or URDF path [default: ur5e]."),
    flange: Flange = None,
    package_path: PackagePath = None,
    scenarios: str = typer.Option(None, help="Built-in scenarios 'a,b,...' or a scenario TOML file [default: a,b,c,d,e,f]."),
    episodes: int = typer.Option(None, help="Episodes per scenario [default: 4]."),
    seed: int = typer.Option(None, help="Seed of every random choice [default: 0]."),
    max_duration: float = typer.Option(None, help="Cut every scenario to at most this many seconds."),
    controller: str = typer.Option(None, help="Behaviour controller: a name of `dmpc evaluate --controllers` (computed-torque, adaptive, deep-mpc, ...) or a kind (cascade) [default: computed-torque, exploring]."),
    exploration: float = typer.Option(None, help="Exploration noise of computed torque, fraction of the torque limit [default: 0.02]."),
    config: Path = typer.Option(None, help="A generate config TOML; the options above override it."),
    workers: int = typer.Option(1, min=1, help="Processes running episodes."),
    ray_address: str = typer.Option(None, help="Run the episodes on this Ray cluster ('local' starts one)."),
    resume: bool = typer.Option(False, help="Continue an interrupted run of the same config."),
    overwrite: bool = typer.Option(False, help="Replace an existing dataset (built beside it, swapped in when whole)."),
) -> None:
    """Run seeded disturbed episodes of the scenarios and write them to a zarr dataset."""
    quiet_warp()
    from dataclasses import replace

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from warp_dmpc.control.computed_torque import ComputedTorqueConfig
    from warp_dmpc.control.registry import preset
    from warp_dmpc.core.config import from_dict, load_toml
    from warp_dmpc.jobs.generate import EXPLORATION, GenerateConfig, episodes_written
    from warp_dmpc.jobs.generate import generate as run

    cfg = from_dict(GenerateConfig, load_toml(config), str(config)) if config else GenerateConfig()
    overrides = {"robot": robot, "flange": flange, "package_path": package_path, "scenarios": scenarios,
                 "episodes": episodes, "seed": seed, "max_duration": max_duration}
    cfg = replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    if controller is not None:
        chosen = preset(controller)
        if chosen.kind == ComputedTorqueConfig.kind:  # a behaviour controller explores unless told not to
            chosen = replace(chosen, exploration=EXPLORATION)
        cfg = replace(cfg, controller=chosen)
    if exploration is not None:
        if cfg.controller.kind != ComputedTorqueConfig.kind:
            raise DmpcError("--exploration applies to the computed-torque controller only")
        cfg = replace(cfg, controller=replace(cfg.controller, exploration=exploration))
    if resume and overwrite:
        raise DmpcError("--resume and --overwrite exclude each other")
    columns = [TextColumn("episodes"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
               TimeElapsedColumn()]
    import time

    done = {"n": 0, "total": 0, "ran": 0, "start": time.perf_counter()}
    progress = Progress(*columns, console=console, transient=False)  # shown once the run is planned and opened:
    task = progress.add_task("generate", total=None, rate="")  # a refused input prints no empty bar
    try:

        def on_start(total: int, pending: int) -> None:
            done.update(total=total, n=total - pending, start=time.perf_counter())
            progress.update(task, total=total, completed=done["n"])
            progress.start()
            done["shown"] = True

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
            if done.get("shown"):
                progress.stop()
            how = ("rerun it with --resume instead of --overwrite (the old dataset is kept until the new one is whole)"
                   if overwrite else "rerun the same command with --resume")
            written = episodes_written(Path(out))  # the store's count: workers may finish episodes unreported
            typer.echo(f"interrupted after {done['n'] if written is None else written} of {done['total']} episodes; "
                       f"{how}", err=True)
            raise typer.Exit(130) from None
        finally:
            signal.signal(signal.SIGINT, previous)
    finally:
        if done.get("shown"):
            progress.stop()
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
    """Check schema version, shapes, episode ends, finiteness, the MJCF hash and that the MJCF it carries
    is the robot its data are of; exit 1 on a problem."""
    quiet_warp()
    from warp_dmpc.datasets import open_dataset
    from warp_dmpc.robots import dataset_robot

    with open_dataset(url) as ds:
        problems = ds.validate()
        try:
            robot = dataset_robot(ds)
            if ds.fields.get("q") != (robot.n,):
                problems.append(f"robot {robot.name!r} (the MJCF it carries) has {robot.n} joints, its q "
                                f"{list(ds.fields.get('q', ()))} per step")
        except DmpcError as e:
            problems.append(f"its robot: {e}")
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
