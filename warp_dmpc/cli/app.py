"""The typer app, its command groups and what every command shares: one-line errors (exit
code 2), quiet Warp, atomic JSON output. Commands live in one module per group beside this one."""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from warp_dmpc.core.atomic import atomic_write_text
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


FLANGE_HELP = ("The frame the controller tracks: a site or body of the MJCF (default: its site named flange), a link "
               "of the URDF (default: the child link of its last revolute joint).")
PACKAGE_PATH_HELP = (f"Folders holding a URDF's packages (package://NAME/...), separated by {os.pathsep!r}; "
                     "ROS_PACKAGE_PATH is searched after them.")


Flange = Annotated[Optional[str], typer.Option("--flange", help=FLANGE_HELP)]
PackagePath = Annotated[Optional[str], typer.Option("--package-path", help=PACKAGE_PATH_HELP)]


def print_robot_notes(robot) -> None:
    """What reading the robot's model changed or chose (a URDF's frozen joints, its home pose)."""
    for note in robot.notes:
        console.print(f"note: {note}")


def load_robot(robot: str, flange: str | None = None, package_path: str | None = None):
    """The robot a command names (shipped name, MJCF or URDF path), its reading's notes printed."""
    from warp_dmpc.robots import RobotModel

    model = RobotModel.from_mjcf(robot, flange=flange, package_path=package_path or "")
    print_robot_notes(model)
    return model


def quiet_warp() -> None:
    """Warp without its start-up chatter (core.warp_init)."""
    from warp_dmpc.core.warp_init import init_warp_quietly

    init_warp_quietly()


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
        atomic_write_text(path, json.dumps(payload, indent=2, default=float) + "\n")
    except OSError as exc:
        raise DmpcError(f"cannot write {path}: {exc.strerror or exc}") from None
