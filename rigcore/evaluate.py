"""Evaluation of pose initializers against ground truth: per-frame errors, success, summaries.

Pure functions over arrays (no files): :func:`labrig.process.evaluate_session` feeds them
from a session's results, its mocap poses and the camera-to-support calibration.

Per frame (Chiodini et al., Sec. IV):

* position error (ATE) ``E_T = ||t - t*||``, eq. (2), metres;
* rotation error ``E_R = arccos((tr(R^T R*) - 1) / 2)``, eq. (3), radians;
* the SPEED score ``|t - t*| / |t*| + 2 arccos|<q, q*>|`` (Kisantal et al. 2020);
* success: the method returned a pose and ``E_T < 30 cm`` and ``E_R < 10 deg`` (strict, as
  the paper states it; both thresholds configurable in :class:`SuccessRule`).

Per method, as the paper's Table I: the success rate over every frame with ground truth
(a frame where the method returned no pose counts as a failure: 126 of 475 for SVD), and
the mean errors of the successful frames; beyond it, medians and percentiles.

References
----------
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for Relative
Navigation Between Non-Cooperative Satellites", Sec. IV, eq. (2)-(3), Table I, Fig. 4-5.
Kisantal et al., "Satellite Pose Estimation Challenge: Dataset, Competition Design and
Results", IEEE TAES 2020, eq. (1)-(3) (SPEED score).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore import geometry as g
from rigcore.config import check_limits, limits

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

PERCENTILES = (50, 75, 90, 95)
"""Percentiles of the errors of the returned poses given in every summary."""


@dataclass(frozen=True)
class SuccessRule:
    """A frame is a success when ``E_T < max_position_error_m`` and ``E_R < max_rotation_error_deg``.

    The defaults are the reference's (Chiodini et al., Sec. IV: 30 cm, 10 deg). Both bounds
    are strict: an error exactly at the bound is a failure.
    """

    max_position_error_m: float = field(default=0.30, metadata=limits(gt=0, unit="m"))
    max_rotation_error_deg: float = field(default=10.0, metadata=limits(gt=0, unit="deg"))

    def __post_init__(self) -> None:
        check_limits(self)

    def is_success(self, position_error_m: ArrayLike, rotation_error_rad: ArrayLike) -> BoolArray:
        """Elementwise success of errors (NaN, i.e. no pose or no truth, is a failure)."""
        e_t = np.asarray(position_error_m, dtype=float)
        e_r = np.asarray(rotation_error_rad, dtype=float)
        with np.errstate(invalid="ignore"):
            return (e_t < self.max_position_error_m) & (e_r < self.max_rotation_error_rad)

    @property
    def max_rotation_error_rad(self) -> float:
        return math.radians(self.max_rotation_error_deg)

    def describe(self) -> str:
        return (f"E_T < {self.max_position_error_m * 100:g} cm and "
                f"E_R < {self.max_rotation_error_deg:g} deg")


def pose_errors(T_est: ArrayLike, T_true: ArrayLike) -> tuple[Array, Array, Array]:
    """Position error (m), rotation error (rad) and SPEED score of each pose pair.

    Parameters
    ----------
    T_est, T_true : (N, 4, 4) or (4, 4) estimated and true ``T_cam_model``, metres.

    Returns
    -------
    e_t : (N,) ``||t - t*||``, metres (Chiodini et al. eq. (2)).
    e_r : (N,) rotation angle of ``R^T R*``, radians in [0, pi] (eq. (3)).
    speed : (N,) SPEED score (NaN where the true translation is zero).
    """
    A = np.asarray(T_est, dtype=float).reshape(-1, 4, 4)
    B = np.asarray(T_true, dtype=float).reshape(-1, 4, 4)
    if A.shape != B.shape:
        raise ValueError(f"{len(A)} estimated poses for {len(B)} true poses")
    if not (np.isfinite(A).all() and np.isfinite(B).all()):
        raise ValueError("poses must be finite (mask the frames without a pose first)")
    e_t = np.atleast_1d(g.position_error(A[:, :3, 3], B[:, :3, 3]))
    e_r = np.atleast_1d(g.rotation_error_rad(A, B))
    speed = np.full(len(A), np.nan)
    for i in range(len(A)):
        if np.linalg.norm(B[i, :3, 3]) > 1e-12:
            speed[i] = g.speed_score(A[i], B[i])
    return e_t, e_r, speed


@dataclass
class FrameErrors:
    """Per-frame evaluation of one method.

    Attributes
    ----------
    index : (N,) frame numbers.
    returned : (N,) the method returned a pose.
    truth_valid : (N,) the frame has a valid ground-truth pose.
    position_error_m, rotation_error_rad, speed_score : (N,) NaN unless both of the above.
    success : (N,) returned, with truth, and within the rule.
    angle_deg : (N,) stage angle of the frame (NaN if unknown).
    rule : the success rule applied.
    """

    index: NDArray[np.int64]
    returned: BoolArray
    truth_valid: BoolArray
    position_error_m: Array
    rotation_error_rad: Array
    speed_score: Array
    success: BoolArray
    angle_deg: Array
    rule: SuccessRule = field(default_factory=SuccessRule)

    def __len__(self) -> int:
        return len(self.index)

    @property
    def evaluated(self) -> BoolArray:
        """Frames that count in the success rate: those with ground truth."""
        return self.truth_valid

    @property
    def compared(self) -> BoolArray:
        """Frames with both an estimate and ground truth (their errors are finite)."""
        return self.returned & self.truth_valid


def frame_errors(
    index: ArrayLike,
    T_est: ArrayLike,
    returned: ArrayLike,
    T_true: ArrayLike,
    truth_valid: ArrayLike,
    rule: SuccessRule | None = None,
    angle_deg: ArrayLike | None = None,
) -> FrameErrors:
    """Errors and success of every frame.

    Parameters
    ----------
    index : (N,) frame numbers.
    T_est : (N, 4, 4) estimates (anything where ``returned`` is False).
    returned : (N,) the method returned a pose.
    T_true : (N, 4, 4) ground truth (anything where ``truth_valid`` is False).
    truth_valid : (N,) the ground truth is valid.
    rule : success rule (default: 30 cm, 10 deg).
    angle_deg : (N,) stage angles, for plots (default NaN).
    """
    rule = rule or SuccessRule()
    idx = np.asarray(index, dtype=np.int64).reshape(-1)
    n = len(idx)
    ret = np.asarray(returned, dtype=bool).reshape(-1)
    ok = np.asarray(truth_valid, dtype=bool).reshape(-1)
    A = np.asarray(T_est, dtype=float).reshape(-1, 4, 4)
    B = np.asarray(T_true, dtype=float).reshape(-1, 4, 4)
    if not (len(ret) == len(ok) == len(A) == len(B) == n):
        raise ValueError(f"inconsistent lengths: {n} indices, {len(A)} estimates, {len(ret)} "
                         f"returned flags, {len(B)} true poses, {len(ok)} truth flags")
    ang = np.full(n, np.nan) if angle_deg is None else np.asarray(angle_deg, dtype=float).reshape(-1)
    if len(ang) != n:
        raise ValueError(f"{len(ang)} angles for {n} frames")
    both = ret & ok & np.isfinite(A).all(axis=(1, 2)) & np.isfinite(B).all(axis=(1, 2))
    e_t, e_r, sp = (np.full(n, np.nan) for _ in range(3))
    if both.any():
        e_t[both], e_r[both], sp[both] = pose_errors(A[both], B[both])
    return FrameErrors(idx, ret & np.isfinite(A).all(axis=(1, 2)), ok, e_t, e_r, sp,
                       rule.is_success(e_t, e_r), ang, rule)


@dataclass
class MethodSummary:
    """Figures of one method on one set of frames (see the module docstring).

    Errors are in metres and degrees; NaN where there is nothing to average.
    ``percentiles_position_m`` / ``percentiles_rotation_deg`` map each of
    :data:`PERCENTILES` to the percentile of the returned poses' errors.
    """

    method: str
    n_frames: int
    n_no_truth: int
    n_returned: int
    n_success: int
    success_rate: float
    mean_position_error_m: float
    mean_rotation_error_deg: float
    median_position_error_m: float
    median_rotation_error_deg: float
    median_position_error_all_m: float
    median_rotation_error_all_deg: float
    mean_speed_score: float
    percentiles_position_m: dict[int, float]
    percentiles_rotation_deg: dict[int, float]
    rule: SuccessRule

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "rule"}
        d["rule"] = {"max_position_error_m": self.rule.max_position_error_m,
                     "max_rotation_error_deg": self.rule.max_rotation_error_deg}
        return d


def _stat(fn, a: Array) -> float:
    return float(fn(a)) if len(a) else float("nan")


def summarize(errors: FrameErrors, method: str = "") -> MethodSummary:
    """Table I figures and more for one method (frames without ground truth left out).

    The success rate is successes over frames with ground truth (a frame where the method
    returned no pose is a failure), as the reference counts it (126 of 475 for SVD).
    """
    ev = errors.evaluated
    comp = errors.compared
    succ = errors.success & ev
    e_t_s = errors.position_error_m[succ]
    e_r_s = np.degrees(errors.rotation_error_rad[succ])
    e_t_a = errors.position_error_m[comp]
    e_r_a = np.degrees(errors.rotation_error_rad[comp])
    n = int(ev.sum())
    return MethodSummary(
        method=method,
        n_frames=n,
        n_no_truth=int((~ev).sum()),
        n_returned=int(comp.sum()),
        n_success=int(succ.sum()),
        success_rate=float(succ.sum() / n) if n else float("nan"),
        mean_position_error_m=_stat(np.mean, e_t_s),
        mean_rotation_error_deg=_stat(np.mean, e_r_s),
        median_position_error_m=_stat(np.median, e_t_s),
        median_rotation_error_deg=_stat(np.median, e_r_s),
        median_position_error_all_m=_stat(np.median, e_t_a),
        median_rotation_error_all_deg=_stat(np.median, e_r_a),
        mean_speed_score=_stat(np.mean, errors.speed_score[succ]),
        percentiles_position_m={p: _stat(lambda a, p=p: np.percentile(a, p), e_t_a)
                                for p in PERCENTILES},
        percentiles_rotation_deg={p: _stat(lambda a, p=p: np.percentile(a, p), e_r_a)
                                  for p in PERCENTILES},
        rule=errors.rule,
    )


def empirical_cdf(values: ArrayLike, n_total: int | None = None) -> tuple[Array, Array]:
    """Sorted finite ``values`` and the fraction of ``n_total`` frames at or below each.

    With ``n_total`` = all evaluated frames, frames without an estimate (NaN) never enter,
    so the curve levels off at the fraction of frames that returned a pose (the reference's
    Fig. 5 reads the success rate off its initial steep rise).
    """
    v = np.asarray(values, dtype=float).reshape(-1)
    n = len(v) if n_total is None else int(n_total)
    x = np.sort(v[np.isfinite(v)])
    if n < len(x):
        raise ValueError(f"n_total {n} is smaller than the {len(x)} finite values")
    F = np.arange(1, len(x) + 1, dtype=float) / n if n else np.zeros(0)
    return x, F


# =========================================================================== the reference


@dataclass(frozen=True)
class ReferenceFigures:
    """One column of the reference's Table I (Chiodini et al.)."""

    label: str
    n_success: int
    n_total: int
    mean_position_error_m: float
    mean_rotation_error_deg: float

    @property
    def success_rate(self) -> float:
        return self.n_success / self.n_total


