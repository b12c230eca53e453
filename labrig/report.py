"""The evaluation report of one session (``labrig report SESSION``).

A folder with a self-contained ``report.html`` (every figure embedded as a base64 PNG, so
the file can be mailed alone) and the same figures as PNG files:

* the comparison table: our figures beside the reference's (Chiodini et al., Table I:
  SVD 27 %, 10 cm, 4.7 deg; silhouette matching 35 %, 14 cm, 5.7 deg), also written as
  ``table.txt``, with all figures in ``summary.yaml``;
* ``errors_vs_angle.png``: each method's position and rotation errors against the stage
  angle (the reference's Fig. 4), successes, failures and frames without a pose marked;
* ``cdf.png``: cumulative distributions of the position and rotation errors over every
  evaluated frame (Fig. 5), the success thresholds and the reference's success rates;
* ``confidence.png``: precision and recall of "confident" (:mod:`rigcore.confidence`)
  against actual success, out of sample: the model is fitted on other sessions
  (``train_sessions``) or, for one session alone, on alternate angular blocks of it and
  reported on the others;
* ``overlays_<method>.png``: typical good and failed frames, the nominal model's
  wireframe drawn at the estimate (orange) and at the ground truth (green).

Ground truth comes from :func:`labrig.process.evaluate_session` (mocap and calibration,
never the simulator's hidden truth).
"""

from __future__ import annotations

import base64
import html
import io
import logging
import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from matplotlib.figure import Figure

from labrig.problems import ACCEPT_FLAG, check_problems, frame_problems, results_problems
from labrig.process import evaluate_session, nominal_model, results_camera
from rigcore import geometry as g
from rigcore.confidence import (
    NEIGHBOUR_FEATURE,
    OTHERS_FEATURE,
    angular_folds,
    cross_fit,
    fit_on_sessions,
    method_agreement,
    neighbour_agreement,
    percent_down,
    precision_recall,
    precision_recall_curve,
)
from rigcore.errors import CalibrationError, ConfigError, SessionError
from rigcore.evaluate import (
    REFERENCE_CITATION,
    SuccessRule,
    comparison_rows,
    comparison_table,
    empirical_cdf,
    reference_for,
)
from sessions._files import plain

log = logging.getLogger(__name__)

COLOURS = {"svd": "#1f77b4", "silhouette": "#d62728"}
_CYCLE = ["#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"]
EST_BGR = (0, 140, 255)    # orange: the estimate
TRUE_BGR = (60, 200, 60)   # green: the ground truth


def _colour(method: str, k: int) -> str:
    return COLOURS.get(method.split("-")[0], _CYCLE[k % len(_CYCLE)])


@dataclass
class ConfidenceOutcome:
    """Out-of-sample confidence of one method from one set of signals.

    ``signals`` names them (the method's quality signals, or those and the agreement with
    the neighbouring frames); ``how`` says where the model was fitted;
    ``scores``/``confident``/``success`` follow the method's evaluated frames; ``result`` is
    precision/recall against success.
    """

    method: str
    signals: str
    how: str
    scores: np.ndarray
    confident: np.ndarray
    success: np.ndarray
    result: Any
    models: list[Any] = field(default_factory=list)

    @property
    def label(self) -> str:
        return {SINGLE: self.method, SEQUENCE: f"{self.method} + neighbours",
                CONSENSUS: f"{self.method} + neighbours + other methods"}[self.signals]


SINGLE = "quality signals"
SEQUENCE = "quality signals + neighbour agreement"
CONSENSUS = "quality signals + neighbour agreement + other methods' agreement"


@dataclass
class Report:
    """What :func:`build_report` wrote."""

    folder: Path
    html: Path
    figures: dict[str, Path]
    table: str
    evaluation: Any
    confidence: dict[str, ConfidenceOutcome]


# =========================================================================== confidence


