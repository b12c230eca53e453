"""Helpers for Python users (notebooks, scripts): one frame, one session, as pandas tables.

Everything here is a thin layer over the code the commands run, so a notebook gets
the same answers as ``labrig process`` and ``labrig report``::

    import labrig

    s = labrig.open_session("sweep1")               # s.frames: a DataFrame, one row a frame
    r = labrig.estimate_frame(s, 42, "svd")         # PoseInitResult: T_cam_model, reason, ...
    df = labrig.errors_table("sweep1", calibration="cal/calibration.yaml")

Poses are ``T_cam_model`` (model-frame points into the camera frame, metres); errors
are in metres and degrees, as the column names say. The initializers get what they
would get on the rig: the image, the recorded intrinsics, the NOMINAL target model
and the rig's coarse range prior, never the ground truth.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from labrig.process import (
    evaluate_session,
    nominal_model,
    processing_camera,
    range_prior_m,
    silhouette_initializer,
    svd_initializer,
)
from rigcore.optics import CameraModel
from rigcore.target import load_target
from sessions import Session, open_session

#: the initializers a user can build by name (``labrig process --method`` names)
INITIALIZERS = {"svd": svd_initializer, "silhouette": silhouette_initializer}


def _session(session: Session | str | Path) -> Session:
    return session if isinstance(session, Session) else open_session(session)


def initializer(method: str, session: Session | str | Path | None = None, *,
                camera: CameraModel | None = None, target: str | None = None,
                **options: Any) -> Any:
    """The ``svd`` or ``silhouette`` initializer for a session's camera and nominal target.

    Give a ``session`` (its target, and the camera model ``labrig process`` would use: the
    corrected one of the calibration recorded in it, else its recorded intrinsics, see
    :func:`labrig.process.processing_camera`), or ``camera`` and ``target`` (a bundled
    target name or a file). ``options`` are the method's, as in ``labrig
    process --options``. The result has ``estimate(image, range_prior_m=None)``.
    """
    if method not in INITIALIZERS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(INITIALIZERS)}")
    s = _session(session) if session is not None else None
    if camera is None:
        if s is None:
            raise ValueError("give a session, or a camera model and a target")
        camera = processing_camera(s)[0]
    if target is not None:
        model = load_target(target)
    elif s is not None:
        model = nominal_model(s)
    else:
        raise ValueError("give a session, or a camera model and a target")
    return INITIALIZERS[method](model, camera, **options)


def estimate_frame(session: Session | str | Path, index: int, method: str = "svd", *,
                   range_prior_mm: float | None = None, no_range_prior: bool = False,
                   debug: bool = False, **options: Any) -> Any:
    """Run one initializer on frame ``index`` of a session; its :class:`PoseInitResult`.

    The range prior is the rig's (``acquisition.range_prior_mm``) unless
    ``range_prior_mm`` or ``no_range_prior`` says otherwise, as in ``labrig process``.
    """
    s = _session(session)
    init = initializer(method, s, **options)
    prior = range_prior_m(s, range_prior_mm, no_range_prior)
    return init.estimate(s.image(int(index)), range_prior_m=prior, debug=debug)


def errors_table(session: Session | str | Path, calibration: str | Path | np.ndarray | None = None,
                 methods: list[str] | None = None, rule: Any = None) -> pd.DataFrame:
    """Every processed frame of every method with its errors against the ground truth.

    One row per method and frame: ``method, index, angle_deg, returned, truth_valid,
    success, position_error_m, rotation_error_deg, speed_score, time_s, reason``, then
    the method's quality signals. ``calibration``: a calibration file or a 4x4
    ``T_support_cam``; default the one recorded in the session (see
    :func:`labrig.process.session_T_support_cam`).
    """
    path = session.path if isinstance(session, Session) else session
    ev = evaluate_session(path, calibration, methods, rule)
    parts = []
    for m, me in ev.methods.items():
        e = me.errors
        df = pd.DataFrame({
            "method": m, "index": e.index, "angle_deg": e.angle_deg, "returned": e.returned,
            "truth_valid": e.truth_valid, "success": e.success,
            "position_error_m": e.position_error_m,
            "rotation_error_deg": np.degrees(e.rotation_error_rad),
            "speed_score": e.speed_score, "time_s": me.time_s, "reason": me.reasons,
        })
        q = me.quality.reset_index(drop=True) if hasattr(me.quality, "reset_index") else None
        parts.append(pd.concat([df, q], axis=1) if q is not None and len(q.columns) else df)
    if not parts:
        return pd.DataFrame(columns=["method", "index", "success"])
    return pd.concat(parts, ignore_index=True)


def overlay(image: np.ndarray, session: Session | str | Path, T_cam_model: np.ndarray,
            colour: tuple[int, int, int] = (0, 255, 0), thickness: int = 2) -> np.ndarray:
    """A BGR copy of ``image`` with the session's nominal target drawn at ``T_cam_model``
    (through the camera model processing uses for the session now,
    :func:`labrig.process.processing_camera`; for the model a method's existing results
    were made with, :func:`labrig.process.results_camera`)."""
    from labrig.report import draw_wireframe

    s = _session(session)
    out = np.array(image, copy=True)
    if out.ndim == 2:
        out = np.repeat(out[:, :, None], 3, axis=2)
    return draw_wireframe(out, nominal_model(s), np.asarray(T_cam_model, dtype=float),
                          processing_camera(s)[0], colour, thickness)


def pose_text(T_cam_model: np.ndarray | None) -> str:
    """A pose for people: translation (mm) and rotation angle (deg)."""
    if T_cam_model is None:
        return "no pose"
    T = np.asarray(T_cam_model, dtype=float)
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(T[:3, :3]) - 1) / 2))))
    return "t = [{}] mm, rotation {:.2f} deg".format(", ".join(f"{x * 1e3:.1f}" for x in T[:3, 3]),
                                                      angle)
