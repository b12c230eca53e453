"""``labrig calibrate``: the click shell over :mod:`labrig.calibrate`.

``labrig calibrate SESSION [--out calibration.yaml] [--prior previous.yaml] [--force]``
calibrates the camera on its support; ``labrig calibrate --intrinsics IMAGES...``
estimates a camera model from chessboard or ChArUco images. A calibration with
problems exits with status 1 (``labrig: error: ...``, via :func:`labrig.cli.main`) and
writes nothing unless ``--force``; a usage error exits 2. An existing output file (or
the calibration's report folder) is never replaced without ``--overwrite``.
"""

from __future__ import annotations

import math
from pathlib import Path

import click


def _board(kind: str, size: str, square_mm: float, marker_mm: float, dictionary: str):
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from calibration.intrinsics import BoardSpec

    try:
        cols, rows = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"board size must look like 9x6, got {size!r}") from None
    try:
        return BoardSpec(kind, cols, rows, square_mm / 1e3, marker_mm / 1e3, dictionary)
    except ValueError as e:
        raise click.BadParameter(str(e)) from None


def _options(intrinsics_sigma: str | None):
    """Calibration options from the command line (None: the session's rig configuration's)."""
    if intrinsics_sigma is None:
        return None
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from calibration.pipeline import CalibrationOptions
    from calibration.solve import SolveOptions
    from rigcore.config import parse_intrinsics_sigma

    try:
        sig = parse_intrinsics_sigma(intrinsics_sigma)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--intrinsics-sigma") from None
    return CalibrationOptions(solve=SolveOptions(intrinsics_sigma=sig))


@click.command("calibrate", short_help="Calibrate the camera to its tracked support.")
@click.argument("paths", nargs=-1, type=click.Path(path_type=Path), metavar="SESSION | --intrinsics IMAGES...")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Calibration file to write (default SESSION/calibration.yaml; "
                   "intrinsics.yaml with --intrinsics); an existing one only with --overwrite.")
@click.option("--prior", type=click.Path(path_type=Path, exists=True), default=None,
              help="A previous calibration file: the rough first pose for the association.")
@click.option("--force", is_flag=True, help="Write the calibration even when problems were found.")
@click.option("--overwrite", is_flag=True,
              help="Replace an existing calibration file and its report folder.")
@click.option("--no-report", is_flag=True, help="Do not draw the detections and residual plots.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="Seed of RANSAC and the Monte Carlo.")
@click.option("--intrinsics-sigma", default=None, metavar="zed-factory|exact|FX,FY,CX,CY,K1,K2",
              help="1-sigma errors of the session's camera model (px, px, px, px, -, -): the prior "
                   "of the corrections the calibration estimates, and part of its bounds; "
                   "'zed-factory' is a ZED factory calibration's, six numbers state a better-known "
                   "camera (0 holds a value fixed), 'exact' none. Default: the session's "
                   "camera.intrinsics_sigma (zed-factory).")
@click.option("--intrinsics", is_flag=True, help="PATHS are board images: estimate the camera model.")
@click.option("--board", type=click.Choice(["chessboard", "charuco"]), default="chessboard",
              show_default=True, help="Board of --intrinsics.")
@click.option("--board-size", default="9x6", show_default=True,
              help="Inner corners (chessboard) or squares (ChArUco), COLSxROWS.")
@click.option("--square-mm", type=float, default=25.0, show_default=True, help="Square side, mm.")
@click.option("--marker-mm", type=float, default=18.0, show_default=True, help="ChArUco marker side, mm.")
@click.option("--dictionary", default="DICT_5X5_100", show_default=True, help="ChArUco ArUco dictionary.")
def calibrate(paths: tuple[Path, ...], out: Path | None, prior: Path | None, force: bool,
              overwrite: bool, no_report: bool, seed: int, intrinsics_sigma: str | None, intrinsics: bool, board: str,
              board_size: str, square_mm: float, marker_mm: float, dictionary: str) -> None:
    """Calibrate the camera's optical frame to its tracked support from the session SESSION.

    With --intrinsics, PATHS are chessboard/ChArUco images (files or folders) instead.
    """
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from labrig.calibrate import intrinsics_lines, run_calibration, run_intrinsics

    if intrinsics:
        if not paths:
            raise click.UsageError("--intrinsics needs image files or a folder")
        spec = _board(board, board_size, square_mm, marker_mm, dictionary)
        target = out or Path("intrinsics.yaml")
        r = run_intrinsics(list(paths), target, spec, overwrite=overwrite)
        c = r.camera
        click.echo(f"camera model from {len(r.used)} images: fx={c.fx:.2f} fy={c.fy:.2f} "
                   f"cx={c.cx:.2f} cy={c.cy:.2f} k1={c.k1:.4f} k2={c.k2:.4f} (RMS {r.rms_px:.3f} px)")
        for p in r.problems:
            click.echo(f"note: {p}")
        click.echo(f"wrote {target}")
        return
    if len(paths) != 1:
        raise click.UsageError("give exactly one SESSION folder (or --intrinsics IMAGES...)")
    options = _options(intrinsics_sigma)
    # an existing file or report folder is refused (exit 2) before calibrating, unless
    # --overwrite (labrig.calibrate.refuse_existing)
    run = run_calibration(paths[0], out, prior, force, not no_report, seed, options,
                          overwrite=overwrite)
    res = run.result
    T = res.T_support_cam
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from rigcore import geometry as g

    rv, t = g.to_rotvec(T)
    b = res.bounds["reported"]
    n_used = sum(rep.used for rep in res.images)
    click.echo(f"T_support_cam from {n_used} of {len(res.images)} images "
               f"(residual RMS {res.residual_stats['rms_px']:.3f} px, sigma {res.sigma_px:.3f} px):")
    click.echo("  translation  [{}] mm".format(", ".join(f"{x * 1e3:.3f}" for x in t)))
    click.echo("  rotation vec [{}] deg".format(", ".join(f"{math.degrees(x):.4f}" for x in rv)))
    click.echo("  1 sigma per axis: position [{}] mm, rotation [{}] deg".format(
        ", ".join(f"{x * 1e3:.3f}" for x in b["sigma"][:3]),
        ", ".join(f"{math.degrees(x):.4f}" for x in b["sigma"][3:])))
    click.echo(f"  95.45 % bounds: |position error| <= {b['position_norm'][1] * 1e3:.3f} mm, "
               f"angle <= {math.degrees(b['angle_norm'][1]):.4f} deg (95.45th percentiles)")
    if "exact_camera" in res.bounds:
        be = res.bounds["exact_camera"]
        click.echo(f"  (they include the camera model's uncertainty; were the corrected model exact: "
                   f"{be['position_norm'][1] * 1e3:.3f} mm, {math.degrees(be['angle_norm'][1]):.4f} deg)")
    click.echo("  camera model (given, correction +- 1 sigma, prior):")
    for line in intrinsics_lines(res.intrinsics):
        click.echo(f"    {line}")
    for p in res.problems:
        click.echo(f"problem (forced): {p}", err=True)
    for n in run.inputs.notes:
        click.echo(f"note: {n}")
    click.echo(f"wrote {run.out_path}" + (f" and {run.report_dir}/" if run.report_dir else ""))
