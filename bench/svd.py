"""Benchmark of the SVD pose initializer on a simulated 360 deg stage sweep.

Renders the simulated lab (``bench/_simsweep.py``: the as-built CubeSat on the turning
stage, clutter, lamp, noise, motion blur, vignetting, lens distortion) one frame at a
time, runs :class:`poseinit.svd.SvdInitializer` on each raw left-eye image with the rig's
factory intrinsics, the NOMINAL target model and the rig's nominal range as the coarse
prior, and scores the estimates against the world's true ``T_cam_model`` (scoring only).

Prints the success rate (E_T < 30 cm and E_R < 10 deg, Chiodini et al. Sec. IV), the mean
errors of the successes, the median and 95th-percentile time per frame (CPU time of the
estimate on one core: BLAS and OpenCV are limited to one thread), with the reference
experiment's figures and this project's targets beside them, the failure reasons, and the
peak memory.

Run: ``python bench/svd.py`` (all 429 frames, a few minutes), ``--every 4`` for a quick
look, ``--no-prior`` to run without the range prior (the ROI's range estimate instead),
``--prior-off 20`` for a prior 20 % longer than the true range (-20: shorter). Other labs:
``--distance-mm 2500 --lighting sun --background curtain`` (the ``simulation:`` keys; the
prior is then the set distance, off by ``--prior-off``). Tune on seeds 0-4 only: the
held-out seeds 100+ are for ``bench/generalization.py``.
"""

from __future__ import annotations

import os

# one core: set before numpy / OpenCV start their thread pools
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import collections  # noqa: E402
import importlib.util  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

_HERE = Path(__file__).resolve().parent
# the sweep helper loaded by its path (the tests import this script from the repository root)
_spec = importlib.util.spec_from_file_location("_simsweep", _HERE / "_simsweep.py")
_simsweep = importlib.util.module_from_spec(_spec)
sys.modules["_simsweep"] = _simsweep
_spec.loader.exec_module(_simsweep)
SimSweep, frame_count = _simsweep.SimSweep, _simsweep.frame_count
if str(_HERE) not in sys.path:  # the machine-speed reference beside this script
    sys.path.append(str(_HERE))
import _speed as speed  # noqa: E402

from poseinit.result import reason_kind  # noqa: E402
from poseinit.svd import SvdInitializer  # noqa: E402
from rigcore.geometry import position_error, rotation_error_rad  # noqa: E402

