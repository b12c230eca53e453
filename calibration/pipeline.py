"""The whole calibration over arrays: detect, associate, resect, adjust, bound.

:func:`calibrate` runs the reference procedure (Chiodini et al., Sec. III):
(1) marker detection with sub-pixel centres (:mod:`calibration.markers`),
(2) association through a rough first pose (:mod:`calibration.associate`),
(3) per-image P3P-RANSAC + LM and the joint adjustment (:mod:`calibration.solve`),
(4) ``T_support_cam`` with its covariance, Monte Carlo spread and bounds; the joint
adjustment also corrects the camera model where the views constrain it, and the bounds
include the model's remaining uncertainty (:attr:`CalibrationResult.intrinsics`).

Nothing here reads files or prints: the result lists every problem in words
(:attr:`CalibrationResult.problems`) and the application decides what to do.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.associate import (
    Association,
    AssociationOptions,
    associate_with_prior,
    associate_without_prior,
)
from calibration.markers import MarkerDetections, MarkerDetectorOptions, detect_markers
from calibration.solve import (
    IntrinsicsEstimate,
    JointSolution,
    Observations,
    SolveOptions,
    bounds,
    monte_carlo,
    single_threaded_blas,
    solve_image_pose,
    solve_joint,
    support_cam_per_image,
)
from rigcore import geometry as g
from rigcore.optics import CameraModel

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class CalibrationOptions:
    """All settings of :func:`calibrate`."""

    detector: MarkerDetectorOptions = field(default_factory=MarkerDetectorOptions)
    association: AssociationOptions = field(default_factory=AssociationOptions)
    solve: SolveOptions = field(default_factory=SolveOptions)


@dataclass
class ImageReport:
    """What happened to one image.

    Attributes
    ----------
    index : image index in the input.
    used : whether its markers entered the joint adjustment.
    reason : why not ("" when used).
    n_detections, n_matched, n_inliers : markers detected, associated, kept.
    rms_px : RMS reprojection error norm of its kept markers in the joint solution.
    T_cam_world : (4, 4) its own resection (NaN if none).
    detections : the detector's output (for the report).
    marker_index : (n_detections,) associated marker of each detection, -1 if none.
    """

    index: int
    used: bool
    reason: str = ""
    n_detections: int = 0
    n_matched: int = 0
    n_inliers: int = 0
    rms_px: float = float("nan")
    T_cam_world: Array = field(default_factory=lambda: np.full((4, 4), np.nan))
    detections: MarkerDetections | None = None
    marker_index: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, dtype=np.intp))


@dataclass
class CalibrationResult:
    """The calibration and its evidence.

    Attributes
    ----------
    success : a transform was computed and no problem was found.
    problems : each problem, one sentence each (no markers, ambiguity, degenerate
        geometry, too few usable images, ...). A computed transform with problems
        is written only on request (``--force``).
    T_support_cam : (4, 4) the estimate (NaN if none).
    covariance : (6, 6) covariance of ``(v [m], w [rad])`` (:mod:`calibration.solve`).
    bounds : :func:`calibration.solve.bounds` output.
    mc_samples : (S, 6) Monte Carlo deviations.
    sigma_px : estimated pixel noise per coordinate.
    images : one :class:`ImageReport` per input image.
    residual_stats : RMS, median, 95th percentile, max of the residual norms (px),
        observations used and rejected.
    joint : the joint solution (None if not reached).
    intrinsics : the camera-model corrections the joint adjustment estimated, with their
        prior and posterior sigmas and whether the views constrain them (None when the
        camera was held exact, ``SolveOptions.intrinsics_sigma = None``).
    """

    success: bool
    problems: list[str] = field(default_factory=list)
    T_support_cam: Array = field(default_factory=lambda: np.full((4, 4), np.nan))
    covariance: Array = field(default_factory=lambda: np.full((6, 6), np.nan))
    bounds: dict = field(default_factory=dict)
    mc_samples: Array = field(default_factory=lambda: np.zeros((0, 6)))
    sigma_px: float = float("nan")
    images: list[ImageReport] = field(default_factory=list)
    residual_stats: dict = field(default_factory=dict)
    joint: JointSolution | None = None
    intrinsics: IntrinsicsEstimate | None = None

    @property
    def has_transform(self) -> bool:
        return bool(np.all(np.isfinite(self.T_support_cam)))


def _check_inputs(T_world_support: ArrayLike, markers_world: ArrayLike, n_images: int) -> tuple[Array, Array]:
    Tws = np.asarray(T_world_support, dtype=float)
    X = np.asarray(markers_world, dtype=float)
    if Tws.ndim != 3 or Tws.shape[1:] != (4, 4):
        raise ValueError(f"T_world_support must be (N, 4, 4), got {Tws.shape}")
    if len(Tws) != n_images:
        raise ValueError(f"{n_images} images but {len(Tws)} support poses")
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"markers_world must be (M, 3), got {X.shape}")
    if not (np.all(np.isfinite(Tws)) and np.all(np.isfinite(X))):
        raise ValueError("support poses and marker positions must be finite")
    return Tws, X


def marker_field_problem(markers_world: Array) -> str:
    """Why the marker field cannot determine a pose ("" if it can)."""
    if len(markers_world) < 4:
        return (f"the marker field has {len(markers_world)} markers: at least 4 are needed "
                "(P3P plus a check); record more markers")
    sv = np.linalg.svd(markers_world - markers_world.mean(axis=0), compute_uv=False)
    if sv[1] <= 1e-3 * sv[0]:
        return ("degenerate geometry: the markers lie on one line, so the rotation about it is not "
                "determined; spread the markers over a plane or a volume")
    return ""


@single_threaded_blas
def calibrate(
    images: list[NDArray] | None,
    T_world_support: ArrayLike,
    markers_world: ArrayLike,
    camera: CameraModel,
    T_support_cam_prior: ArrayLike | None = None,
    options: CalibrationOptions | None = None,
    rng: np.random.Generator | int | None = None,
    detections: list[MarkerDetections] | None = None,
    support_sigma: ArrayLike | None = None,
) -> CalibrationResult:
    """Calibrate ``T_support_cam`` from images of the marker field (see the module docstring).

    Parameters
    ----------
    images : N images (grayscale or BGR), or None when ``detections`` are given.
    T_world_support : (N, 4, 4) support pose in the world for each image (mocap).
    markers_world : (M, 3) marker centres in the world (mocap labeled markers), metres.
    camera : camera model of the images (distorted).
    T_support_cam_prior : (4, 4) rough first pose of the camera on its support (nominal
        placement or a previous calibration); None searches P3P hypotheses instead.
    options : settings.
    rng : seed or generator (RANSAC, Monte Carlo).
    detections : precomputed detections (one per image) instead of ``images``.
    support_sigma : (N, 2) measured 1-sigma per axis of each support pose, (position m,
        rotation rad): the standard error of its mean over the view's dwell (recorded by
        the acquisition); None (or a NaN row) for support poses of one mocap sample
        (:func:`calibration.solve.support_sigmas`).

    Returns
    -------
    CalibrationResult; never raises for bad data (it lists the problems), raises
    ``ValueError`` for inconsistent shapes.

    Steps: detection, :func:`_associate` (2), :func:`_resect` (3a),
    :func:`_consistent_images`, :func:`_adjust` (3b), :func:`_uncertainty` (4).
    """
    o = options or CalibrationOptions()
    r = np.random.default_rng(rng)
    if detections is None:
        if images is None:
            raise ValueError("give images or detections")
        detections = [detect_markers(im, camera, o.detector) for im in images]
    n = len(detections)
    log.debug("markers detected per image: %s", [len(d) for d in detections])
    Tws, X = _check_inputs(T_world_support, markers_world, n)
    sup = None
    if support_sigma is not None:
        sup = np.asarray(support_sigma, dtype=float)
        if sup.shape != (n, 2) or np.any(sup < 0) or np.any(np.isinf(sup)):
            raise ValueError(f"support_sigma must be ({n}, 2) values >= 0 (NaN: one sample), "
                             f"got {sup.shape}")
    res = CalibrationResult(False, images=[ImageReport(i, False, detections=d, n_detections=len(d))
                                           for i, d in enumerate(detections)])
    field_problem = marker_field_problem(X)
    if field_problem:
        res.problems.append(field_problem)
        return res
    for rep, d in zip(res.images, detections, strict=True):
        if len(d) == 0:
            rep.reason = "no markers found in the image"
            rep.marker_index = np.zeros(0, dtype=np.intp)
    prior = None if T_support_cam_prior is None else np.asarray(T_support_cam_prior, dtype=float)
    assoc = _associate(detections, Tws, X, camera, prior, o.association, r)
    poses = _resect(res, detections, assoc, X, camera, o.solve, r)
    if not poses:
        res.problems.append(_image_problems(res) or "no image could be used")
        return res
    T_init, used = _consistent_images(res, Tws, poses, o.solve)
    log.debug("%d of %d images resected, %d consistent with each other", len(poses), n, len(used))
    bad = _image_problems(res)
    if bad:
        res.problems.append(bad)
    if len(used) < o.solve.min_images:
        res.problems.append(f"too few usable images: {len(used)} of {n}, need at least "
                            f"{o.solve.min_images}; record more images with the markers in view")
        return res
    sol = _adjust(res, detections, used, Tws, X, camera, T_init, o.solve,
                  None if sup is None else sup[used])
    _uncertainty(res, sol, o.solve, r)
    res.success = not res.problems
    return res


def _associate(detections: list[MarkerDetections], Tws: Array, X: Array, camera: CameraModel,
               prior: Array | None, options: AssociationOptions, r: np.random.Generator
               ) -> list[Association | None]:
    """Step (2): the markers of each image associated through a rough pose.

    The rough pose of an image is ``inv(T_world_support_i @ T_support_cam_prior)``; without
    a prior, P3P hypotheses are searched image by image until one associates, and its
    transform becomes the prior of the others. None for images without detections.
    """
    n = len(detections)
    assoc: list[Association | None] = [None] * n
    if prior is None:
        for i, d in enumerate(detections):
            if len(d) == 0:
                continue
            a = associate_without_prior(d.centres_uv, X, camera, options, r)
            assoc[i] = a
            if a.ok:
                prior = g.invert(Tws[i]) @ g.invert(a.T_cam_world)
                break
    for i, d in enumerate(detections):
        if len(d) == 0 or (assoc[i] is not None and assoc[i].ok):
            continue
        if prior is None:
            if assoc[i] is None:
                assoc[i] = Association(False, "no_pose", "no image could be associated without a prior")
            continue
        T0 = g.invert(Tws[i] @ prior)
        assoc[i] = associate_with_prior(d.centres_uv, X, T0, camera, options, r)
    return assoc


def _resect(res: CalibrationResult, detections: list[MarkerDetections],
            assoc: list[Association | None], X: Array, camera: CameraModel,
            options: SolveOptions, r: np.random.Generator) -> list[int]:
    """Step (3a): ``T_cam_world`` of each associated image by P3P-RANSAC + LM.

    Fills each image's report (associated markers, RANSAC inliers, reason when it fails);
    returns the indices of the images with a pose.
    """
    poses = []
    for i, (rep, a) in enumerate(zip(res.images, assoc, strict=True)):
        if a is None:
            continue
        mi = np.full(rep.n_detections, -1, dtype=np.intp)
        mi[a.detection_index] = a.marker_index
        rep.marker_index = mi
        rep.n_matched = a.n_matched
        if not a.ok:
            rep.reason = a.reason
            continue
        uv = detections[i].centres_uv[a.detection_index]
        pr = solve_image_pose(uv, X[a.marker_index], camera, options, r)
        if not pr.success:
            rep.reason = f"no camera pose: {pr.reason}"
            continue
        rep.T_cam_world = pr.T_cam_model
        keep = pr.inliers
        rep.n_inliers = int(keep.sum())
        mi[a.detection_index[~keep]] = -1
        rep.marker_index = mi
        poses.append(i)
    return poses


def _consistent_images(res: CalibrationResult, Tws: Array, poses: list[int],
                       options: SolveOptions) -> tuple[Array, list[int]]:
    """The robust mean of the images' own ``T_support_cam`` and the images consistent with it.

    Marks those images used and says why the others are not; returns ``(T_init, used)``.
    """
    Tsc_i = support_cam_per_image(Tws[poses], np.stack([res.images[i].T_cam_world for i in poses]))
    mean = g.robust_mean_pose(Tsc_i, max_position_m=options.image_consistency_m,
                              max_rotation_rad=options.image_consistency_rad)
    T_init, keep = mean.T, mean.kept
    for i, k in zip(poses, keep, strict=True):
        if not k:
            rep = res.images[i]
            rep.reason = ("its own camera-to-support transform disagrees with the other images' by "
                          "more than the consistency limit (did the support move during the exposure, "
                          "or is the association wrong?)")
    used = [i for i, k in zip(poses, keep, strict=True) if k]
    for i in used:
        res.images[i].used = True
    return T_init, used


def _adjust(res: CalibrationResult, detections: list[MarkerDetections], used: list[int],
            Tws: Array, X: Array, camera: CameraModel, T_init: Array,
            options: SolveOptions, support_sigma: Array | None = None) -> JointSolution:
    """Step (3b): the joint adjustment over the used images' kept markers.

    Puts the transform, its covariance and the pixel noise in ``res``, each used image's
    inliers and RMS, and the residual statistics.
    """
    uv_l, mk_l, rms_l = [], [], []
    for i in used:
        mi = res.images[i].marker_index
        det = np.flatnonzero(mi >= 0)
        uv_l.append(detections[i].centres_uv[det])
        mk_l.append(mi[det])
        e = detections[i].edge_rms_px
        rms_l.append(e[det] if len(e) == len(mi) else np.zeros(len(det)))
    scales = centre_noise_scale(rms_l, options.centre_noise_power)
    obs = Observations.from_lists(uv_l, mk_l, scales)
    sol = solve_joint(obs, Tws[used], X, camera, T_init, options, support_sigma)
    res.joint = sol
    res.T_support_cam = sol.T_support_cam
    res.covariance = sol.covariance
    res.sigma_px = sol.sigma_px
    res.intrinsics = sol.intrinsics
    start = 0
    for k, i in enumerate(used):
        cnt = len(mk_l[k])
        act = sol.active[start:start + cnt]
        e = np.linalg.norm(sol.residuals_px[start:start + cnt], axis=1)
        rep = res.images[i]
        rep.n_inliers = int(act.sum())
        rep.rms_px = float(np.sqrt(np.mean(e[act] ** 2))) if act.any() else float("nan")
        start += cnt
    e_all = np.linalg.norm(sol.residuals_px, axis=1)
    ea = e_all[sol.active]
    res.residual_stats = {
        "rms_px": float(np.sqrt(np.mean(ea**2))), "median_px": float(np.median(ea)),
        "p95_px": float(np.percentile(ea, 95)), "max_px": float(ea.max()),
        "n_observations": int(len(e_all)), "n_rejected": int((~sol.active).sum()),
        "sigma_px": float(sol.sigma_px),
    }
    return sol


def _uncertainty(res: CalibrationResult, sol: JointSolution, options: SolveOptions,
                 r: np.random.Generator) -> None:
    """Step (4): Monte Carlo spread and bounds in ``res``; a problem when the geometry does
    not determine the transform (singular information, or bounds beyond the limits)."""
    res.mc_samples = monte_carlo(sol, options.monte_carlo_samples, options, r)
    res.bounds = bounds(sol.covariance, res.mc_samples if len(res.mc_samples) else None, r)
    if sol.covariance_exact_camera is not None:  # for comparison: the camera model exact
        res.bounds["exact_camera"] = bounds(sol.covariance_exact_camera, None, r)["covariance"]
    rep_b = res.bounds["reported"]
    if not np.all(np.isfinite(sol.covariance)) or sol.condition > 1e12:
        res.problems.append("degenerate geometry: the images do not determine all six degrees of "
                            "freedom of the transform (singular normal equations)")
    elif (rep_b["position_norm"][1] > options.max_position_bound_m
          or rep_b["angle_norm"][1] > options.max_angle_bound_rad):
        res.problems.append(
            "degenerate geometry: the 95.45 % bounds ({:.2f} mm, {:.3f} deg) exceed the limits "
            "({:.2f} mm, {:.3f} deg); move the camera more between images and fill the field "
            "with markers".format(rep_b["position_norm"][1] * 1e3, np.degrees(rep_b["angle_norm"][1]),
                                  options.max_position_bound_m * 1e3,
                                  np.degrees(options.max_angle_bound_rad)))


def centre_noise_scale(edge_rms_per_image: list[ArrayLike], power: float) -> list[Array] | None:
    """Each marker centre's noise relative to a typical one's, from its ellipse fit (per image).

    A marker whose rim is touched by clutter or partly hidden fits its ellipse worse, and
    its centre is off by more: on the simulated ZED's calibration views (tuning seeds 0-49,
    12 500 centres) the centre error's RMS is 0.015 px where the fit's edge RMS is at most
    the session's median, 0.03 px at 1.2-1.5 times it, 0.06 px at 1.5-1.75, 0.11 px at
    2-2.5 and beyond. The scale is ``max(1, edge_rms / median) ** power`` (``power`` 2
    follows those figures to within their spread); None when the fits give no edge RMS
    (the centroid refinement) or ``power`` is 0, so every centre counts alike.
    """
    if power <= 0 or not edge_rms_per_image:
        return None
    allv = np.concatenate([np.asarray(e, dtype=float).reshape(-1) for e in edge_rms_per_image])
    ok = np.isfinite(allv) & (allv > 0)
    if not ok.any():
        return None
    ref = float(np.median(allv[ok]))
    out = []
    for e in edge_rms_per_image:
        v = np.asarray(e, dtype=float).reshape(-1)
        ratio = np.where(np.isfinite(v) & (v > 0), v / ref, 1.0)
        out.append(np.maximum(1.0, ratio) ** power)
    return out


def _image_problems(res: CalibrationResult) -> str:
    """One sentence listing the images that could not be used and why."""
    bad = [f"image {rep.index}: {rep.reason}" for rep in res.images if rep.reason]
    if not bad:
        return ""
    return f"{len(bad)} image(s) unusable - " + "; ".join(bad)
