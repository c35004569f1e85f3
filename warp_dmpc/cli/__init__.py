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

from ..errors import DmpcError

app = typer.Typer(
    help="Self-adaptive robust deep MPC for robot arms, on differentiable Warp dynamics.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks: each prints a table; --json FILE writes the same figures.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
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
    from ..robots import SHIPPED_ROBOTS, RobotModel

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
    seed: int = typer.Option(0, help="Seed of the random states."),
    json_path: Path = typer.Option(None, "--json", help="Also write the report as JSON to this file."),
) -> None:
    """Compare the Warp dynamics with MuJoCo; exit 1 when an error exceeds its tolerance."""
    _quiet_warp()
    from ..check import compare_with_mujoco
    from ..robots import RobotModel

    report = compare_with_mujoco(RobotModel.from_mjcf(robot), samples=samples, seed=seed)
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
    from ..bench import bench_dynamics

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


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
