"""The whole job on the simulated rig, end to end (``labrig demo``).

1. record a calibration session (the camera support moved between views of the marker
   field: :class:`labrig.acquire.Acquisition`, plan ``calibration``);
2. calibrate ``T_support_cam`` from it (:func:`labrig.calibrate.run_calibration`);
3. record a full 360 deg sweep (plan ``sweep``: one frame every 0.84 deg, 429 frames) with
   both initializers running live on it (``labrig acquire --live all``, :mod:`labrig.live`):
   the sweep ends with every frame processed, the running figures against the mocap
   ground truth of step 2's calibration on the progress line;
4. process what the live worker left (nothing, normally: the check that the results are
   complete; :func:`labrig.process.process_session` resumes them);
5. evaluate against the mocap ground truth with the calibration of step 2, and write the
   report (:func:`labrig.report.build_report`); print the comparison table, and the
   calibration's error against the simulation's hidden truth beside its bounds (read from
   the calibration session's truth files for this summary only, :func:`calibration_check`).

Everything the real rig would run runs here: the real drivers speak to the device
simulators, the calibration is estimated (the simulator's hidden ``T_support_cam`` is not
used), and the initializers see only the images, the recorded intrinsics, the nominal
target model and the coarse range prior.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from calibration.solve import error_vector
from labrig.acquire import Acquisition
from labrig.calibrate import run_calibration
from labrig.live import LiveOptions
from labrig.process import process_session, resolve_methods
from labrig.report import build_report
from rigcore.config import RigConfig
from rigcore.errors import LabrigError
from sessions.truth import read_truth

log = logging.getLogger(__name__)

DEFAULT_TIME_SCALE = 3.0
"""Simulated seconds per real second of the demo's rig (the sweep takes 240 s simulated)."""


@dataclass
class DemoResult:
    """What the demo produced (paths) and the comparison table it printed."""

    out: Path
    calibration_session: Path
    calibration_file: Path
    sweep_session: Path
    report: Any
    table: str
    timings_s: dict[str, float] = field(default_factory=dict)
    #: what step 4 processed per method (:class:`labrig.process.MethodRun`): nothing, when
    #: the live worker did every frame
    runs: dict[str, Any] = field(default_factory=dict)
    #: what the live worker did (:class:`labrig.live.LiveSummary`)
    live: Any = None
    #: the calibration against the simulation's truth (:func:`calibration_check`)
    calibration_check: dict[str, Any] = field(default_factory=dict)


def calibration_check(result: Any, session: Path) -> dict[str, Any]:
    """The calibration's error against the simulated world's hidden ``T_support_cam``.

    Read from the calibration session's truth files (``truth/world.yaml``, written by the
    simulator); for the demo's summary only: no processing step ever reads them. Returns
    ``position_mm``, ``angle_deg`` (error norms), ``bound_position_mm``, ``bound_angle_deg``
    (the reported 95.45 % bounds) and ``inside`` (both errors within their bounds); empty
    when the session holds no truth.
    """
    T_true = (read_truth(session).docs.get("world") or {}).get("T_support_cam")
    if T_true is None or not result.has_transform:
        return {}
    e = error_vector(result.T_support_cam, np.asarray(T_true, dtype=float))
    b = result.bounds["reported"]
    out = {"position_mm": float(np.linalg.norm(e[:3]) * 1e3),
           "angle_deg": float(math.degrees(np.linalg.norm(e[3:]))),
           "bound_position_mm": float(b["position_norm"][1] * 1e3),
           "bound_angle_deg": float(math.degrees(b["angle_norm"][1]))}
    out["inside"] = (out["position_mm"] <= out["bound_position_mm"]
                     and out["angle_deg"] <= out["bound_angle_deg"])
    return out


def calibration_check_text(check: dict[str, Any]) -> str:
    """One line of :func:`calibration_check` for the demo's summary."""
    if not check:
        return "calibration against the simulated truth: no truth recorded"
    return (f"calibration against the simulated truth (demo only): error {check['position_mm']:.3f} mm, "
            f"{check['angle_deg']:.4f} deg; 95.45 % bounds {check['bound_position_mm']:.3f} mm, "
            f"{check['bound_angle_deg']:.4f} deg: "
            f"{'inside' if check['inside'] else 'OUTSIDE'}")


def demo_config(time_scale: float = DEFAULT_TIME_SCALE, sweep_deg: float | None = None,
                seed: int = 0, base: RigConfig | None = None) -> RigConfig:
    """The simulated rig of the demo (the reference geometry), faster than real time."""
    cfg = base or RigConfig()
    sim = dataclasses.replace(cfg.simulation, time_scale=float(time_scale), seed=int(seed))
    acq = cfg.acquisition if sweep_deg is None else dataclasses.replace(
        cfg.acquisition, sweep_deg=float(sweep_deg))
    return dataclasses.replace(cfg, simulation=sim, acquisition=acq)


def _bar_progress(desc: str, quiet: bool) -> tuple[Callable[[Any], None], Callable[[], None]]:
    """An acquisition progress callback drawing a tqdm bar, and its closer."""
    if quiet:
        return (lambda p: None), (lambda: None)
    bar = tqdm(total=0, unit="frame", desc=desc, dynamic_ncols=True, leave=True)

    def on_progress(p: Any) -> None:
        bar.total = p.total
        bar.n = p.done
        # a calibration set turns no stage: its angle is NaN
        angle = f"{p.angle_deg:6.1f} deg " if math.isfinite(p.angle_deg) else ""
        bar.set_postfix_str(f"{angle}{p.message}"[:60]
                            + (f" {p.live}" if p.live else ""), refresh=True)

    return on_progress, bar.close


