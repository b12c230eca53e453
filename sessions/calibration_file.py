"""``calibration.yaml``: the camera-to-support transform, its uncertainty and its evidence.

Written by ``labrig calibrate`` (:func:`write_calibration`), read by offline
processing (:func:`load_calibration`). One YAML mapping::

    format: labrig-calibration
    version: 1
    status: ok | forced            # forced: written with --force despite problems
    problems: [...]
    T_support_cam:
      matrix: 4x4, full precision  # for code: p_support = T @ p_cam, metres
      translation_mm, rotation_vector_deg, quaternion_xyzw   # for people
    covariance:
      parameters: [v_x_m, v_y_m, v_z_m, w_x_rad, w_y_rad, w_z_rad]
      convention: T = [exp([w]x) R, t + v], support-frame axes
      matrix: 6x6
    bounds: per axis (1 sigma and k = 2, i.e. 95.45 %) and norms (percentiles); they include
      the camera model's remaining uncertainty (exact_camera: without it, for comparison)
    intrinsics:                    # the camera model's corrections estimated with T_support_cam
      estimated: true | false      # false: the model was taken as exact
      parameters: {fx|fy|cx|cy|k1|k2: {given, correction, corrected, prior_sigma_1, sigma_1,
                   status: observable | not observable: the prior alone stands | held fixed}}
      camera_corrected: the corrected camera model
    residuals, images, camera, session, created_utc, ...

Floats are written with ``repr`` precision (PyYAML), so the matrix read back is
bit-identical to the one computed.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from rigcore.config import read_text_file
from rigcore.errors import CalibrationError
from rigcore.geometry import check_rigid
from rigcore.optics import CameraModel
from sessions._files import plain, yaml_error_text

log = logging.getLogger(__name__)

FORMAT = "labrig-calibration"
#: the calibration a processing run used, recorded in the session (relative to its folder)
SESSION_CALIBRATION = "results/calibration.yaml"
VERSION = 1
HEADER = (
    "# labrig calibration: the camera's optical frame in its tracked support frame.\n"
    "# T_support_cam maps camera-frame points (x right, y down, z forward) into the support frame.\n"
    "# Written by 'labrig calibrate'; read with sessions.calibration_file.load_calibration.\n"
)


@dataclass
class CalibrationFile:
    """A calibration read back from YAML.

    Attributes
    ----------
    T_support_cam : (4, 4) float64.
    covariance : (6, 6) covariance of ``(v [m], w [rad])`` (module docstring).
    bounds : the ``bounds`` mapping as written (mm / deg).
    status : ``ok`` or ``forced``.
    problems : problems found when it was computed (empty when ``ok``).
    data : the whole file as plain data.
    """

    T_support_cam: NDArray[np.float64]
    covariance: NDArray[np.float64]
    bounds: dict[str, Any] = field(default_factory=dict)
    status: str = "ok"
    problems: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def camera_corrected(self) -> CameraModel | None:
        """The camera model corrected by the calibration (None: not estimated, or an older file)."""
        d = (self.data.get("intrinsics") or {}).get("camera_corrected")
        if not isinstance(d, dict):
            return None
        try:
            return CameraModel.from_dict(d)
        except (TypeError, ValueError, KeyError):
            return None


def write_calibration(path: str | Path, data: dict[str, Any]) -> Path:
    """Write a calibration mapping (see the module docstring) atomically; returns the path.

    ``data`` must hold ``T_support_cam.matrix`` (4x4) and ``covariance.matrix`` (6x6);
    ``format``, ``version`` and ``created_utc`` are filled in.
    """
    p = Path(path)
    d = plain(dict(data))
    _validate(d, str(p))
    out = {"format": FORMAT, "version": VERSION,
           "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    out.update({k: v for k, v in d.items() if k not in out})
    text = HEADER + yaml.safe_dump(out, sort_keys=False, default_flow_style=None, width=120)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(p)
    except BaseException:
        # a failed write (p a folder, a full disk, Ctrl-C) leaves no half-written file behind
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise
    return p


def _validate(d: dict[str, Any], where: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    def fail(msg: str) -> CalibrationError:
        return CalibrationError(f"{where}: {msg}; recompute it with 'labrig calibrate SESSION'")

    try:
        T = np.asarray(d["T_support_cam"]["matrix"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise fail("T_support_cam.matrix is missing or not a 4x4 list of numbers") from None
    try:
        T = check_rigid(T, "T_support_cam.matrix")
    except ValueError as e:
        raise fail(str(e)) from None
    try:
        C = np.asarray(d["covariance"]["matrix"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise fail("covariance.matrix is missing or not a 6x6 list of numbers") from None
    if C.shape != (6, 6) or not np.all(np.isfinite(C)):
        raise fail(f"covariance.matrix must be a finite 6x6 matrix, got shape {C.shape}")
    return T, C


def load_calibration(path: str | Path) -> CalibrationFile:
    """Read ``calibration.yaml``: ``T_support_cam``, covariance, bounds, status, problems.

    Raises
    ------
    CalibrationError : a missing, unreadable or malformed file (the message says which key).
    """
    p = Path(path)
    text = read_text_file(p, "calibration file", CalibrationError, "; run 'labrig calibrate SESSION'")
    try:
        d = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"{p}: not valid YAML{yaml_error_text(e)}: make it again with "
                               "'labrig calibrate SESSION'") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise CalibrationError(f"{p}: not a labrig calibration file (format: {FORMAT} expected)")
    if d.get("version") != VERSION:
        raise CalibrationError(f"{p}: calibration file version {d.get('version')!r} is not supported "
                               f"(this labrig reads version {VERSION})")
    T, C = _validate(d, str(p))
    return CalibrationFile(T, C, d.get("bounds") or {}, str(d.get("status", "ok")),
                           list(d.get("problems") or []), d)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def record_session_calibration(session: str | Path, calibration: str | Path) -> Path:
    """Record in ``session`` the calibration file that processing used (``results/calibration.yaml``).

    A copy of the file (so the session keeps it when moved, and ``labrig report --train``
    evaluates it as it is) with where it came from: ``recorded_from: {path, sha256,
    created_utc, recorded_utc}``. A calibration recorded before is replaced. The file is
    read and validated first: a bad one records nothing (CalibrationError).
    """
    src = Path(calibration).resolve()
    cal = load_calibration(src)
    root = Path(session)
    target = root / SESSION_CALIBRATION
    data = {k: v for k, v in cal.data.items() if k not in ("format", "version", "recorded_from")}
    data["recorded_from"] = {
        "path": str(src), "sha256": _sha256(src), "created_utc": cal.data.get("created_utc", ""),
        "recorded_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    old = target.exists()
    write_calibration(target, data)
    log.debug("%s calibration %s in %s", "replaced the" if old else "recorded the", src, target)
    return target


def session_calibration(session: str | Path) -> CalibrationFile | None:
    """The calibration recorded in ``session`` by processing, or None (CalibrationError if damaged)."""
    p = Path(session) / SESSION_CALIBRATION
    return load_calibration(p) if p.exists() else None


def calibration_source_changed(cal: CalibrationFile) -> str:
    """Why the file a recorded calibration was copied from differs from the copy now ('' if not).

    A source that no longer exists is not a problem (the session holds the copy).
    """
    src = (cal.data.get("recorded_from") or {}).get("path")
    sha = (cal.data.get("recorded_from") or {}).get("sha256")
    if not src or not sha:
        return ""
    p = Path(src)
    try:
        now = _sha256(p)
    except OSError:
        return ""
    return "" if now == sha else (f"{src} has changed since it was recorded in this session: "
                                  "process again with --calibration to record the new one")
