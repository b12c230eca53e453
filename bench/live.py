"""Benchmark: live pose during acquisition (``labrig acquire --live all``) on the simulated rig.

Two sweeps of the same simulated lab, one after the other: without ``--live``, then with
``--live all`` (both initializers in the live worker process, competing for the CPU with
the simulated devices). For each it prints frames taken / expected (a missed trigger is a
frame not taken), trigger-to-exposure lag, the recorded stage angle's error at exposure
against the simulator's truth, and the acquisition process's CPU time; for the live run,
the time from the sweep's end until every frame has results, the backlog over time, the
live figures against the mocap ground truth, and the peak memory of both processes.

The evaluation's calibration here is the simulator's hidden ``T_support_cam`` (written to
a calibration file for the judging only; the initializers never see it, and
``labrig demo`` uses an estimated one). The lab is seed 0 (a tuning seed) unless
``--seed`` says otherwise. The initializers get the rig configuration's range prior
(``acquisition.range_prior_mm``, 1630 mm), which is the simulated lab's own distance
(``simulation.target_distance_mm``): an exact prior, as a tape-measured rig would give
within a few per cent. ``--range-prior-mm none`` runs them without one (they estimate the
range from the images), ``--range-prior-mm 1956`` with one 20 % long.

    nice -n 10 python bench/live.py [--frames 429] [--time-scale 1] [--seed 0]
        [--range-prior-mm MM|none] [--out DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.world import SimWorld
from labrig.acquire import Acquisition, frame_count
from labrig.live import LiveOptions, live_table
from rigcore import config as cfgmod
from sessions import open_session, validate_session
from sessions.calibration_file import write_calibration
from sessions.results import read_results
from sessions.truth import read_truth

if str(Path(__file__).resolve().parent) not in sys.path:  # the machine-speed reference
    sys.path.append(str(Path(__file__).resolve().parent))
import _speed as speed  # noqa: E402


def _sweep_figures(out: Path) -> dict[str, float]:
    """Lag and angle error of a recorded sweep against the simulator's truth."""
    s = open_session(out)
    f = s.frames
    tf = read_truth(out).frames.set_index("index").loc[f["index"]]
    d_ang = (f["angle_deg"].to_numpy() - tf["angle_deg"].to_numpy() + 180.0) % 360.0 - 180.0
    lag = (f["exposure_host_time_s"] - f["trigger_host_time_s"]).to_numpy()
    return {
        "frames": len(f),
        "valid": validate_session(out).ok,
        "rms_deg": float(np.sqrt(np.mean(d_ang**2))),
        "max_deg": float(np.max(np.abs(d_ang))),
        "lag_mean_ms": 1000 * float(np.mean(lag)),
        "lag_max_ms": 1000 * float(np.max(lag)),
    }


