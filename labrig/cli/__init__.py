"""The ``labrig`` command: a thin shell over functions that the tests call directly.

Each sub-command lives in its own module and is registered here lazily, so
``labrig --help`` stays fast and ``import labrig`` imports no CLI.
"""

from __future__ import annotations

import importlib
import sys

import click

from labrig import __version__
from rigcore.errors import LabrigError

# name -> "module:attribute" of a click command; imported only when used or listed.
# Each sub-command module adds one line here.
COMMANDS: dict[str, str] = {
    "acquire": "labrig.cli.acquire:acquire",
    "calibrate": "labrig.cli.calibrate:calibrate",
    "check": "labrig.cli.check:check",
    "demo": "labrig.cli.demo:demo",
    "import": "labrig.cli.import_:import_",
    "process": "labrig.cli.process:process",
    "report": "labrig.cli.report:report",
    "devices": "labrig.cli.devices:devices",
    "doctor": "labrig.cli.doctor:doctor",
    "sim": "labrig.cli.sim:sim",
}


class LazyGroup(click.Group):
    """A click group whose sub-commands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(COMMANDS))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name in COMMANDS:
            module, attr = COMMANDS[name].split(":")
            return getattr(importlib.import_module(module), attr)
        return super().get_command(ctx, name)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="labrig")
def cli() -> None:
    """labrig: run the satellite relative-navigation test rig and evaluate pose initializers."""


def main(argv: list[str] | None = None) -> int:
    """Console entry point: LabrigError becomes a one-line message and exit status 2."""
    try:
        # without standalone mode click returns (not raises) a sub-command's ctx.exit(n) code
        rv = cli.main(args=argv, prog_name="labrig", standalone_mode=False)
    except click.exceptions.Exit as e:
        return int(e.exit_code or 0)
    except click.ClickException as e:
        e.show()
        return e.exit_code
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return 130
    except LabrigError as e:
        click.echo(f"labrig: error: {e}", err=True)
        return 2
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