def _acquire(cfg: RigConfig, out: Path, plan: str, *, images: int, max_frames: int | None,
             quiet: bool, live: LiveOptions | None = None) -> Any:
    on_progress, close = _bar_progress(plan, quiet)
    try:
        summary = Acquisition(cfg, out, plan=plan, images=images, on_progress=on_progress,
                              max_frames=max_frames, live=live or LiveOptions(),
                              live_bar=not quiet).run()
    finally:
        close()
    if summary.status != "complete" or summary.frames == 0:
        raise LabrigError(
            f"the simulated {plan} recording did not complete ({summary.status}: "
            f"{summary.reason or 'no frames'}); the session {out} keeps what was recorded")
    return summary


def run_demo(
    out: str | Path,
    *,
    methods: str | Sequence[str] = "all",
    calibration_images: int = 12,
    sweep_frames: int | None = None,
    sweep_deg: float | None = None,
    time_scale: float = DEFAULT_TIME_SCALE,
    workers: int | None = 2,
    executor: str = "local",
    options: Mapping[str, Mapping[str, Any]] | None = None,
    seed: int = 0,
    calibration_report: bool = True,
    quiet: bool = False,
    echo: Callable[[str], None] = print,
) -> DemoResult:
    """Run the demo into the folder ``out`` (created; it must be empty or absent).

    Parameters
    ----------
    out : the demo folder: ``calibration/``, ``calibration.yaml``, ``sweep/``, ``report/``.
    methods : initializers to run (``all`` = svd and silhouette).
    calibration_images : views of the calibration session.
    sweep_frames : stop the sweep after this many frames (default: the full sweep).
    sweep_deg : sweep length (default: the rig's, 360 deg).
    time_scale : simulated seconds per real second.
    workers, executor, options : see :func:`labrig.process.process_session`.
    seed : the simulated lab's seed.
    calibration_report : draw the calibration's detections and residuals.
    quiet : no progress bars (the step messages are still echoed).
    echo : where the messages and the final table go.

    Raises
    ------
    LabrigError : a step failed (the message says which; what was done is kept).
    """
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise LabrigError(f"demo folder {out} is not empty: choose a new --out folder")
    out.mkdir(parents=True, exist_ok=True)
    cfg = demo_config(time_scale, sweep_deg, seed)
    cal_session, cal_file = out / "calibration", out / "calibration.yaml"
    sweep, report_dir = out / "sweep", out / "report"
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    def step(n: int, text: str) -> float:
        log.info("demo step %d of 5: %s", n, text)
        echo(f"[{n}/5] {text}")
        return time.perf_counter()

    t = step(1, f"recording a calibration session ({calibration_images} views of the marker "
                f"field) -> {cal_session}")
    _acquire(cfg, cal_session, "calibration", images=calibration_images, max_frames=None,
             quiet=quiet)
    timings["calibration_session"] = time.perf_counter() - t

    t = step(2, f"calibrating T_support_cam -> {cal_file}")
    cal = run_calibration(cal_session, cal_file, report=calibration_report, seed=seed)
    T = cal.result.T_support_cam
    t_mm = ", ".join(f"{v:.1f}" for v in T[:3, 3] * 1000)
    echo(f"      T_support_cam: translation ({t_mm}) mm, from {len(cal.inputs.images)} images")
    timings["calibration"] = time.perf_counter() - t
    check = calibration_check(cal.result, cal_session)
    echo(f"      {calibration_check_text(check)}")

    n_sweep = "" if sweep_frames is None else f", first {sweep_frames} frames"
    names = resolve_methods(methods)
    t = step(3, f"recording the sweep ({cfg.acquisition.sweep_deg:g} deg every "
                f"{cfg.acquisition.step_deg:g} deg{n_sweep}) -> {sweep}, with "
                f"{', '.join(names)} live")
    live = LiveOptions(methods=tuple(names), calibration=str(cal_file),
                       options={m: dict(v) for m, v in (options or {}).items()})
    summary = _acquire(cfg, sweep, "sweep", images=0, max_frames=sweep_frames, quiet=quiet,
                       live=live)
    echo(f"      {summary.frames} frames, {summary.flagged_frames} flagged, "
         f"{summary.wall_time_s:.0f} s")
    lv = summary.live
    if lv is not None:
        echo(f"      live: {lv.status}{f' ({lv.reason})' if lv.reason else ''}, "
             f"{lv.backlog_after_sweep} frames left when the sweep ended, done "
             f"{lv.finish_s:.0f} s after it")
        for s in lv.methods.values():
            echo(f"      {s.text()}")
    timings["sweep"] = time.perf_counter() - t

    n_w = "one worker" if workers == 1 else f"{workers or 'all the'} workers"
    t = step(4, f"processing what the live worker left ({methods}) with {n_w}")
    runs = process_session(sweep, methods, workers=workers, executor=executor, options=options,
                           progress=not quiet)
    for r in runs.values():
        echo(f"      {r.describe()}")
        if r.errors:
            raise LabrigError(f"processing {r.method} failed on {r.errors} frames: {r.first_error}")
    timings["processing"] = time.perf_counter() - t

    t = step(5, f"evaluating against the mocap ground truth and writing the report -> {report_dir}")
    rep = build_report(sweep, report_dir, calibration=cal_file)
    timings["report"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_all

    echo("")
    echo(rep.table)
    for label, c in rep.confidence.items():
        echo(f"confidence of {label}: {c.result.describe()}")
    echo(calibration_check_text(check))
    echo(f"report: {rep.html}")
    echo(f"demo finished in {timings['total']:.0f} s")
    return DemoResult(out, cal_session, cal_file, sweep, rep, rep.table, timings, runs, lv, check)
