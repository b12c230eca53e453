"""The ``labrig`` command: a thin shell over functions that the tests call directly.

Each sub-command lives in its own module and is registered here lazily, so
``labrig --help`` stays fast and ``import labrig`` imports no CLI.
"""

from __future__ import annotations

import importlib
import logging
import sys
import warnings
from pathlib import Path

import click

from labrig import __version__
from labrig.cli._logging import PACKAGES, configure, reset
from rigcore.errors import ConfigError, DeviceError, LabrigError

# name -> "module:attribute" of a click command; imported only when used or listed.
# Measured (2 loaded cores, best of 5): `import labrig.cli` 0.6 s, every command module
# 1.2 s (what `labrig --help` pays); with their runners imported too, 11 s. So the runners
# (and sessions, drivers, calibration) are imported inside the commands.
# Each sub-command module adds one line here.
COMMANDS: dict[str, str] = {
    "acquire": "labrig.cli.acquire:acquire",
    "calibrate": "labrig.cli.calibrate:calibrate",
    "check": "labrig.cli.check:check",
    "config": "labrig.cli.config:config",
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


#: exit statuses, the same in every command (README "Exit status")
EXIT_OK = 0
EXIT_INVALID = 1  # invalid data (a session, a calibration, a data set), or frames that failed
EXIT_USAGE = 2  # a usage or configuration error
EXIT_DEVICE = 3  # a device error (fault, timeout, protocol, not found, failed pre-flight)
EXIT_INTERRUPTED = 130  # interrupted (Ctrl-C, SIGTERM)

EXIT_TEXT = """\b
Exit status (every command):
  0    success
  1    invalid data (a session, a calibration, a data set) or frames that failed
  2    usage or configuration error
  3    device error (fault, timeout, no answer, failed pre-flight)
  130  interrupted (Ctrl-C, SIGTERM)"""


def exit_status(e: BaseException) -> int:
    """The exit status of a LabrigError (see :data:`EXIT_TEXT`)."""
    if isinstance(e, ConfigError):
        return EXIT_USAGE
    if isinstance(e, DeviceError):
        return EXIT_DEVICE
    return EXIT_INVALID


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]},
             epilog=EXIT_TEXT)
@click.version_option(__version__, prog_name="labrig")
@click.option("-v", "--verbose", count=True,
              help="More messages on standard error: -v progress (INFO), -vv the devices' "
                   "conversations (DEBUG).")
@click.option("--log-file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also append every message, DEBUG included, to this file.")
def cli(verbose: int, log_file: Path | None) -> None:
    """labrig: run the satellite relative-navigation test rig and evaluate pose initializers.

    Acquisition and processing runs also write their log into the session folder
    (SESSION/logs/).
    """
    configure(verbose, log_file)


def _unexpected(e: Exception) -> int:
    """The last resort: one line for an exception no command turned into a LabrigError.

    The traceback goes to the DEBUG log only (``-vv`` on the console, ``--log-file``), and to
    the run's log in the session folder when the error ended a run; the line says where.
    """
    logging.getLogger("labrig.cli").debug("unexpected error", exc_info=True)
    where: Path | None = None
    try:
        # imported here: labrig.runlog imports sessions (pandas), which `labrig --help` avoids
        from labrig.runlog import failed_run_log

        where = failed_run_log(e)
    except Exception:  # noqa: BLE001 - the last resort must not fail itself
        where = None
    hint = (f"details in the log {where}" if where is not None else
            "details in the log: rerun with 'labrig -vv ...' or 'labrig --log-file PATH ...'")
    message = str(e).strip() or "(no message)"
    click.echo(f"labrig: error: {type(e).__name__}: {message} ({hint})", err=True)
    return EXIT_INVALID


def _warnings_to_log(seen: set[str]):  # noqa: ANN202 - a warnings.showwarning
    """A ``warnings.showwarning`` that logs each warning once, as one WARNING line.

    Python prints a warning with its source line, once per place that warns: the stage's
    TriggerStepWarning came twice (the driver, then the pre-flight). A user wants the
    message once; it is logged under the warning's module's name, so a run log open at
    the time holds it too.
    """

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: object = None, line: str | None = None) -> None:
        text = f"{category.__name__}: {message}"
        if text in seen:
            return
        seen.add(text)
        module = getattr(category, "__module__", "")
        name = module if module.split(".")[0] in PACKAGES else "py.warnings"
        logging.getLogger(name).warning("%s", text)

    return show




def main(argv: list[str] | None = None) -> int:
    """Console entry point: a LabrigError becomes a one-line message and its exit status.

    Any other exception (a bug, an unforeseen failure) becomes one line too, with exit
    status 1, never a traceback (:func:`_unexpected`); Ctrl-C is status 130.
    """
    try:
        # the library's warnings (its classes stay, for library users) become log lines here
        with warnings.catch_warnings():
            warnings.showwarning = _warnings_to_log(set())
            # without standalone mode click returns (not raises) a sub-command's ctx.exit(n) code
            rv = cli.main(args=argv, prog_name="labrig", standalone_mode=False)
    except click.exceptions.Exit as e:
        return int(e.exit_code or 0)
    except click.ClickException as e:
        e.show()
        return e.exit_code
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return EXIT_INTERRUPTED
    except LabrigError as e:
        logging.getLogger("labrig.cli").debug("error", exc_info=True)
        click.echo(f"labrig: error: {e}", err=True)
        return exit_status(e)
    except Exception as e:  # the last resort: the user sees one line, the log the traceback
        return _unexpected(e)
    finally:
        reset()
    return rv if isinstance(rv, int) and not isinstance(rv, bool) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