def _run(cfg: cfgmod.RigConfig, out: Path, frames: int, live: LiveOptions) -> tuple:
    cpu0, t0 = time.process_time(), time.perf_counter()
    summary = Acquisition(cfg, out, max_frames=frames, live=live, live_bar=False).run()
    return summary, time.process_time() - cpu0, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--frames", type=int, default=None, help="frames of the sweep (default: all 429)"
    )
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument(
        "--seed", type=int, default=0, help="the simulated lab (0-4 tuning, 100+ held out)"
    )
    ap.add_argument("--methods", default="all", help="live methods (default all)")
    ap.add_argument(
        "--live-nice",
        type=int,
        default=None,
        help="niceness added to the live worker (default: the rig configuration's live.nice, 10)",
    )
    ap.add_argument(
        "--idle-helpers",
        type=int,
        default=None,
        help="live helper processes at SCHED_IDLE (default: the rig configuration's "
        "live.idle_helpers, 1; 0 for the worker alone)",
    )
    ap.add_argument(
        "--range-prior-mm",
        default=None,
        help="the initializers' range prior, mm, or 'none' (default: the rig configuration's, "
        "1630 mm, the simulated lab's own distance)",
    )
    ap.add_argument("--out", type=Path, default=None, help="keep the sessions here")
    args = ap.parse_args()

    cfg = cfgmod.RigConfig()
    cfg = dataclasses.replace(
        cfg,
        simulation=dataclasses.replace(cfg.simulation, time_scale=args.time_scale, seed=args.seed),
    )
    if args.range_prior_mm is not None:
        text = args.range_prior_mm.strip().lower()
        try:
            prior = None if text == "none" else float(text)
        except ValueError:
            prior = float("nan")
        if prior is not None and not (np.isfinite(prior) and prior > 0):
            ap.error(f"--range-prior-mm must be a positive distance in mm or 'none', got {args.range_prior_mm!r}")
        cfg = dataclasses.replace(
            cfg, acquisition=dataclasses.replace(cfg.acquisition, range_prior_mm=prior)
        )
    expected = frame_count(cfg.acquisition.sweep_deg, cfg.acquisition.step_deg)
    if args.frames is not None:
        expected = min(expected, args.frames)
    tmp = None
    root = args.out
    if root is None:
        tmp = Path(tempfile.mkdtemp(prefix="labrig-bench-live-"))
        root = tmp
    root.mkdir(parents=True, exist_ok=True)
    T_sc = np.array(SimWorld.from_config(cfg).truths()["T_support_cam"])
    cal = write_calibration(
        root / "calibration.yaml",
        {"T_support_cam": {"matrix": T_sc.tolist()}, "covariance": {"matrix": np.eye(6).tolist()}},
    )
    methods = tuple(m.strip() for m in args.methods.split(","))

    print(
        f"simulated sweep of {expected} frames ({cfg.acquisition.step_deg} deg at "
        f"{cfg.acquisition.speed_deg_s} deg/s: a frame every "
        f"{cfg.acquisition.step_deg / cfg.acquisition.speed_deg_s:.2f} s simulated), time scale "
        f"{args.time_scale:g}, seed {args.seed}; range prior "
        f"{'none' if cfg.acquisition.range_prior_mm is None else f'{cfg.acquisition.range_prior_mm:g} mm'}"
        f" (the simulated lab's distance: {cfg.simulation.target_distance_mm:g} mm); live worker niceness +"
        f"{cfg.live.nice if args.live_nice is None else args.live_nice}",
        flush=True,
    )
    ref0 = speed.measure()
    print(speed.describe(ref0, "before"), flush=True)
    base, cpu_base, wall_base = _run(cfg, root / "without", expected, LiveOptions())
    fig_base = _sweep_figures(root / "without")
    print(f"without --live: {base.status}, {wall_base:.0f} s", flush=True)
    rss_parent_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    live_opts = LiveOptions(
        methods=methods,
        calibration=str(cal),
        nice=cfg.live.nice if args.live_nice is None else args.live_nice,
        idle_helpers=cfg.live.idle_helpers if args.idle_helpers is None else args.idle_helpers,
    )
    with_live, cpu_live, wall_live = _run(cfg, root / "with", expected, live_opts)
    fig_live = _sweep_figures(root / "with")
    rss_parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    lv = with_live.live
    print(
        f"with --live {args.methods}: {with_live.status}, {wall_live:.0f} s; live {lv.status}"
        f"{f' ({lv.reason})' if lv.reason else ''}",
        flush=True,
    )
    print()

    w = 46
    print(f"{'quantity':<{w}}{'without':>12}{'--live':>12}   target")
    rows = [
        (
            "frames taken / expected",
            f"{fig_base['frames']}/{expected}",
            f"{fig_live['frames']}/{expected}",
            "same; none missed",
        ),
        (
            "missed triggers (frames not taken)",
            expected - fig_base["frames"],
            expected - fig_live["frames"],
            "0",
        ),
        (
            "session status / valid",
            f"{base.status[:4]}/{'ok' if fig_base['valid'] else 'BAD'}",
            f"{with_live.status[:4]}/{'ok' if fig_live['valid'] else 'BAD'}",
            "complete/ok",
        ),
        (
            "trigger-to-exposure lag, mean (ms)",
            f"{fig_base['lag_mean_ms']:.1f}",
            f"{fig_live['lag_mean_ms']:.1f}",
            "< 33 (a frame period) + exposure",
        ),
        (
            "trigger-to-exposure lag, max (ms)",
            f"{fig_base['lag_max_ms']:.1f}",
            f"{fig_live['lag_max_ms']:.1f}",
            "",
        ),
        (
            "stage angle at exposure, RMS error (deg)",
            f"{fig_base['rms_deg']:.4f}",
            f"{fig_live['rms_deg']:.4f}",
            "same",
        ),
        (
            "stage angle at exposure, max error (deg)",
            f"{fig_base['max_deg']:.4f}",
            f"{fig_live['max_deg']:.4f}",
            "same",
        ),
        ("dropped camera frames", base.dropped_frames, with_live.dropped_frames, "same"),
        ("flagged frames", base.flagged_frames, with_live.flagged_frames, "same"),
        (
            "acquisition wall time, sweep (s)",
            f"{base.wall_time_s:.0f}",
            f"{with_live.wall_time_s - lv.finish_s:.0f}",
            "",
        ),
        ("acquisition process CPU time (s)", f"{cpu_base:.0f}", f"{cpu_live:.0f}", ""),
    ]
    for name, a, b, t in rows:
        print(f"{name:<{w}}{a!s:>12}{b!s:>12}   {t}")
    print()
    print(f"{'live worker':<{w}}{'value':>12}   target")
    n_done = {m: len(read_results(root / "with", m).estimates) for m in lv.methods}
    live_rows = [
        (
            "frames with results, per method",
            " ".join(str(v) for v in n_done.values()),
            f"{fig_live['frames']} each",
        ),
        ("frames left by a full queue (skipped)", lv.skipped, ""),
        ("backlog when the sweep ended (frames)", lv.backlog_after_sweep, ""),
        ("sweep end -> results for every frame (s)", f"{lv.finish_s:.1f}", "<= 60"),
        (
            "peak RSS, acquisition process (MiB)",
            f"{rss_parent:.0f}",
            f"(before the live run {rss_parent_before:.0f})",
        ),
        ("peak RSS, live worker process (MiB)", f"{lv.peak_rss_mb:.0f}", ""),
        ("peak RSS, largest idle helper (MiB)", f"{lv.helper_peak_rss_mb:.0f}", ""),
        (
            "CPU per frame in the live processes (s), per method",
            " ".join(
                f"{s.cpu_s / s.cpu_frames:.2f}" if s.cpu_frames else "-"
                for s in lv.methods.values()
            ),
            f"frame period {cfg.acquisition.step_deg / cfg.acquisition.speed_deg_s / args.time_scale:.2f} s",
        ),
        (
            "frames the live processes ran, per method",
            " ".join(str(s.cpu_frames) for s in lv.methods.values()),
            "(the rest: the backlog pool)",
        ),
        (
            "  of which the idle helpers ran",
            " ".join(str(s.helper_frames) for s in lv.methods.values()),
            f"({live_opts.idle_helpers} helper(s) at SCHED_IDLE)",
        ),
        (
            "  their pixels from the frame ring / all",
            f"{lv.ring_frames}/{lv.image_frames}",
            "(the rest decoded from the PNG)",
        ),
    ]
    for name, v, t in live_rows:
        print(f"{name:<{w}}{v!s:>12}   {t}")
    print(speed.describe(speed.measure(), "after"))
    for r in lv.runs.values():
        print(f"  {r}")
    for s in lv.methods.values():
        print(f"  {s.text()}")
    print()
    print("backlog over time (frames recorded without results of every method):")
    hist = lv.history
    step = max(1, len(hist) // 12)
    print(f"{'t (s)':>8}{'recorded':>10}{'done':>8}{'backlog':>9}{'skipped':>9}")
    for t, rec, done, skipped in [*hist[::step], *([hist[-1]] if (len(hist) - 1) % step else [])]:
        print(f"{t:8.0f}{rec:10d}{done:8d}{rec - done:9d}{skipped:9d}")
    print(
        f"{'end':>8}{len(hist):10d}{min(n_done.values(), default=0):8d}{0:9d}"
        f"{lv.skipped:9d}   (after {lv.finish_s:.0f} s)"
    )
    print()
    print(live_table(root / "with", cal, list(lv.methods)))
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
