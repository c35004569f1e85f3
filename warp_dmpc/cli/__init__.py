"""The `dmpc` command line: only wiring; each command is a thin call into the library, in one
module per command group (robots, data, learn, evaluate, experiment, bench).

Errors the library raises on purpose (`DmpcError`) become one line on stderr and exit code 2.
Each command imports the library inside its function: `dmpc --help` and the one-line errors must
not wait for torch, Warp and MuJoCo to load.
"""

from __future__ import annotations

import sys

import typer

from warp_dmpc.cli.app import app

# isort: off
# Importing a group's module registers its commands, in the order `dmpc --help` lists them.
from warp_dmpc.cli import robots, data, learn, evaluate, experiment, bench  # noqa: F401
# isort: on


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
