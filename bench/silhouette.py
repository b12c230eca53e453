"""Benchmark of the silhouette-matching initializer on a simulated 360 deg sweep.

The simulated lab (``drivers.world.SimWorld`` with a manual clock) turns the target at
1.5 deg/s; the simulated ZED (``drivers.camera.sim.SimRenderer``) renders the left eye every
0.84 deg (429 frames for 360 deg), one frame at a time. The initializer gets only what the
rig has: the raw image, the intrinsics of the (simulated) factory calibration, the nominal
target model with its view database, and the coarse range prior (the rig's nominal
1.63 m). The true ``T_cam_model`` of every frame (``RenderRecord``) is used for scoring only.

Printed: database build time, success rate (E_T < 30 cm and E_R < 10 deg), mean errors of
the successes, median time per frame (wall and CPU, one thread), false positives (a pose
reported as found but wrong), the reasons of the failures, and peak memory, each with the
reference figure (Chiodini et al., Table I: 35 %, 14 cm, 5.7 deg) and the target beside it.
In the same run, our shape-context distance is compared with OpenCV's
``cv2.createShapeContextDistanceExtractor`` (opencv-contrib-python-headless, installed only
in its own virtual environment, ``/tmp/venv-contrib`` by default, run as a peer process on
the same contour pairs): time per comparison and whether both pick the same best view
among each frame's shape-context candidates. The view is handed to OpenCV at the measured
silhouette's scale (OpenCV normalises both shapes by the first one's mean distance), and
both shapes are turned by 1e-5 rad, off the angle-0 bin edge that OpenCV's binning misses
(it drops pairs exactly to the right); the largest change that turn makes to our
distances is printed. Two OpenCV configurations: its default (3 thin-plate-spline
iterations and a bending-energy term: another distance) and the plain shape-context cost
that ours computes.

Seeds other than 0 lay the lab's clutter out differently (``--seed``).

Run: ``python bench/silhouette.py [--frames 429] [--step-deg 0.84] [--seed 0]
[--compare-every 10] [--no-contrib] [--venv /tmp/venv-contrib] [--no-prior]``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core, as the target says

import argparse  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from drivers.camera.sim import SimCameraSettings, SimRenderer, sim_factory_calibration  # noqa: E402
from drivers.world import ManualClock, SimWorld  # noqa: E402
from labrig.dbcache import load_or_build  # noqa: E402
from poseinit.result import reason_kind  # noqa: E402
from poseinit.silhouette.database import (  # noqa: E402
    DatabaseOptions,
    ViewDatabase,
    ViewGrid,
    build_database,
    database_key,
)
from poseinit.silhouette.initializer import SilhouetteInitializer  # noqa: E402
from poseinit.silhouette.shape_context import (  # noqa: E402
    chi2_cost,
    match_shape_contexts,
    nearest_neighbour_distance,
    rotate_points,
    shape_context,
)
from rigcore import geometry as g  # noqa: E402

if str(Path(__file__).resolve().parent) not in sys.path:  # the machine-speed reference
    sys.path.append(str(Path(__file__).resolve().parent))
import _speed as speed  # noqa: E402

EDGE_TURN_RAD = 1e-5
PEER = Path(__file__).resolve().parent / "_sc_contrib_peer.py"
REF = {"success": 35.0, "et_cm": 14.0, "er_deg": 5.7}
TARGET = {"success": 75.0, "et_cm": 5.0, "er_deg": 2.0, "time_s": 0.3, "build_s": 60.0,
          "speedup": 5.0, "agree": 90.0}


def start_sweep(world: SimWorld, speed_deg_s: float = 1.5) -> float:
    """Put the stage at mechanical angle 0, turning at the sweep's speed; returns t0."""
    stage = world.stage
    offset = world.stage_angle_rad() - stage.state()[0]
    end = stage.move_to(-offset)
    world.clock.t = end + 0.5
    stage.move_velocity(math.radians(speed_deg_s))
    return world.clock.now() + 1.0  # past the acceleration


