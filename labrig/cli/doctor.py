"""``labrig doctor``: check everything about the rig that can be checked without moving it.

Exit status: 0 when the rig is ready (no FAIL; with ``--strict``, no WARN
either), 3 when it is not (a device error, as in every command), 2 for an invalid
configuration.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from labrig.cli import EXIT_DEVICE, EXIT_OK


@click.command("doctor", short_help="Check the rig without moving it.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Rig configuration (YAML). Default: the built-in simulated rig.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("."), show_default=True,
              help="Where the sessions will be written (checked for free space).")
@click.option("--window", "window_s", type=click.FloatRange(0.2, 60.0), default=1.0,
              show_default=True, help="Seconds over which camera and mocap frames are counted.")
@click.option("--strict", is_flag=True, help="A warning also makes the rig not ready.")
@click.option("--json", "as_json", is_flag=True,
              help="Print the gathered facts and the verdicts as JSON instead.")
@click.pass_context
def doctor(ctx: click.Context, config_path: Path | None, out_dir: Path, window_s: float,
           strict: bool, as_json: bool) -> None:
    """Check the rig without moving anything: ports, drivers, devices, mocap stream, disk.

    Each check prints OK, WARN or FAIL with what to do. With no --config, the
    built-in simulated rig is checked (every device simulated behind its real
    driver). The stage is only asked who it is and how it is: never enabled,
    homed or moved. Exit status 0 when the rig is ready, 3 when it is not.
    """
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from labrig.doctor import diagnose, format_report, ready, to_plain
    from rigcore import config as cfgmod

    cfg = cfgmod.load_rig(config_path)
    progress = None if as_json else (lambda msg: click.echo(f"... {msg}", err=True))
    report = diagnose(cfg, out_dir, window_s=window_s, progress=progress)
    ok = ready(report.verdicts, strict)
    if as_json:
        click.echo(json.dumps({
            "ready": ok,
            "verdicts": [to_plain(v) for v in report.verdicts],
            "facts": to_plain(report.facts),
        }, indent=2))
    else:
        click.echo(format_report(cfg, report.verdicts, strict))
    ctx.exit(EXIT_OK if ok else EXIT_DEVICE)
