"""``labrig calibrate``: camera-to-support calibration of a recorded calibration session.

Wires the session reader, the calibration algorithms (:mod:`calibration.pipeline`)
and the calibration file (:mod:`sessions.calibration_file`):

1. :func:`load_inputs` reads the session: images, the support pose of each frame
   (``support_*`` columns of ``frames.csv``, mocap), the camera intrinsics
   (``session.yaml`` ``camera``), the marker field (``session.yaml``
   ``metadata.markers_world_m``: a list of [x, y, z] in metres, recorded by the
   acquisition from the mocap's labeled markers) and an optional prior
   (``metadata.T_support_cam_prior``, a 4x4 list, or a previous calibration file).
2. :func:`run_calibration` calibrates; with any problem (no markers in an image,
   ambiguous associations, degenerate geometry, too few usable images) it raises
   :class:`~rigcore.errors.CalibrationError` listing them all, and writes nothing,
   unless ``force``.
3. The calibration YAML (mm and deg for people, full precision for code) and a
   report folder (detections drawn on every image, residual plots).

``run_intrinsics`` estimates a camera model from chessboard or ChArUco images.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from calibration.intrinsics import calibrate_intrinsics
from calibration.pipeline import CalibrationOptions, calibrate
from calibration.solve import INTRINSICS, SolveOptions
from labrig.problems import check_problems, frame_problems, losing
from labrig.runlog import run_log
from rigcore import geometry as g
from rigcore.config import ZED_FACTORY_SIGMA, MocapConfig, parse_intrinsics_sigma
from rigcore.errors import CalibrationError, ConfigError, LabrigError
from rigcore.optics import CameraModel
from sessions import open_session
from sessions.calibration_file import load_calibration, write_calibration
from sessions.images import read_image_file
from sessions.reports import ReportFolder
from sessions.schema import CALIBRATION_FILE, pose_column_names

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass
class CalibrationInputs:
    """What a calibration session gives the algorithms."""

    images: list[NDArray]
    T_world_support: Array
    markers_world: Array
    camera: CameraModel
    frame_indices: list[int]
    prior: Array | None = None
    notes: list[str] = field(default_factory=list)
    #: the camera model's 1-sigma errors the session's rig configuration states
    #: (``camera.intrinsics_sigma``; None: exact)
    intrinsics_sigma: tuple[float, ...] | None = ZED_FACTORY_SIGMA
    #: (N, 2) the measured standard error (position m, rotation rad, per axis) of each
    #: image's support pose, the mean over its view's dwell (the ``support_dwell`` stream);
    #: NaN rows for poses of one sample; None when the session has no such stream
    support_sigma: Array | None = None
    #: the mocap's systematic error of a static body the rig configuration states
    #: (``mocap.systematic_position_mm`` / ``systematic_rotation_deg``): (m, rad), per axis
    mocap_systematic: tuple[float, float] = field(default_factory=lambda: (
        MocapConfig().systematic_position_mm * 1e-3,
        math.radians(MocapConfig().systematic_rotation_deg)))
    #: what is wrong with the session's frames (:func:`labrig.problems.frame_problems`)
    session_problems: list[Any] = field(default_factory=list)


def _support_pose_text(support_sigma: Array | None) -> str:
    """How the support poses' prior sigmas were made, for calibration.yaml: dwell means
    (how many of the images), one sample each, or both."""
    n_dwell = 0 if support_sigma is None else int(np.isfinite(support_sigma).all(axis=1).sum())
    n = 0 if support_sigma is None else len(support_sigma)
    if n_dwell == 0:
        return "one mocap sample each: prior sigma = mocap_*_sigma"
    text = ("dwell means (support_dwell stream): prior sigma = systematic (+) measured "
            "standard error")
    return text if n_dwell == n else (f"{text}, for {n_dwell} of {n} images; the others one "
                                      "mocap sample each: prior sigma = mocap_*_sigma")


def load_inputs(session_path: str | Path, prior_path: str | Path | None = None) -> CalibrationInputs:
    """Read a calibration session (see the module docstring for where each input comes from).

    Frames without an image or without a valid support pose are left out, with a note.

    Raises
    ------
    CalibrationError : the session lacks the marker field or intrinsics, or no frame is usable.
    SessionError : the session cannot be read.
    """
    s = open_session(session_path)
    notes = []
    if s.meta.kind != "calibration":
        notes.append(f"session kind is {s.meta.kind!r}, not 'calibration'")
    camera = s.camera_model()
    raw = (s.meta.metadata or {}).get("markers_world_m")
    if raw is None:
        raise CalibrationError(
            f"{session_path}: session.yaml has no metadata.markers_world_m (the marker field's "
            "positions from the mocap's labeled markers); record the session with "
            "'labrig acquire --plan calibration' or add the list of [x, y, z] metres")
    try:
        X = np.asarray(raw, dtype=float).reshape(-1, 3)
    except (TypeError, ValueError):
        raise CalibrationError(f"{session_path}: metadata.markers_world_m must be a list of "
                               "[x, y, z] in metres") from None
    if not np.all(np.isfinite(X)):
        raise CalibrationError(f"{session_path}: metadata.markers_world_m has non-finite values")
    prior = None
    if prior_path is not None:
        prior = load_calibration(prior_path).T_support_cam
    elif (s.meta.metadata or {}).get("T_support_cam_prior") is not None:
        try:
            prior = np.asarray(s.meta.metadata["T_support_cam_prior"], dtype=float).reshape(4, 4)
        except (TypeError, ValueError):
            prior = None
        if prior is None or not np.all(np.isfinite(prior)):
            raise CalibrationError(f"{session_path}: metadata.T_support_cam_prior must be a finite "
                                   "4x4 matrix (rows of T_support_cam, metres); fix it or remove it")
    cols = pose_column_names("support")
    images, poses, idx = [], [], []
    seen: set[int] = set()
    for row, img in s.iter_frames(images=True):
        i = int(row["index"])
        if i in seen:  # a repeated index (frame_problems says it): its first row only
            continue
        seen.add(i)
        vals = np.array([row.get(c, np.nan) for c in cols], dtype=float)
        valid = _flag(row.get("support_valid"), True) and bool(np.all(np.isfinite(vals)))
        if img is None:
            notes.append(f"frame {i}: no image, left out")
            continue
        if not valid:
            notes.append(f"frame {i}: no valid support pose from the mocap, left out")
            continue
        images.append(img)
        poses.append(g.from_quat_xyzw(vals[3:], vals[:3]))
        idx.append(i)
    if not images:
        raise CalibrationError(f"{session_path}: no frame has both an image and a valid support pose")
    support_sigma = _dwell_sigmas(s, idx, notes)
    sigma = ZED_FACTORY_SIGMA
    rig_camera = (s.meta.rig or {}).get("camera") or {}
    if "intrinsics_sigma" in rig_camera:
        try:
            sigma = parse_intrinsics_sigma(rig_camera["intrinsics_sigma"])
        except ValueError as e:
            raise CalibrationError(f"{session_path}: session.yaml rig.camera.intrinsics_sigma: {e}") from None
    rig_mocap = (s.meta.rig or {}).get("mocap") or {}
    default = MocapConfig()
    try:
        sys_mm = float(rig_mocap.get("systematic_position_mm", default.systematic_position_mm))
        sys_deg = float(rig_mocap.get("systematic_rotation_deg", default.systematic_rotation_deg))
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{session_path}: session.yaml rig.mocap.systematic_*: {e}") from None
    mocap_sys = (sys_mm * 1e-3, math.radians(sys_deg))
    if (sys_mm, sys_deg) == (default.systematic_position_mm, default.systematic_rotation_deg):
        # the default is the simulated lab's value: a real system's may be larger, and the
        # bounds are only as honest as this figure
        notes.append(f"the mocap's systematic error of a static body is the configuration's "
                     f"default ({sys_mm:g} mm, {sys_deg:g} deg per axis, the simulated lab's): "
                     "state your system's in mocap.systematic_position_mm / "
                     "systematic_rotation_deg (from repeated placements of a body); the bounds "
                     "assume it")
    if not all(math.isfinite(v) and v > 0 for v in mocap_sys):
        raise CalibrationError(f"{session_path}: session.yaml rig.mocap.systematic_position_mm "
                               "and systematic_rotation_deg must be positive numbers")
    return CalibrationInputs(images, np.stack(poses), X, camera, idx, prior, notes, sigma,
                             support_sigma, mocap_sys, frame_problems(s))


def _dwell_sigmas(s: Any, frame_indices: list[int], notes: list[str]) -> Array | None:
    """(N, 2) standard errors of the frames' support poses from the ``support_dwell`` stream
    (the acquisition's dwell means); NaN for a frame without a row; None without the stream."""
    if "support_dwell" not in s.stream_names():
        notes.append("no streams/support_dwell.csv (a session recorded before the dwell mean): "
                     "each support pose is taken as one mocap sample")
        return None
    try:
        df = s.stream("support_dwell")
        by_index = {int(i): (float(p), float(r)) for i, p, r in zip(
            df["index"], df["position_sem_m"], df["rotation_sem_rad"], strict=True)}
    except (KeyError, ValueError, TypeError, LabrigError) as e:
        notes.append(f"streams/support_dwell.csv cannot be read ({e}): each support pose is "
                     "taken as one mocap sample")
        return None
    out = np.array([by_index.get(i, (np.nan, np.nan)) for i in frame_indices], dtype=float)
    out[~np.all(np.isfinite(out) & (out >= 0), axis=1)] = np.nan
    missing = [i for i, row in zip(frame_indices, out, strict=True) if not np.isfinite(row).all()]
    if missing:
        notes.append(f"frames {missing}: no dwell statistics, their support poses are taken as "
                     "one mocap sample")
    return out


def _flag(value: Any, default: bool) -> bool:
    """A boolean cell of a frames table; an empty one (None, NaN, pandas NA) is ``default``."""
    if value is None:
        return default
    try:
        return bool(value) if value == value else default  # NaN != NaN
    except TypeError:  # pandas NA has no truth value
        return default


def _mm(v: Any) -> list[float]:
    return [round(float(x) * 1e3, 6) for x in np.ravel(v)]


def _deg(v: Any) -> list[float]:
    return [round(math.degrees(float(x)), 6) for x in np.ravel(v)]


def result_data(res: Any, inputs: CalibrationInputs, session_path: str | Path, forced: bool,
                options: Any = None) -> dict:
    """The calibration file's mapping (:mod:`sessions.calibration_file`) for a result."""
    so = (options or CalibrationOptions()).solve
    T = res.T_support_cam
    t, q = g.to_quat_xyzw(T)
    rv, _ = g.to_rotvec(T)
    b = res.bounds
    axes = ["x", "y", "z"]
    intr = res.intrinsics

    def block(src: dict) -> dict:
        return {
            "position_mm": {a: {"sigma_1": round(src["sigma"][k] * 1e3, 6),
                                "k2_95_45": round(src["k2"][k] * 1e3, 6)} for k, a in enumerate(axes)},
            "rotation_deg": {a: {"sigma_1": round(math.degrees(src["sigma"][3 + k]), 6),
                                 "k2_95_45": round(math.degrees(src["k2"][3 + k]), 6)}
                             for k, a in enumerate(axes)},
            "position_norm_mm": {"p68_27": round(src["position_norm"][0] * 1e3, 6),
                                 "p95_45": round(src["position_norm"][1] * 1e3, 6)},
            "angle_norm_deg": {"p68_27": round(math.degrees(src["angle_norm"][0]), 6),
                               "p95_45": round(math.degrees(src["angle_norm"][1]), 6)},
        }

    bounds_out = {
        "meaning": ("per axis: sigma_1 is 1 standard deviation, k2_95_45 is 2 standard deviations "
                    "(the two-sided 95.45 % interval of a Gaussian); axes are the support frame's, "
                    "rotations are the rotation-vector components of the error. Norms: p68_27 and "
                    "p95_45 are the 68.27th and 95.45th percentiles of the position-error length and "
                    "of the rotation angle (not sigma multiples). 'reported' is the larger of the "
                    "joint covariance's and the Monte Carlo's value; both include the camera "
                    "model's remaining uncertainty (see intrinsics). 'exact_camera' (for "
                    "comparison only) is what the covariance would be if the corrected camera "
                    "model were exact."),
    }
    for key in ("reported", "covariance", "monte_carlo", "exact_camera"):
        if key in b:
            bounds_out[key] = block(b[key])
    images = []
    for rep in res.images:
        images.append({"frame": int(inputs.frame_indices[rep.index]), "used": bool(rep.used),
                       "reason": rep.reason, "detections": int(rep.n_detections),
                       "matched": int(rep.n_matched), "inliers": int(rep.n_inliers),
                       "rms_px": None if not np.isfinite(rep.rms_px) else round(rep.rms_px, 5)})
    return {
        "status": "forced" if forced else "ok",
        "problems": list(res.problems),
        "session": str(session_path),
        "T_support_cam": {
            "matrix": T.tolist(),
            "translation_mm": _mm(t),
            "rotation_vector_deg": _deg(rv),
            "quaternion_xyzw": [float(x) for x in q],
        },
        "covariance": {
            "parameters": ["v_x_m", "v_y_m", "v_z_m", "w_x_rad", "w_y_rad", "w_z_rad"],
            "convention": ("T_support_cam = [exp([w]x) R, t + v]: v moves the camera origin in the "
                           "support frame, w rotates about the support frame's axes"),
            "matrix": res.covariance.tolist(),
        },
        "bounds": bounds_out,
        "intrinsics": intrinsics_data(intr, so.observable_ratio),
        "residuals": dict(res.residual_stats),
        "monte_carlo_samples": int(len(res.mc_samples)),
        "noise_model": {
            "pixel_sigma_px": round(float(res.sigma_px), 6),
            "pixel_sigma_source": "given" if so.pixel_sigma_px else "estimated from the residuals",
            "mocap_position_sigma_mm": so.mocap_position_sigma_m * 1e3,
            "mocap_rotation_sigma_deg": math.degrees(so.mocap_rotation_sigma_rad),
            "mocap_position_systematic_mm": so.mocap_position_systematic_m * 1e3,
            "mocap_rotation_systematic_deg": math.degrees(so.mocap_rotation_systematic_rad),
            "support_poses": _support_pose_text(inputs.support_sigma),
            "variance_factors": ({k: round(float(v), 4) for k, v in res.joint.variance_factors.items()}
                                 if res.joint is not None else {}),
            "support_rotation_sigma_deg_median": (
                round(math.degrees(float(np.median(res.joint.support_rotation_sigma_rad))), 6)
                if res.joint is not None else None),
            "marker_position_sigma_mm": so.marker_position_sigma_m * 1e3,
            "intrinsics_sigma": (None if so.intrinsics_sigma is None else dict(zip(
                ("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2"), map(float, so.intrinsics_sigma),
                strict=True))),
            "intrinsics_sigma_width_px": int(so.intrinsics_sigma_width_px),
        },
        "images": images,
        "camera": inputs.camera.to_dict(),
        "markers_world_m": inputs.markers_world.tolist(),
        "notes": list(inputs.notes),
    }


def intrinsics_data(intr: Any, observable_ratio: float) -> dict:
    """The ``intrinsics`` mapping of the calibration file: the camera model's corrections.

    ``intr``: the result's :class:`calibration.solve.IntrinsicsEstimate` (None when the camera
    was held exact); ``observable_ratio``: ``SolveOptions.observable_ratio``.
    """
    if intr is None:
        return {"estimated": False,
                "meaning": ("the camera model was taken as exact (intrinsics_sigma: exact): no "
                            "corrections, and its errors are not in the bounds")}
    params = {}
    for k, name in enumerate(INTRINSICS):
        params[name] = {
            "given": float(intr.given[k]), "correction": float(intr.correction[k]),
            "corrected": float(intr.given[k] + intr.correction[k]),
            "prior_sigma_1": float(intr.prior_sigma[k]), "sigma_1": float(intr.sigma[k]),
            "status": ("held fixed" if not intr.estimated[k] else
                       "observable" if intr.observable[k] else "not observable: the prior alone stands"),
        }
    return {
        "estimated": True,
        "meaning": ("corrections of the session's camera model (given: the factory file's) "
                    "estimated with T_support_cam, the given model's uncertainty (prior_sigma_1) as "
                    "their prior; sigma_1 is the posterior 1 sigma. 'observable': the views "
                    f"constrain it (sigma_1 below {observable_ratio:g} prior_sigma_1); otherwise the prior alone "
                    "stands. fx, fy, cx, cy in pixels, k1, k2 dimensionless. The bounds of "
                    "T_support_cam include this uncertainty."),
        "parameters": params,
        "observable": [n for k, n in enumerate(INTRINSICS) if intr.observable[k]],
        "not_observable": [n for k, n in enumerate(INTRINSICS) if intr.estimated[k]
                           and not intr.observable[k]],
        "camera_corrected": intr.camera.to_dict(),
    }


def intrinsics_lines(intr: Any) -> list[str]:
    """The camera-model corrections in words, one line per parameter (the report's text)."""
    if intr is None:
        return ["camera model taken as exact (intrinsics_sigma: exact)"]
    out = []
    for k, name in enumerate(INTRINSICS):
        if not intr.estimated[k]:
            out.append(f"{name:3s} {intr.given[k]:12.6g}  held fixed")
            continue
        unit = " px" if k < 4 else ""
        state = ("observable" if intr.observable[k]
                 else "NOT observable from these views: the prior alone stands")
        out.append(f"{name:3s} {intr.given[k]:12.6g} {intr.correction[k]:+10.4g} +- "
                   f"{intr.sigma[k]:.3g}{unit} (prior +- {intr.prior_sigma[k]:.3g}{unit}): {state}")
    return out


@dataclass
class CalibrationRun:
    """What :func:`run_calibration` did."""

    result: Any
    inputs: CalibrationInputs
    out_path: Path | None
    report_dir: Path | None


def refuse_existing(target: str | Path, report_dir: str | Path | None, overwrite: bool) -> None:
    """Refuse (ConfigError, exit status 2) to write the calibration file ``target`` (or fill
    its report folder ``report_dir``; None: no report) when that would replace work: a
    ``target`` that is a folder, and, unless ``overwrite``, an existing ``target`` or a report
    folder that exists and is not empty.

    Checked before a calibration runs (it takes a while) and before anything is written:
    labrig never writes over work without being asked to.
    """
    target = Path(target)
    if target.is_dir():
        raise ConfigError(f"{target} is a folder: give the calibration file to write "
                          "(e.g. --out calibration.yaml)")
    if overwrite:
        return
    if target.exists():
        raise ConfigError(f"{target} exists: choose another --out file, or pass "
                          "--overwrite to replace it")
    report_dir = None if report_dir is None else Path(report_dir)
    if report_dir is not None and report_dir.exists() and (
            not report_dir.is_dir() or any(report_dir.iterdir())):
        raise ConfigError(f"{report_dir} exists and is not empty: choose another --out "
                          "file, pass --no-report, or --overwrite to replace it")


def run_calibration(
    session_path: str | Path,
    out: str | Path | None = None,
    prior_path: str | Path | None = None,
    force: bool = False,
    report: bool = True,
    seed: int = 0,
    options: Any = None,
    *,
    overwrite: bool = False,
) -> CalibrationRun:
    """Calibrate a session and write ``calibration.yaml`` (+ a report folder beside it).

    Parameters
    ----------
    session_path : the calibration session folder.
    out : the calibration file (default ``SESSION/calibration.yaml``,
        :data:`sessions.schema.CALIBRATION_FILE`: ``labrig check`` knows it and its report
        folder); the report goes to ``<out without .yaml>_report/``.
    prior_path : a previous calibration file to start the association from.
    force : write the result even when problems were found (status ``forced``).
    report : draw the detections and residual plots.
    seed : seed of RANSAC and the Monte Carlo.
    options : :class:`calibration.pipeline.CalibrationOptions`; None: the defaults, with the
        camera model's uncertainty of the session's rig configuration
        (``camera.intrinsics_sigma``, a ZED factory calibration's unless stated).
    overwrite : replace an existing calibration file and its report folder.

    Raises
    ------
    ConfigError : ``out`` is a folder, or it (or its report folder, not empty) exists and
        not ``overwrite`` (:func:`refuse_existing`); checked first, nothing is written.
    CalibrationError : problems found and not ``force`` (nothing is written), or no
        transform could be computed at all.
    """
    out_path = Path(out) if out is not None else Path(session_path) / CALIBRATION_FILE
    report_dir = out_path.with_name(out_path.stem + "_report") if report else None
    refuse_existing(out_path, report_dir, overwrite)
    inputs = load_inputs(session_path, prior_path)
    # frames lost or repeated in frames.csv: refused before calibrating, unless force
    check_problems(session_path, inputs.session_problems, accept=force, error=CalibrationError,
                   remedy="pass --force to calibrate from the frames that can be read (the "
                          "file is then marked 'forced')")
    lost = [f"{p.where}: {p.message}" for p in losing(inputs.session_problems)]
    inputs.notes.extend(f"session problem (forced): {t}" for t in lost)
    if options is None:  # the camera model's uncertainty the session's rig configuration states
        pos_sys, rot_sys = inputs.mocap_systematic
        options = CalibrationOptions(solve=SolveOptions(
            intrinsics_sigma=inputs.intrinsics_sigma, mocap_position_systematic_m=pos_sys,
            mocap_rotation_systematic_rad=rot_sys))
    with contextlib.ExitStack() as logs:
        with contextlib.suppress(OSError):  # a log that cannot be written stops nothing
            logs.enter_context(run_log(session_path, "calibrate"))
        log.info("calibrating %s: %d images, %d markers, seed %d", session_path,
                 len(inputs.images), len(inputs.markers_world), seed)
        res = calibrate(inputs.images, inputs.T_world_support, inputs.markers_world, inputs.camera,
                        inputs.prior, options, seed, support_sigma=inputs.support_sigma)
        listing = "\n  ".join(res.problems)
        for p in res.problems:
            log.warning("calibration problem: %s", p)
        if not res.has_transform:
            raise CalibrationError(f"calibration of {session_path} failed:\n  {listing}")
        if res.problems and not force:
            raise CalibrationError(
                f"calibration of {session_path} found problems, so no calibration file was "
                f"written:\n  {listing}\n  (use --force to write it anyway, marked 'forced')")
        write_calibration(out_path, result_data(res, inputs, session_path,
                                                bool(res.problems) or bool(lost), options))
        log.info("wrote %s (residual RMS %.3f px)", out_path, res.residual_stats["rms_px"])
        for line in intrinsics_lines(res.intrinsics):
            log.info("camera model: %s", line)
        if report_dir is not None:
            write_report(res, inputs, report_dir)
        return CalibrationRun(res, inputs, out_path, report_dir)


def write_report(res: Any, inputs: CalibrationInputs, folder: str | Path) -> Path:
    """Detections drawn on each image (``frame_NNNNNN.png``) and ``residuals.png``.

    On the images: green circles are markers used in the joint solution (labelled
    with their marker number), orange ones were matched but rejected, red ones are
    unmatched detections; small blue crosses are the markers' predictions at the
    final calibration.
    """
    # an earlier report's pictures go (only the files this function writes): a frame it
    # drew and this calibration has not would stay beside the new ones
    out = ReportFolder(folder, stale=("frame_[0-9]*.png", "residuals.png"))
    T_sc = res.T_support_cam
    joint = res.joint
    used_images = [rep.index for rep in res.images if rep.used]
    for rep in res.images:
        img = inputs.images[rep.index]
        vis = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        vis = (vis / max(1, int(vis.max())) * 255).astype(np.uint8) if vis.dtype != np.uint8 else vis.copy()
        d = rep.detections
        if d is not None:
            for k, (u, v) in enumerate(d.centres_uv):
                mk = int(rep.marker_index[k]) if k < len(rep.marker_index) else -1
                col = (0, 200, 0) if (mk >= 0 and rep.used) else ((0, 165, 255) if mk >= 0 else (0, 0, 255))
                r = int(round(d.radii_px[k] + 4))
                cv2.circle(vis, (int(round(u)), int(round(v))), r, col, 1, cv2.LINE_AA)
                if mk >= 0:
                    cv2.putText(vis, str(mk), (int(u) + r + 2, int(v) - r), cv2.FONT_HERSHEY_SIMPLEX,
                                0.5, col, 1, cv2.LINE_AA)
        if np.all(np.isfinite(T_sc)):
            Tws = inputs.T_world_support[rep.index]
            if joint is not None and rep.index in used_images:
                Tws = joint.T_world_support[used_images.index(rep.index)]
            uv = inputs.camera.project(g.transform_points(g.invert(Tws @ T_sc), inputs.markers_world))
            for u, v in uv[np.isfinite(uv).all(axis=1)]:
                cv2.drawMarker(vis, (int(round(u)), int(round(v))), (255, 128, 0), cv2.MARKER_CROSS, 6, 1)
        status = "used" if rep.used else f"rejected: {rep.reason}"
        cv2.putText(vis, f"frame {inputs.frame_indices[rep.index]}: {status}"[:150], (10, 25),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        out.write_image(f"frame_{inputs.frame_indices[rep.index]:06d}.png", vis)
    if joint is not None:
        out.write_bytes("residuals.png", _residual_plots(res, inputs))
    return out.path


def _residual_plots(res: Any, inputs: CalibrationInputs) -> bytes:
    """The residual plots as PNG bytes (:class:`sessions.reports.ReportFolder` writes them)."""
    # imported here: choosing the Agg backend is process-wide, so only when plots are written
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sol = res.joint
    r = sol.residuals_px
    act = sol.active
    e = np.linalg.norm(r, axis=1)
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    ax[0].scatter(r[act, 0], r[act, 1], s=6, label="used")
    if (~act).any():
        ax[0].scatter(r[~act, 0], r[~act, 1], s=12, c="r", marker="x", label="rejected")
    ax[0].set_xlabel("du, px")
    ax[0].set_ylabel("dv, px")
    ax[0].set_title(f"reprojection residuals (sigma = {sol.sigma_px:.3f} px)")
    ax[0].axis("equal")
    ax[0].legend()
    ax[1].hist(e[act], bins=30)
    ax[1].set_xlabel("|residual|, px")
    ax[1].set_title("residual norms (used)")
    used = [rep for rep in res.images if rep.used]
    ax[2].bar([inputs.frame_indices[rep.index] for rep in used], [rep.rms_px for rep in used])
    ax[2].set_xlabel("frame")
    ax[2].set_ylabel("RMS, px")
    ax[2].set_title("per-image RMS residual")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def run_intrinsics(paths: list[str | Path], out: str | Path, board: Any, *,
                   overwrite: bool = False) -> Any:
    """Estimate a camera model from board images and write it as YAML (``CameraModel.to_dict``)
    to ``out`` (an existing file only when ``overwrite``).

    Raises
    ------
    ConfigError : ``out`` is a folder, or exists and not ``overwrite`` (checked first).
    CalibrationError : no images, or the board was found in too few.
    """
    refuse_existing(out, None, overwrite)
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(q for q in p.iterdir() if q.suffix.lower() in (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp"))
        elif p.exists():
            files.append(p)
        else:
            raise CalibrationError(f"intrinsics image not found: {p}")
    if not files:
        raise CalibrationError("no images given for --intrinsics (pass image files or a folder)")
    try:
        images = [read_image_file(f) for f in files]
    except (LabrigError, OSError, ValueError) as e:
        raise CalibrationError(f"cannot read an intrinsics image: {e}") from None
    r = calibrate_intrinsics(images, board)
    if not r.success:
        raise CalibrationError("intrinsics calibration failed: " + "; ".join(r.problems))
    data = {"camera": r.camera.to_dict(), "rms_px": r.rms_px,
            "images": [str(files[i]) for i in r.used], "per_image_rms_px": r.per_image_rms_px,
            "problems": r.problems, "board": {"kind": board.kind, "columns": board.columns,
                                              "rows": board.rows, "square_mm": board.square_m * 1e3}}
    Path(out).write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return r