REFERENCE = {"success": 27.0, "e_t_cm": 10.0, "e_r_deg": 4.7}  # Chiodini et al., Tab. I
TARGET = {"success": 65.0, "e_t_cm": 5.0, "e_r_deg": 2.0, "time_s": 0.5}
SUCCESS_T_M, SUCCESS_R_DEG = 0.30, 10.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    ap.add_argument("--sweep-deg", type=float, default=360.0)
    ap.add_argument("--step-deg", type=float, default=0.84)
    ap.add_argument("--every", type=int, default=1, help="use every n-th frame only")
    ap.add_argument("--no-prior", action="store_true", help="no range prior (ROI range instead)")
    ap.add_argument("--prior-off", type=float, default=0.0,
                    help="the prior is the set distance times (1 + this / 100)")
    ap.add_argument("--distance-mm", type=float, default=None,
                    help="simulation.target_distance_mm (default: the built-in sweep's 1630)")
    ap.add_argument("--lighting", choices=["lamp", "sun", "dim"], default=None)
    ap.add_argument("--background", choices=["clutter", "curtain", "wall"], default=None)
    ap.add_argument("--debug-dir", type=Path, default=None,
                    help="write the debug images of the failed frames here")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)

    sim = None
    if args.distance_mm is not None or args.lighting or args.background:
        from rigcore.config import SimulationConfig

        kw = {"seed": args.seed}
        if args.distance_mm is not None:
            kw["target_distance_mm"] = args.distance_mm
        if args.lighting:
            kw["lighting"] = args.lighting
        if args.background:
            kw["background"] = args.background
        sim = SimulationConfig(**kw)
    sweep = SimSweep(seed=args.seed, sweep_deg=args.sweep_deg, step_deg=args.step_deg,
                     simulation=sim)
    camera = sweep.camera  # the factory calibration, as on the rig
    init = SvdInitializer(sweep.model, camera)
    nominal = sweep.nominal_range_m if sim is None else sim.target_distance_mm / 1000.0
    prior = None if args.no_prior else nominal * (1.0 + args.prior_off / 100.0)
    indices = range(0, frame_count(args.sweep_deg, args.step_deg), max(1, args.every))
    n = len(indices)
    lab = "built-in lab" if sim is None else (
        f"{sim.target_distance_mm:g} mm, {sim.lighting}, {sim.background}")
    print(f"SVD pose initializer, simulated sweep: {args.sweep_deg:g} deg, a frame every "
          f"{args.step_deg:g} deg, {n} frames (seed {args.seed}, "
          f"{'tuning' if args.seed < 100 else 'held-out'}; {lab}), range prior "
          f"{'none' if prior is None else f'{prior:.2f} m'}", flush=True)

    ref0 = speed.measure()
    print(speed.describe(ref0, "before"), flush=True)
    # peak memory of one estimate (traced once, untimed: tracing slows numpy down)
    first = sweep.frame(indices[0])
    tracemalloc.start()
    init.estimate(first.image, prior)
    _, peak_trace = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    e_t, e_r, cpu, wall = [], [], [], []
    reasons: collections.Counter[str] = collections.Counter()
    t_start = time.perf_counter()
    for k, frame in enumerate(sweep.frames(indices)):
        c0, w0 = time.process_time(), time.perf_counter()
        res = init.estimate(frame.image, prior, debug=args.debug_dir is not None)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        T = frame.T_cam_model_true
        if res.success:
            et = float(position_error(res.T_cam_model[:3, 3], T[:3, 3]))
            er = float(np.degrees(rotation_error_rad(res.T_cam_model[:3, :3], T[:3, :3])))
            if not (et < SUCCESS_T_M and er < SUCCESS_R_DEG):
                reasons["pose found but wrong (E_T >= 30 cm or E_R >= 10 deg)"] += 1
        else:
            et = er = float("inf")
            reasons[reason_kind(res.reason)] += 1
        e_t.append(et)
        e_r.append(er)
        ok = et < SUCCESS_T_M and er < SUCCESS_R_DEG
        if args.debug_dir is not None and not ok:
            args.debug_dir.mkdir(parents=True, exist_ok=True)
            for name, img in res.debug.items():
                cv2.imwrite(str(args.debug_dir / f"{frame.index:03d}_{name}.png"), img)
        if (k + 1) % 50 == 0:
            done = (np.array(e_t) < SUCCESS_T_M) & (np.array(e_r) < SUCCESS_R_DEG)
            print(f"  {k + 1}/{n} frames, success so far {100 * done.mean():.1f} %, "
                  f"{time.perf_counter() - t_start:.0f} s", flush=True)

    e_t_a, e_r_a = np.array(e_t), np.array(e_r)
    ok = (e_t_a < SUCCESS_T_M) & (e_r_a < SUCCESS_R_DEG)
    rate = 100.0 * ok.mean()
    mt = 100.0 * e_t_a[ok].mean() if ok.any() else float("nan")
    mr = e_r_a[ok].mean() if ok.any() else float("nan")
    cpu_a, wall_a = np.array(cpu), np.array(wall)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    def mark(good: bool) -> str:
        return "ok" if good else "MISSED"

    print()
    print(f"{'':34s}{'this run':>14s}{'reference':>12s}{'target':>12s}")
    print(f"{'success rate (E_T<30cm, E_R<10deg)':34s}{rate:13.1f}%{REFERENCE['success']:11.0f}%"
          f"{'>= 65%':>12s}  {mark(rate >= TARGET['success'])}")
    print(f"{'mean E_T of the successes':34s}{mt:11.2f} cm{REFERENCE['e_t_cm']:9.0f} cm"
          f"{'<= 5 cm':>12s}  {mark(mt <= TARGET['e_t_cm'])}")
    print(f"{'mean E_R of the successes':34s}{mr:10.2f} deg{REFERENCE['e_r_deg']:8.1f} deg"
          f"{'<= 2 deg':>12s}  {mark(mr <= TARGET['e_r_deg'])}")
    print(f"{'median E_T / E_R of the successes':34s}"
          f"{100 * np.median(e_t_a[ok]) if ok.any() else float('nan'):8.2f} cm / "
          f"{np.median(e_r_a[ok]) if ok.any() else float('nan'):.2f} deg")
    print(f"{'time per frame, median (CPU)':34s}{np.median(cpu_a):12.3f} s{'-':>12s}"
          f"{'<= 0.5 s':>12s}  {mark(np.median(cpu_a) <= TARGET['time_s'])}")
    print(f"{'time per frame, 95th pct (CPU)':34s}{np.percentile(cpu_a, 95):12.3f} s{'-':>12s}"
          f"{'<= 0.5 s':>12s}  {mark(np.percentile(cpu_a, 95) <= TARGET['time_s'])}")
    ref = 0.5 * (ref0.total_s + speed.measure().total_s)
    print(f"{'time per frame, median / p95 (ref.)':34s}{np.median(cpu_a) / ref:8.3f} / "
          f"{np.percentile(cpu_a, 95) / ref:.3f} reference units (CPU-s over the machine-speed "
          f"reference, {ref:.3f} CPU-s on this run)")
    print(f"{'time per frame, median / p95 (wall)':34s}{np.median(wall_a):8.3f} / "
          f"{np.percentile(wall_a, 95):.3f} s")
    print(f"{'peak memory of one estimate':34s}{peak_trace / 2**20:11.1f} MB (tracemalloc)")
    print(f"{'peak RSS of the benchmark process':34s}{rss_mb:11.1f} MB (renderer included)")
    print(f"successes: {int(ok.sum())}/{n}; reference: 126/475 (Chiodini et al., Tab. I)")
    if reasons:
        print("failures:")
        for why, cnt in reasons.most_common():
            print(f"  {cnt:4d}  {why}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