def contrib_python(venv: Path) -> tuple[Path | None, str]:
    """The venv's python with opencv-contrib, making the venv if needed; or a reason."""
    py = venv / "bin" / "python"
    probe = [str(py), "-c", "import cv2; cv2.createShapeContextDistanceExtractor"]
    try:
        if py.exists() and subprocess.run(probe, capture_output=True, timeout=60).returncode == 0:
            return py, ""
        if not py.exists():
            r = subprocess.run([sys.executable, "-m", "venv", str(venv)], capture_output=True,
                               text=True, timeout=300)
            if r.returncode != 0:
                return None, f"cannot make the venv {venv}: {r.stderr.strip()[-200:]}"
        r = subprocess.run([str(py), "-m", "pip", "install", "-q",
                            "opencv-contrib-python-headless", "numpy"],
                           capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            return None, f"pip install in {venv} failed: {r.stderr.strip()[-200:]}"
        if subprocess.run(probe, capture_output=True, timeout=60).returncode != 0:
            return None, "the contrib venv's cv2 has no createShapeContextDistanceExtractor"
        return py, ""
    except (OSError, subprocess.TimeoutExpired) as e:
        return None, f"{type(e).__name__}: {e}"


def our_distance_timed(a: np.ndarray, b_hist: np.ndarray, params) -> tuple[float, float]:
    """Our shape-context distance of samples ``a`` to a view (its stored histograms), and
    the seconds it took (descriptors of ``a``, chi-square costs, the distance and the
    Hungarian assignment that gives the correspondences)."""
    t0 = time.perf_counter()
    h = shape_context(a, params)
    d = match_shape_contexts(h, b_hist, cost=chi2_cost(h, b_hist)).distance
    return d, time.perf_counter() - t0


def view_descriptor_seconds(b: np.ndarray, params) -> float:
    """Seconds to describe a view's samples: the database holds them precomputed, OpenCV
    computes them on every call (printed beside ours for a like-for-like figure)."""
    t0 = time.perf_counter()
    shape_context(b, params)
    return time.perf_counter() - t0


def mean_distance(P: np.ndarray) -> float:
    """Mean of all N^2 pairwise distances of points (N, 2), pixels."""
    P = np.asarray(P, dtype=float)
    return float(np.linalg.norm(P[:, None] - P[None], axis=-1).mean())


def to_mean_distance(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``b`` scaled about its centroid to the mean pairwise distance of ``a``.

    OpenCV normalises both shapes by the FIRST one's mean distance (ours each by its own):
    handing it the view at the measured silhouette's scale makes the two normalisations
    the same, as a user of OpenCV would for a scale-free comparison."""
    c = np.asarray(b, dtype=float).mean(axis=0)
    return (np.asarray(b, dtype=float) - c) * (mean_distance(a) / mean_distance(b)) + c


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=None,
                    help="frames to process (default: the whole sweep)")
    ap.add_argument("--sweep-deg", type=float, default=360.0)
    ap.add_argument("--step-deg", type=float, default=0.84)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--range-prior-m", type=float, default=1.63)
    ap.add_argument("--no-prior", action="store_true",
                    help="estimate without a range prior (estimate(image, None))")
    ap.add_argument("--compare-every", type=int, default=10,
                    help="compare the shape-context distances on every k-th frame")
    ap.add_argument("--no-contrib", action="store_true", help="skip the OpenCV comparison")
    ap.add_argument("--venv", default="/tmp/venv-contrib")
    args = ap.parse_args(argv)
    if args.no_prior:
        args.range_prior_m = None
    cv2.setNumThreads(1)

    world = SimWorld.create(clock=ManualClock(0.0), seed=args.seed)
    settings = SimCameraSettings(seed=args.seed)
    renderer = SimRenderer(world, settings)
    camera = sim_factory_calibration(world, settings).camera_model("HD1080", "left")
    model = world.target_nominal

    # the database: built (timed), then stored and read back through the app-layer cache
    grid, dopts = ViewGrid(), DatabaseOptions()
    t0 = time.perf_counter()
    db = build_database(model, camera, grid, dopts)
    build_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as cache:
        key = database_key(model, camera, grid, dopts)
        load_or_build(key, db.to_bytes, cache, prefix="silhouette-db")
        t0 = time.perf_counter()
        db = ViewDatabase.from_bytes(load_or_build(key, db.to_bytes, cache,
                                                   prefix="silhouette-db"))
        load_s = time.perf_counter() - t0
    init = SilhouetteInitializer(model, camera, db)

    # frames at 0, step, 2 step, ... below the sweep length: 429 for 360 deg at 0.84 deg
    n_all = int(math.floor(args.sweep_deg / args.step_deg - 1e-9)) + 1
    n = n_all if args.frames is None else min(n_all, args.frames)
    period = args.step_deg / 1.5
    ref0 = speed.measure()
    print(speed.describe(ref0, "before"), flush=True)
    t_start = start_sweep(world)
    print(f"silhouette benchmark: {n} frames every {args.step_deg} deg "
          f"({n_all} in {args.sweep_deg:g} deg), database {len(db)} views, seed {args.seed}",
          flush=True)

    et, er, wall, cpu = [], [], [], []
    ok = np.zeros(n, dtype=bool)
    found = np.zeros(n, dtype=bool)
    reasons: collections.Counter = collections.Counter()
    pairs_a, pairs_b, pair_frame, pair_view, ours_d, ours_t = [], [], [], [], [], []
    turn_change: list[float] = []
    view_t: list[float] = []
    params = db.options.shape_context
    H_db = db.shape_contexts()
    for k in range(n):
        eye = renderer.render_at(t_start + k * period, counter=k)
        image, T_true = eye.image, eye.record.T_cam_model
        c0, w0 = time.process_time(), time.perf_counter()
        res = init.estimate(image, range_prior_m=args.range_prior_m)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        found[k] = res.success
        if res.success:
            e_t = g.position_error(res.T_cam_model[:3, 3], T_true[:3, 3])
            e_r = math.degrees(g.rotation_error_rad(res.T_cam_model, T_true))
            ok[k] = e_t < 0.30 and e_r < 10.0
            if ok[k]:
                et.append(e_t)
                er.append(e_r)
        else:
            reasons[reason_kind(res.reason)] += 1
        if args.compare_every > 0 and k % args.compare_every == 0:
            desc, matches, _ = init.match(image, args.range_prior_m)
            for m in matches:
                a = rotate_points(desc.samples, -m.roll_rad, desc.moments.centroid)
                d, dt = our_distance_timed(a, H_db[m.view], params)
                view_t.append(view_descriptor_seconds(db.samples_uv[m.view], params))
                # OpenCV's angular bins miss the angle-0 edge (atan2 + pi lands on 2 pi +
                # eps, past its last bin): it drops the pairs exactly to the right, ~2 % of
                # a pixel contour's. Both shapes are turned by EDGE_TURN_RAD, which moves
                # them off that edge and leaves our histograms as they were (checked)
                # (centred, so that float32 keeps the small turn: shape contexts ignore
                # translation)
                b = to_mean_distance(db.samples_uv[m.view], a)
                a_t = rotate_points(a - a.mean(axis=0), EDGE_TURN_RAD, (0.0, 0.0))
                b_t = rotate_points(b - b.mean(axis=0), EDGE_TURN_RAD, (0.0, 0.0))
                d_t = nearest_neighbour_distance(chi2_cost(shape_context(a_t, params),
                                                           shape_context(b_t, params)))
                turn_change.append(abs(d_t - d))
                pairs_a.append(a_t.astype(np.float32))
                pairs_b.append(b_t.astype(np.float32))
                pair_frame.append(k)
                pair_view.append(m.view)
                ours_d.append(d)
                ours_t.append(dt)
        if (k + 1) % 50 == 0:
            print(f"  {k + 1}/{n} frames, success so far {100 * ok[:k + 1].mean():.1f} %",
                  flush=True)
        del image, eye

    succ = 100.0 * ok.mean() if n else float("nan")
    fp = int((found & ~ok).sum())
    print()
    print(f"{'':28s}{'ours':>14s}{'reference':>12s}{'target':>12s}")
    print(f"{'database build':28s}{build_s:12.1f} s{'':>12s}{'< 60 s':>12s}   "
          f"({len(db)} views; read back from the cache in {load_s:.2f} s)")
    print(f"{'success rate':28s}{succ:12.1f} %{REF['success']:10.0f} %{'>= 75 %':>12s}   "
          f"({int(ok.sum())} of {n}: E_T < 30 cm and E_R < 10 deg)")
    if et:
        print(f"{'mean E_T of the successes':28s}{100 * np.mean(et):11.1f} cm"
              f"{REF['et_cm']:9.0f} cm{'<= 5 cm':>12s}")
        print(f"{'mean E_R of the successes':28s}{np.mean(er):10.2f} deg"
              f"{REF['er_deg']:8.1f} deg{'<= 2 deg':>12s}")
    print(f"{'median time per frame':28s}{np.median(wall):12.3f} s{'':>12s}{'<= 0.3 s':>12s}   "
          f"(CPU {np.median(cpu):.3f} s, one thread; p90 wall {np.percentile(wall, 90):.3f} s)")
    ref = 0.5 * (ref0.total_s + speed.measure().total_s)
    print(f"{'CPU per frame (ref. units)':28s}{np.median(cpu) / ref:12.3f}     median, p95 "
          f"{np.percentile(cpu, 95) / ref:.3f} (CPU-s over the machine-speed reference, "
          f"{ref:.3f} CPU-s on this run)")
    print(f"{'false positives':28s}{fp:14d}   (pose reported but wrong)")
    print(f"{'reported failures':28s}{int((~found).sum()):14d}")
    for r, c in reasons.most_common(6):
        print(f"    {c:4d}  {r}")
    print(f"{'peak memory (RSS)':28s}"
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:11.0f} MB   "
          "(renderer, database and one frame at a time)")

    checks = [("success", succ >= TARGET["success"]),
              ("mean E_T", bool(et) and 100 * np.mean(et) <= TARGET["et_cm"]),
              ("mean E_R", bool(er) and np.mean(er) <= TARGET["er_deg"]),
              ("time", np.median(cpu) <= TARGET["time_s"]),
              ("database build", build_s < TARGET["build_s"])]
    print("targets: " + ", ".join(f"{k} {'met' if ok_ else 'MISSED'}" for k, ok_ in checks))

    # ---------------------------------------------------------------- OpenCV comparison
    print()
    if args.no_contrib or not pairs_a:
        print("shape-context comparison with OpenCV: skipped: "
              + ("--no-contrib" if args.no_contrib else "no frame had matches"))
        return 0
    py, why = contrib_python(Path(args.venv))
    if py is None:
        print(f"shape-context comparison with OpenCV: skipped: {why}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "pairs.npz"
        np.savez(f, a=np.array(pairs_a), b=np.array(pairs_b))
        r = subprocess.run([str(py), str(PEER), str(f)], capture_output=True, text=True,
                           timeout=3600)
    if r.returncode != 0:
        print(f"shape-context comparison with OpenCV: skipped: the peer failed: "
              f"{r.stderr.strip()[-300:]}")
        return 0
    peer = json.loads(r.stdout)
    frames = np.array(pair_frame)
    views = np.array(pair_view)
    ours = np.array(ours_d)
    t_ours = float(np.median(ours_t))
    print(f"shape-context distance vs OpenCV {peer['opencv']} ShapeContextDistanceExtractor "
          f"(5 x 12 bins, radii 1/8..2), {len(pairs_a)} (measured, view) pairs from "
          f"{len(np.unique(frames))} frames (each frame's shape-context candidates):")
    print(f"{'  ours':28s}{1e3 * t_ours:10.2f} ms per comparison (descriptors, chi-square "
          "costs, distance, Hungarian assignment)")
    t_view = float(np.median(view_t))
    print(f"{'  ours, view described too':28s}{1e3 * (t_ours + t_view):10.2f} ms per comparison "
          "(as OpenCV works: both shapes described on every call)")
    print(f"  (inputs turned by {EDGE_TURN_RAD:g} rad off OpenCV's degenerate angle edge; our "
          f"distances change by at most {max(turn_change):.1e} with it)")
    for name in ("default", "aligned"):
        cfg = peer[name]
        cvd = np.array(cfg["distances"])
        # a frame's candidates can hold one view at two rolls: the VIEW chosen is compared
        # frames whose candidates are one view only agree by construction: left out
        sels = [sel for sel in (np.nonzero(frames == k)[0] for k in np.unique(frames))
                if len(np.unique(views[sel])) >= 2]
        same = [views[sel[np.argmin(ours[sel])]] == views[sel[np.argmin(cvd[sel])]]
                for sel in sels]
        t_cv = float(cfg["seconds_per_comparison"])
        rho = float(np.corrcoef(ours, cvd)[0, 1]) if len(ours) > 2 else float("nan")
        print(f"  OpenCV {name:8s} ({cfg['iterations']} it., bending {cfg['bending_energy_weight']:g})"
              f"{1e3 * t_cv:8.2f} ms   speed-up {t_cv / t_ours:5.1f}x "
              f"({t_cv / (t_ours + t_view):.1f}x with the view described; target >= "
              f"{TARGET['speedup']:g}x)   same best view {100 * np.mean(same):5.1f} % of "
              f"{len(same)} frames with 2+ views (target >= {TARGET['agree']:g} %)   "
              f"correlation {rho:+.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