REFERENCE: dict[str, ReferenceFigures] = {
    "svd": ReferenceFigures("SVD", 126, 475, 0.10, 4.7),
    "silhouette": ReferenceFigures("silhouette matching", 167, 475, 0.14, 5.7),
}
"""Chiodini et al., Table I and Sec. IV: 27 % (126/475) and 35 % (167/475) successes."""

REFERENCE_CITATION = "Chiodini et al., Table I (475 images, success: E_T < 30 cm and E_R < 10 deg)"


def reference_for(method: str) -> ReferenceFigures | None:
    """The reference column of a method (``svd``, ``silhouette``, or a variant ``svd-v2``)."""
    if method in REFERENCE:
        return REFERENCE[method]
    base = method.split("-")[0].split(".")[0]
    return REFERENCE.get(base)


def _fmt(v: float, scale: float = 1.0, digits: int = 1, unit: str = "") -> str:
    if v is None or not np.isfinite(v):
        return "-"
    return f"{v * scale:.{digits}f}{unit}"


def comparison_rows(summaries: Sequence[MethodSummary]) -> list[list[str]]:
    """The comparison table as rows of text: a header, then one row per quantity.

    Columns: quantity, then for each method ``ours`` and ``reference``.
    """
    header = ["quantity"]
    for s in summaries:
        header += [f"{s.method} (ours)", f"{s.method} (reference)"]
    rows = [header]

    def add(name: str, ours, ref) -> None:
        row = [name]
        for s in summaries:
            r = reference_for(s.method)
            row += [ours(s), ref(r) if r is not None else "-"]
        rows.append(row)

    add("frames", lambda s: str(s.n_frames), lambda r: str(r.n_total))
    add("successes", lambda s: str(s.n_success), lambda r: str(r.n_success))
    add("success rate", lambda s: _fmt(s.success_rate, 100, 1, " %"),
        lambda r: _fmt(r.success_rate, 100, 1, " %"))
    add("mean E_T of successes", lambda s: _fmt(s.mean_position_error_m, 100, 1, " cm"),
        lambda r: _fmt(r.mean_position_error_m, 100, 0, " cm"))
    add("mean E_R of successes", lambda s: _fmt(s.mean_rotation_error_deg, 1, 1, " deg"),
        lambda r: _fmt(r.mean_rotation_error_deg, 1, 1, " deg"))
    add("median E_T of successes", lambda s: _fmt(s.median_position_error_m, 100, 1, " cm"),
        lambda r: "-")
    add("median E_R of successes", lambda s: _fmt(s.median_rotation_error_deg, 1, 1, " deg"),
        lambda r: "-")
    add("poses returned", lambda s: str(s.n_returned), lambda r: "-")
    add("median E_T of returned poses", lambda s: _fmt(s.median_position_error_all_m, 100, 1, " cm"),
        lambda r: "-")
    add("median E_R of returned poses", lambda s: _fmt(s.median_rotation_error_all_deg, 1, 1, " deg"),
        lambda r: "-")
    for p in (90,):
        add(f"p{p} E_T of returned poses",
            lambda s, p=p: _fmt(s.percentiles_position_m.get(p, np.nan), 100, 1, " cm"), lambda r: "-")
        add(f"p{p} E_R of returned poses",
            lambda s, p=p: _fmt(s.percentiles_rotation_deg.get(p, np.nan), 1, 1, " deg"), lambda r: "-")
    add("mean SPEED score of successes", lambda s: _fmt(s.mean_speed_score, 1, 3), lambda r: "-")
    return rows


def format_table(rows: Sequence[Sequence[str]]) -> str:
    """Rows of text as an aligned plain-text table (first row: header)."""
    if not rows:
        return ""
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for k, r in enumerate(rows):
        lines.append("  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths, strict=True))))
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def comparison_table(summaries: Sequence[MethodSummary] | Mapping[str, MethodSummary]) -> str:
    """The comparison with the reference as plain text (what ``labrig demo`` prints)."""
    if isinstance(summaries, Mapping):
        summaries = list(summaries.values())
    return format_table(comparison_rows(summaries)) + f"\nreference: {REFERENCE_CITATION}"
