"""``labrig process SESSION``: run the pose initializers on every frame of a session."""

from __future__ import annotations

from pathlib import Path

import click

from rigcore.errors import CalibrationError, ConfigError


def _load_options(path: Path | None) -> dict:
    if path is None:
        return {}
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from rigcore.config import load_yaml

    data = load_yaml(path)
    if data is None:
        return {}
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise ConfigError("expected a mapping of method name -> mapping of options "
                          "(e.g. 'silhouette: {grid: {alpha_step_deg: 20}}')", source=str(path))
    return data


def process_and_summarize(session: Path, method: str, *, calibration: Path | None = None,
                          workers: int | None = None, force: bool = False, executor: str = "local",
                          scheduler: str | None = None, options: dict | None = None,
                          range_prior_mm: float | None = None, no_range_prior: bool = False,
                          debug: bool = False, accept_problems: bool = False,
                          progress: bool = True, echo=click.echo) -> bool:
    """Process, print what was done and (when a calibration is at hand) the comparison table.

    The session's problems are warnings first; those that lose or repeat frames refuse the
    session (SessionError) unless ``accept_problems`` (:mod:`labrig.problems`).
    Returns True when every frame was processed without an error (an image that could not be
    read is one).
    """
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from labrig.process import evaluate_session, process_session

    # the initializers run with the calibration's corrected camera model when it has one
    # (labrig.process.processing_camera); a session that loses or repeats frames is refused
    # before anything is written, unless accept_problems
    runs = process_session(session, method, workers=workers, force=force, executor=executor,
                           scheduler=scheduler, options=options, range_prior_mm=range_prior_mm,
                           no_range_prior=no_range_prior, debug=debug, progress=progress,
                           calibration=calibration, accept_problems=accept_problems)
    for r in runs.values():
        echo(r.describe())
        if r.dropped_quality:
            echo(f"  note: quality signals not declared in the existing results were not stored: "
                 f"{', '.join(sorted(r.dropped_quality))} (use --force to redo with them)")
    if calibration is not None:
        # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
        from sessions.calibration_file import record_session_calibration

        # the session remembers it: `labrig report` and `--train` evaluate it as it is
        rec = record_session_calibration(session, calibration)
        echo(f"calibration {calibration} recorded in {rec}")
    try:
        ev = evaluate_session(session, calibration, methods=list(runs))
    except CalibrationError as e:
        echo(f"not evaluated: {e}")
    else:
        # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
        from rigcore.evaluate import comparison_table

        echo(f"ground truth: mocap poses, T_support_cam {ev.calibration_source}")
        echo(comparison_table({m: e.summary for m, e in ev.methods.items()}))
    return all(r.errors == 0 and r.image_failures == 0 and r.status != "interrupted"
               for r in runs.values())


@click.command("process", short_help="Run the pose initializers on a session.")
@click.argument("session", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--method", default="all", show_default=True,
              help="svd, silhouette, all, or a comma-separated list.")
@click.option("--calibration", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="calibration.yaml (labrig calibrate) to evaluate against the mocap ground "
                   "truth; recorded in the session (results/calibration.yaml) for later reports. "
                   "Its corrected camera model, when it has one, is the one the initializers "
                   "run with.")
@click.option("--workers", type=click.IntRange(1, 512), default=None,
              help="Worker processes of the local executor (default: the CPU count).")
@click.option("--force", is_flag=True, help="Redo every frame (replaces these methods' results).")
@click.option("--executor", type=click.Choice(["local", "dask", "serial"]), default="local",
              show_default=True, help="local processes, a Dask cluster, or this process only.")
@click.option("--scheduler", default=None, help="Dask scheduler address (tcp://host:8786).")
@click.option("--options", "options_path", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="YAML: per method, options of its initializer.")
@click.option("--range-prior-mm", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Coarse camera-to-target range, a hint taken within +-25 % (default: the "
                   "rig's acquisition.range_prior_mm; none when that is null).")
@click.option("--no-range-prior", is_flag=True,
              help="Give the initializers no range prior (they estimate it from the images), "
                   "whatever the rig configuration says.")
@click.option("--accept-problems", is_flag=True,
              help="Process the frames that can be read even when frames.csv loses or repeats "
                   "frames (malformed or cut rows, a repeated index; see labrig check), which "
                   "refuses the session otherwise.")
@click.option("--debug", is_flag=True, help="Store the initializers' debug images.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.pass_context
def process(ctx: click.Context, session: Path, method: str, calibration: Path | None,
            workers: int | None, force: bool, executor: str, scheduler: str | None,
            options_path: Path | None, range_prior_mm: float | None, no_range_prior: bool,
            accept_problems: bool, debug: bool, quiet: bool) -> None:
    """Run the pose initializers on every frame of SESSION and store per-frame results.

    Results go to SESSION/results/<method>/ (recorded data is never touched). A second run
    skips the frames already done (--force redoes them). With a calibration (--calibration,
    or one recorded in the session) the results are also evaluated against the mocap
    ground truth. What the session reader skipped is said as warnings; a session that loses or
    repeats frames (labrig check) is refused unless --accept-problems. Exit status 1 when
    some frames could not be processed.
    """
    if executor == "dask" and not scheduler:
        raise click.UsageError("--executor dask needs --scheduler ADDRESS")
    if no_range_prior and range_prior_mm is not None:
        raise click.UsageError("give --range-prior-mm or --no-range-prior, not both")
    ok = process_and_summarize(session, method, calibration=calibration, workers=workers,
                               force=force, executor=executor, scheduler=scheduler,
                               options=_load_options(options_path), range_prior_mm=range_prior_mm,
                               no_range_prior=no_range_prior, debug=debug,
                               accept_problems=accept_problems, progress=not quiet)
    ctx.exit(0 if ok else 1)
