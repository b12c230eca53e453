"""Benchmark of rigcore.pnp (P3P-RANSAC + LM) against OpenCV's solvePnPRansac + solvePnPRefineLM.

Seeded synthetic scenes, realistic for the rig: 50-200 points on a 0.1-0.3 m object at
1.0-2.5 m, the nominal ZED HD1080 camera (with distortion), Gaussian pixel noise of 0.1, 0.5
and 1 px, and 0, 10, 25 and 50 % outliers displaced 10-150 px from their true projection.
Every solver gets the raw distorted pixels, the same intrinsics and the same 4 px inlier
threshold and 0.999 confidence:

* ``labrig`` : :func:`rigcore.pnp.estimate_pose_ransac` (Lambda Twist in vectorised batches,
  MSAC + local optimisation, LM in raw pixels on the inliers);
* ``cv-p3p`` : ``cv2.solvePnPRansac(flags=cv2.SOLVEPNP_P3P)`` then ``cv2.solvePnPRefineLM``
  on its inliers;
* ``cv-magsac`` : ``cv2.solvePnPRansac(flags=cv2.USAC_MAGSAC)`` then ``cv2.solvePnPRefineLM``.

A trial succeeds when the solver returns a pose within 2 % of the range and 2 deg of the truth.
Printed per cell: success rate, median position error (mm) and rotation error (deg) over the
successes, median wall time (ms) and our time over OpenCV's (target: <= 1.5 x, with equal or
better accuracy). A second table runs initializer-sized problems (1000-3000 points, 50-70 %
outliers). Peak memory: tracemalloc peak of one labrig call on the largest problem, and the
process's maximum RSS.

Run: ``python bench/pnp.py [--trials 40] [--seed 0]``
"""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc
from collections.abc import Callable

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from rigcore import geometry as geo
from rigcore.optics import CameraModel, zed_hd1080_nominal
from rigcore.pnp import RansacOptions, estimate_pose_ransac, reprojection_jacobian

TIME_RATIO_TARGET = 1.5
THRESHOLD_PX = 4.0
CONFIDENCE = 0.999


