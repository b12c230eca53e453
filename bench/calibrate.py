"""Benchmark of ``labrig calibrate`` on the simulated rig, as a real rig runs it.

Default (``--camera sim``): the simulated ZED (:mod:`drivers.camera.sim`) renders the
world's calibration scene (the 12-marker field, the dimmed target with its own markers,
the lab behind) at the calibration plan's views (:mod:`rigcore.viewplan`); the mocap
measures the markers with its noise, and each view's support pose as the acquisition takes
it (the bench draws it itself rather than running the acquisition, with the same physics
as the NatNet simulator, :func:`calibration.synthetic.measure_support_poses`): the robust
mean of ``--dwell-samples`` samples (100; the acquisition's 1 s dwell at Motive's default 120 Hz averages about 120, so the figures are slightly conservative) of white jitter (0.03 deg,
0.1 mm per sample) around a systematic error that the view's placement keeps
(``--mocap-systematic-deg`` 0.01, ``--mocap-systematic-mm`` 0.1 per axis: the simulator's
defaults, stated to the calibration; drawn from the NatNet simulator's field over the
support's pose, :class:`drivers.mocap.sim.SystematicField`, so nearby views share part of
it), with the mean's measured standard error passed on; and the calibration is given
the camera model a recorded session carries: the simulated factory file
``SN<serial>.conf`` (:func:`drivers.camera.sim.sim_factory_calibration`), off from the true
camera by a factory calibration's errors (focal lengths 1.5 px, principal point 1 px, k1
0.002, k2 0.0005, one sigma; ~1 px of principal point turns the optical frame by 0.04 deg).
The calibration corrects that model with its uncertainty as the prior (the default
``camera.intrinsics_sigma: zed-factory``), and its bounds include what remains of it.

Over world seeds 100 and up (held out: the plan's design and every setting were looked at
on seeds 0-4 only), with 12 and 30 images (the 12-image set is the first 12 views of the
30), it prints: how often the truth lies inside the reported 95.45 % bounds (position and
angle norm; target 95.45 +- 3 %); the errors at the 95.45th percentile over the seeds
(targets <= 0.3 mm and 0.015 deg with 12 images, <= 0.2 mm and 0.01 deg with 30); the run
time per calibration (detection, association, resection, adjustment, Monte Carlo; target
< 5 s); the camera-model corrections against the true camera (error over the reported
sigma); peak memory. Beside ours, on the same per-image resections: the per-image
``T_support_cam`` composed from each image's resection and robustly averaged
(:func:`rigcore.geometry.robust_mean_pose` with the image-consistency limits, the joint
problem's starting value),
``cv2.calibrateRobotWorldHandEye`` (Li) and ``cv2.calibrateHandEye`` (Park).

``--camera synthetic`` renders the marker spheres with :mod:`calibration.synthetic`
(cluttered background, ``--markers`` markers) and calibrates with the TRUE intrinsics; it
also prints the marker-centre errors of the raw Hough and the refined centres.

Run:  nice -n 15 python bench/calibrate.py [--seeds 50] [--first-seed 100] [--images 12 30]
      [--camera sim|synthetic] [--markers 10] [--mocap-rotation-deg 0.03]
      [--mocap-systematic-deg 0.01] [--mocap-systematic-mm 0.1] [--dwell-samples 100]

The angle's floor is the support rotation's per-view error over the square root of the
images: ``sqrt(systematic^2 + jitter^2 / samples)``. ``--dwell-samples 1`` is the pose of one
sample (the acquisition before the dwell mean); ``--mocap-systematic-deg`` states how much of
the mocap's error a placement keeps (the figure a real rig's mocap decides).
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration.markers import MarkerDetectorOptions, hough_candidates, match_to_truth  # noqa: E402
from calibration.pipeline import CalibrationOptions, calibrate  # noqa: E402
from calibration.solve import (  # noqa: E402
    INTRINSICS,
    P_K2,
    SolveOptions,
    error_vector,
    hand_eye_li,
    hand_eye_park,
    support_cam_per_image,
)
from calibration.synthetic import (  # noqa: E402
    NoiseModel,
    SyntheticCalibration,
    simulate_calibration,
)
from drivers.world import calibration_truth  # noqa: E402
from rigcore import geometry as g  # noqa: E402
from rigcore.optics import CameraModel, zed_hd1080_nominal  # noqa: E402

PRIOR = g.translation([0.0, 0.05, -0.03])  # the nominal bracket: a few cm and deg off the truth


def synthetic_rig(seed: int, n_images: int, n_markers: int) -> SyntheticCalibration:
    return simulate_calibration(*calibration_truth(seed, n_images, n_markers), rng=seed + 1000)


def simcam_rig(seed: int, n_images: int, noise: NoiseModel | None = None
               ) -> tuple[SyntheticCalibration, CameraModel]:
    """Images from the simulated ZED; (rig with the TRUE camera, the factory calibration's model)."""
    from drivers.camera.sim import sim_factory_calibration
    from labrig.simcal import simulated_calibration

    rig, world = simulated_calibration(seed, n_images, noise)
    return rig, sim_factory_calibration(world).camera_model("HD1080", "left")


def subset(rig: SyntheticCalibration, n: int) -> SyntheticCalibration:
    """The first ``n`` images of a rig (the first ``n`` views of the plan)."""
    fields = ("camera", "T_world_support", "markers_world", "images", "truth_T_support_cam",
              "truth_T_world_support", "truth_markers_world", "truth_centres_uv", "truth_visible",
              "support_sigma")
    per_image = ("T_world_support", "images", "truth_T_world_support", "truth_centres_uv",
                 "truth_visible", "support_sigma")
    cut = {f: getattr(rig, f)[:n] if f in per_image and getattr(rig, f) is not None
           else getattr(rig, f) for f in fields}
    return SyntheticCalibration(**cut)


PEERS = ("ours (joint LM)", "per-image resection, robust mean", "cv2 Li (RobotWorldHandEye)",
         "cv2 Park (HandEye)")


@dataclass
class Tally:
    """Figures of one configuration over the seeds."""

    errors: dict = field(default_factory=lambda: {k: [] for k in PEERS})
    inside: list = field(default_factory=list)
    inside_axes: list = field(default_factory=list)
    mahal: list = field(default_factory=list)  # squared Mahalanobis distances (position, angle)
    bounds: list = field(default_factory=list)
    times: list = field(default_factory=list)
    cpu: list = field(default_factory=list)
    e_ref: list = field(default_factory=list)
    e_hough: list = field(default_factory=list)
    intr_z: list = field(default_factory=list)  # (est - true) / reported sigma, per intrinsic
    intr_obs: list = field(default_factory=list)
    intr_given_z: list = field(default_factory=list)  # (given - true) / prior sigma
    factors: list = field(default_factory=list)  # the joint solution's variance factors
    fails: int = 0
    problems: int = 0


def evaluate(t: Tally, rig: SyntheticCalibration, cam: CameraModel, seed: int, centres: bool,
             options: CalibrationOptions | None = None) -> None:
    t0, c0 = time.perf_counter(), time.process_time()
    res = calibrate(rig.images, rig.T_world_support, rig.markers_world, cam, PRIOR, options, rng=seed,
                    support_sigma=rig.support_sigma)
    t.times.append(time.perf_counter() - t0)
    t.cpu.append(time.process_time() - c0)
    if not res.has_transform:
        t.fails += 1
        return
    t.problems += bool(res.problems)
    if res.joint is not None:
        t.factors.append(dict(res.joint.variance_factors))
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
    truth = rig.truth_T_support_cam
    e = error_vector(res.T_support_cam, truth)
    b = res.bounds["reported"]
    t.bounds.append((b["position_norm"][1], b["angle_norm"][1]))
    t.inside.append((np.linalg.norm(e[:3]) <= b["position_norm"][1],
                     np.linalg.norm(e[3:]) <= b["angle_norm"][1]))
    t.inside_axes.append(np.abs(e) <= b["k2"])
    C = res.covariance
    t.mahal.append((float(e[:3] @ np.linalg.solve(C[:3, :3], e[:3])),
                    float(e[3:] @ np.linalg.solve(C[3:, 3:], e[3:]))))
    used = [rep for rep in res.images if rep.used]
    Tws = np.stack([rig.T_world_support[rep.index] for rep in used])
    Tcw = np.stack([rep.T_cam_world for rep in used])
    so = (options or CalibrationOptions()).solve
    T_mean = g.robust_mean_pose(support_cam_per_image(Tws, Tcw), max_position_m=so.image_consistency_m,
                                max_rotation_rad=so.image_consistency_rad).T
    for name, T in zip(PEERS, (res.T_support_cam, T_mean, hand_eye_li(Tws, Tcw), hand_eye_park(Tws, Tcw)),
                       strict=True):
        t.errors[name].append(error_vector(T, truth))
    intr = res.intrinsics
    if intr is not None:
        c = rig.camera  # the TRUE camera
        true = np.array([c.fx, c.fy, c.cx, c.cy, c.k1, c.k2])
        est = intr.given + intr.correction
        with np.errstate(divide="ignore", invalid="ignore"):
            t.intr_z.append(np.where(intr.estimated, (est - true) / intr.sigma, np.nan))
            t.intr_given_z.append(np.where(intr.estimated, (intr.given - true) / intr.prior_sigma, np.nan))
        t.intr_obs.append(intr.observable.copy())


TARGETS = {12: (0.3, 0.015), 30: (0.2, 0.01)}


def report(title: str, t: Tally, n_images: int) -> None:
    n = len(t.inside)
    print(f"\n== {title}: {len(t.times)} seeds ({t.fails} calibrations without a transform, "
          f"{t.problems} with problems)")
    if t.e_ref:
        eh = np.linalg.norm(np.array(t.e_hough), axis=1)
        er = np.linalg.norm(np.concatenate(t.e_ref), axis=1)
        print(f"{'marker centre error (px)':36s} {'RMS':>8s} {'median':>8s} {'p95':>8s}   target")
        print(f"{'  raw Hough centres':36s} {np.sqrt(np.mean(eh**2)):8.3f} {np.median(eh):8.3f} "
              f"{np.percentile(eh, 95):8.3f}")
        print(f"{'  refined centres':36s} {np.sqrt(np.mean(er**2)):8.3f} {np.median(er):8.3f} "
              f"{np.percentile(er, 95):8.3f}   RMS <= 0.05")
    if not n:
        return
    q = 100 * P_K2
    tp, ta = TARGETS.get(n_images, (float("nan"), float("nan")))
    print(f"T_support_cam error over the seeds     {'pos p95.45 mm':>14s} {'ang p95.45 deg':>15s} "
          f"{'pos RMS mm':>11s} {'ang RMS deg':>12s}")
    for name in PEERS:
        E = np.array(t.errors[name])
        p = np.linalg.norm(E[:, :3], axis=1) * 1e3
        r = np.degrees(np.linalg.norm(E[:, 3:], axis=1))
        print(f"  {name:36s} {np.percentile(p, q):14.3f} {np.percentile(r, q):15.4f} "
              f"{np.sqrt(np.mean(p**2)):11.3f} {np.sqrt(np.mean(r**2)):12.4f}")
    print(f"  {'target (ours)':36s} {'<= ' + format(tp, 'g'):>14s} {'<= ' + format(ta, 'g'):>15s}")
    ins = np.array(t.inside)
    ax = np.array(t.inside_axes)
    B = np.array(t.bounds)
    # binomial standard error of a coverage estimated from n seeds
    se = 100 * np.sqrt(P_K2 * (1 - P_K2) / n)
    print(f"truth inside our reported 95.45 % bounds (target 95.45 % +- 3; +-{se:.1f} is the "
          f"sampling error of {n} seeds):")
    print(f"  position-norm bound {100 * ins[:, 0].mean():6.1f} %   angle-norm bound "
          f"{100 * ins[:, 1].mean():6.1f} %   per-axis k=2 (mean of 6) {100 * ax.mean():6.1f} %  "
          f"(per axis: {', '.join(f'{100 * v:.0f}' for v in ax.mean(axis=0))})")
    M = np.array(t.mahal)
    print(f"  squared Mahalanobis distance of the error under the covariance, mean (3 if it is "
          f"honest; +-{np.sqrt(6 / n):.2f} is the sampling error of {n} seeds): position "
          f"{M[:, 0].mean():.2f}, angle {M[:, 1].mean():.2f}")
    print(f"  the bounds themselves: position median {1e3 * np.median(B[:, 0]):.3f} mm, angle median "
          f"{np.degrees(np.median(B[:, 1])):.4f} deg")
    if t.factors and t.factors[0]:
        print("  mocap noise estimated from the views over the stated (variance factors, median "
              "[10th, 90th percentile]): " + ", ".join(
                  f"{k} {np.median([f[k] for f in t.factors]):.2f} "
                  f"[{np.percentile([f[k] for f in t.factors], 10):.2f}, "
                  f"{np.percentile([f[k] for f in t.factors], 90):.2f}]" for k in t.factors[0]))
    if t.intr_z:
        Z, G, Ob = np.array(t.intr_z), np.array(t.intr_given_z), np.array(t.intr_obs)
        print("camera model: error over the reported sigma (RMS; 1 if the sigmas are honest), "
              "share of seeds observable")
        print("  " + "   ".join(f"{nm} {np.sqrt(np.nanmean(Z[:, k] ** 2)):.2f} "
                              f"(given {np.sqrt(np.nanmean(G[:, k] ** 2)):.2f}) {100 * Ob[:, k].mean():.0f} %"
                              for k, nm in enumerate(INTRINSICS)))
    print(f"run time per calibration ({n_images} images, incl. detection and Monte Carlo; target "
          f"< 5 s): wall median {np.median(t.times):.2f} s, max {max(t.times):.2f} s; CPU median "
          f"{np.median(t.cpu):.2f} s, max {max(t.cpu):.2f} s (one thread, OpenCV's too; wall = CPU on an idle "
          f"core; 1-min load average at the end {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=50, help="how many world seeds")
    ap.add_argument("--first-seed", type=int, default=100,
                    help="the first world seed (100 and up: held out; 0-4 were for tuning)")
    ap.add_argument("--images", type=int, nargs="+", default=[12, 30])
    ap.add_argument("--markers", type=int, default=10, help="markers of the synthetic field")
    ap.add_argument("--camera", choices=["synthetic", "sim"], default="sim")
    ap.add_argument("--mocap-rotation-deg", type=float, default=math.degrees(NoiseModel.mocap_rotation_rad),
                    help="the simulated mocap's white rotation jitter of each sample (1 sigma per axis)")
    ap.add_argument("--mocap-systematic-deg", type=float, default=0.01,
                    help="the simulated mocap's per-view systematic rotation error (1 sigma per "
                         "axis; the simulation setting mocap_rotation_systematic_deg)")
    ap.add_argument("--mocap-systematic-mm", type=float, default=0.1,
                    help="the per-view systematic position error (mocap_position_systematic_mm)")
    ap.add_argument("--stated-systematic-deg", type=float,
                    default=math.degrees(SolveOptions.mocap_rotation_systematic_rad),
                    help="the per-view systematic rotation error the calibration is TOLD (the "
                         "solver's default, what labrig calibrate assumes); set it apart from "
                         "--mocap-systematic-deg to see the bounds under a misstated mocap")
    ap.add_argument("--stated-systematic-mm", type=float,
                    default=1e3 * SolveOptions.mocap_position_systematic_m,
                    help="the per-view systematic position error the calibration is told")
    ap.add_argument("--dwell-samples", type=int, default=100,
                    help="mocap samples averaged per view (100 by default, fewer than the acquisition's 1 s dwell at 120 Hz gives; "
                         "1: one sample, as the acquisition took before)")
    a = ap.parse_args()
    # one core, as the target says: OpenCV's own threads (blur, morphology, Hough) off, BLAS is
    # single-threaded inside the calibration already
    cv2.setNumThreads(1)
    rot, sys_r = math.radians(a.mocap_rotation_deg), math.radians(a.mocap_systematic_deg)
    jit_t, sys_t = NoiseModel.mocap_position_m, a.mocap_systematic_mm * 1e-3
    noise = NoiseModel(mocap_rotation_rad=rot, mocap_rotation_systematic_rad=sys_r,
                       mocap_position_systematic_m=sys_t, mocap_samples=a.dwell_samples)
    # the calibration is told the noise as a rig's configuration states it: one sample's
    # whole error, and the systematic part that a dwell mean keeps (floors keep the priors'
    # weights finite); the dwell means' standard errors come with the data
    # (the stated systematic part is the solver's default unless --stated-* say otherwise:
    # by default it equals the simulated one, so the bounds are checked with a correctly
    # stated mocap; --stated-* apart from --mocap-systematic-* checks a misstated one)
    tiny_r, tiny_t = math.radians(1e-4), 1e-7
    st_r, st_t = math.radians(a.stated_systematic_deg), a.stated_systematic_mm * 1e-3
    options = CalibrationOptions(solve=SolveOptions(
        mocap_rotation_sigma_rad=max(math.hypot(rot, st_r), tiny_r),
        mocap_position_sigma_m=max(math.hypot(jit_t, st_t), tiny_t),
        mocap_rotation_systematic_rad=max(st_r, tiny_r),
        mocap_position_systematic_m=max(st_t, tiny_t)))
    t_start = time.perf_counter()
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    sizes = sorted(set(a.images))
    tallies = {n: Tally() for n in sizes}
    for seed in seeds:
        if a.camera == "synthetic":
            for n in sizes:
                evaluate(tallies[n], synthetic_rig(seed, n, a.markers), zed_hd1080_nominal(), seed, True,
                         CalibrationOptions(solve=SolveOptions(intrinsics_sigma=None)))
        else:
            rig, factory = simcam_rig(seed, max(sizes), noise)
            for n in sizes:
                evaluate(tallies[n], subset(rig, n), factory, seed, False, options)
    for n in sizes:
        if a.camera == "synthetic":
            title = (f"synthetic renderer, {n} images, {a.markers} markers, TRUE intrinsics (held "
                     f"exact), seeds {seeds.start}-{seeds.stop - 1}")
        else:
            title = (f"simulated ZED, {n} images, 12-marker field, the session's FACTORY intrinsics "
                     f"corrected with their uncertainty as the prior (default), support pose the "
                     f"mean of {a.dwell_samples} mocap sample(s) (jitter {a.mocap_rotation_deg:g} "
                     f"deg, {1e3 * jit_t:g} mm per sample; systematic {a.mocap_systematic_deg:g} "
                     f"deg, {a.mocap_systematic_mm:g} mm per view), seeds "
                     f"{seeds.start}-{seeds.stop - 1}")
        report(title, tallies[n], n)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak memory (max RSS): {peak:.0f} MB; whole benchmark {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
