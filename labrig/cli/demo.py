"""``labrig demo``: calibration, sweep, processing and report on the simulated rig."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import click

from labrig.cli._common import refuse_busy_folder


@click.command("demo", short_help="Run the whole job on the simulated rig.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Demo folder (default: a time-stamped folder here).")
@click.option("--method", default="all", show_default=True,
              help="svd, silhouette, all, or a comma-separated list.")
@click.option("--frames", "sweep_frames", type=click.IntRange(1), default=None,
              help="Stop the sweep after this many frames (a short demo).")
@click.option("--calibration-images", type=click.IntRange(3, 1000), default=12, show_default=True,
              help="Views of the marker field in the calibration session.")
@click.option("--time-scale", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Simulated seconds per real second (default 3).")
@click.option("--workers", type=click.IntRange(1, 512), default=2, show_default=True,
              help="Worker processes of the processing step.")
@click.option("--options", "options_path", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="YAML: per method, options of its initializer.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the simulated lab.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
def demo(out: Path | None, method: str, sweep_frames: int | None, calibration_images: int,
         time_scale: float | None, workers: int, options_path: Path | None, seed: int,
         quiet: bool) -> None:
    """Run the whole job on the simulated rig and print the comparison with the reference.

    Records a calibration session, calibrates the camera on its support, records a full
    360 deg sweep, processes it with both pose initializers, evaluates them against the
    mocap ground truth and writes the report (OUT/report/report.html).
    """
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from labrig.cli.process import _load_options
    from labrig.demo import DEFAULT_TIME_SCALE, run_demo

    if out is None:
        out = Path.cwd() / f"labrig-demo-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    refuse_busy_folder(out)
    run_demo(out, methods=method, calibration_images=calibration_images,
             sweep_frames=sweep_frames, time_scale=time_scale or DEFAULT_TIME_SCALE,
             workers=workers, options=_load_options(options_path), seed=seed, quiet=quiet,
             echo=click.echo)
