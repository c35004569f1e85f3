"""`dmpc robots` and `dmpc check`: the shipped models, and a model's Warp dynamics against MuJoCo."""

from __future__ import annotations

import math
from pathlib import Path

import typer
from rich.table import Table

from warp_dmpc.cli.app import Flange, PackagePath, app, console, handle_errors, load_robot, quiet_warp, write_json


def _fmt_limit(values) -> str:
    return ",".join("inf" if math.isinf(v) else f"{v:g}" for v in values)


@app.command()
@handle_errors
def robots() -> None:
    """List the shipped robot models: joints, limits and file paths."""
    from warp_dmpc.robots import SHIPPED_ROBOTS, RobotModel

    table = Table(title="Shipped robots")
    for column in ("name", "joints", "moving mass kg", "rated payload kg", "torque limits N m", "speed limits rad/s",
                   "flange", "file"):
        table.add_column(column, overflow="fold")
    for name in SHIPPED_ROBOTS:
        r = RobotModel.from_mjcf(name)
        table.add_row(
            name,
            str(r.n),
            f"{r.total_mass:.2f}",
            f"{r.rated_payload:.3g}",
            _fmt_limit(r.torque_limit),
            _fmt_limit(r.velocity_limit),
            f"{r.flange_site} ({r.link_names[r.flange_link]})",
            str(r.mjcf_path),
        )
    console.print(table)


@app.command()
@handle_errors
def check(
    robot: str = typer.Argument(..., help="A shipped robot name or the path of a serial-arm MJCF or URDF file."),
    samples: int = typer.Option(200, min=1, help="Random states, torques and wrenches to compare."),
    seed: int = typer.Option(0, min=0, help="Seed of the random states."),
    flange: Flange = None,
    package_path: PackagePath = None,
    json_path: Path = typer.Option(None, "--json", help="Also write the report as JSON to this file."),
) -> None:
    """Compare the Warp dynamics with MuJoCo; exit 1 when an error exceeds its tolerance."""
    quiet_warp()
    from warp_dmpc.jobs.check import compare_with_mujoco
    model = load_robot(robot, flange, package_path)
    console.print(f"{model.name}: {model.n} joints, flange {model.flange_frame} (site {model.flange_site!r} on link "
                  f"{model.link_names[model.flange_link]})")
    report = compare_with_mujoco(model, samples=samples, seed=seed)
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
