"""Confidence of a pose estimate without ground truth, from the method's own quality signals.

The reference leaves this as future work ("methods to detect low-confidence cases without
ground-truth, as an example by checking the number of matched points and the optimization
error", Chiodini et al., Sec. V). Here each method's per-frame quality signals (inlier
counts, reprojection RMS, shape distance, ... as its results declare them) feed an
L2-regularised logistic regression of "the frame is a success" (:class:`ConfidenceModel`,
:func:`fit_confidence`), fitted on training frames. A frame is *confident* when the model
gives it a probability of success of at least the target precision (default 95 %): each
confident frame is then a success with that probability, so the confident set reaches the
target as far as the model is calibrated. (The alternative rule, the lowest threshold
whose measured precision reaches the target on held-out training scores,
:func:`choose_threshold`, takes more recall but is noisy on a few hundred frames.) The
model and its threshold come from one set of frames and are reported on another: other
sessions, or the held-out angular blocks of one session (:func:`cross_fit`).

A sequence adds one more signal, still without ground truth: whether a frame's estimate
agrees with its neighbours' (:func:`neighbour_agreement`: a sweep turns the target by one
step per frame, so a flipped pose stands out), and, with several methods, whether the
other methods found the same pose (:func:`method_agreement`); the report gives the
confidence from the method's own signals alone, then with each of these added.

Features: a few of the scene-independent quality keys every initializer makes
(:data:`QUALITY_KEYS`, normalised by the target's image size and the scene's edge density,
so that a model fitted in one lab reads the same in another): :data:`DEFAULT_FEATURES`,
each weight held to the sign of :data:`QUALITY_SIGNS` (a monotone model), and the sequence
signals, when the results hold them (:func:`default_features`; older results: every
quality signal finite in training). Fitted on several labs or sessions
(:func:`fit_on_sessions`) the threshold is the one that meets the target in the most of
them, each scored by a model of the others (:func:`choose_threshold_per_group`). A
non-negative feature is taken as
``log1p`` (counts and residuals are skewed); all are standardised by the training mean and
spread; a missing value is the training mean. Frames where the method returned no pose are
never confident.

Pure numpy/scipy: no files.

References
----------
Chiodini et al., Sec. V (future work: low-confidence detection without ground truth).
Hastie, Tibshirani and Friedman, "The Elements of Statistical Learning", 2nd ed., Sec. 4.4
(logistic regression) and Sec. 7.10 (cross-validation).
Wilson, "Probable inference, the law of succession, and statistical inference", JASA 22,
1927 (the score interval used as the precision's lower bound).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize
from scipy.special import expit

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class PrecisionRecall:
    """Precision and recall of "confident" against actual success.

    ``precision`` = successes among the confident frames / confident frames (NaN if none is
    confident); ``recall`` = confident successes / successes (NaN if there is no success).
    """

    precision: float
    recall: float
    n_confident: int
    n_success: int
    n_true_positive: int
    n_frames: int

    def describe(self) -> str:
        """``precision 96.0 %, recall 61.0 % (24 confident, 39 successes)`` ('-' if undefined)."""
        pct = percent_down
        return (f"precision {pct(self.precision)}, recall {pct(self.recall)} "
                f"({self.n_confident} confident, {self.n_success} successes)")

    def meets(self, min_precision: float = 0.95, min_recall: float = 0.5) -> bool:
        """Whether the target (precision >= 95 % at recall >= 50 % by default) is met."""
        return bool(np.isfinite(self.precision) and np.isfinite(self.recall)
                    and self.precision >= min_precision and self.recall >= min_recall)


def percent_down(v: float) -> str:
    """``v`` as a percentage with one decimal, rounded down (94.96 % does not read as a met
    95 % target); ``-`` when undefined."""
    return "-" if not np.isfinite(v) else f"{math.floor(v * 1000 + 1e-9) / 10:.1f}%"


def precision_recall(confident: ArrayLike, success: ArrayLike) -> PrecisionRecall:
    """Precision and recall of a confident mask against the success mask (same length)."""
    c = np.asarray(confident, dtype=bool).reshape(-1)
    s = np.asarray(success, dtype=bool).reshape(-1)
    if len(c) != len(s):
        raise ValueError(f"{len(c)} confidence flags for {len(s)} success flags")
    tp = int((c & s).sum())
    nc, ns = int(c.sum()), int(s.sum())
    return PrecisionRecall(tp / nc if nc else float("nan"), tp / ns if ns else float("nan"),
                           nc, ns, tp, len(c))


def precision_recall_curve(scores: ArrayLike, success: ArrayLike) -> tuple[Array, Array, Array]:
    """Precision and recall of ``score >= t`` for each distinct score ``t``, highest first.

    Returns
    -------
    thresholds : (K,) distinct finite scores, decreasing.
    precision, recall : (K,) at each threshold.
    """
    sc = np.asarray(scores, dtype=float).reshape(-1)
    s = np.asarray(success, dtype=bool).reshape(-1)
    if len(sc) != len(s):
        raise ValueError(f"{len(sc)} scores for {len(s)} success flags")
    fin = np.isfinite(sc)
    sc, s_f = sc[fin], s[fin]
    order = np.argsort(-sc, kind="stable")
    sc, s_f = sc[order], s_f[order]
    tp = np.cumsum(s_f)
    n = np.arange(1, len(sc) + 1)
    # the last position of each run of equal scores: ">= t" takes the whole run
    last = np.r_[sc[1:] != sc[:-1], True] if len(sc) else np.zeros(0, dtype=bool)
    n_succ = int(s.sum())
    prec = tp[last] / n[last]
    rec = tp[last] / n_succ if n_succ else np.full(int(last.sum()), np.nan)
    return sc[last], prec.astype(float), np.asarray(rec, dtype=float)


def wilson_lower(successes: ArrayLike, n: ArrayLike, z: float) -> Array:
    """Lower end of the Wilson score interval of a proportion (``z`` standard deviations)."""
    k = np.asarray(successes, dtype=float)
    m = np.asarray(n, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / m
        if z <= 0:
            return p
        den = 1 + z * z / m
        centre = p + z * z / (2 * m)
        half = z * np.sqrt(p * (1 - p) / m + z * z / (4 * m * m))
        return (centre - half) / den


def choose_threshold(scores: ArrayLike, success: ArrayLike, target_precision: float = 0.95,
                     z: float = 0.0) -> float:
    """The lowest threshold whose precision reaches ``target_precision`` (most recall).

    The precision of ``score >= t`` is judged on the lower end of its Wilson interval at
    ``z`` standard deviations (``z = 0``: the plain ratio), so that a threshold picked on a
    few training frames is not merely lucky there. Returns ``inf`` (nothing is confident)
    when no threshold reaches the target.
    """
    if not 0 < target_precision <= 1:
        raise ValueError(f"target_precision must be in (0, 1], got {target_precision}")
    t, _, _ = precision_recall_curve(scores, success)
    if not len(t):
        return math.inf
    sc = np.asarray(scores, dtype=float).reshape(-1)
    s = np.asarray(success, dtype=bool).reshape(-1)
    fin = np.isfinite(sc)
    order = np.sort(sc[fin])[::-1]
    n_at = np.searchsorted(-order, -t, side="right")  # frames with score >= t
    tp_at = np.array([int((s[fin] & (sc[fin] >= x)).sum()) for x in t])
    ok = wilson_lower(tp_at, n_at, z) >= target_precision - 1e-12
    if not ok.any():
        return math.inf
    return float(t[np.flatnonzero(ok)[-1]])


def choose_threshold_per_group(scores: ArrayLike, success: ArrayLike, groups: ArrayLike,
                               target_precision: float = 0.95, min_recall: float = 0.80,
                               max_wrong_fraction: float = 0.01) -> float:
    """The threshold that meets the target in the most groups (labs, sessions).

    A group meets it at ``t`` when its frames with ``score >= t`` have a precision of at
    least ``target_precision``, a recall of at least ``min_recall`` of the group's
    successes, and hold at most ``max_wrong_fraction`` of its frames as failures. Judged
    per group, not pooled: a threshold that is right on average over labs can still pass
    one lab's failures, as a lab nobody tuned on would. Among the thresholds that meet it
    in the most groups, the one whose worst group is furthest inside the target (the
    largest of the least slack, precision and recall taken as ratios to their targets) is
    taken (when none meets it anywhere: the one closest to it). Frames without a pose
    should score ``-inf`` (never confident). Returns ``inf`` (nothing confident) when no
    frame has a finite score.
    """
    sc = np.asarray(scores, dtype=float).reshape(-1)
    s = np.asarray(success, dtype=bool).reshape(-1)
    g = np.asarray(groups).reshape(-1)
    if not (len(sc) == len(s) == len(g)):
        raise ValueError(f"{len(sc)} scores, {len(s)} success flags, {len(g)} groups")
    if not 0 < target_precision <= 1:
        raise ValueError(f"target_precision must be in (0, 1], got {target_precision}")
    cand = np.unique(sc[np.isfinite(sc)])
    if not len(cand):
        return math.inf
    keys = np.unique(g)
    best, best_key = math.inf, (-1, -math.inf)
    for t in cand:
        met, slack = 0, math.inf
        for k in keys:
            sel = g == k
            c = sel & (sc >= t)
            n_s, n_c = int((sel & s).sum()), int(c.sum())
            tp = int((c & s).sum())
            prec = tp / n_c if n_c else 0.0
            rec = tp / n_s if n_s else 1.0
            wrong = (n_c - tp) / max(1, int(sel.sum()))
            ok = (prec >= target_precision - 1e-12 and rec >= min_recall - 1e-12
                  and wrong <= max_wrong_fraction + 1e-12)
            met += ok
            slack = min(slack, prec / target_precision, rec / max(min_recall, 1e-12))
        key = (met, slack)
        if key > best_key:
            best, best_key = float(t), key
    return best


# =========================================================================== the model


def _quality_matrix(quality: pd.DataFrame | Mapping[str, ArrayLike], names: Sequence[str],
                    n: int | None = None) -> Array:
    cols = []
    for name in names:
        if name in quality:
            cols.append(np.asarray(quality[name], dtype=float).reshape(-1))
        else:
            if n is None:
                raise ValueError(f"quality signal {name!r} is missing")
            cols.append(np.full(n, np.nan))
    if not cols:
        return np.zeros((0 if n is None else n, 0))
    return np.column_stack(cols)


@dataclass
class ConfidenceModel:
    """Logistic model of success from quality signals, with its decision threshold.

    Attributes
    ----------
    method : the method whose quality signals it reads.
    features : quality columns used, in order.
    log_features : (F,) which of them enter as ``log1p``.
    center, scale : (F,) standardisation of the (transformed) features.
    coef : (F,) weights; ``intercept`` the bias.
    threshold : probability at and above which a frame is confident (``inf``: never).
    target_precision : the precision the threshold was chosen for.
    train : how it was trained (frames, successes, precision and recall there).
    """

    method: str
    features: tuple[str, ...]
    log_features: tuple[bool, ...]
    center: Array
    scale: Array
    coef: Array
    intercept: float
    threshold: float = math.inf
    target_precision: float = 0.95
    train: dict[str, Any] = field(default_factory=dict)

    def _design(self, quality: pd.DataFrame | Mapping[str, ArrayLike], n: int) -> Array:
        X = _quality_matrix(quality, self.features, n)
        X = _transform(X, np.asarray(self.log_features, dtype=bool))
        Z = (X - self.center) / self.scale
        return np.where(np.isfinite(Z), Z, 0.0)

    def score(self, quality: pd.DataFrame | Mapping[str, ArrayLike], returned: ArrayLike) -> Array:
        """Probability of success of each frame, 0 where no pose was returned, (N,)."""
        ret = np.asarray(returned, dtype=bool).reshape(-1)
        Z = self._design(quality, len(ret))
        p = expit(Z @ np.asarray(self.coef, dtype=float) + self.intercept) if len(self.features) \
            else np.full(len(ret), expit(self.intercept))
        return np.where(ret, p, 0.0)

    def confident(self, quality: pd.DataFrame | Mapping[str, ArrayLike], returned: ArrayLike) -> BoolArray:
        """Frames whose score reaches the threshold (never one without a pose)."""
        ret = np.asarray(returned, dtype=bool).reshape(-1)
        return ret & (self.score(quality, ret) >= self.threshold)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (YAML): ``threshold`` ``inf`` is written as null."""
        return {
            "method": self.method, "features": list(self.features),
            "log_features": [bool(b) for b in self.log_features],
            "center": [float(v) for v in self.center], "scale": [float(v) for v in self.scale],
            "coef": [float(v) for v in self.coef], "intercept": float(self.intercept),
            "threshold": None if not math.isfinite(self.threshold) else float(self.threshold),
            "target_precision": float(self.target_precision), "train": dict(self.train),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ConfidenceModel:
        try:
            f = tuple(str(x) for x in d["features"])
            m = cls(
                method=str(d["method"]), features=f,
                log_features=tuple(bool(x) for x in d["log_features"]),
                center=np.asarray(d["center"], dtype=float), scale=np.asarray(d["scale"], dtype=float),
                coef=np.asarray(d["coef"], dtype=float), intercept=float(d["intercept"]),
                threshold=math.inf if d.get("threshold") is None else float(d["threshold"]),
                target_precision=float(d.get("target_precision", 0.95)),
                train=dict(d.get("train") or {}),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not a confidence model: {e}") from None
        if not (len(m.log_features) == len(m.center) == len(m.scale) == len(m.coef) == len(f)):
            raise ValueError("confidence model: features, log_features, center, scale and coef "
                             "must have the same length")
        return m


def _transform(X: Array, log_mask: BoolArray) -> Array:
    Y = X.copy()
    if log_mask.any():
        with np.errstate(invalid="ignore"):
            Y[:, log_mask] = np.log1p(np.maximum(X[:, log_mask], 0.0))
    return Y


#: The quality signals that mean the same in any scene (normalised by the target's image
#: size, the edge density, the contrast), made by every pose initializer
#: (``poseinit.base.pose_quality`` documents each); the confidence model reads these by
#: default, not the method-specific counts and pixel values, which shift with the range,
#: the lens and the lab.
QUALITY_KEYS: tuple[str, ...] = ("q_support", "q_chamfer_rel", "q_fit_rms_rel", "q_margin",
                                 "q_edge_density", "q_contrast", "q_range_ratio",
                                 "q_support_chance", "q_support_excess", "q_symmetry_margin")


def default_features(quality: pd.DataFrame) -> list[str]:
    """The features the confidence model reads by default: the usable
    :data:`DEFAULT_FEATURES` and sequence signals (:data:`NEIGHBOUR_FEATURE`,
    :data:`OTHERS_FEATURE`) when the columns hold any of the :data:`QUALITY_KEYS`;
    otherwise (results of an older version) every usable quality column
    (:func:`quality_features`)."""
    usable = quality_features(quality)
    shared = [k for k in (*DEFAULT_FEATURES, NEIGHBOUR_FEATURE, OTHERS_FEATURE) if k in usable]
    if any(k in usable for k in QUALITY_KEYS):
        return shared
    return usable


def quality_features(quality: pd.DataFrame, exclude: Sequence[str] = ()) -> list[str]:
    """Numeric quality columns usable as features: finite somewhere and not constant."""
    out = []
    for c in quality.columns:
        if c in exclude:
            continue
        try:
            v = pd.to_numeric(quality[c], errors="coerce").to_numpy(dtype=float)
        except (TypeError, ValueError):
            continue
        v = v[np.isfinite(v)]
        if len(v) >= 2 and np.ptp(v) > 0:
            out.append(str(c))
    return out


#: The direction in which each signal can only raise the probability of success (+1:
#: higher is better, -1: lower is better). :func:`fit_confidence` holds each such weight
#: to its sign (a monotone model): a model fitted in some labs then cannot learn that, say,
#: a larger chamfer there went with success, which would not transfer to another lab.
QUALITY_SIGNS: dict[str, int] = {"q_support": +1, "q_support_excess": +1, "q_chamfer_rel": -1,
                                 "q_fit_rms_rel": -1, "q_margin": +1, "q_symmetry_margin": +1,
                                 "neighbour_agreement": +1, "other_method_agreement": +1}

#: The quality keys the confidence model reads by default: few, monotone (each with its
#: sign in :data:`QUALITY_SIGNS`), each a measure of how well the pose explains the image
#: relative to the scene (the edge support above what the scene's edges give by chance,
#: the chamfer and fit residual in units of the target's image size, the margin to the
#: best alternative pose). The scene descriptors (``q_edge_density``, ``q_contrast``,
#: ``q_support_chance``) describe the lab, not the pose: a flexible model fitted on a few
#: labs reads them as "this lab's frames fail", which does not carry to another lab. The
#: range ratio (wrong either way, and the ROI's range is itself unreliable in clutter) and
#: the symmetry margin (it added nothing on the tuning labs) stay in the results for
#: diagnosis. Chosen on leave-one-lab-out fits over the tuning labs (seeds 0-4) only.
DEFAULT_FEATURES: tuple[str, ...] = ("q_support_excess", "q_support", "q_chamfer_rel",
                                     "q_fit_rms_rel", "q_margin")


def _fit_logistic(q: pd.DataFrame, ret: BoolArray, s: BoolArray, method: str,
                  names: Sequence[str], l2: float, target_precision: float,
                  signs: Mapping[str, int] | None = None) -> ConfidenceModel:
    """The logistic model on the returned frames (threshold left at ``inf``); the weight
    of each feature in ``signs`` is held to that sign (0 or absent: free)."""
    X = _quality_matrix(q, names, len(ret))[ret]
    y = s[ret].astype(float)
    log_mask = np.array([bool(np.nanmin(X[:, j]) >= 0) if np.isfinite(X[:, j]).any() else False
                         for j in range(X.shape[1])], dtype=bool)
    Xt = _transform(X, log_mask)
    center = np.array([np.nanmean(c) if np.isfinite(c).any() else 0.0 for c in Xt.T])
    scale = np.array([np.nanstd(c) if np.isfinite(c).sum() > 1 else 1.0 for c in Xt.T])
    scale = np.where(np.isfinite(scale) & (scale > 1e-12), scale, 1.0)
    Z = np.where(np.isfinite((Xt - center) / scale), (Xt - center) / scale, 0.0)
    k = len(names)
    if len(y) == 0 or y.min() == y.max():
        # one class only: a constant probability, the class frequency
        coef = np.zeros(k)
        p = float(y.mean()) if len(y) else 0.0
        intercept = float(np.clip(np.log(max(p, 1e-9) / max(1 - p, 1e-9)), -30, 30))
    else:
        def nll(w: Array) -> tuple[float, Array]:
            a = Z @ w[:k] + w[k]
            # log(1 + e^a) - y a, computed stably
            loss = float(np.sum(np.logaddexp(0.0, a) - y * a) + 0.5 * l2 * w[:k] @ w[:k])
            r = expit(a) - y
            grad = np.r_[Z.T @ r + l2 * w[:k], r.sum()]
            return loss, grad

        sg = signs or {}
        bounds = [(0.0, None) if sg.get(n, 0) > 0 else (None, 0.0) if sg.get(n, 0) < 0
                  else (None, None) for n in names] + [(None, None)]
        res = minimize(nll, np.zeros(k + 1), jac=True, method="L-BFGS-B", bounds=bounds)
        coef, intercept = res.x[:k], float(res.x[k])
    return ConfidenceModel(method, tuple(names), tuple(bool(b) for b in log_mask), center, scale,
                           np.asarray(coef, dtype=float), intercept,
                           target_precision=target_precision)


def contiguous_folds(n: int, blocks: int = 8, n_folds: int = 2) -> NDArray[np.int64]:
    """Fold of each of ``n`` rows in order: ``blocks`` contiguous blocks dealt in turn."""
    return (np.arange(n) * max(1, int(blocks)) // max(1, n)) % int(n_folds)


def fit_confidence(
    quality: pd.DataFrame | Mapping[str, ArrayLike],
    returned: ArrayLike,
    success: ArrayLike,
    *,
    method: str = "",
    features: Sequence[str] | None = None,
    l2: float = 1.0,
    target_precision: float = 0.95,
    z: float = 0.0,
    threshold_folds: ArrayLike | None = None,
    rule: str = "probability",
    signs: Mapping[str, int] | None = None,
    max_wrong_fraction: float = 0.01,
    min_recall: float = 0.80,
) -> ConfidenceModel:
    """Fit a :class:`ConfidenceModel` on labelled frames and choose its threshold there.

    Parameters
    ----------
    quality : (N rows) the method's quality signals per frame (``estimates.csv`` columns).
    returned : (N,) the method returned a pose; only those frames are fitted.
    success : (N,) the frame is a success (from ground truth).
    features : quality columns to use (default: :func:`default_features`).
    l2 : ridge penalty on the standardised weights (``l2 * ||w||^2 / 2``).
    target_precision, z : see :func:`choose_threshold`.
    threshold_folds : (N,) fold of each training row for the ``empirical`` rule (default:
        :func:`contiguous_folds`: 8 blocks of rows, in frame order, dealt into 4 folds).
    signs : the sign each named feature's weight is held to (+1, -1; 0 or absent: free);
        default :data:`QUALITY_SIGNS`; ``{}`` for an unconstrained model.
    rule : how the threshold is chosen.

        ``probability`` (default): a frame is confident when the fitted model gives it a
        probability of success of at least ``target_precision``: each confident frame is
        then a success with at least that probability, so the confident set's precision
        reaches the target as far as the model is calibrated (maximum likelihood makes a
        logistic model calibrated on its training set). Robust on a few hundred frames.

        ``empirical``: the lowest threshold whose precision on the training frames reaches
        the target (:func:`choose_threshold`), judged on scores those frames get from models
        that did not see them (each fold of ``threshold_folds`` scored by a model of the
        others: in-sample scores flatter the model). Takes the most recall the training set
        allows, but on a few hundred frames the threshold is noisy.

        ``groups``: ``threshold_folds`` are groups (tuning labs, sessions); each group is
        scored by a model fitted on the others, and the threshold is the one that meets
        the target in the most groups on those scores (:func:`choose_threshold_per_group`:
        precision >= ``target_precision`` at recall >= ``min_recall``, confident failures
        <= ``max_wrong_fraction`` of its frames). What a lab nobody tuned on asks of the
        model, judged on labs the model did not see.

    A training set with a single class gives a constant model: never confident without
    successes, always confident (for every returned pose) with nothing but successes.
    """
    if rule not in ("probability", "empirical", "groups"):
        raise ValueError(f"rule must be 'probability', 'empirical' or 'groups', got {rule!r}")
    if rule == "groups" and threshold_folds is None:
        raise ValueError("rule 'groups' needs threshold_folds: the group (lab, session) of "
                         "each training frame")
    ret = np.asarray(returned, dtype=bool).reshape(-1)
    s = np.asarray(success, dtype=bool).reshape(-1)
    if len(ret) != len(s):
        raise ValueError(f"{len(ret)} returned flags for {len(s)} success flags")
    if not (np.isfinite(l2) and l2 >= 0):
        raise ValueError(f"l2 must be >= 0, got {l2}")
    q = quality if isinstance(quality, pd.DataFrame) else pd.DataFrame(
        {k: np.asarray(v).reshape(-1) for k, v in quality.items()})
    if len(q) != len(ret):
        raise ValueError(f"{len(q)} quality rows for {len(ret)} frames")
    q = q.reset_index(drop=True)
    s = s & ret
    names = list(features) if features is not None else default_features(q[ret])
    sg = QUALITY_SIGNS if signs is None else dict(signs)
    m = _fit_logistic(q, ret, s, method, names, l2, target_precision, sg)
    if rule == "probability":
        single_class = not (s.any() and (ret & ~s).any())
        # a constant model of successes only is confident on every returned pose
        m.threshold = (0.0 if s[ret].all() and ret.any() else math.inf) if single_class \
            else float(target_precision)
    else:
        folds = contiguous_folds(len(ret), 8, 4) if threshold_folds is None else \
            np.asarray(threshold_folds, dtype=np.int64).reshape(-1)
        if len(folds) != len(ret):
            raise ValueError(f"{len(folds)} threshold folds for {len(ret)} frames")
        oof = m.score(q, ret)
        if len(np.unique(folds)) > 1 and s.any() and (ret & ~s).any():
            for k in np.unique(folds):
                test = folds == k
                inner = _fit_logistic(q[~test].reset_index(drop=True), ret[~test], s[~test],
                                      method, names, l2, target_precision, sg)
                oof[test] = inner.score(q[test].reset_index(drop=True), ret[test])
        if rule == "groups":
            m.threshold = choose_threshold_per_group(np.where(ret, oof, -np.inf), s, folds,
                                                     target_precision, min_recall,
                                                     max_wrong_fraction)
        else:
            m.threshold = choose_threshold(oof[ret], s[ret], target_precision, z)
    pr = precision_recall(m.confident(q, ret), s)
    m.train = {"frames": int(len(ret)), "returned": int(ret.sum()), "successes": int(s.sum()),
               "precision": pr.precision, "recall": pr.recall, "l2": float(l2), "rule": rule}
    return m


def fit_on_sessions(parts: Sequence[tuple[pd.DataFrame, ArrayLike, ArrayLike]], *,
                    method: str = "", target_precision: float = 0.95,
                    min_recall: float = 0.80, max_wrong_fraction: float = 0.01,
                    **fit_kw: Any) -> ConfidenceModel:
    """One :class:`ConfidenceModel` from several labelled sessions (labs), each
    ``(quality, returned, success)``.

    With two sessions or more the threshold follows the ``groups`` rule of
    :func:`fit_confidence` (each session scored by a model of the others; the threshold
    that meets precision >= ``target_precision`` at recall >= ``min_recall`` with
    confident failures <= ``max_wrong_fraction`` in the most sessions); with one, the
    ``probability`` rule (confident at a modelled probability of success >=
    ``target_precision``). Used by ``labrig report --train`` and ``bench/generalization.py``.
    """
    if not parts:
        raise ValueError("fit_on_sessions needs at least one labelled session")
    q = pd.concat([pd.DataFrame(p[0]).reset_index(drop=True) for p in parts], ignore_index=True)
    ret = np.concatenate([np.asarray(p[1], dtype=bool).reshape(-1) for p in parts])
    succ = np.concatenate([np.asarray(p[2], dtype=bool).reshape(-1) for p in parts])
    groups = np.concatenate([np.full(len(np.asarray(p[1]).reshape(-1)), i)
                             for i, p in enumerate(parts)])
    if len(parts) >= 2:
        fit_kw.setdefault("rule", "groups")
        fit_kw.setdefault("threshold_folds", groups)
    return fit_confidence(q, ret, succ, method=method, target_precision=target_precision,
                          min_recall=min_recall, max_wrong_fraction=max_wrong_fraction, **fit_kw)


@dataclass
class CrossFit:
    """Out-of-sample confidence: each frame scored by a model not trained on its fold.

    Attributes
    ----------
    scores : (N,) out-of-fold probabilities.
    confident : (N,) out-of-fold confident flags (each fold's own threshold).
    folds : (N,) fold of each frame.
    models : one model per fold (trained on the other folds).
    result : precision and recall of ``confident`` against success over all frames.
    """

    scores: Array
    confident: BoolArray
    folds: NDArray[np.int64]
    models: list[ConfidenceModel]
    result: PrecisionRecall


def angular_folds(angle_deg: ArrayLike, block_deg: float = 45.0, n_folds: int = 2,
                  index: ArrayLike | None = None) -> NDArray[np.int64]:
    """Fold of each frame: contiguous blocks of ``block_deg`` of stage angle, dealt in turn.

    Neighbouring frames look alike; keeping whole angular blocks together keeps the
    held-out frames genuinely unseen. Frames without an angle (imported data) use their
    ``index``, in blocks of as many frames as a block would hold if all the frames covered
    one turn.
    """
    a = np.asarray(angle_deg, dtype=float).reshape(-1)
    if n_folds < 2:
        raise ValueError(f"n_folds must be >= 2, got {n_folds}")
    if not block_deg > 0:
        raise ValueError(f"block_deg must be > 0, got {block_deg}")
    idx = np.arange(len(a)) if index is None else np.asarray(index, dtype=np.int64).reshape(-1)
    blocks = np.zeros(len(a), dtype=np.int64)
    fin = np.isfinite(a)
    blocks[fin] = np.floor(np.mod(a[fin], 360.0) / block_deg).astype(np.int64)
    if (~fin).any():
        per = max(1, int(round(len(a) * block_deg / 360.0)))
        blocks[~fin] = idx[~fin] // per
    return np.mod(blocks, n_folds)


def cross_fit(quality: pd.DataFrame | Mapping[str, ArrayLike], returned: ArrayLike, success: ArrayLike,
              folds: ArrayLike, *, method: str = "", **fit_kw: Any) -> CrossFit:
    """Fit on all folds but one, score that one, for each fold (see :func:`fit_confidence`)."""
    ret = np.asarray(returned, dtype=bool).reshape(-1)
    s = np.asarray(success, dtype=bool).reshape(-1)
    f = np.asarray(folds, dtype=np.int64).reshape(-1)
    q = quality if isinstance(quality, pd.DataFrame) else pd.DataFrame(
        {k: np.asarray(v).reshape(-1) for k, v in quality.items()})
    if not (len(ret) == len(s) == len(f) == len(q)):
        raise ValueError("quality, returned, success and folds must have one entry per frame")
    scores = np.zeros(len(ret))
    conf = np.zeros(len(ret), dtype=bool)
    models = []
    for k in np.unique(f):
        test = f == k
        train = ~test
        m = fit_confidence(q[train].reset_index(drop=True), ret[train], s[train], method=method,
                           **fit_kw)
        qt = q[test].reset_index(drop=True)
        scores[test] = m.score(qt, ret[test])
        conf[test] = m.confident(qt, ret[test])
        models.append(m)
    return CrossFit(scores, conf, f, models, precision_recall(conf, s))


# =========================================================================== sequence signal

NEIGHBOUR_FEATURE = "neighbour_agreement"
"""Name of the sequence signal added by :func:`neighbour_agreement`."""


def neighbour_agreement(T_est: ArrayLike, returned: ArrayLike, index: ArrayLike, *, window: int = 3,
                        max_rotation_deg: float = 10.0, max_position_m: float = 0.10,
                        per_frame_rotation_deg: float = 1.0) -> Array:
    """Fraction of a frame's neighbours whose own estimate agrees with its estimate, (N,).

    Still without ground truth, but from the sequence: in a sweep the target turns by one
    step between frames, so two correct estimates of frames ``d`` apart differ by about
    ``d`` steps, while a wrong one (a flipped or mirrored view) disagrees with its
    neighbours. Neighbours are the frames up to ``window`` frame numbers away; they agree
    when their rotations differ by less than ``max_rotation_deg + d *
    per_frame_rotation_deg`` and their positions by less than ``max_position_m``. Missing
    neighbours and neighbours without a pose count as disagreeing; a frame without a pose
    gets 0.

    Parameters
    ----------
    T_est : (N, 4, 4) estimated ``T_cam_model`` (anything where ``returned`` is False).
    returned : (N,) the method returned a pose.
    index : (N,) frame numbers.
    """
    from rigcore import geometry as geo

    T = np.asarray(T_est, dtype=float).reshape(-1, 4, 4)
    ret = np.asarray(returned, dtype=bool).reshape(-1)
    idx = np.asarray(index, dtype=np.int64).reshape(-1)
    if not (len(T) == len(ret) == len(idx)):
        raise ValueError(f"{len(T)} poses, {len(ret)} returned flags, {len(idx)} indices")
    if int(window) < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    ok = ret & np.isfinite(T).all(axis=(1, 2))
    pos = {int(i): k for k, i in enumerate(idx)}
    out = np.zeros(len(T))
    for k in np.flatnonzero(ok):
        agree = 0
        for d in range(1, int(window) + 1):
            for j in (pos.get(int(idx[k]) - d), pos.get(int(idx[k]) + d)):
                if j is None or not ok[j]:
                    continue
                rot = math.degrees(geo.rotation_error_rad(T[k], T[j]))
                dist = geo.position_error(T[k, :3, 3], T[j, :3, 3])
                if rot < max_rotation_deg + d * per_frame_rotation_deg and dist < max_position_m:
                    agree += 1
        out[k] = agree / (2 * int(window))
    return out


OTHERS_FEATURE = "other_method_agreement"
"""Name of the cross-method signal added by :func:`method_agreement`."""


def method_agreement(T_est: ArrayLike, returned: ArrayLike, index: ArrayLike,
                     others: Sequence[tuple[ArrayLike, ArrayLike, ArrayLike]], *,
                     max_rotation_deg: float = 10.0, max_position_m: float = 0.10) -> Array:
    """Fraction of the other methods whose estimate of the same frame agrees, (N,).

    Two methods that fail do not usually fail the same way (the SVD method flips a view
    that the silhouette matches, and back), so agreeing estimates are likely right. Each of
    ``others`` is ``(T_est, returned, index)`` of another method; a frame it did not
    process, or without its pose, counts as disagreeing. A frame without a pose gets 0.
    """
    from rigcore import geometry as geo

    T = np.asarray(T_est, dtype=float).reshape(-1, 4, 4)
    ret = np.asarray(returned, dtype=bool).reshape(-1) & np.isfinite(T).all(axis=(1, 2))
    idx = np.asarray(index, dtype=np.int64).reshape(-1)
    if not (len(T) == len(ret) == len(idx)):
        raise ValueError(f"{len(T)} poses, {len(ret)} returned flags, {len(idx)} indices")
    if not others:
        return np.zeros(len(T))
    count = np.zeros(len(T))
    for To, ro, io in others:
        To = np.asarray(To, dtype=float).reshape(-1, 4, 4)
        ro = np.asarray(ro, dtype=bool).reshape(-1) & np.isfinite(To).all(axis=(1, 2))
        pos = {int(i): k for k, i in enumerate(np.asarray(io, dtype=np.int64).reshape(-1))}
        for k in np.flatnonzero(ret):
            j = pos.get(int(idx[k]))
            if j is None or not ro[j]:
                continue
            rot = math.degrees(geo.rotation_error_rad(T[k], To[j]))
            if rot < max_rotation_deg and geo.position_error(T[k, :3, 3], To[j, :3, 3]) < max_position_m:
                count[k] += 1
    return count / len(others)
