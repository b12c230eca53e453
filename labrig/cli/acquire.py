"""``labrig acquire``: record a sweep or a calibration set on the simulated or the real rig."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import signal
import sys
from pathlib import Path

import click

from labrig.cli import EXIT_DEVICE, EXIT_INTERRUPTED
from rigcore import config as cfgmod
from rigcore.errors import ConfigError


def _default_out(plan: str) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path.cwd() / f"session-{plan}-{stamp}"


def _with_time_scale(cfg: cfgmod.RigConfig, time_scale: float | None) -> cfgmod.RigConfig:
    """``cfg`` with ``simulation.time_scale`` (simulated seconds per real second) set to the
    option's value, checked against that key's own limits (a usage error, exit 2)."""
    if time_scale is None:
        return cfg
    # through the configuration's own check: one source of truth for the key's limits
    data = {**cfgmod.to_dict(cfg.simulation), "time_scale": time_scale}
    try:
        simulation = cfgmod.from_dict(cfgmod.SimulationConfig, data, "simulation")
    except ConfigError as e:
        raise click.BadParameter(str(e), param_hint="--time-scale") from None
    return dataclasses.replace(cfg, simulation=simulation)


def load_resume_config(session: Path) -> cfgmod.RigConfig:
    """The rig configuration recorded in an interrupted session."""
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from sessions import open_session

    s = open_session(session)
    try:
        return cfgmod.from_dict(cfgmod.RigConfig, s.meta.rig)
    except ConfigError as e:
        raise ConfigError(f"the configuration recorded in {session} is not valid: {e}") from None


@click.command("acquire", short_help="Record a sweep or a calibration set.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Rig configuration (YAML). Default: the built-in simulated rig.")
@click.option("--print-config", is_flag=True, help="Print the configuration in use as YAML and exit.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              help="New session folder (default: a time-stamped folder here).")
@click.option("--resume", "resume", type=click.Path(file_okay=False, exists=True, path_type=Path),
              help="Continue an interrupted session from its last frame.")
@click.option("--plan", type=click.Choice(["sweep", "calibration"]), default="sweep", show_default=True)
@click.option("--images", type=click.IntRange(3, 10000), default=30, show_default=True,
              help="Images of a calibration plan.")
@click.option("--time-scale", type=float, default=None,
              help="Run the simulated rig K times faster than real time.")
@click.option("--frames", "max_frames", type=click.IntRange(1), default=None,
              help="Stop after this many frames (a short test sweep).")
@click.option("--live", "live", default=None, metavar="METHOD",
              help="Run pose initializers on every frame while recording: svd, silhouette, all, "
                   "a comma-separated list, or none (default: the configuration's live.methods).")
@click.option("--calibration", "calibration", type=click.Path(dir_okay=False, path_type=Path),
              default=None, help="With --live: calibration file (labrig calibrate) to show the "
                                 "errors against the mocap ground truth as the sweep goes.")
@click.option("--confidence", "confidence", type=click.Path(file_okay=False, path_type=Path),
              default=None, help="With --live: a report folder of 'labrig report --train' "
                                 "(confidence_<method>.yaml) to show the share of confident poses.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.pass_context
def acquire(ctx: click.Context, config_path: Path | None, print_config: bool, out: Path | None, resume: Path | None,
            plan: str, images: int, time_scale: float | None, max_frames: int | None,
            live: str | None, calibration: Path | None, confidence: Path | None,
            quiet: bool) -> None:
    """Record a position-triggered sweep (or a calibration set) into a session folder.

    With no --config, the built-in simulated rig is used: the reference geometry
    (target 1630 mm from the camera, rotation axis tilted 30 deg from its long side),
    with every device's real driver in front of its simulator.

    Every device is opened and checked first (the stage's identity and state, both
    mocap bodies tracked, a camera frame): a failed check writes nothing and exits 3.

    With --live (or live.methods in the configuration) a worker process runs the pose
    initializers on each frame as it is recorded and writes results/<method>/ as
    'labrig process' would; the progress line shows their figures (with --calibration, the
    errors against the mocap ground truth), and the backlog is finished before the
    command returns.
    Exit status 0 complete, 3 a device fault ended the run, 130 stopped by Ctrl-C or
    SIGTERM (the session is readable and says why; continue with --resume).
    """
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from labrig.acquire import Acquisition, StopRequest
    from labrig.live import LiveOptions

    if out is not None and print_config:
        raise click.UsageError("--print-config prints the configuration and records nothing: "
                               "--out has no meaning with it; leave one of them out")
    if out is not None and resume is not None:
        raise click.UsageError(f"--resume continues the session in {resume} itself: do not "
                               "give --out (to record a new session, leave --resume out)")
    if resume is not None:
        if config_path is not None:
            raise click.UsageError("--resume uses the configuration recorded in the session; "
                                   "do not give --config")
        cfg = load_resume_config(resume)
    else:
        cfg = cfgmod.load_rig(config_path)
    cfg = _with_time_scale(cfg, time_scale)
    if print_config:
        click.echo(cfgmod.dump_yaml(cfg), nl=False)
        return
    target = resume if resume is not None else (out or _default_out(plan))
    if resume is None and target.exists() and any(target.iterdir()):
        raise click.UsageError(
            f"{target} exists and is not empty: choose a new --out folder, or continue an "
            f"interrupted session with --resume {target}"
        )
    if resume is not None:
        # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
        from sessions import open_session

        plan = open_session(resume).meta.kind
        plan = "calibration" if plan == "calibration" else "sweep"
    live_opts = _live_options(cfg, live, calibration, confidence, LiveOptions)
    if live_opts.enabled and plan != "sweep":
        if live is not None:
            raise click.UsageError("--live runs the pose initializers on a sweep, not on a "
                                   "calibration set")
        live_opts = LiveOptions()

    stop = StopRequest()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set(f"stopped by {signal.Signals(signum).name}")

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    bar = None
    try:
        if not quiet:
            # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
            from tqdm import tqdm

            bar = tqdm(total=0, unit="frame", dynamic_ncols=True, file=sys.stderr)

        def on_progress(p) -> None:
            if bar is None:
                return
            bar.total = p.total
            bar.n = p.done
            # a calibration set turns no stage: its angle is NaN
            angle = f"{p.angle_deg:7.2f} deg  " if math.isfinite(p.angle_deg) else ""
            bar.set_postfix_str(
                f"{angle}dropped {p.dropped}  target "
                f"{'ok' if p.target_tracked else 'LOST'}  support "
                f"{'ok' if p.support_tracked else 'LOST'}  {p.message}"
                + (f"  {p.live}" if p.live else ""), refresh=True)

        def prompt(text: str) -> None:
            click.prompt(text, default="", show_default=False, prompt_suffix=" ")

        run = Acquisition(cfg, target, plan=plan, images=images, resume=resume is not None,
                          stop=stop, on_progress=on_progress, prompt=prompt,
                          max_frames=max_frames, live=live_opts, live_bar=not quiet)
        summary = run.run()
    finally:
        if bar is not None:
            bar.close()
        for s, h in old.items():
            signal.signal(s, h)
    click.echo(f"session: {summary.path}")
    click.echo(f"status: {summary.status}" + (f" ({summary.reason})" if summary.reason else ""))
    click.echo(f"frames: {summary.frames} of {summary.expected}, dropped camera frames: "
               f"{summary.dropped_frames}, flagged frames: {summary.flagged_frames}, "
               f"wall time {summary.wall_time_s:.1f} s")
    if summary.live is not None:
        _echo_live(summary, live_opts)
    if summary.stopped_as_asked:
        # --frames recorded what it was asked for; the session's plan has more
        click.echo(f"continue with: labrig acquire --resume {summary.path}")
        return
    if summary.status != "complete":
        click.echo(f"the run's log: {summary.path / 'logs'}/")
        if summary.recorded_frames > 0 and summary.frames < summary.expected:
            click.echo(f"continue with: labrig acquire --resume {summary.path}")
        elif summary.recorded_frames == 0:
            click.echo(f"no frame was recorded: run 'labrig doctor' to check the rig, then start "
                       f"again in a new folder (or remove {summary.path})")
        ctx.exit(EXIT_INTERRUPTED if summary.stopped_by_user else EXIT_DEVICE)


def _live_options(cfg: cfgmod.RigConfig, live: str | None, calibration: Path | None,
                  confidence: Path | None, options_cls: type) -> object:
    """The live options: the configuration's ``live:``, with --live, --calibration and
    --confidence over it."""
    opts = options_cls.from_config(cfg.live)
    if live is not None:
        names = () if live.strip().lower() == "none" else \
            tuple(m.strip() for m in live.split(",") if m.strip())
        opts = dataclasses.replace(opts, methods=names)
    if calibration is not None:
        if not opts.enabled:
            raise click.UsageError("--calibration is for --live: give --live METHOD too")
        opts = dataclasses.replace(opts, calibration=str(calibration))
    if confidence is not None:
        if not opts.enabled:
            raise click.UsageError("--confidence is for --live: give --live METHOD too")
        opts = dataclasses.replace(opts, confidence=str(confidence))
    return opts


def _echo_live(summary: object, opts: object) -> None:
    """The live worker's figures, then (with a calibration) the comparison table of labrig demo."""
    from labrig.live import live_table

    lv = summary.live
    click.echo(f"live: {lv.status}" + (f" ({lv.reason})" if lv.reason else "")
               + f", {lv.skipped} frames left to the backlog by a full queue, "
               f"{lv.backlog_after_sweep} to do when the sweep ended, done "
               f"{lv.finish_s:.1f} s after it")
    for s in lv.methods.values():
        click.echo(f"  {s.text()}")
    if lv.status != "complete":
        click.echo(f"  finish the results with: labrig process {summary.path}")
    if opts.calibration is not None and lv.status == "complete":
        click.echo("")
        click.echo(live_table(summary.path, opts.calibration, list(lv.methods)))
