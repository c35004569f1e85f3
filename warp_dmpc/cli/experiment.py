"""`dmpc experiment ...`: the experiments behind the claims, each writing tables and figures to --out."""

from __future__ import annotations

from pathlib import Path

import typer

from warp_dmpc.cli.app import Flange, PackagePath, console, experiment_app, handle_errors, load_robot, quiet_warp
from warp_dmpc.core.errors import DmpcError


@experiment_app.command("adaptive")
@handle_errors
def experiment_adaptive(
    robot: str = typer.Option("ur5e", help="Robot: a shipped name, an MJCF or a URDF."),
    flange: Flange = None,
    package_path: PackagePath = None,
    scenarios: str = typer.Option("a,b,c,d,e,f", help="Built-in scenarios or a scenario TOML file."),
    law: str = typer.Option("sign", help="Update law: sign, gradient or adam."),
    rate: float = typer.Option(None, help="Update rate eta [default: 1e-3, tuned for the sign law; the plain gradient needs about 100]."),
    out: Path = typer.Option(Path("runs/adaptive"), help="Folder for results.json, results.md, tracking_error.png."),
) -> None:
    """Adaptive dynamic inversion vs the same controller without adaptation, on the scenarios."""
    quiet_warp()
    from dataclasses import replace

    from warp_dmpc.control.adaptive import DynamicInversionConfig
    from warp_dmpc.jobs.experiments import adaptive_vs_nominal
    from warp_dmpc.nets.update_laws import UpdateLawConfig

    update = UpdateLawConfig(law=law) if rate is None else UpdateLawConfig(law=law, rate=rate)
    config = replace(DynamicInversionConfig(), update=update)
    config.validate()
    adaptive_vs_nominal(load_robot(robot, flange, package_path), scenarios, out, config, on_done=lambda s, c: console.print(f"scenario {s}: {c} done"))
    console.print((out / "results.md").read_text())
    console.print(f"figures and tables in {out}")


@experiment_app.command("gradients")
@handle_errors
def experiment_gradients(
    robot: str = typer.Option("ur5e", help="Robot: a shipped name, an MJCF or a URDF."),
    flange: Flange = None,
    package_path: PackagePath = None,
    scenario: str = typer.Option("a", help="Built-in scenario."),
    hidden_layers: int = typer.Option(6, min=1, help="Hidden layers of f_hat."),
    width: int = typer.Option(32, min=1, help="Neurons per hidden layer."),
    duration: float = typer.Option(4.0, help="Seconds."),
    out: Path = typer.Option(Path("runs/gradients"), help="Folder for gradients.json, gradients.md, gradient_flow.png."),
) -> None:
    """Per-layer gradient norms of a deep f_hat: the plain gradient law at several rates vs the sign law."""
    quiet_warp()
    from warp_dmpc.jobs.experiments import gradient_flow

    if not duration > 0:
        raise DmpcError(f"duration: must be positive, got {duration}")
    gradient_flow(load_robot(robot, flange, package_path), scenario, hidden_layers, width, out, duration)
    console.print((out / "gradients.md").read_text())


@experiment_app.command("mpc")
@handle_errors
def experiment_mpc(
    robot: str = typer.Option("ur5e", help="Robot: a shipped name, an MJCF or a URDF."),
    flange: Flange = None,
    package_path: PackagePath = None,
    scenarios: str = typer.Option("a,b,c,d,e,f", help="Built-in scenarios or a scenario TOML file."),
    max_duration: float = typer.Option(float("inf"), help="Cut every scenario to at most this many seconds."),
    out: Path = typer.Option(Path("runs/mpc"), help="Folder for mpc.json, mpc.md, tracking_error.png."),
) -> None:
    """The cascade (robust MPC + adaptive inversion) vs its Adam-planner twin, the MPC alone, MPPI and more."""
    quiet_warp()
    from warp_dmpc.jobs.experiments import mpc_comparison

    if not max_duration > 0:
        raise DmpcError(f"max-duration: must be positive, got {max_duration}")
    mpc_comparison(load_robot(robot, flange, package_path), scenarios, out, max_duration=max_duration,
                   on_done=lambda s, c: console.print(f"scenario {s}: {c} done"))
    console.print((out / "mpc.md").read_text())
    console.print(f"figures and tables in {out}")


@experiment_app.command("value")
@handle_errors
def experiment_value(
    robot: str = typer.Option("planar2", help="Robot: a shipped name, an MJCF or a URDF."),
    flange: Flange = None,
    package_path: PackagePath = None,
    scenario: str = typer.Option("a", help="Built-in scenario whose reference the episodes follow."),
    rounds: int = typer.Option(4, min=1, help="Algorithm 1 rounds (collect, fit, evaluate, online episodes)."),
    fit_steps: int = typer.Option(200, min=1, help="Adam steps per round."),
    out: Path = typer.Option(Path("runs/value"), help="Folder for value_ablations.json/.md/.png."),
) -> None:
    """Value-function ablations: horizon with and without V_hat, terminal vs running, dense vs sparse, Sobolev."""
    quiet_warp()
    from warp_dmpc.jobs.experiments import value_ablations

    value_ablations(load_robot(robot, flange, package_path), scenario, out, rounds, fit_steps, on_done=lambda v: console.print(f"{v} done"))
    console.print((out / "value_ablations.md").read_text())


@experiment_app.command("full-mode")
@handle_errors
def experiment_full_mode(
    robots: str = typer.Option("planar2,ur5e", help="Robots, comma-separated."),
    scenario: str = typer.Option("a", help="Built-in scenario."),
    out: Path = typer.Option(Path("runs/full_mode"), help="Folder for full_mode.json and full_mode.md."),
) -> None:
    """The model-free ("full") mode of f_hat against the residual mode and no adaptation."""
    quiet_warp()
    from warp_dmpc.jobs.experiments import full_mode

    full_mode(tuple(r.strip() for r in robots.split(",") if r.strip()), scenario, out)
    console.print((out / "full_mode.md").read_text())