def _labelled(evaluation: Any, m: str, signals: str) -> tuple[Any, np.ndarray, np.ndarray,
                                                               np.ndarray]:
    """Signals, returned, success and angle of method ``m``'s frames with ground truth."""
    me = evaluation.methods[m]
    fe = me.errors
    ev = fe.evaluated
    q = me.quality.copy()
    if signals in (SEQUENCE, CONSENSUS):
        q[NEIGHBOUR_FEATURE] = neighbour_agreement(me.T_est, fe.returned, fe.index)
    if signals == CONSENSUS:
        others = [(o.T_est, o.errors.returned, o.errors.index)
                  for k, o in evaluation.methods.items() if k != m]
        q[OTHERS_FEATURE] = method_agreement(me.T_est, fe.returned, fe.index, others)
    return q[ev].reset_index(drop=True), fe.returned[ev], fe.success[ev], fe.angle_deg[ev]


def session_confidence(evaluation: Any, train: Sequence[Any] = (), target_precision: float = 0.95,
                       block_deg: float = 45.0, sequence: bool = True) -> dict[str, ConfidenceOutcome]:
    """Confidence of each method of ``evaluation``, judged out of sample.

    With ``train`` (evaluations of other sessions) the model and its threshold are fitted
    there and reported here; otherwise the session's frames are split into alternate
    ``block_deg`` blocks of stage angle: each block is scored by a model fitted on the
    others (:func:`rigcore.confidence.cross_fit`). Each method is judged from its own
    quality signals, then (``sequence``) with the agreement of its neighbouring frames
    added, then (with several methods) with the other methods' agreement added too.

    Returns ``{label: outcome}``: ``svd``, ``svd + neighbours``, ...
    """
    variants = [SINGLE]
    if sequence:
        variants.append(SEQUENCE)
        if len(evaluation.methods) > 1:
            variants.append(CONSENSUS)
    out: dict[str, ConfidenceOutcome] = {}
    for m, me in evaluation.methods.items():
        for signals in variants:
            q, ret, succ, ang = _labelled(evaluation, m, signals)
            tr = [t for t in train if m in t.methods]
            if tr:
                parts = [_labelled(t, m, signals)[:3] for t in tr]
                model = fit_on_sessions(parts, method=m, target_precision=target_precision)
                conf = model.confident(q, ret)
                rule = (f"confident at a probability of success >= {model.threshold:.3g}, "
                        f"the threshold that met precision >= {target_precision:g} at recall "
                        f">= 80 % in the most training sessions, each scored by a model of "
                        f"the others" if model.train.get("rule") == "groups" else
                        f"confident at a probability of success >= {target_precision:g}")
                how = (f"model fitted on {len(tr)} other session(s) "
                       f"({sum(len(p[1]) for p in parts)} frames), {rule}, reported on this one")
                o = ConfidenceOutcome(m, signals, how, model.score(q, ret), conf, succ,
                                      precision_recall(conf, succ), [model])
            else:
                folds = angular_folds(ang, block_deg=block_deg,
                                      index=me.errors.index[me.errors.evaluated])
                cf = cross_fit(q, ret, succ, folds, method=m, target_precision=target_precision)
                how = (f"model fitted on alternate {block_deg:g} deg blocks of stage angle, "
                       f"confident at a probability of success >= {target_precision:g}, "
                       "reported on the other blocks (no other session given)")
                o = ConfidenceOutcome(m, signals, how, cf.scores, cf.confident, succ, cf.result,
                                      cf.models)
            out[o.label] = o
    return out


# =========================================================================== figures


def _figure(w: float, h: float) -> Any:
    # "tight" rather than "constrained": the same look here at a fraction of the cost
    fig = Figure(figsize=(w, h), dpi=100)
    fig.set_layout_engine("tight", pad=0.6)
    return fig


def _save(fig: Any, path: Path) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    data = buf.getvalue()
    path.write_bytes(data)
    return data


def _x_axis(me: Any) -> tuple[np.ndarray, str]:
    a = me.errors.angle_deg
    if np.isfinite(a).any():
        return a, "stage angle, deg"
    return me.errors.index.astype(float), "frame"


