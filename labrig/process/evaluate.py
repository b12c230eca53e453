"""Evaluation of processed sessions: results joined with the ground truth (reads only).

The ground truth is formed from the mocap poses of the session and ``T_support_cam`` from a
calibration file (``labrig calibrate``) or a calibration recorded in the session
(``session.yaml: metadata.calibration``). Never the simulator's hidden truth.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from labrig.process.methods import DEFAULT_METHODS, nominal_model
from rigcore.errors import CalibrationError, SessionError
from rigcore.evaluate import SuccessRule, frame_errors, summarize
from rigcore.geometry import check_rigid
from sessions import open_session
from sessions.calibration_file import load_calibration, session_calibration
from sessions.groundtruth import session_ground_truth
from sessions.results import list_results, poses_from_table, read_results
from sessions.schema import RESULT_COLUMNS


@dataclass
class MethodEvaluation:
    """One method's results joined with the ground truth (see :func:`evaluate_session`).

    Attributes
    ----------
    method : the method.
    errors : per-frame errors and success (:class:`rigcore.evaluate.FrameErrors`).
    summary : Table I figures (:class:`rigcore.evaluate.MethodSummary`).
    T_est : (N, 4, 4) estimates (identity where none), one per frame of ``errors``.
    quality : (N rows) the method's quality columns, aligned with ``errors``.
    reasons : (N,) the reason column.
    time_s : (N,) processing time per frame.
    missing : frames of the session not (yet) in the results.
    run : ``run.yaml`` of the results.
    problems : what the reader skipped in the results (malformed or cut rows).
    """

    method: str
    errors: Any
    summary: Any
    T_est: np.ndarray
    quality: Any
    reasons: list[str]
    time_s: np.ndarray
    missing: int
    run: dict[str, Any]
    #: what the results' reader skipped (:attr:`sessions.results.Results.problems`)
    problems: list[Any] = field(default_factory=list)


@dataclass
class SessionEvaluation:
    """All methods of one session against the ground truth.

    ``T_true`` (N, 4, 4) and ``truth_valid`` (N,) follow ``session.frames``;
    ``calibration_source`` says where ``T_support_cam`` came from.
    """

    session: Any
    T_support_cam: np.ndarray
    calibration_source: str
    T_true: np.ndarray
    truth_valid: np.ndarray
    methods: dict[str, MethodEvaluation]
    rule: Any


def _T_from_calibration_mapping(d: Any, where: str) -> np.ndarray:
    try:
        block = d["T_support_cam"]
        T = np.asarray(block["matrix"] if isinstance(block, Mapping) else block, dtype=float)
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{where}: no T_support_cam matrix (a 4x4 list) in it") from None
    try:
        return check_rigid(T, "T_support_cam")
    except ValueError as e:
        raise CalibrationError(f"{where}: {e}") from None


def session_T_support_cam(session: Any, calibration: str | Path | np.ndarray | None = None
                          ) -> tuple[np.ndarray, str]:
    """``T_support_cam`` for evaluating a session, and where it came from.

    ``calibration`` may be a calibration file (``labrig calibrate``) or a 4x4 array; without
    it, the calibration recorded in the session: the one ``labrig process --calibration``
    used (``results/calibration.yaml``), else the one recorded at creation
    (``session.yaml: metadata.calibration``, as ``labrig import`` writes it).

    Raises
    ------
    CalibrationError : none given and none recorded. The simulator's hidden
        ``T_support_cam`` is never used: evaluation with it would not be a measurement.
    """
    if isinstance(calibration, np.ndarray):
        return _T_from_calibration_mapping({"T_support_cam": calibration}, "the given calibration"), \
            "given as a matrix"
    if calibration is not None:
        cal = load_calibration(calibration)
        return np.asarray(cal.T_support_cam, dtype=float), f"calibration file {calibration}"
    used = session_calibration(session.path)
    if used is not None:
        src = (used.data.get("recorded_from") or {}).get("path", "")
        return np.asarray(used.T_support_cam, dtype=float), \
            f"recorded in the session by processing (from {src})" if src else \
            "recorded in the session by processing"
    rec = (session.meta.metadata or {}).get("calibration")
    if rec is not None:
        return _T_from_calibration_mapping(rec, f"{session.path}/session.yaml: metadata.calibration"), \
            "recorded in the session"
    raise CalibrationError(
        f"session {session.path} records no calibration, so its ground truth cannot be formed: "
        "give the camera-to-support calibration with --calibration calibration.yaml (made by "
        "'labrig calibrate CALIBRATION_SESSION --out calibration.yaml'). The simulator's hidden "
        "truth is never used for evaluation.")


def evaluate_session(
    session_path: str | Path,
    calibration: str | Path | np.ndarray | None = None,
    methods: Sequence[str] | None = None,
    rule: Any = None,
) -> SessionEvaluation:
    """Join each method's results with the session's ground truth and evaluate them.

    Ground truth: ``T_cam_model = inv(T_support_cam) inv(T_world_support) T_world_target
    T_target_model`` (:func:`sessions.groundtruth.session_ground_truth`), with the
    session's mocap poses, the calibration (:func:`session_T_support_cam`) and the NOMINAL
    model's ``T_target_model``. Frames not yet processed are left out of the figures (and
    counted in ``missing``).

    Raises
    ------
    CalibrationError : no calibration given or recorded.
    SessionError : no results of a requested method.
    """
    session = open_session(session_path)
    rule = rule or SuccessRule()
    T_sc, source = session_T_support_cam(session, calibration)
    model = nominal_model(session)
    T_true, valid = session_ground_truth(session, T_sc, model.T_target_model)
    have = list_results(session.path)
    # the reference's order first (SVD, silhouette), then any other method by name
    names = list(methods) if methods is not None else \
        [m for m in DEFAULT_METHODS if m in have] + [m for m in have if m not in DEFAULT_METHODS]
    frames = session.frames
    pos: dict[int, int] = {}
    for k, i in enumerate(frames["index"]):
        # a repeated index (read with --accept-problems): its first row, as processing and
        # the session's images take it
        pos.setdefault(int(i), k)
    angles = frames["angle_deg"].to_numpy(dtype=float)
    fixed = {c.name for c in RESULT_COLUMNS}
    out: dict[str, MethodEvaluation] = {}
    for m in names:
        if m not in have:
            raise SessionError(f"session {session.path} has no results of {m!r}: run "
                               f"'labrig process {session.path} --method {m}' first")
        res = read_results(session.path, m)  # one row per frame: a retry's, the last
        est = res.estimates
        est = est[est["index"].isin(list(pos))].sort_values("index").reset_index(drop=True)
        k = np.array([pos[int(i)] for i in est["index"]], dtype=int)
        T_est, ok = _poses(est)
        errs = frame_errors(est["index"].to_numpy(), T_est, ok, T_true[k], valid[k], rule,
                            angles[k])
        quality = est[[c for c in est.columns if c not in fixed]].reset_index(drop=True)
        out[m] = MethodEvaluation(
            m, errs, summarize(errs, m), T_est, quality, [str(r) for r in est["reason"]],
            est["time_s"].to_numpy(dtype=float), len(frames) - len(est), res.run,
            list(res.problems))
    return SessionEvaluation(session, T_sc, source, T_true, valid, out, rule)


def _poses(est: Any) -> tuple[np.ndarray, np.ndarray]:
    return poses_from_table(est, "", "success")