def scene(rng: np.random.Generator, cam: CameraModel, n: int, outlier_frac: float,
          noise_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Model points (n, 3), measured pixels (n, 2), the true T_cam_model, the outlier mask."""
    while True:
        size = rng.uniform(0.1, 0.3)
        X = rng.uniform(-size / 2, size / 2, (n, 3))
        dist = rng.uniform(1.0, 2.5)
        T = geo.make_transform(Rotation.random(random_state=rng).as_matrix(),
                               [rng.uniform(-0.25, 0.25) * dist,
                                rng.uniform(-0.12, 0.12) * dist, dist])
        uv = cam.project(geo.transform_points(T, X))
        if cam.in_image(uv).all():
            break
    uv = uv + rng.normal(0.0, noise_px, uv.shape)
    k = int(round(outlier_frac * n))
    idx = rng.choice(n, k, replace=False)
    ang = rng.uniform(0.0, 2.0 * np.pi, k)
    uv[idx] += rng.uniform(10.0, 150.0, k)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    outliers = np.zeros(n, dtype=bool)
    outliers[idx] = True
    return X, uv, T, outliers


def noise_std(X: np.ndarray, uv: np.ndarray, T: np.ndarray, inliers: np.ndarray,
              cam: CameraModel, noise_px: float) -> tuple[float, float]:
    """Position (m) and rotation (rad) std devs the noise alone allows (Cramer-Rao bound)."""
    _, J = reprojection_jacobian(T, X[inliers], uv[inliers], cam)
    Jf = J.reshape(-1, 6)
    C = noise_px**2 * np.linalg.inv(Jf.T @ Jf)
    return float(np.sqrt(np.trace(C[3:, 3:]))), float(np.sqrt(np.trace(C[:3, :3])))


def solve_labrig(X, uv, cam, seed):
    res = estimate_pose_ransac(X, uv, cam, RansacOptions(max_reproj_error_px=THRESHOLD_PX,
                                                         confidence=CONFIDENCE), rng=seed)
    return (res.T_cam_model, res.inliers) if res.success else (None, None)


def _solve_cv(flags: int) -> Callable:
    def solve(X, uv, cam, seed):
        cv2.setRNGSeed(int(seed))
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X, uv, cam.K, cam.dist, iterationsCount=10000, reprojectionError=THRESHOLD_PX,
            confidence=CONFIDENCE, flags=flags)
        if not ok or inl is None or len(inl) < 4:
            return None, None
        i = inl[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(X[i], uv[i], cam.K, cam.dist, rvec, tvec)
        mask = np.zeros(len(X), dtype=bool)
        mask[i] = True
        return geo.make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()), mask
    return solve


SOLVERS: dict[str, Callable] = {
    "labrig": solve_labrig,
    "cv-p3p": _solve_cv(cv2.SOLVEPNP_P3P),
    "cv-magsac": _solve_cv(cv2.USAC_MAGSAC),
}


def run_cell(rng, cam, trials, n_range, outlier_frac, noise_px):
    """Per solver: success flags, errors (m, rad), errors over the noise bound, inlier
    recall and outlier leakage, times (s)."""
    keys = ("ok", "pos", "rot", "pos_n", "rot_n", "recall", "leak", "time")
    out = {name: {k: [] for k in keys} for name in SOLVERS}
    for trial in range(trials):
        n = int(rng.integers(n_range[0], n_range[1] + 1))
        X, uv, T, outliers = scene(rng, cam, n, outlier_frac, noise_px)
        s_pos, s_rot = noise_std(X, uv, T, ~outliers, cam, noise_px)
        names = list(SOLVERS)
        rng.shuffle(names)  # interleave, so load changes on a shared machine hit all alike
        for name in names:
            t0 = time.perf_counter()
            T_est, inl = SOLVERS[name](X, uv, cam, trial)
            dt = time.perf_counter() - t0
            rec = out[name]
            rec["time"].append(dt)
            if T_est is None:
                rec["ok"].append(False)
                continue
            pe = geo.position_error(T_est[:3, 3], T[:3, 3])
            re = geo.rotation_error_rad(T_est, T)
            good = pe < 0.02 * T[2, 3] and re < np.radians(2.0)
            rec["ok"].append(good)
            if good:
                rec["pos"].append(pe)
                rec["rot"].append(re)
                rec["pos_n"].append(pe / s_pos)
                rec["rot_n"].append(re / s_rot)
                rec["recall"].append(np.mean(inl[~outliers]))
                if outliers.any():
                    rec["leak"].append(np.mean(inl[outliers]))
    return out


def _med(v) -> float:
    return float(np.median(v)) if len(v) else float("nan")


def print_table(title: str, rows: list[tuple[str, dict]]) -> None:
    names = list(SOLVERS)
    print(f"\n{title}")
    head = f"{'case':<18}"
    for name in names:
        head += f" | {name + ' ok%':>12} {'pos mm':>7} {'rot deg':>8} {'ms':>6}"
    head += f" | {'t/p3p':>6} {'t/magsac':>8}"
    print(head)
    print("-" * len(head))
    ratios_p3p, ratios_mag, acc = [], [], []
    for case, out in rows:
        line = f"{case:<18}"
        for name in names:
            r = out[name]
            line += (f" | {100 * np.mean(r['ok']):>12.1f} {1e3 * _med(r['pos']):>7.3f} "
                     f"{np.degrees(_med(r['rot'])):>8.4f} {1e3 * _med(r['time']):>6.2f}")
        t_ours = _med(out["labrig"]["time"])
        rp, rm = t_ours / _med(out["cv-p3p"]["time"]), t_ours / _med(out["cv-magsac"]["time"])
        ratios_p3p.append(rp)
        ratios_mag.append(rm)
        line += f" | {rp:>6.2f} {rm:>8.2f}"
        print(line)
        acc.append((out["labrig"], out["cv-p3p"], out["cv-magsac"]))
    print(f"time ratio labrig/OpenCV: median {np.median(ratios_p3p):.2f} vs cv-p3p, "
          f"{np.median(ratios_mag):.2f} vs cv-magsac (target <= {TIME_RATIO_TARGET})")
    for label, k in (("position", "pos"), ("rotation", "rot")):
        better = [
            sum(_med(a[k]) <= _med(b[k]) * 1.0001 for b in (p, m)) for a, p, m in acc
        ]
        print(f"{label}: labrig median error <= OpenCV's in {sum(better)} of {2 * len(acc)} "
              "(cell, peer) pairs")
    print("over all scenes of the table (successes):")
    print(f"  {'solver':<10} {'ok %':>6} {'pos/CRB':>8} {'rot/CRB':>8} {'RMS pos/CRB':>12} "
          f"{'inlier recall %':>16} {'outliers kept %':>16}")
    for name in names:
        cat = {k: np.concatenate([np.asarray(out[name][k], dtype=float) for _, out in rows])
               for k in ("ok", "pos_n", "rot_n", "recall", "leak")}
        print(f"  {name:<10} {100 * cat['ok'].mean():>6.1f} {np.median(cat['pos_n']):>8.3f} "
              f"{np.median(cat['rot_n']):>8.3f} {np.sqrt(np.mean(cat['pos_n'] ** 2)):>12.3f} "
              f"{100 * cat['recall'].mean():>16.2f} "
              f"{100 * cat['leak'].mean() if len(cat['leak']) else 0.0:>16.3f}")
    print("  (x/CRB: error over the std dev the noise alone allows on the true inliers; "
          "an ML estimate on all true inliers gives RMS pos/CRB ~ 1)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40, help="scenes per cell")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cam = zed_hd1080_nominal()
    rng = np.random.default_rng(args.seed)
    cv2.setNumThreads(1)  # the machine is shared; numpy runs on one core too
    # warm-up (imports, first-call allocations)
    X, uv, _, _ = scene(rng, cam, 100, 0.25, 0.5)
    for solver in SOLVERS.values():
        solver(X, uv, cam, 0)

    print(f"rigcore.pnp vs OpenCV {cv2.__version__}: {args.trials} scenes per cell, "
          f"threshold {THRESHOLD_PX} px, confidence {CONFIDENCE}, 1 thread")
    rows = []
    for noise in (0.1, 0.5, 1.0):
        for frac in (0.0, 0.1, 0.25, 0.5):
            out = run_cell(rng, cam, args.trials, (50, 200), frac, noise)
            rows.append((f"{noise:.1f}px {int(100 * frac):>2}% out", out))
    print_table("rig scenes: 50-200 points, 0.1-0.3 m object at 1.0-2.5 m", rows)

    big = []
    for frac in (0.5, 0.7):
        out = run_cell(rng, cam, max(5, args.trials // 4), (1000, 3000), frac, 1.0)
        big.append((f"1.0px {int(100 * frac):>2}% N=1-3k", out))
    print_table("initializer-sized problems: 1000-3000 points, 1 px noise", big)

    X, uv, _, _ = scene(rng, cam, 3000, 0.7, 1.0)
    tracemalloc.start()
    solve_labrig(X, uv, cam, 0)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak memory: rigcore.pnp tracemalloc peak {peak / 2**20:.1f} MiB on 3000 points "
          f"at 70 % outliers; process max RSS {rss_mb:.0f} MiB")


if __name__ == "__main__":
    main()