def errors_vs_angle_figure(evaluation: Any) -> Any:
    """Per method: E_T (cm) and E_R (deg) against the stage angle, log scale."""
    rule = evaluation.rule
    ms = list(evaluation.methods.values())
    fig = _figure(11, 2.6 * max(1, len(ms)) + 0.4)
    axes = fig.subplots(max(1, len(ms)), 2, squeeze=False)
    for row, me in enumerate(ms):
        fe = me.errors
        x, xlabel = _x_axis(me)
        ev = fe.evaluated
        succ = fe.success & ev
        fail = fe.compared & ~fe.success
        nopose = ev & ~fe.returned
        for col, (vals, thr, unit) in enumerate((
                (fe.position_error_m * 100, rule.max_position_error_m * 100, "cm"),
                (np.degrees(fe.rotation_error_rad), rule.max_rotation_error_deg, "deg"))):
            ax = axes[row, col]
            ax.scatter(x[succ], vals[succ], s=9, c="#2ca02c", label=f"success ({succ.sum()})")
            ax.scatter(x[fail], vals[fail], s=9, c="#d62728", marker="x",
                       label=f"failure ({fail.sum()})")
            fin = vals[np.isfinite(vals) & (vals > 0)]
            lo = max(float(fin.min()) / 2, 1e-3) if len(fin) else 0.1
            ax.scatter(x[nopose], np.full(nopose.sum(), lo), s=9, c="#7f7f7f", marker="|",
                       label=f"no pose ({nopose.sum()})")
            ax.axhline(thr, color="k", lw=0.8, ls="--")
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(("E_T" if col == 0 else "E_R") + f", {unit}")
            ax.set_title(f"{me.method}: {'position' if col == 0 else 'rotation'} error")
            ax.grid(True, alpha=0.3)
            if col == 0:
                ax.legend(fontsize=7, loc="upper right")
    return fig


def cdf_figure(evaluation: Any) -> Any:
    """CDFs of E_T and E_R over every evaluated frame (no pose: never reached)."""
    rule = evaluation.rule
    fig = _figure(11, 4)
    axes = fig.subplots(1, 2)
    for k, me in enumerate(evaluation.methods.values()):
        fe = me.errors
        n = int(fe.evaluated.sum())
        c = _colour(me.method, k)
        for ax, vals in ((axes[0], fe.position_error_m[fe.evaluated] * 100),
                         (axes[1], np.degrees(fe.rotation_error_rad[fe.evaluated]))):
            x, F = empirical_cdf(vals, n)
            if len(x):
                ax.step(np.r_[x[0], x], np.r_[0, F], where="post", color=c, label=me.method)
            ref = reference_for(me.method)
            if ref is not None:
                ax.axhline(ref.success_rate, color=c, ls=":", lw=1,
                           label=f"{me.method} reference success rate")
    axes[0].axvline(rule.max_position_error_m * 100, color="k", ls="--", lw=0.8)
    axes[1].axvline(rule.max_rotation_error_deg, color="k", ls="--", lw=0.8)
    axes[0].set_xlabel("E_T, cm")
    axes[1].set_xlabel("E_R, deg")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_ylim(0, 1)
        ax.set_ylabel("fraction of frames")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    axes[0].set_title("position error CDF")
    axes[1].set_title("rotation error CDF")
    return fig


