"""``labrig check SESSION``: validate a session folder and list every problem with file:line.

Exit status: 0 for a valid session (warnings allowed, e.g. an interrupted
recording), 1 for an invalid one (including a folder that is not a session).
"""

from __future__ import annotations

from pathlib import Path

import click


def check_session(path: str | Path, decode_images: bool = True, warnings: bool = True) -> tuple[bool, str]:
    """Validate ``path``; return (valid, report text) as ``labrig check`` prints it."""
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from sessions.validate import validate_session

    report = validate_session(path, decode_images=decode_images)
    shown = report.problems if warnings else report.errors
    text = "\n".join([*(str(p) for p in shown), report.summary()])
    return report.ok, text


@click.command("check", short_help="Validate a session, every problem listed.")
@click.argument("session", type=click.Path(path_type=Path))
@click.option("--no-decode", is_flag=True, help="Only check that images exist; do not decode them (faster).")
@click.option("--errors-only", is_flag=True, help="List errors only (warnings are still counted).")
@click.pass_context
def check(ctx: click.Context, session: Path, no_decode: bool, errors_only: bool) -> None:
    """Validate the recorded session SESSION: every problem, each with file:line.

    Exit status 0 if the session is valid (warnings allowed), 1 if it is not.
    """
    ok, text = check_session(session, decode_images=not no_decode, warnings=not errors_only)
    click.echo(text)
    ctx.exit(0 if ok else 1)
