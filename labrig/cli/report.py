"""``labrig report SESSION``: the evaluation report (HTML with embedded figures, and PNGs)."""

from __future__ import annotations

import math
from pathlib import Path

import click


def _finite(_ctx: click.Context, param: click.Parameter, value: float) -> float:
    """A click callback: refuse NaN and infinities (click.FloatRange lets NaN through)."""
    if value is not None and not math.isfinite(value):
        raise click.BadParameter(f"must be a finite number, got {value!r}", param=param)
    return value


@click.command("report", short_help="Write the evaluation report of a session.")
@click.argument("session", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Report folder (default: SESSION-report beside the session).")
@click.option("--calibration", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="calibration.yaml (labrig calibrate); default: the one recorded in the session "
                   "(by labrig process --calibration, or at import).")
@click.option("--method", "methods", multiple=True, help="Only these methods (repeatable).")
@click.option("--train", "train", multiple=True,
              type=click.Path(file_okay=False, exists=True, path_type=Path),
              help="Other processed sessions to fit the confidence model on (repeatable); each "
                   "is evaluated with the calibration recorded in it.")
@click.option("--max-position-error-cm", type=click.FloatRange(min=0, min_open=True), default=30.0,
              show_default=True, callback=_finite, help="Success bound on E_T.")
@click.option("--max-rotation-error-deg", type=click.FloatRange(min=0, min_open=True),
              default=10.0, show_default=True, callback=_finite, help="Success bound on E_R.")
@click.option("--target-precision", type=click.FloatRange(0, 1, min_open=True), default=0.95,
              show_default=True, callback=_finite,
              help="Confidence threshold: a pose is confident when its modelled probability of "
                   "success is at least this.")
@click.option("--accept-problems", is_flag=True,
              help="Report the frames that can be read even when the session or its results "
                   "lose or repeat frames (see labrig check), which refuses them otherwise.")
def report(session: Path, out: Path | None, calibration: Path | None, methods: tuple[str, ...],
           train: tuple[Path, ...], max_position_error_cm: float, max_rotation_error_deg: float,
           target_precision: float, accept_problems: bool) -> None:
    """Write the evaluation report of the processed session SESSION.

    The comparison table with the reference (Chiodini et al., Table I), errors against the
    stage angle, error CDFs, confidence precision/recall and overlays of typical frames, as
    one self-contained report.html and PNG files.
    """
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from labrig.report import build_report
    from rigcore.evaluate import SuccessRule

    # a --train session that is SESSION, or an --out folder that cannot take the report, is
    # refused (exit 2) before anything is evaluated (labrig.report.refuse_in_sample and
    # refuse_report_folder)
    rule = SuccessRule(max_position_error_cm / 100.0, max_rotation_error_deg)
    rep = build_report(session, out, calibration=calibration, methods=list(methods) or None,
                       rule=rule, train_sessions=list(train), target_precision=target_precision,
                       accept_problems=accept_problems)
    click.echo(rep.table)
    for label, c in rep.confidence.items():
        click.echo(f"confidence of {label}: {c.result.describe()} ({c.how})")
    click.echo(f"report: {rep.html}")