def confidence_figure(conf: dict[str, ConfidenceOutcome], target_precision: float = 0.95,
                      target_recall: float = 0.5) -> Any:
    """Precision against recall of ``score >= t`` (out of sample), with the chosen point."""
    fig = _figure(6.5, 4.5)
    ax = fig.subplots()
    ax.axhspan(target_precision, 1.0, xmin=target_recall, xmax=1.0, color="#2ca02c", alpha=0.12,
               label=f"target: precision >= {target_precision:.0%} at recall >= {target_recall:.0%}")
    methods = list(dict.fromkeys(c.method for c in conf.values()))
    for label, c in conf.items():
        col = _colour(c.method, methods.index(c.method))
        ls = {SINGLE: "-", SEQUENCE: "--", CONSENSUS: ":"}[c.signals]
        if c.success.any():
            _, p, r = precision_recall_curve(c.scores, c.success)
            ax.plot(np.r_[0, r], np.r_[p[:1] if len(p) else [1.0], p], color=col, ls=ls,
                    label=label)
        pr = c.result
        if np.isfinite(pr.precision) and np.isfinite(pr.recall):
            ax.plot([pr.recall], [pr.precision], {SINGLE: "o", SEQUENCE: "s", CONSENSUS: "^"}[
                c.signals], color=col,
                    ms=7, label=f"{label} at its threshold: P {pr.precision:.0%}, "
                                f"R {pr.recall:.0%}")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall (confident successes / successes)")
    ax.set_ylabel("precision (successes / confident)")
    ax.set_title("confidence without ground truth (out of sample)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    return fig


def draw_wireframe(image: np.ndarray, model: Any, T_cam_model: np.ndarray, camera: Any,
                   colour: tuple[int, int, int], thickness: int = 1, samples: int = 12) -> np.ndarray:
    """Draw the model's wireframe at a pose on a BGR image (in place; returned).

    Segments are sampled so that the lens distortion bends them as in the image; points
    behind the camera are skipped.
    """
    seg = np.asarray(model.segments, dtype=float)
    if not len(seg):
        return image
    t = np.linspace(0.0, 1.0, samples)[None, :, None]
    pts = seg[:, :1] + t * (seg[:, 1:] - seg[:, :1])          # (S, samples, 3)
    P = g.transform_points(T_cam_model, pts.reshape(-1, 3)).reshape(len(seg), samples, 3)
    front = P[..., 2] > 1e-3
    uv = np.full(P.shape[:2] + (2,), np.nan)
    if front.any():
        uv[front] = camera.project(P[front])
    for s in range(len(seg)):
        ok = front[s] & np.isfinite(uv[s]).all(axis=1)
        line = uv[s][ok]
        if len(line) >= 2 and np.abs(line).max() < 1e5:
            cv2.polylines(image, [np.round(line * 4).astype(np.int32)], False, colour, thickness,
                          cv2.LINE_AA, shift=2)
    return image


def _crop_box(boxes: list[np.ndarray], W: int, H: int, min_side: int = 160) -> tuple[int, int, int, int]:
    pts = np.vstack([b for b in boxes if len(b)])
    pts = pts[np.isfinite(pts).all(axis=1)]
    if not len(pts):
        return 0, 0, W, H
    lo = np.clip(pts.min(axis=0), [0, 0], [W - 1, H - 1])
    hi = np.clip(pts.max(axis=0), [0, 0], [W - 1, H - 1])
    c = (lo + hi) / 2
    side = max(float((hi - lo).max()) * 1.3 + 20, min_side)
    side = min(side, W, H)
    u0 = int(np.clip(c[0] - side / 2, 0, W - side))
    v0 = int(np.clip(c[1] - side / 2, 0, H - side))
    return u0, v0, int(side), int(side)


def _projected_box(model: Any, T: np.ndarray, camera: Any) -> np.ndarray:
    P = g.transform_points(T, np.asarray(model.segments, dtype=float).reshape(-1, 3))
    P = P[P[:, 2] > 1e-3]
    if not len(P):
        return np.zeros((0, 2))
    uv = camera.project(P)
    return uv[np.isfinite(uv).all(axis=1) & (np.abs(uv) < 1e5).all(axis=1)]


def overlay_image(image: np.ndarray, model: Any, camera: Any, T_est: np.ndarray | None,
                  T_true: np.ndarray | None) -> np.ndarray:
    """A crop of ``image`` (BGR) around the target, wireframes at the truth and the estimate."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (img.astype(float) / max(1.0, float(img.max())) * 255).astype(np.uint8)
    vis = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[..., :3].copy()
    H, W = vis.shape[:2]
    boxes = []
    if T_true is not None:
        draw_wireframe(vis, model, T_true, camera, TRUE_BGR, 1)
        boxes.append(_projected_box(model, T_true, camera))
    if T_est is not None:
        draw_wireframe(vis, model, T_est, camera, EST_BGR, 1)
        b = _projected_box(model, T_est, camera)
        # an estimate far off would blow the crop up: keep it to what lies near the truth
        boxes.append(b if T_true is None or not len(boxes[0]) else b[:0])
    u0, v0, w, h = _crop_box(boxes, W, H)
    return vis[v0:v0 + h, u0:u0 + w]


def pick_typical(me: Any, n: int = 2) -> tuple[list[int], list[int]]:
    """Positions (in ``me.errors``) of typical good and failed frames.

    Good: successes at evenly spread quantiles of their position error (the median for
    one). Failed: returned poses that failed, the same way; frames without a pose when
    there are not enough of those.
    """
    fe = me.errors

    def spread(mask: np.ndarray, key: np.ndarray) -> list[int]:
        idx = np.flatnonzero(mask)
        if not len(idx):
            return []
        idx = idx[np.argsort(key[idx], kind="stable")]
        q = (np.arange(n) + 1) / (n + 1)
        return sorted({int(idx[min(len(idx) - 1, int(round(x * (len(idx) - 1))))]) for x in q})

    good = spread(fe.success & fe.evaluated, fe.position_error_m)
    bad = spread(fe.compared & ~fe.success, fe.position_error_m)
    if len(bad) < n:
        rest = np.flatnonzero(fe.evaluated & ~fe.returned)
        bad += [int(i) for i in rest[: n - len(bad)]]
    return good, bad


def overlays_figure(evaluation: Any, me: Any, model: Any, camera: Any, n: int = 2) -> Any | None:
    """Typical good (top row) and failed (bottom row) frames of one method."""
    good, bad = pick_typical(me, n)
    if not good and not bad:
        return None
    fe = me.errors
    pos = {int(i): k for k, i in enumerate(evaluation.session.frames["index"])}
    fig = _figure(3.2 * n, 3.6 * 2)
    axes = fig.subplots(2, n, squeeze=False)
    for row, (label, picks) in enumerate((("good", good), ("failed", bad))):
        for col in range(n):
            ax = axes[row, col]
            ax.set_axis_off()
            if col >= len(picks):
                continue
            k = picks[col]
            idx = int(fe.index[k])
            try:
                image = evaluation.session.image(idx)
            except Exception as e:  # a missing image is shown as such
                ax.set_title(f"frame {idx}: no image ({type(e).__name__})", fontsize=8)
                continue
            kk = pos[idx]
            T_true = evaluation.T_true[kk] if evaluation.truth_valid[kk] else None
            T_est = me.T_est[k] if fe.returned[k] else None
            crop = overlay_image(image, model, camera, T_est, T_true)
            ax.imshow(cv2.cvtColor(crop, cv2.COLOR_BGR2RGB))
            if fe.returned[k] and np.isfinite(fe.position_error_m[k]):
                err = (f"E_T {fe.position_error_m[k] * 100:.1f} cm, "
                       f"E_R {math.degrees(fe.rotation_error_rad[k]):.1f} deg")
            else:
                err = (me.reasons[k] or "no pose")[:40]
            ax.set_title(f"{label}: frame {idx}\n{err}", fontsize=8)
    fig.suptitle(f"{me.method}: wireframe at the estimate (orange) and the truth (green)",
                 fontsize=9)
    return fig


# =========================================================================== the report


def _png_tag(data: bytes, alt: str) -> str:
    return (f'<img alt="{html.escape(alt)}" style="max-width:100%" '
            f'src="data:image/png;base64,{base64.b64encode(data).decode()}">')


def _html_table(rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>"
                   for r in rows[1:])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


_CSS = """body{font-family:sans-serif;max-width:1150px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;
text-align:right}td:first-child,th:first-child{text-align:left}th{background:#eee}
.note{color:#555;font-size:90%}"""


def default_report_dir(session_path: str | Path) -> Path:
    """Where the report goes by default: ``<session>-report`` beside the session folder."""
    p = Path(session_path).resolve()
    return p.parent / f"{p.name}-report"


def is_report_folder(path: str | Path) -> bool:
    """Whether ``path`` is the folder of an earlier report (:func:`build_report` replaces
    one): it holds the report's own ``report.html`` and ``summary.yaml`` and is no session
    (no ``session.yaml``): anything else may be someone's work."""
    from sessions.schema import META_FILE

    p = Path(path)
    return (p / "report.html").is_file() and (p / "summary.yaml").is_file() \
        and not (p / META_FILE).exists()


def refuse_report_folder(out: str | Path, session_path: str | Path) -> None:
    """Refuse (ConfigError, exit status 2) a report folder ``out`` that cannot take the report
    of ``session_path``: inside the session, a file, or a folder that is not empty and not an
    earlier report (:func:`is_report_folder`, which is replaced). Absent or empty: accepted."""
    out, session = Path(out), Path(session_path)
    o, s = out.resolve(), session.resolve()
    if o == s or s in o.parents:
        raise ConfigError(f"{out} is inside the session {session}: the report goes beside "
                          "it (leave --out out for SESSION-report), a session holds only "
                          "what labrig records and processes")
    if not out.exists():
        return
    if not out.is_dir():
        raise ConfigError(f"{out} is a file: give a folder (--out)")
    if any(out.iterdir()) and not is_report_folder(out):
        raise ConfigError(f"{out} exists and is not empty, and is not an earlier report "
                          "of 'labrig report': choose a new --out folder (an earlier "
                          "report's folder is replaced)")


def refuse_in_sample(session_path: str | Path, train_sessions: Sequence[str | Path]) -> None:
    """Refuse (ConfigError, exit status 2) training sessions that hold the session reported:
    the confidence is judged out of sample, fitted on other sessions."""
    for t in train_sessions:
        if Path(t).resolve() == Path(session_path).resolve():
            raise ConfigError(
                f"--train {t} is the session being reported: a confidence model fitted on it "
                "would give in-sample figures; give other processed sessions, or leave --train "
                "out (the session is then split into alternate blocks of stage angle)")


def build_report(
    session_path: str | Path,
    out_dir: str | Path | None = None,
    *,
    calibration: str | Path | np.ndarray | None = None,
    methods: Sequence[str] | None = None,
    rule: SuccessRule | None = None,
    train_sessions: Sequence[str | Path] = (),
    train_calibration: str | Path | np.ndarray | None = None,
    target_precision: float = 0.95,
    n_overlays: int = 2,
    accept_problems: bool = False,
) -> Report:
    """Evaluate a processed session and write its report folder (see the module docstring).

    Parameters
    ----------
    session_path : a session with results (``labrig process``).
    out_dir : the report folder (default :func:`default_report_dir`); created.
    calibration : calibration file or 4x4 ``T_support_cam`` (default: recorded in the session).
    methods : methods to report (default: all with results).
    rule : success rule (default 30 cm, 10 deg).
    train_sessions : other processed sessions to fit the confidence model on.
    train_calibration : their calibration (default: theirs recorded, else ``calibration``).
    target_precision : the confidence threshold, a probability of success: a pose is
        confident when the model gives it at least this.
    n_overlays : good and failed frames shown per method.
    accept_problems : report the frames that can be read even when the session's frames or
        the results lose or repeat frames (malformed or cut rows...); their problems are
        logged as warnings either way (:mod:`labrig.problems`).

    Raises
    ------
    ConfigError : a training session that is the session reported
        (:func:`refuse_in_sample`), or a report folder inside the session, or one that is
        not empty and no earlier report (:func:`refuse_report_folder`); checked first,
        nothing is written.
    CalibrationError : no calibration given or recorded.
    SessionError : no results, results without a frame, or frames lost or repeated (and not
        ``accept_problems``).
    """
    refuse_in_sample(session_path, train_sessions)
    out = Path(out_dir) if out_dir is not None else default_report_dir(session_path)
    refuse_report_folder(out, session_path)
    rule = rule or SuccessRule()
    ev = evaluate_session(session_path, calibration, methods, rule)
    if not ev.methods:
        raise SessionError(f"session {session_path} has no results yet: run "
                           f"'labrig process {session_path}' first")
    problems = frame_problems(ev.session)
    for me in ev.methods.values():
        problems += results_problems(me)
    check_problems(session_path, problems, accept=accept_problems,
                   remedy=f"pass {ACCEPT_FLAG} to report the frames that can be read")
    for m, me in list(ev.methods.items()):
        if not len(me.errors.index):
            log.warning("the results of %s hold no frame: left out of the report (redo them with "
                        "'labrig process %s --force --method %s')", m, session_path, m)
            del ev.methods[m]
    if not ev.methods:
        raise SessionError(f"the results of {session_path} hold no frame to report: redo them "
                           f"with 'labrig process {session_path} --force'")
    train = []
    for t in train_sessions:
        try:
            train.append(evaluate_session(t, train_calibration, None, rule))
        except CalibrationError:
            if train_calibration is not None or calibration is None:
                raise
            train.append(evaluate_session(t, calibration, None, rule))
    conf = session_confidence(ev, train, target_precision)
    log.info("report of %s (%s; T_support_cam %s, %d training session(s)) -> %s", session_path,
             ", ".join(ev.methods), ev.calibration_source, len(train), out)
    if out.is_dir() and is_report_folder(out):
        # an earlier report is replaced, not written over: the plots of a method it had and
        # this one has not would stay beside the new ones
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    model = nominal_model(ev.session)
    # the camera model each method's results were made with (run.yaml: params.camera)
    cameras = {m: results_camera(ev.session, m) or ev.session.camera_model()
               for m in ev.methods}

    figures: dict[str, Path] = {}
    pngs: dict[str, bytes] = {}

    def keep(name: str, fig: Any) -> None:
        if fig is None:
            return
        p = out / f"{name}.png"
        pngs[name] = _save(fig, p)
        figures[name] = p

    keep("errors_vs_angle", errors_vs_angle_figure(ev))
    keep("cdf", cdf_figure(ev))
    keep("confidence", confidence_figure(conf, target_precision))
    for m, me in ev.methods.items():
        keep(f"overlays_{m}", overlays_figure(ev, me, model, cameras[m], n_overlays))

    summaries = [me.summary for me in ev.methods.values()]
    table = comparison_table(summaries)
    (out / "table.txt").write_text(table + "\n", encoding="utf-8")
    _write_summary(out / "summary.yaml", ev, conf)
    for c in conf.values():
        if len(c.models) == 1:
            suffix = {SINGLE: "", SEQUENCE: "_neighbours", CONSENSUS: "_consensus"}[c.signals]
            _write_yaml(out / f"confidence_{c.method}{suffix}.yaml", c.models[0].to_dict())
    html_path = out / "report.html"
    html_path.write_text(_html(ev, conf, summaries, pngs, target_precision), encoding="utf-8")
    return Report(out, html_path, figures, table, ev, conf)


def _write_yaml(path: Path, data: Any) -> None:
    path.write_text(yaml.safe_dump(plain(data), sort_keys=False, width=100), encoding="utf-8")


def _write_summary(path: Path, ev: Any, conf: dict[str, ConfidenceOutcome]) -> None:
    data = {
        "session": str(ev.session.path), "calibration": ev.calibration_source,
        "rule": {"max_position_error_m": ev.rule.max_position_error_m,
                 "max_rotation_error_deg": ev.rule.max_rotation_error_deg},
        "reference": REFERENCE_CITATION,
        "methods": {},
    }
    for m, me in ev.methods.items():
        t = me.time_s[np.isfinite(me.time_s)]
        data["methods"][m] = {
            **me.summary.to_dict(),
            "frames_not_processed": me.missing,
            "mean_time_per_frame_s": float(t.mean()) if len(t) else None,
            "confidence": {c.signals: {
                "how": c.how, "precision": c.result.precision, "recall": c.result.recall,
                "confident": c.result.n_confident, "successes": c.result.n_success}
                for c in conf.values() if c.method == m},
        }
    _write_yaml(path, data)


def _html(ev: Any, conf: dict[str, ConfidenceOutcome], summaries: list[Any],
          pngs: dict[str, bytes], target_precision: float) -> str:
    s = ev.session
    esc = html.escape
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>labrig report: {esc(s.path.name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>Pose initialization report: {esc(s.path.name)}</h1>",
        f"<p>Session <code>{esc(str(s.path))}</code> ({esc(s.meta.kind)}, {esc(s.status)}, "
        f"{len(s.frames)} frames, target <code>{esc(s.meta.target)}</code>). Ground truth: the "
        f"mocap poses with <code>T_support_cam</code> {esc(ev.calibration_source)}. Success: "
        f"{esc(ev.rule.describe())}.</p>",
        "<h2>Comparison with the reference</h2>",
        _html_table(comparison_rows(summaries)),
        f"<p class='note'>Reference: {esc(REFERENCE_CITATION)}. Success rate = successes / "
        "frames with ground truth (a frame without a pose is a failure); mean errors over "
        "the successes, as in Table I.</p>",
    ]
    notes = [f"{m}: {me.missing} frames of the session are not processed yet"
             for m, me in ev.methods.items() if me.missing]
    notes += [f"{m}: {me.summary.n_no_truth} frames have no valid ground truth (left out)"
              for m, me in ev.methods.items() if me.summary.n_no_truth]
    if notes:
        parts.append("<ul class='note'>" + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul>")
    if "errors_vs_angle" in pngs:
        parts += ["<h2>Errors against the stage angle</h2>",
                  _png_tag(pngs["errors_vs_angle"], "errors against the stage angle")]
    if "cdf" in pngs:
        parts += ["<h2>Cumulative distributions of the errors</h2>", _png_tag(pngs["cdf"], "CDFs")]
    parts.append("<h2>Confidence without ground truth</h2>")
    rows = [["method", "signals", "precision", "recall", "confident", "successes", "target met",
             "how it was fitted"]]
    for c in conf.values():
        pr = c.result
        rows.append([c.method, c.signals, percent_down(pr.precision), percent_down(pr.recall),
                     str(pr.n_confident), str(pr.n_success),
                     "yes" if pr.meets(target_precision, 0.5) else "no", c.how])
    parts.append(_html_table(rows))
    parts.append(f"<p class='note'>A frame is confident when its signals give it a "
                 f"probability of success of at least {target_precision:.0%}, the precision "
                 f"targeted (logistic model, rigcore.confidence). The "
                 "quality signals are the method's own, from the one image; the neighbour "
                 "agreement compares the estimate with those of the neighbouring frames of the "
                 "sweep, the other methods' agreement with their estimates of the same frame "
                 "(still no ground truth, but no longer one image and one method). Target: "
                 f"precision >= {target_precision:.0%} at recall >= 50 %.</p>")
    if "confidence" in pngs:
        parts.append(_png_tag(pngs["confidence"], "precision and recall"))
    parts.append("<h2>Typical good and failed frames</h2>")
    for m in ev.methods:
        if f"overlays_{m}" in pngs:
            parts.append(_png_tag(pngs[f"overlays_{m}"], f"overlays of {m}"))
    parts.append("<h2>Processing</h2><ul>")
    for m, me in ev.methods.items():
        t = me.time_s[np.isfinite(me.time_s) & (me.time_s > 0)]
        params = me.run.get("params", {})
        parts.append(f"<li><b>{esc(m)}</b>: results {esc(str(me.run.get('status', '')))}, "
                     f"{len(me.errors)} frames, mean {t.mean() if len(t) else float('nan'):.3f} s "
                     f"per frame; parameters <code>{esc(str(params))}</code></li>")
    parts.append("</ul></body></html>")
    return "\n".join(parts)
