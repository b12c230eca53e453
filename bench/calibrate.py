"""Benchmark of ``labrig calibrate`` on the simulated rig (30 images, 10 markers, >= 50 seeds).

Prints, side by side: marker-centre RMS error of the raw Hough centres and of the
refined centres (target: refined <= 0.05 px); the error of our T_support_cam over
the seeds at the 95.45th percentile (target <= 1 mm and 0.05 deg) and the same for
cv2.calibrateRobotWorldHandEye (Li) and cv2.calibrateHandEye (Park) fed with the
same per-image poses; how often the truth lies inside our reported 95.45 % bounds
(target 95.45 % +- 3 points); the run time per calibration (target < 5 s); peak memory.

``--camera synthetic`` (default) renders the marker spheres with
:mod:`calibration.synthetic` (cluttered background, 10 markers) and calibrates with
the true intrinsics. ``--camera sim`` renders the calibration scene with the
simulated ZED (:mod:`drivers.camera.sim`: the world's 12-marker field, the dimmed
target with its own markers, the lab) and calibrates twice: with the true
intrinsics, and with the simulated factory calibration that a recorded session
carries (whose principal-point error, ~1 px, turns the optical frame by ~0.04 deg:
an input error the images cannot reveal), the factory file's error size given to
the Monte Carlo (``SolveOptions.intrinsics_sigma``) so that the bounds include it.

Run:  python bench/calibrate.py [--seeds 50] [--images 30] [--markers 10] [--camera sim]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration.markers import MarkerDetectorOptions, hough_candidates, match_to_truth  # noqa: E402
from calibration.pipeline import CalibrationOptions, calibrate  # noqa: E402
from calibration.solve import (  # noqa: E402
    P_K2,
    ZED_FACTORY_SIGMA,
    SolveOptions,
    error_vector,
    hand_eye_li,
    hand_eye_park,
)
from calibration.synthetic import (  # noqa: E402
    SyntheticCalibration,
    simulate_calibration,
)
from drivers.world import calibration_truth  # noqa: E402
from rigcore import geometry as g  # noqa: E402
from rigcore.optics import CameraModel, zed_hd1080_nominal  # noqa: E402

PRIOR = g.translation([0.0, 0.05, -0.03])  # the nominal bracket: a few cm and deg off the truth


def synthetic_rig(seed: int, n_images: int, n_markers: int) -> SyntheticCalibration:
    return simulate_calibration(*calibration_truth(seed, n_images, n_markers), rng=seed + 1000)


def simcam_rig(seed: int, n_images: int) -> tuple[SyntheticCalibration, CameraModel]:
    """Images from the simulated ZED; (rig with the TRUE camera, the factory calibration's model)."""
    from drivers.camera.sim import sim_factory_calibration, simulated_calibration

    rig, world = simulated_calibration(seed, n_images)
    return rig, sim_factory_calibration(world).camera_model("HD1080", "left")


@dataclass
class Tally:
    """Figures of one configuration over the seeds."""

    ours: list = field(default_factory=list)
    li: list = field(default_factory=list)
    park: list = field(default_factory=list)
    inside: list = field(default_factory=list)
    inside_axes: list = field(default_factory=list)
    times: list = field(default_factory=list)
    cpu: list = field(default_factory=list)
    e_ref: list = field(default_factory=list)
    e_hough: list = field(default_factory=list)
    fails: int = 0


def evaluate(t: Tally, rig: SyntheticCalibration, cam: CameraModel, seed: int, centres: bool,
             options: CalibrationOptions | None = None) -> None:
    t0, c0 = time.perf_counter(), time.process_time()
    res = calibrate(rig.images, rig.T_world_support, rig.markers_world, cam, PRIOR, options, rng=seed)
    t.times.append(time.perf_counter() - t0)
    t.cpu.append(time.process_time() - c0)
    if not res.has_transform:
        t.fails += 1
        return
    if centres:
        opts = MarkerDetectorOptions()
        for rep, img, uv in zip(res.images, rig.images, rig.truth_centres_uv, strict=True):
            d = rep.detections
            i, j = match_to_truth(d.centres_uv, uv, 2.0)
            t.e_ref.append(d.centres_uv[i] - uv[j])
            c = hough_candidates(img if img.ndim == 2 else img.mean(axis=2).astype(np.uint8), opts)
            hi, hj = match_to_truth(c[:, :2], uv[j], 3.0)
            # the raw Hough centre nearest to each true centre (favourable to Hough)
            for jj in np.unique(hj):
                k = hi[hj == jj]
                dd = np.linalg.norm(c[k, :2] - uv[j][jj], axis=1)
                t.e_hough.append(c[k[np.argmin(dd)], :2] - uv[j][jj])
    e = error_vector(res.T_support_cam, rig.truth_T_support_cam)
    t.ours.append(e)
    b = res.bounds["reported"]
    t.inside.append((np.linalg.norm(e[:3]) <= b["position_norm"][1],
                     np.linalg.norm(e[3:]) <= b["angle_norm"][1]))
    t.inside_axes.append(np.abs(e) <= b["k2"])
    used = [rep for rep in res.images if rep.used]
    Tws = np.stack([rig.T_world_support[rep.index] for rep in used])
    Tcw = np.stack([rep.T_cam_world for rep in used])
    t.li.append(error_vector(hand_eye_li(Tws, Tcw), rig.truth_T_support_cam))
    t.park.append(error_vector(hand_eye_park(Tws, Tcw), rig.truth_T_support_cam))


def report(title: str, t: Tally, n_images: int) -> None:
    print(f"\n== {title}: {len(t.times)} seeds ({t.fails} calibrations without a transform)")
    if t.e_ref:
        eh = np.linalg.norm(np.array(t.e_hough), axis=1)
        er = np.linalg.norm(np.concatenate(t.e_ref), axis=1)
        print(f"{'marker centre error (px)':32s} {'RMS':>8s} {'median':>8s} {'p95':>8s}   target")
        print(f"{'  raw Hough centres':32s} {np.sqrt(np.mean(eh**2)):8.3f} {np.median(eh):8.3f} "
              f"{np.percentile(eh, 95):8.3f}")
        print(f"{'  refined centres':32s} {np.sqrt(np.mean(er**2)):8.3f} {np.median(er):8.3f} "
              f"{np.percentile(er, 95):8.3f}   RMS <= 0.05")
    if not t.ours:
        return
    q = 100 * P_K2
    print(f"T_support_cam error over seeds   {'pos p95.45 mm':>14s} {'ang p95.45 deg':>15s} "
          f"{'pos RMS mm':>11s} {'ang RMS deg':>12s}")
    for name, E in (("ours (joint LM)", t.ours), ("cv2 Li (RobotWorldHandEye)", t.li),
                    ("cv2 Park (HandEye)", t.park)):
        E = np.array(E)
        p = np.linalg.norm(E[:, :3], axis=1) * 1e3
        r = np.degrees(np.linalg.norm(E[:, 3:], axis=1))
        print(f"  {name:30s} {np.percentile(p, q):14.3f} {np.percentile(r, q):15.4f} "
              f"{np.sqrt(np.mean(p**2)):11.3f} {np.sqrt(np.mean(r**2)):12.4f}")
    print("  target                          <= 1 mm        <= 0.05 deg")
    ins = np.array(t.inside)
    ax = np.array(t.inside_axes)
    n = len(ins)
    # binomial standard error of a coverage estimated from n seeds
    se = 100 * np.sqrt(P_K2 * (1 - P_K2) / n)
    print(f"truth inside our reported 95.45 % bounds (target 95.45 % +- 3; +-{se:.1f} is the "
          f"sampling error of {n} seeds):")
    print(f"  position-norm bound {100 * ins[:, 0].mean():6.1f} %   angle-norm bound "
          f"{100 * ins[:, 1].mean():6.1f} %   per-axis k=2 (mean of 6) {100 * ax.mean():6.1f} %  "
          f"(per axis: {', '.join(f'{100 * v:.0f}' for v in ax.mean(axis=0))})")
    print(f"run time per calibration ({n_images} images, incl. detection and Monte Carlo; target "
          f"< 5 s): wall median {np.median(t.times):.2f} s, max {max(t.times):.2f} s; CPU median "
          f"{np.median(t.cpu):.2f} s, max {max(t.cpu):.2f} s (one thread; wall = CPU on an idle "
          f"core; 1-min load average at the end {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--images", type=int, default=30)
    ap.add_argument("--markers", type=int, default=10, help="markers of the synthetic field")
    ap.add_argument("--camera", choices=["synthetic", "sim"], default="synthetic")
    a = ap.parse_args()
    t_start = time.perf_counter()
    if a.camera == "synthetic":
        tally = Tally()
        for seed in range(a.seeds):
            evaluate(tally, synthetic_rig(seed, a.images, a.markers), zed_hd1080_nominal(), seed, True)
        report(f"synthetic renderer, {a.images} images, {a.markers} markers, true intrinsics",
               tally, a.images)
    else:
        true_t, fac_t = Tally(), Tally()
        for seed in range(a.seeds):
            rig, factory = simcam_rig(seed, a.images)
            evaluate(true_t, rig, rig.camera, seed, True)
            evaluate(fac_t, rig, factory, seed, False,
                     CalibrationOptions(solve=SolveOptions(intrinsics_sigma=ZED_FACTORY_SIGMA)))
        report(f"simulated ZED (drivers.camera.sim), {a.images} images, 12-marker field, "
               "TRUE intrinsics", true_t, a.images)
        report("same images, the session's simulated FACTORY intrinsics, their errors "
               "(ZED_FACTORY_SIGMA) in the Monte Carlo", fac_t, a.images)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak memory (max RSS): {peak:.0f} MB; whole benchmark {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
