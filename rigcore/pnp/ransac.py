"""Robust estimation in :mod:`rigcore.pnp`: a generic RANSAC loop (MSAC score, local
optimisation, adaptive stopping) over an estimator, the P3P estimator of absolute pose, and
:func:`estimate_pose_ransac`, which chains RANSAC and the LM refinement.

References
----------
Fischler and Bolles, "Random Sample Consensus", CACM 1981; Torr and Zisserman, "MLESAC",
CVIU 2000 (MSAC); Chum, Matas and Kittler, "Locally Optimized RANSAC", DAGM 2003; PoseLib
``robust/ransac_impl.h``; Chiodini et al., Sec. III, eq. (1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore.geometry import make_transform
from rigcore.optics import CameraModel
from rigcore.pnp.options import (
    _MIN_DEPTH_M,
    Array,
    BoolArray,
    LMOptions,
    PoseResult,
    RansacOptions,
    _check_correspondences,
    _failure,
)
from rigcore.pnp.p3p import p3p_batch
from rigcore.pnp.projection import _pose_errors
from rigcore.pnp.refine import _finish, _levenberg_marquardt


def num_ransac_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """Samples needed so that one is all-inlier with probability ``confidence``.

    ``log(1 - confidence) / log(1 - w^s)`` (Fischler and Bolles 1981); ``inf`` for ``w = 0``
    and 0 when ``w^s`` is 1 to machine precision.
    """
    p = float(inlier_ratio) ** int(sample_size)
    if p <= 0.0:
        return math.inf
    if p >= 1.0 - 1e-15:
        return 0.0
    return math.log(1.0 - confidence) / math.log1p(-p)


def _spread(P: Array) -> Array:
    """Singular values (descending) of the centred points (N, d), via the d x d scatter."""
    Pc = P - P.mean(axis=0)
    ev = np.linalg.eigvalsh(Pc.T @ Pc)[::-1]
    return np.sqrt(np.maximum(ev, 0.0))


def _degeneracy(X: Array, uv: Array) -> str:
    """Reason why the correspondences cannot determine a pose, or "" if they can."""
    sv = _spread(X)
    # the scatter squares the singular values: 1e-6 here is 1e-12 in its eigenvalues,
    # still far above their round-off (~1e-16 of the largest)
    if sv[0] <= 1e-12 or sv[1] <= 1e-6 * sv[0]:
        return (
            "degenerate 3D points: all coincident or on one line, so the rotation about that "
            "line is not determined; use non-colinear model points"
        )
    sv2 = _spread(uv)
    if sv2[0] <= 1e-9 or sv2[1] <= 1e-6 * sv2[0]:
        return "degenerate image points: all coincident or on one line in the image"
    return ""


class Estimator(Protocol):
    """What :func:`ransac` needs from a model (PoseLib's estimator adapter).

    Models travel in batches (any object with ``len``); ``score`` returns the MSAC cost of
    each model in a batch (lower is better) and its inlier count. ``best_num_inliers`` is the
    inlier count of the best model so far: an estimator may use it to skip the full scoring of
    models that cannot beat it (return ``inf`` cost for them).
    """

    sample_size: int
    num_data: int

    def generate(self, samples: NDArray[np.intp]) -> Any: ...

    def score(
        self, models: Any, best_num_inliers: int = 0
    ) -> tuple[Array, NDArray[np.intp]]: ...

    def take(self, models: Any, index: int) -> Any: ...

    def inliers(self, model: Any) -> BoolArray: ...

    def refine(self, model: Any, inliers: BoolArray) -> Any: ...


@dataclass
class RansacOutcome:
    """Best model of :func:`ransac` (``None`` if no sample gave one) and its statistics."""

    model: Any
    cost: float
    num_inliers: int
    iterations: int
    refinements: int


def _draw_samples(rng: np.random.Generator, n: int, size: int, count: int) -> NDArray[np.intp]:
    """``count`` samples of ``size`` distinct indices in [0, n), uniformly, vectorised."""
    if size == 3:
        # draw from shrinking ranges and shift past the already-drawn (sorted) indices
        a = rng.integers(0, n, count)
        b = rng.integers(0, n - 1, count)
        b += b >= a
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        c = rng.integers(0, n - 2, count)
        c += c >= lo
        c += c >= hi
        return np.stack([a, b, c], axis=1)
    return np.argsort(rng.random((count, n)), axis=1)[:, :size]


def ransac(
    estimator: Estimator, options: RansacOptions, rng: np.random.Generator | int | None = None
) -> RansacOutcome:
    """Generic RANSAC with MSAC scoring, local optimisation and adaptive stopping.

    Draws minimal samples in vectorised batches; each batch is solved and scored at once. A
    batch whose best model beats the best so far is locally optimised (``estimator.refine``
    on its inliers, re-scored, kept while it improves) unless its inlier ratio already stops
    the loop (the caller's final refinement then does that work once). The number of samples is
    ``max(min_iterations, min(max_iterations, k(w)))`` with ``k`` from
    :func:`num_ransac_iterations` and ``w`` the best model's inlier ratio.

    References
    ----------
    Fischler and Bolles (1981); Torr and Zisserman (2000), MSAC; Chum et al. (2003),
    LO-RANSAC; PoseLib ``robust/ransac_impl.h``.
    """
    gen = np.random.default_rng(rng)
    n, s = estimator.num_data, estimator.sample_size
    out = RansacOutcome(model=None, cost=math.inf, num_inliers=0, iterations=0, refinements=0)
    if n < s:
        return out
    max_it, min_it = int(options.max_iterations), int(options.min_iterations)
    needed = max_it
    while out.iterations < max(min_it, min(needed, max_it)):
        target = max(min_it, min(needed, max_it))
        # the first batch is small (the inlier ratio is unknown); later ones may be larger
        cap = int(options.batch_size) * (1 if out.iterations == 0 else 4)
        count = max(1, min(cap, target - out.iterations))
        samples = _draw_samples(gen, n, s, count)
        out.iterations += count
        models = estimator.generate(samples)
        if len(models) == 0:
            continue
        cost, ninl = estimator.score(models, out.num_inliers)
        if len(cost) == 0:  # no sample of the batch gave a model (models may be a tuple of arrays)
            continue
        j = int(np.argmin(cost))
        if not cost[j] < out.cost:
            continue
        model, mcost, mninl = estimator.take(models, j), float(cost[j]), int(ninl[j])
        k = num_ransac_iterations(mninl / n, s, options.confidence)
        # Local optimisation pays when it can stop the loop earlier; when the loop stops
        # anyway, the final refinement of the caller does the same work once.
        if options.local_optimization and out.iterations < max(min_it, k):
            # refine on the inliers while that lowers the cost and changes the inlier set
            inl = estimator.inliers(model)
            for _ in range(3):
                cand = estimator.refine(model, inl)
                if cand is None:
                    break
                out.refinements += 1
                c_cost, c_ninl = estimator.score(cand)
                if not c_cost[0] < mcost:
                    break
                model, mcost, mninl = estimator.take(cand, 0), float(c_cost[0]), int(c_ninl[0])
                new_inl = estimator.inliers(model)
                if np.array_equal(new_inl, inl):
                    break
                inl = new_inl
        out.model, out.cost, out.num_inliers = model, mcost, mninl
        k = num_ransac_iterations(mninl / n, s, options.confidence)
        needed = max_it if not math.isfinite(k) else int(math.ceil(k))
    return out


# =========================================================================== absolute pose


class AbsolutePoseEstimator:
    """P3P estimator for :func:`ransac`: 2D-3D correspondences, MSAC on reprojection error.

    Scoring works on undistorted normalized coordinates (the camera's ``normalize`` applied
    once) with errors scaled to pixels by the focal lengths; local optimisation runs LM in
    that undistorted pinhole image. Models are ``(R (H, 3, 3), t (H, 3))`` batches.
    """

    sample_size = 3
    #: hypothesis x point errors held at once while scoring (bounds the temporaries' memory)
    score_budget = 262_144
    #: points of the preliminary test (used when there are at least 4 times as many)
    preemptive_points = 100

    def __init__(
        self, points_3d: Array, normalized: Array, camera: CameraModel, threshold_px: float,
        lo_iterations: int = 2, rng: np.random.Generator | int | None = None,
    ) -> None:
        self.X = points_3d
        self.Xt = np.ascontiguousarray(points_3d.T)
        self.xy = normalized
        self.num_data = len(points_3d)
        rays = np.column_stack([normalized, np.ones(len(normalized))])
        self.bearings = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        self.fx, self.fy = camera.fx, camera.fy
        self.th2 = float(threshold_px) ** 2
        self.pinhole = camera.without_distortion()
        self.uv_pinhole = normalized * [camera.fx, camera.fy] + [camera.cx, camera.cy]
        self.lo_options = LMOptions(max_iterations=int(lo_iterations))
        m = self.preemptive_points
        self.subset = (np.sort(np.random.default_rng(rng).choice(self.num_data, m, replace=False))
                       if self.num_data >= 4 * m else None)
        self._all = (self.Xt, normalized[:, 0].copy(), normalized[:, 1].copy())
        idx = self.subset if self.subset is not None else slice(None)
        self._sub = (np.ascontiguousarray(self.Xt[:, idx]), normalized[idx, 0].copy(),
                     normalized[idx, 1].copy())
        self._ws: tuple[Array, Array, Array] | None = None

    def generate(self, samples: NDArray[np.intp]) -> tuple[Array, Array]:
        R, t, valid = p3p_batch(self.bearings[samples], self.X[samples])
        return R[valid], t[valid]

    def _buffers(self, size: int) -> tuple[Array, Array, Array]:
        # Reused scratch space: fresh arrays above ~128 kB come from mmap and are paid for
        # in page faults on every call, which costs more than the arithmetic here.
        if self._ws is None or len(self._ws[1]) < size:
            self._ws = (np.empty(3 * size), np.empty(size), np.empty(size))
        return self._ws

    def _sq_errors(self, R: Array, t: Array, subset: bool = False) -> Array:
        """Squared reprojection errors (H, N) in (undistorted) pixels^2, inf behind.

        The result is a view into scratch space, valid until the next call.
        """
        Xt, xn, yn = self._sub if subset else self._all
        H, N = len(R), Xt.shape[1]
        bP, b1, b2 = self._buffers(H * N)
        # one (3H x 3) @ (3 x N) product: much faster than a batched matmul of 3x3 blocks
        P = np.matmul(R.reshape(-1, 3), Xt, out=bP[: 3 * H * N].reshape(3 * H, N))
        P = P.reshape(H, 3, N)
        P += t[:, :, None]
        z = P[:, 2]
        ex = b1[: H * N].reshape(H, N)
        ey = b2[: H * N].reshape(H, N)
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(P[:, 0], z, out=ex)
            np.divide(P[:, 1], z, out=ey)
        ex -= xn
        ey -= yn
        ex *= ex
        ey *= ey
        ex *= self.fx * self.fx
        ey *= self.fy * self.fy
        ex += ey
        np.copyto(ex, np.inf, where=~(z > _MIN_DEPTH_M))
        return ex

    def _msac(self, R: Array, t: Array) -> tuple[Array, NDArray[np.intp]]:
        chunk = max(1, int(self.score_budget // max(self.num_data, 1)))
        cost = np.empty(len(R))
        count = np.empty(len(R), dtype=np.intp)
        for i in range(0, len(R), chunk):
            e2 = self._sq_errors(R[i : i + chunk], t[i : i + chunk])
            count[i : i + chunk] = np.count_nonzero(e2 < self.th2, axis=1)
            cost[i : i + chunk] = np.minimum(e2, self.th2, out=e2).sum(axis=1)
        return cost, count

    def score(
        self, models: tuple[Array, Array], best_num_inliers: int = 0
    ) -> tuple[Array, NDArray[np.intp]]:
        """MSAC cost (sum of min(e^2, th^2), px^2) and inlier count of each model.

        With many points, every model is first tried on a fixed random subset (a bail-out
        test in the spirit of Capel, BMVC 2005): only models whose subset inlier count is
        within 3.5 binomial standard deviations of the best ratio seen (so far, or in this
        batch) are scored on all points; the others get ``inf`` cost and 0 inliers.
        """
        R, t = models
        if self.subset is None or len(R) < 2:
            return self._msac(R, t)
        m = len(self.subset)
        sub = np.count_nonzero(self._sq_errors(R, t, subset=True) < self.th2, axis=1)
        eps = max(best_num_inliers / self.num_data, sub.max() / m)
        keep = sub >= m * eps - 3.5 * math.sqrt(m * eps * (1.0 - eps))
        keep[np.argmax(sub)] = True
        cost = np.full(len(R), np.inf)
        count = np.zeros(len(R), dtype=np.intp)
        cost[keep], count[keep] = self._msac(R[keep], t[keep])
        return cost, count

    @staticmethod
    def take(models: tuple[Array, Array], index: int) -> tuple[Array, Array]:
        return models[0][index], models[1][index]

    def inliers(self, model: tuple[Array, Array]) -> BoolArray:
        return self._sq_errors(model[0][None], model[1][None])[0] < self.th2

    def refine(self, model: tuple[Array, Array], inliers: BoolArray) -> tuple[Array, Array] | None:
        if inliers.sum() < 4 or self.lo_options.max_iterations == 0:
            return None
        st = _levenberg_marquardt(model[0], model[1], self.X[inliers], self.uv_pinhole[inliers],
                                  self.pinhole, self.lo_options)
        if not st.in_front:
            return None
        return st.R[None], st.t[None]


def estimate_pose_ransac(
    points_3d: ArrayLike,
    points_2d: ArrayLike,
    camera: CameraModel,
    options: RansacOptions | None = None,
    rng: np.random.Generator | int | None = None,
) -> PoseResult:
    """Pose ``T_cam_model`` from 2D-3D correspondences with outliers: P3P-RANSAC, then LM.

    1. ``camera.normalize`` once: undistorted normalized coordinates and bearings.
    2. :func:`ransac` over :class:`AbsolutePoseEstimator` (Lambda Twist P3P, MSAC score with
       ``max_reproj_error_px``, local optimisation, adaptive number of samples).
    3. LM on the inliers in raw pixels (full camera model, ``options.lm``), re-classify the
       inliers at the new pose, repeat until the set is stable (``final_rounds``).

    Parameters
    ----------
    points_3d : (N, 3) model points, metres.
    points_2d : (N, 2) measured raw (distorted) pixels, row j matching ``points_3d[j]``.
    camera : the camera model.
    options : :class:`RansacOptions` (default values if None).
    rng : generator or seed of the sampling.

    Returns
    -------
    PoseResult. ``success=False`` (with ``reason``) for fewer than 4 correspondences,
    colinear/coincident points, when no sample gives a hypothesis, or fewer than
    ``min_inliers`` inliers. Raises ``ValueError`` for bad shapes or non-finite values.

    References
    ----------
    Chiodini et al., Sec. III, eq. (1) and the text after it: P3P in RANSAC initialises the
    LM, which runs on the inliers only.
    """
    X, uv, camera = _check_correspondences(points_3d, points_2d, camera)
    opts = RansacOptions() if options is None else options
    if not isinstance(opts, RansacOptions):
        raise ValueError(f"options must be a RansacOptions, got {type(opts).__name__}")
    n = len(X)
    th = float(opts.max_reproj_error_px)
    if n < 4:
        return _failure(f"too few correspondences: {n}, need at least 4 (3 for P3P plus one "
                        "to choose among its solutions)", n)
    reason = _degeneracy(X, uv)
    if reason:
        return _failure(reason, n)
    gen = np.random.default_rng(rng)
    est = AbsolutePoseEstimator(X, camera.normalize(uv), camera, th, opts.lo_iterations, gen)
    outcome = ransac(est, opts, gen)
    if outcome.model is None:
        return _failure(f"no P3P hypothesis from {outcome.iterations} samples: the sampled "
                        "configurations are degenerate", n, ransac_iterations=outcome.iterations)
    R, t = outcome.model
    inl = est.inliers(outcome.model)
    if inl.sum() < opts.min_inliers:
        e = _pose_errors(R, t, X, uv, camera)
        return _failure(
            f"best hypothesis has {int(inl.sum())} inliers within {th:g} px, fewer than "
            f"min_inliers={opts.min_inliers}: too many outliers, wrong correspondences, or a "
            "threshold too tight for the noise", n, T_cam_model=make_transform(R, t),
            inliers=e <= th, residuals_px=e, num_inliers=int((e <= th).sum()),
            ransac_iterations=outcome.iterations,
        )
    lm_iters = 0
    for _ in range(int(opts.final_rounds)):
        st = _levenberg_marquardt(R, t, X[inl], uv[inl], camera, opts.lm)
        lm_iters += st.iterations
        if not st.in_front:
            break
        R, t = st.R, st.t
        new_inl = _pose_errors(R, t, X, uv, camera) <= th
        if np.array_equal(new_inl, inl) or new_inl.sum() < opts.min_inliers:
            break
        inl = new_inl
    else:
        # out of rounds with a changed set: weights and covariance must belong to it
        st = _levenberg_marquardt(R, t, X[inl], uv[inl], camera, opts.lm, max_iterations=0)
    res = _finish(st, X, uv, camera, opts.lm, inl, th, outcome.iterations, lm_iters)
    if res.success and res.num_inliers < opts.min_inliers:
        return _failure(f"only {res.num_inliers} inliers within {th:g} px after refinement, "
                        f"fewer than min_inliers={opts.min_inliers}", n,
                        T_cam_model=res.T_cam_model, inliers=res.inliers,
                        residuals_px=res.residuals_px, num_inliers=res.num_inliers,
                        ransac_iterations=res.ransac_iterations, lm_iterations=lm_iters)
    return res
