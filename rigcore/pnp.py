"""Camera resection: P3P inside RANSAC, then Levenberg-Marquardt on the reprojection error.

Composed like PoseLib: a vectorised minimal solver (:func:`p3p_batch`, Lambda Twist), a
generic RANSAC loop over an estimator (:func:`ransac`: sample, generate, score, locally
optimise the best model, adaptive number of samples), and a Levenberg-Marquardt refinement of
the reprojection error in raw (distorted) pixels (:func:`refine_pose`), with an optional robust
loss. :func:`estimate_pose_ransac` chains them; the result is a :class:`PoseResult`.

Building blocks for joint optimisations (calibration, multi-image LM):
:func:`projection_jacobian` (pixels and d(uv)/d(p_cam) of camera-frame points),
:func:`reprojection_jacobian` (one image's residuals and their Jacobian w.r.t. its pose),
:func:`reprojection_residuals`, :func:`rotvec_exp` (the update of the parametrisation below).

Conventions
-----------
* The pose is ``T_cam_model`` (4x4): it maps model points into the camera's optical frame
  (x right, y down, z forward), ``p_cam = R @ X + t``; metres and radians.
* Image points are raw, distorted pixels ``(u, v)`` = (column, row) with pixel centres at
  integer coordinates (OpenCV); the camera is a :class:`rigcore.optics.CameraModel`.
* Pose perturbation (Jacobians and covariance) is ``delta = (omega, v)``, 6 values:
  ``R <- exp([omega]x) @ R`` and ``t <- t + v``, i.e. a rotation vector (rad) about the camera
  frame's axes applied on the left of ``R``, then a translation (m) of the model origin
  expressed in the camera frame. The position block of the covariance is thus directly the
  uncertainty of ``t`` (the model origin in the camera frame).

References
----------
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for Relative
Navigation Between Non-Cooperative Satellites", Sec. III, eq. (1): the pose is initialised by
P3P in RANSAC and refined by LM on the reprojection error of the RANSAC inliers.
Persson and Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective Three Point (P3P)
Solver", ECCV 2018.
Fischler and Bolles, "Random Sample Consensus", CACM 1981; Torr and Zisserman, "MLESAC",
CVIU 2000 (the truncated-quadratic MSAC score); Chum, Matas and Kittler, "Locally Optimized
RANSAC", DAGM 2003.
Larsson et al., PoseLib (``solvers/p3p``, ``robust/ransac_impl.h``, ``robust/optim``).
Madsen, Nielsen and Tingleff, "Methods for Non-Linear Least Squares Problems", 2004 (LM with
gain-ratio damping control).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore.geometry import make_transform
from rigcore.optics import CameraModel

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "LMOptions",
    "RansacOptions",
    "PoseResult",
    "RansacOutcome",
    "Estimator",
    "AbsolutePoseEstimator",
    "p3p",
    "p3p_batch",
    "ransac",
    "estimate_pose_ransac",
    "refine_pose",
    "reprojection_residuals",
    "reprojection_jacobian",
    "projection_jacobian",
    "rotvec_exp",
    "num_ransac_iterations",
]

#: smallest depth (m) at which a point counts as in front of the camera
_MIN_DEPTH_M = 1e-9


# =========================================================================== options / results


@dataclass(frozen=True)
class LMOptions:
    """Options of the Levenberg-Marquardt refinement (:func:`refine_pose`).

    Attributes
    ----------
    max_iterations : maximum number of LM iterations (accepted or rejected steps).
    loss : ``"squared"`` (least squares: the ML estimate under Gaussian pixel noise),
        ``"huber"`` or ``"cauchy"`` (robust, by iteratively reweighted least squares).
    loss_scale_px : scale of the robust loss in pixels (residual norm where it bends).
    gradient_tol : stop when the max-norm of the gradient falls below this (px^2 units).
    step_tol : stop when the relative step norm falls below this.
    cost_tol : stop when an accepted step lowers the cost by less than this fraction (the
        default leaves the pose within ~1 % of its standard deviation from the optimum).
    initial_damping : initial damping, relative to the diagonal of J^T J (Marquardt).
    sigma_px : known image-noise standard deviation (px, per coordinate) used for the
        covariance; ``None`` estimates it from the residuals (``cost / (2n - 6)``).
    """

    max_iterations: int = 50
    loss: Literal["squared", "huber", "cauchy"] = "squared"
    loss_scale_px: float = 2.0
    gradient_tol: float = 1e-12
    step_tol: float = 1e-12
    cost_tol: float = 1e-7
    initial_damping: float = 1e-4
    sigma_px: float | None = None

    def __post_init__(self) -> None:
        if int(self.max_iterations) < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}")
        if self.loss not in ("squared", "huber", "cauchy"):
            raise ValueError(f"loss must be 'squared', 'huber' or 'cauchy', got {self.loss!r}")
        if not (np.isfinite(self.loss_scale_px) and self.loss_scale_px > 0):
            raise ValueError(f"loss_scale_px must be > 0, got {self.loss_scale_px}")
        for name in ("gradient_tol", "step_tol", "cost_tol", "initial_damping"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite value >= 0, got {v}")
        if self.sigma_px is not None and not (np.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise ValueError(f"sigma_px must be > 0 or None, got {self.sigma_px}")


@dataclass(frozen=True)
class RansacOptions:
    """Options of :func:`estimate_pose_ransac` (and of the generic :func:`ransac`).

    Attributes
    ----------
    max_reproj_error_px : inlier threshold on the reprojection error norm, pixels.
    confidence : probability that at least one all-inlier sample was drawn when the loop
        stops (drives the adaptive number of samples).
    max_iterations : hard cap on the number of minimal samples.
    min_iterations : samples always drawn, whatever the inlier ratio.
    batch_size : minimal samples solved and scored together per vectorised batch.
    min_inliers : fewest inliers of an accepted pose (at least 4: P3P plus one check).
    local_optimization : refine every new best model on its inliers (LO-RANSAC).
    lo_iterations : LM iterations per local-optimisation round.
    final_rounds : LM plus re-classification rounds after RANSAC (stops when the inlier set
        is stable).
    lm : options of the final LM refinement (robust loss, tolerances, noise sigma).
    """

    max_reproj_error_px: float = 4.0
    confidence: float = 0.999
    max_iterations: int = 10000
    min_iterations: int = 16
    batch_size: int = 64
    min_inliers: int = 6
    local_optimization: bool = True
    lo_iterations: int = 2
    final_rounds: int = 3
    lm: LMOptions = field(default_factory=LMOptions)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.max_reproj_error_px) and self.max_reproj_error_px > 0):
            raise ValueError(f"max_reproj_error_px must be > 0, got {self.max_reproj_error_px}")
        if not (0.0 < self.confidence < 1.0):
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")
        if int(self.max_iterations) < 1 or int(self.min_iterations) < 0:
            raise ValueError("max_iterations must be >= 1 and min_iterations >= 0")
        if int(self.batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if int(self.min_inliers) < 4:
            raise ValueError(f"min_inliers must be >= 4, got {self.min_inliers}")
        if int(self.lo_iterations) < 0 or int(self.final_rounds) < 1:
            raise ValueError("lo_iterations must be >= 0 and final_rounds >= 1")
        if not isinstance(self.lm, LMOptions):
            raise ValueError(f"lm must be an LMOptions, got {type(self.lm).__name__}")


def _nan_pose() -> Array:
    return np.full((4, 4), np.nan)


@dataclass
class PoseResult:
    """Outcome of a resection (:func:`estimate_pose_ransac`, :func:`refine_pose`).

    Attributes
    ----------
    success : whether a pose was found; when False, ``reason`` says why and the other fields
        hold the best effort (``T_cam_model`` all NaN if there was none): do not use them.
    T_cam_model : (4, 4) pose mapping model points into the camera frame.
    inliers : (N,) bool, correspondences within the inlier threshold at the final pose.
    residuals_px : (N,) reprojection error norm of every correspondence at the final pose,
        raw pixels (``inf`` for points behind the camera).
    rms_px : RMS of the reprojection error norm over the inliers, pixels.
    covariance : (6, 6) covariance of the pose perturbation ``(omega [rad], v [m])`` (see the
        module docstring), ``sigma^2 (J^T W J)^-1`` at the solution.
    num_inliers : number of inliers.
    ransac_iterations : minimal samples drawn (0 for a refinement alone).
    lm_iterations : LM iterations of the final refinement (summed over rounds).
    reason : why the estimate failed ("" on success).
    sigma_px : the per-coordinate noise sigma used for the covariance (px).
    """

    success: bool
    T_cam_model: Array = field(default_factory=_nan_pose)
    inliers: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    residuals_px: Array = field(default_factory=lambda: np.zeros(0))
    rms_px: float = float("nan")
    covariance: Array = field(default_factory=lambda: np.full((6, 6), np.nan))
    num_inliers: int = 0
    ransac_iterations: int = 0
    lm_iterations: int = 0
    reason: str = ""
    sigma_px: float = float("nan")


def _failure(reason: str, n: int, **kw: Any) -> PoseResult:
    kw.setdefault("inliers", np.zeros(n, dtype=bool))
    kw.setdefault("residuals_px", np.full(n, np.inf))
    return PoseResult(success=False, reason=reason, **kw)


# =========================================================================== small helpers


def _as_rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


_C1, _C2 = [1, 2, 0], [2, 0, 1]


def _cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis (twice as fast as ``np.cross`` on small stacks)."""
    return a[..., _C1] * b[..., _C2] - a[..., _C2] * b[..., _C1]


def rotvec_exp(omega: ArrayLike) -> Array:
    """Rotation matrix ``exp([omega]x)`` of a rotation vector (3,), radians (Rodrigues).

    Exact to machine precision also for tiny angles (Taylor terms below 1e-4 rad), which
    matters inside LM where steps are small.
    """
    wx, wy, wz = (float(c) for c in np.asarray(omega, dtype=float).reshape(3))
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-8:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    # I + a K + b K^2 with K = [omega]x, and K^2 = omega omega^T - th2 I
    return np.array(
        [
            [1.0 - b * (wy * wy + wz * wz), b * wx * wy - a * wz, b * wx * wz + a * wy],
            [b * wx * wy + a * wz, 1.0 - b * (wx * wx + wz * wz), b * wy * wz - a * wx],
            [b * wx * wz - a * wy, b * wy * wz + a * wx, 1.0 - b * (wx * wx + wy * wy)],
        ]
    )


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


def _check_points(points_3d: ArrayLike, points_2d: ArrayLike) -> tuple[Array, Array]:
    X = np.asarray(points_3d, dtype=float)
    uv = np.asarray(points_2d, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"points_3d must have shape (N, 3), got {X.shape}")
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"points_2d must have shape (N, 2) (u, v pixels), got {uv.shape}")
    if len(X) != len(uv):
        raise ValueError(f"{len(X)} 3D points but {len(uv)} image points: they must pair up")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(uv))):
        raise ValueError("points_3d and points_2d must be finite (drop NaN/inf rows first)")
    return X, uv


def _check_camera(camera: Any) -> CameraModel:
    if not isinstance(camera, CameraModel):
        raise ValueError(f"camera must be a rigcore.optics.CameraModel, got {type(camera).__name__}")
    return camera


def _check_pose(T: ArrayLike, name: str = "T_init") -> Array:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite 4x4 transform, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation block is not a proper rotation (R^T R != I or det < 0)")
    return T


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


# =========================================================================== P3P (Lambda Twist)


def p3p_batch(bearings: ArrayLike, points: ArrayLike) -> tuple[Array, Array, BoolArray]:
    """Solve many P3P problems at once with Lambda Twist.

    Finds every ``(R, t)`` with ``lambda_i * y_i = R @ X_i + t`` and ``lambda_i > 0`` for the
    three correspondences of each problem.

    Parameters
    ----------
    bearings : (M, 3, 3) viewing rays ``y_i`` in the camera frame (row i is point i; need not
        be unit length).
    points : (M, 3, 3) model points ``X_i`` (metres), row i matching bearing i.

    Returns
    -------
    R : (M, 4, 3, 3) candidate rotations (``T_cam_model`` rotation blocks).
    t : (M, 4, 3) candidate translations, metres.
    valid : (M, 4) which of the four candidate slots hold a solution. Degenerate problems
        (colinear points, parallel rays) give no valid slot.

    References
    ----------
    Persson and Nordberg, ECCV 2018, Sec. 3-4 (Alg. 1): the two conics of the squared-distance
    constraints are combined into a degenerate one by a root of a cubic, which factors into
    two lines; each line gives a quadratic in the depth ratio; Gauss-Newton polishes the
    depths; the rotation comes from the two triangle edges and their cross product.
    """
    y = np.asarray(bearings, dtype=float)
    X = np.asarray(points, dtype=float)
    if y.shape != X.shape or y.ndim != 3 or y.shape[1:] != (3, 3):
        raise ValueError(f"bearings and points must both be (M, 3, 3), got {y.shape}, {X.shape}")
    with np.errstate(all="ignore"):
        return _lambda_twist(y, X)


def _lambda_twist(y: Array, X: Array) -> tuple[Array, Array, BoolArray]:
    M = y.shape[0]
    y = y / np.linalg.norm(y, axis=2, keepdims=True)
    y1, y2, y3 = y[:, 0], y[:, 1], y[:, 2]
    d12 = X[:, 0] - X[:, 1]
    d13 = X[:, 0] - X[:, 2]
    d23 = X[:, 1] - X[:, 2]
    a12 = np.einsum("ij,ij->i", d12, d12)
    a13 = np.einsum("ij,ij->i", d13, d13)
    a23 = np.einsum("ij,ij->i", d23, d23)
    # The constraints are homogeneous in (lambda^2, a): solve at unit scale so that the
    # absolute tolerances below mean the same for a 0.1 m object and a 10 m one.
    scale2 = np.maximum(np.maximum(a12, a13), a23)
    ok = scale2 > 0
    s2 = np.where(ok, scale2, 1.0)
    a12, a13, a23 = a12 / s2, a13 / s2, a23 / s2
    b12 = np.einsum("ij,ij->i", y1, y2)
    b13 = np.einsum("ij,ij->i", y1, y3)
    b23 = np.einsum("ij,ij->i", y2, y3)

    # det(D1 + g D2) for the conics D1 ~ a23 e12 - a12 e23 and D2 ~ a23 e13 - a13 e23,
    # with the common factor -a23 divided out (expanded symbolically).
    b12s, b13s, b23s = b12 * b12, b13 * b13, b23 * b23
    b123 = b12 * b13 * b23
    c3 = a13 * (a13 * b23s - a13 - a23 * b13s + a23)
    c2 = (
        2 * a12 * a13 * (b23s - 1) + a12 * a23 * (1 - b13s) + a13 * a13 * (b23s - 1)
        - 2 * a13 * a23 * b123 + 2 * a13 * a23 + a23 * a23 * (b13s - 1)
    )
    c1 = (
        a12 * a12 * (b23s - 1) + 2 * a12 * a13 * (b23s - 1) - 2 * a12 * a23 * b123
        + 2 * a12 * a23 + a13 * a23 * (1 - b12s) + a23 * a23 * (b12s - 1)
    )
    c0 = a12 * (a12 * b23s - a12 - a23 * b12s + a23)
    ok &= np.abs(c3) > 1e-14
    p2, p1, p0 = c2 / c3, c1 / c3, c0 / c3
    # largest real root of the monic cubic (Cardano if one real root, trigonometric if three)
    A = p1 - p2 * p2 / 3.0
    B = (2.0 * p2**3 - 9.0 * p2 * p1) / 27.0 + p0
    disc = B * B / 4.0 + A**3 / 27.0
    sq = np.sqrt(np.maximum(disc, 0.0))
    g_cardano = np.cbrt(-B / 2.0 + sq) + np.cbrt(-B / 2.0 - sq)
    Aneg = np.minimum(A, -1e-300)
    cosarg = np.clip(3.0 * B / (2.0 * Aneg) * np.sqrt(-3.0 / Aneg), -1.0, 1.0)
    g_trig = 2.0 * np.sqrt(-Aneg / 3.0) * np.cos(np.arccos(cosarg) / 3.0)
    g = np.where(disc > 0, g_cardano, g_trig) - p2 / 3.0
    f = ((g + p2) * g + p1) * g + p0
    df = (3.0 * g + 2.0 * p2) * g + p1
    g = np.where(df != 0, g - f / df, g)

    # D0 = D1 + g D2 is a degenerate conic: eigen-decompose it knowing one eigenvalue is 0
    m00 = a23 * (1.0 + g)
    m01 = -a23 * b12
    m02 = -g * a23 * b13
    m11 = a23 - a12 - g * a13
    m12 = b23 * (a12 + g * a13)
    m22 = -a12 + g * (a23 - a13)
    tr = m00 + m11 + m22
    minors = m00 * m11 + m00 * m22 + m11 * m22 - m01 * m01 - m02 * m02 - m12 * m12
    root = np.sqrt(np.maximum(tr * tr / 4.0 - minors, 0.0))
    sa, sb = tr / 2.0 + root, tr / 2.0 - root
    swap = np.abs(sa) < np.abs(sb)
    sig1, sig2 = np.where(swap, sb, sa), np.where(swap, sa, sb)

    def eigvec(sig: Array) -> Array:
        c = sig * sig + m00 * m11 - sig * (m00 + m11) - m01 * m01
        e1 = (sig * m02 + m01 * m12 - m02 * m11) / c
        e2 = (sig * m12 + m01 * m02 - m00 * m12) / c
        n = 1.0 / np.sqrt(1.0 + e1 * e1 + e2 * e2)
        return np.stack([e1 * n, e2 * n, n], axis=-1)

    E1, E2 = eigvec(sig1), eigvec(sig2)
    ratio = -sig2 / sig1
    ok &= ratio >= 0
    s = np.sqrt(np.maximum(ratio, 0.0))

    # The factored conic is the line pair (e1 -+ s e2) . lambda = 0: the lines are axis 1
    # (+s, -s) and the two roots of each line's quadratic axis 2; slots = lines x roots.
    u = E1[:, None, :] - (s[:, None] * np.array([1.0, -1.0]))[:, :, None] * E2[:, None, :]
    u1, u2, u3 = u[..., 0], u[..., 1], u[..., 2]
    A12, A13, A23 = a12[:, None], a13[:, None], a23[:, None]
    B12, B13, B23 = b12[:, None], b13[:, None], b23[:, None]
    # solve for whichever of lambda1, lambda2 has the larger coefficient
    sw = np.abs(u1) < np.abs(u2)
    den = np.where(sw, u2, u1)
    w0 = -np.where(sw, u1, u2) / den
    w1 = -u3 / den
    w00, w01, w11 = w0 * w0, w0 * w1, w1 * w1
    d1312 = A13 - A12
    # default: lambda1 = w0 lambda2 + w1 lambda3, tau = lambda3 / lambda2;
    # switched: lambda2 = w0 lambda1 + w1 lambda3, tau = lambda3 / lambda1
    qa = np.where(sw, A23 - A13 - A13 * w11 + 2 * A13 * B23 * w1,
                  d1312 * w11 + 2 * A12 * B13 * w1 - A12)
    qb = np.where(sw, 2 * A13 * B23 * w0 - 2 * A13 * w01 - 2 * A23 * B13,
                  2 * A12 * B13 * w0 - 2 * A13 * B12 * w1 + 2 * d1312 * w01)
    qc = np.where(sw, A23 - A13 * w00, d1312 * w00 - 2 * A13 * B12 * w0 + A13)
    qd = qb * qb - 4.0 * qa * qc
    # the discriminant relative to its terms: the coefficients can be tiny (near-isosceles
    # triangles), so an absolute tolerance would drop true roots
    qd_rel = qd / np.maximum(np.maximum(qb * qb, np.abs(4.0 * qa * qc)), 1e-300)
    line_ok = ok[:, None] & (qd_rel >= -1e-10) & np.isfinite(qd)
    sqd = np.sqrt(np.maximum(qd, 0.0))
    # numerically stable pair of roots (no cancellation in -b +- sqrt(d))
    tau1 = 2.0 * qc / np.where(qb > 0, -qb - sqd, -qb + sqd)
    tau = np.stack([tau1, qc / (qa * tau1)], axis=-1)  # (M, 2, 2)
    slot_ok = np.stack([line_ok, line_ok & (qd_rel > 1e-15)], axis=-1)
    a_base = np.where(sw, A13, A23)[..., None]
    b_base = np.where(sw, B13, B23)[..., None]
    lb = np.sqrt(a_base / (tau * (tau - 2.0 * b_base) + 1.0))
    l3 = tau * lb
    lo = w0[..., None] * lb + w1[..., None] * l3
    swe = sw[..., None]
    l1 = np.where(swe, lb, lo)
    l2 = np.where(swe, lo, lb)
    valid = (slot_ok & (tau > 0) & (l1 > 0) & (l2 > 0)).reshape(M, 4)
    lam = np.stack([l1, l2, l3], axis=-1).reshape(M, 4, 3)

    lam = _refine_depths(lam, valid, a12, a13, a23, b12, b13, b23) * np.sqrt(s2)[:, None, None]

    # rotation from the two triangle edges and their normal, in both frames
    n = _cross(d12, d13)
    det = np.einsum("ij,ij->i", n, n)
    ok_tri = det > 1e-20 * (scale2 * scale2)
    Xinv = np.stack([_cross(d13, n), _cross(n, d12), n], axis=1) / np.where(
        ok_tri, det, 1.0
    )[:, None, None]
    p1 = lam[..., 0:1] * y1[:, None, :]
    v1 = p1 - lam[..., 1:2] * y2[:, None, :]
    v2 = p1 - lam[..., 2:3] * y3[:, None, :]
    Y = np.stack([v1, v2, _cross(v1, v2)], axis=-1)
    R = Y @ Xinv[:, None]
    t = p1 - np.einsum("mkij,mj->mki", R, X[:, 0])
    RtR = np.swapaxes(R, -1, -2) @ R
    orth = np.abs(RtR - np.eye(3)).max(axis=(-2, -1)) < 1e-6
    valid &= ok_tri[:, None] & orth & np.isfinite(t).all(-1) & (lam > 0).all(-1)
    return R, t, valid


def _refine_depths(
    lam: Array, valid: BoolArray, a12: Array, a13: Array, a23: Array, b12: Array, b13: Array,
    b23: Array, iterations: int = 5,
) -> Array:
    """Newton polish of the depths on the three squared-distance equations (unit scale).

    ``lam`` is (M, K, 3), ``valid`` (M, K) the slots holding a solution; the 3x3 Jacobian has
    three zeros, so its inverse is written out. Stops when every equation of every valid
    slot holds to 1e-12 of the squared depths (usually after one or two
    steps: the closed-form depths are already close).
    """
    l1, l2, l3 = lam[..., 0], lam[..., 1], lam[..., 2]
    b12, b13, b23 = b12[:, None], b13[:, None], b23[:, None]
    a12, a13, a23 = a12[:, None], a13[:, None], a23[:, None]
    for _ in range(iterations):
        x11 = l1 - l2 * b12
        x12 = l2 - l1 * b12
        x21 = l1 - l3 * b13
        x23 = l3 - l1 * b13
        x32 = l2 - l3 * b23
        x33 = l3 - l2 * b23
        # e_ij = l_i^2 + l_j^2 - 2 b_ij l_i l_j - a_ij, written with the Jacobian's terms
        r1 = l1 * x11 + l2 * x12 - a12
        r2 = l1 * x21 + l3 * x23 - a13
        r3 = l2 * x32 + l3 * x33 - a23
        # converged when every valid slot holds its equations to 1e-12 relative to the depths
        err = (np.abs(r1) + np.abs(r2) + np.abs(r3)) / (l1 * l1 + l2 * l2 + l3 * l3)
        if not np.any(valid & ~(err < 1e-12) & np.isfinite(err)):
            break
        h = 0.5 / (x11 * x23 * x32 + x12 * x21 * x33)
        h[~np.isfinite(h)] = 0.0  # singular Jacobian: keep the closed-form depths
        l1 = l1 + (-x23 * x32 * r1 - x12 * x33 * r2 + x12 * x23 * r3) * h
        l2 = l2 + (-x21 * x33 * r1 + x11 * x33 * r2 - x11 * x23 * r3) * h
        l3 = l3 + (x21 * x32 * r1 - x11 * x32 * r2 - x12 * x21 * r3) * h
    return np.stack([l1, l2, l3], axis=-1)


def p3p(bearings: ArrayLike, points: ArrayLike) -> Array:
    """All P3P solutions of one problem, as candidate ``T_cam_model`` poses.

    Parameters
    ----------
    bearings : (3, 3) viewing rays in the camera frame (rows), e.g. ``camera.bearing(uv)``.
    points : (3, 3) matching model points, metres.

    Returns
    -------
    (K, 4, 4) candidate transforms, 0 <= K <= 4 (K = 0 for degenerate input).

    References
    ----------
    Persson and Nordberg, ECCV 2018 (see :func:`p3p_batch`).
    """
    y = np.asarray(bearings, dtype=float)
    X = np.asarray(points, dtype=float)
    if y.shape != (3, 3) or X.shape != (3, 3):
        raise ValueError(f"bearings and points must both be (3, 3), got {y.shape}, {X.shape}")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(X))):
        raise ValueError("bearings and points must be finite")
    R, t, valid = p3p_batch(y[None], X[None])
    R, t = R[0][valid[0]], t[0][valid[0]]
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return T


# =========================================================================== projection model


def _project(P: Array, cam: CameraModel, jac: bool) -> tuple[Array, Array, tuple | None]:
    """Distorted pixels ``u, v`` (N,) of camera-frame points and the rows of d(u, v)/dP.

    The same pinhole + Brown-Conrady model as :meth:`CameraModel.project` (checked in the
    tests), written out once here because the LM needs the intermediate terms for its
    Jacobian; one pass, no temporaries beyond (N,) vectors, since it runs in every LM step.
    Returns ``u, v`` and, if ``jac``, ``(a0, a1, a2, b0, b1, b2)`` with
    ``du/dP = (a0, a1, a2)`` and ``dv/dP = (b0, b1, b2)``. Points with z <= 0 give junk
    (callers test the depth).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = 1.0 / P[:, 2]
        x = P[:, 0] * iz
        y = P[:, 1] * iz
    fx, fy = cam.fx, cam.fy
    if cam.k1 or cam.k2 or cam.k3 or cam.p1 or cam.p2:
        k1, k2, k3, p1, p2 = cam.k1, cam.k2, cam.k3, cam.p1, cam.p2
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        u = fx * (x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)) + cam.cx
        v = fy * (y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy) + cam.cy
        if not jac:
            return u, v, None
        dr = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))  # d(radial)/d(r2), doubled
        d00 = radial + xx * dr + 2.0 * p1 * y + 6.0 * p2 * x
        d01 = xy * dr + 2.0 * (p1 * x + p2 * y)
        d11 = radial + yy * dr + 6.0 * p1 * y + 2.0 * p2 * x
        fiz, giz = fx * iz, fy * iz
        a0, a1 = fiz * d00, fiz * d01
        b0, b1 = giz * d01, giz * d11
    else:
        u = fx * x + cam.cx
        v = fy * y + cam.cy
        if not jac:
            return u, v, None
        a0 = fx * iz
        a1 = np.zeros_like(a0)
        b1 = fy * iz
        b0 = a1
    # chain with d(x, y)/dP = [[iz, 0, -x iz], [0, iz, -y iz]]
    a2 = -(a0 * x + a1 * y)
    b2 = -(b0 * x + b1 * y)
    return u, v, (a0, a1, a2, b0, b1, b2)


def projection_jacobian(points_cam: ArrayLike, camera: CameraModel) -> tuple[Array, Array]:
    """Pixels of camera-frame points and the Jacobian of the pixels w.r.t. the points.

    The building block of joint optimisations (calibration, multi-image LM): chain
    ``d(uv)/d(p_cam)`` with the derivative of ``p_cam`` w.r.t. any parameter.

    Parameters
    ----------
    points_cam : (N, 3) points in the camera frame, metres.
    camera : pinhole + Brown-Conrady model (OpenCV's 5 coefficients).

    Returns
    -------
    uv : (N, 2) distorted pixels (NaN for points with z <= 0).
    J : (N, 2, 3) ``d(u, v) / d(x, y, z)``, px/m (NaN for points with z <= 0).
    """
    P = np.asarray(points_cam, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points_cam must have shape (N, 3), got {P.shape}")
    camera = _check_camera(camera)
    u, v, rows = _project(P, camera, jac=True)
    assert rows is not None
    uv = np.column_stack([u, v])
    J = np.stack(rows, axis=-1).reshape(-1, 2, 3)
    behind = ~(P[:, 2] > 0)
    uv[behind] = np.nan
    J[behind] = np.nan
    return uv, J


def _residuals(
    R: Array, t: Array, X: Array, uv: Array, camera: CameraModel, jac: bool
) -> tuple[Array, Array, Array | None]:
    """Residuals ``pi(R X + t) - uv`` (N, 2), depths (N,), and if ``jac`` J (N, 2, 6)."""
    q = X @ R.T
    P = q + t
    u, v, rows = _project(P, camera, jac)
    r = np.empty((len(X), 2))
    r[:, 0] = u - uv[:, 0]
    r[:, 1] = v - uv[:, 1]
    if rows is None:
        return r, P[:, 2], None
    a0, a1, a2, b0, b1, b2 = rows
    q0, q1, q2 = q[:, 0], q[:, 1], q[:, 2]
    J = np.empty((len(X), 2, 6))
    # dP/domega = -[q]x, so a row a of d(uv)/dP becomes a @ -[q]x = q x a
    J[:, 0, 0] = q1 * a2 - q2 * a1
    J[:, 0, 1] = q2 * a0 - q0 * a2
    J[:, 0, 2] = q0 * a1 - q1 * a0
    J[:, 0, 3] = a0
    J[:, 0, 4] = a1
    J[:, 0, 5] = a2
    J[:, 1, 0] = q1 * b2 - q2 * b1
    J[:, 1, 1] = q2 * b0 - q0 * b2
    J[:, 1, 2] = q0 * b1 - q1 * b0
    J[:, 1, 3] = b0
    J[:, 1, 4] = b1
    J[:, 1, 5] = b2
    return r, P[:, 2], J


def reprojection_residuals(
    T_cam_model: ArrayLike, points_3d: ArrayLike, points_2d: ArrayLike, camera: CameraModel
) -> Array:
    """Reprojection residuals ``pi(X_j, T) - x_j`` of every correspondence, raw pixels.

    Parameters
    ----------
    T_cam_model : (4, 4) pose.
    points_3d : (N, 3) model points, metres.
    points_2d : (N, 2) measured distorted pixels (u, v).
    camera : the camera model (with distortion).

    Returns
    -------
    (N, 2) residuals in pixels; NaN rows for points behind the camera.

    References
    ----------
    Chiodini et al., Sec. III, eq. (1): the terms ``x_ij - pi(X_j, T_i)`` (sign flipped).
    """
    T = _check_pose(T_cam_model, "T_cam_model")
    X, uv = _check_points(points_3d, points_2d)
    camera = _check_camera(camera)
    r, _, _ = _residuals(T[:3, :3], T[:3, 3], X, uv, camera, jac=False)
    return r


def reprojection_jacobian(
    T_cam_model: ArrayLike, points_3d: ArrayLike, points_2d: ArrayLike, camera: CameraModel
) -> tuple[Array, Array]:
    """Residuals and their Jacobian w.r.t. the pose perturbation, for one image.

    The per-image block of a joint LM (e.g. calibration over many images): stack the
    residuals and Jacobians of several images and chain with the derivative of each image's
    perturbation w.r.t. the shared parameters.

    Returns
    -------
    residuals : (N, 2) ``pi(X_j, T) - x_j``, pixels (NaN rows behind the camera).
    J : (N, 2, 6) derivative w.r.t. ``delta = (omega [rad], v [m])`` with
        ``R <- exp([omega]x) R``, ``t <- t + v`` (see the module docstring), px/rad and px/m.
    """
    T = _check_pose(T_cam_model, "T_cam_model")
    X, uv = _check_points(points_3d, points_2d)
    camera = _check_camera(camera)
    r, _, J = _residuals(T[:3, :3], T[:3, 3], X, uv, camera, jac=True)
    return r, J


# =========================================================================== Levenberg-Marquardt


def _robust(sq: Array, loss: str, scale: float) -> tuple[Array, Array]:
    """Robust cost rho(s) and weight rho'(s) of squared residual norms ``sq`` (px^2)."""
    if loss == "squared":
        return sq, np.ones_like(sq)
    c2 = scale * scale
    if loss == "huber":
        r = np.sqrt(sq)
        inside = sq <= c2
        rho = np.where(inside, sq, 2.0 * scale * r - c2)
        w = np.where(inside, 1.0, scale / np.maximum(r, 1e-300))
        return rho, w
    # cauchy
    return c2 * np.log1p(sq / c2), 1.0 / (1.0 + sq / c2)


@dataclass
class _LMState:
    R: Array
    t: Array
    cost: float
    r: Array  # (n, 2)
    J: Array  # (n, 2, 6)
    w: Array  # (n,) robust weights
    iterations: int
    converged: bool
    in_front: bool


def _levenberg_marquardt(
    R: Array, t: Array, X: Array, uv: Array, camera: CameraModel, opts: LMOptions,
    max_iterations: int | None = None,
) -> _LMState:
    """Minimise sum_j rho(||pi(R X_j + t) - uv_j||^2) over the pose (module parametrisation).

    LM with the gain-ratio damping update of Madsen et al. (2004, eq. 2.21); robust losses by
    IRLS (weights from the current residuals). A step that puts a point behind the camera is
    rejected like a step that raises the cost.
    """
    iters_max = opts.max_iterations if max_iterations is None else max_iterations
    r, z, J = _residuals(R, t, X, uv, camera, jac=True)
    in_front = bool(np.all(z > _MIN_DEPTH_M))
    rho, w = _robust(np.einsum("ij,ij->i", r, r), opts.loss, opts.loss_scale_px)
    cost = float(rho.sum())
    st = _LMState(R, t, cost, r, J, w, 0, False, in_front)
    if not in_front or not np.isfinite(cost):
        return st
    mu = opts.initial_damping
    nu = 2.0
    weighted = opts.loss != "squared"
    eye6 = np.eye(6)
    H = g = None
    for it in range(1, iters_max + 1):
        st.iterations = it
        if H is None:  # normal equations at the current (accepted) pose
            Jf = st.J.reshape(-1, 6)
            rf = st.r.reshape(-1)
            if weighted:
                wf = np.repeat(st.w, 2)
                H = Jf.T @ (Jf * wf[:, None])
                g = Jf.T @ (wf * rf)
            else:
                H = Jf.T @ Jf
                g = Jf.T @ rf
            if np.abs(g).max() <= opts.gradient_tol:
                st.converged = True
                break
            # Marquardt's scaling by diag(H): the damping is dimensionless, so rotation
            # (px/rad) and translation (px/m) columns are damped alike
            D = np.diag(H).copy()
            np.maximum(D, 1e-12 * max(float(D.max()), 1e-300), out=D)
        try:
            step = -np.linalg.solve(H + mu * (eye6 * D), g)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(step)):
            break
        if math.sqrt(float(step @ step)) <= opts.step_tol * (math.sqrt(float(st.t @ st.t)) + 1.0):
            st.converged = True
            break
        R_new = rotvec_exp(step[:3]) @ st.R
        t_new = st.t + step[3:]
        r_new, z_new, J_new = _residuals(R_new, t_new, X, uv, camera, jac=True)
        if np.all(z_new > _MIN_DEPTH_M):
            rho_new, w_new = _robust(np.einsum("ij,ij->i", r_new, r_new), opts.loss,
                                     opts.loss_scale_px)
            cost_new = float(rho_new.sum())
        else:
            cost_new = math.inf
        # predicted decrease of the (IRLS-)quadratic model, in the same units as the cost
        predicted = float(step @ (mu * D * step - g))
        gain = (st.cost - cost_new) / predicted if predicted > 0 else -1.0
        if np.isfinite(cost_new) and cost_new < st.cost:
            rel = (st.cost - cost_new) / max(st.cost, 1e-300)
            st.R, st.t, st.r, st.J, st.w = R_new, t_new, r_new, J_new, w_new
            st.cost = cost_new
            H = None
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3) if gain > 0 else 1.0
            nu = 2.0
            if rel <= opts.cost_tol:
                st.converged = True
                break
        else:
            mu *= nu
            nu *= 2.0
    return st


def _covariance(st: _LMState, opts: LMOptions) -> tuple[Array, float]:
    """``sigma^2 (J^T W J)^-1`` at the solution and the sigma used (px)."""
    n = len(st.r)
    Jf = st.J.reshape(-1, 6)
    wf = np.repeat(st.w, 2)
    H = Jf.T @ (Jf * wf[:, None])
    if opts.sigma_px is not None:
        sigma2 = opts.sigma_px**2
    elif 2 * n > 6:
        sigma2 = float(np.sum(wf * st.r.reshape(-1) ** 2)) / (2 * n - 6)
    else:
        return np.full((6, 6), np.nan), float("nan")
    # a rank-deficient H (e.g. colinear points) has no covariance: say so with inf
    ev = np.linalg.eigvalsh(H)
    if ev[0] <= 1e-12 * max(ev[-1], 1e-300):
        return np.full((6, 6), np.inf), math.sqrt(sigma2)
    return sigma2 * np.linalg.inv(H), math.sqrt(sigma2)


def _pose_errors(R: Array, t: Array, X: Array, uv: Array, camera: CameraModel) -> Array:
    """Per-point reprojection error norms (N,), raw pixels, inf behind the camera."""
    r, z, _ = _residuals(R, t, X, uv, camera, jac=False)
    e = np.sqrt(np.einsum("ij,ij->i", r, r))
    e[~(z > _MIN_DEPTH_M) | ~np.isfinite(e)] = np.inf
    return e


def refine_pose(
    T_init: ArrayLike,
    points_3d: ArrayLike,
    points_2d: ArrayLike,
    camera: CameraModel,
    options: LMOptions | None = None,
    mask: ArrayLike | None = None,
    inlier_threshold_px: float | None = None,
) -> PoseResult:
    """Levenberg-Marquardt refinement of a pose on the reprojection error in raw pixels.

    Minimises ``sum_j rho(||x_j - pi(X_j, T)||^2)`` over ``T_cam_model``, with ``pi`` the full
    camera model (pinhole and distortion) and ``rho`` the loss of ``options`` (identity for
    least squares). Analytic Jacobian in the perturbation of the module docstring.

    Parameters
    ----------
    T_init : (4, 4) initial ``T_cam_model``.
    points_3d : (N, 3) model points, metres.
    points_2d : (N, 2) measured distorted pixels.
    camera : the camera model.
    options : LM options (default :class:`LMOptions`).
    mask : (N,) bool, the correspondences to optimise on (default all).
    inlier_threshold_px : if given, ``inliers`` of the result are the correspondences within
        it at the final pose (over all N); else the optimised ones.

    Returns
    -------
    PoseResult with ``ransac_iterations = 0``. Fails (``success=False``) with fewer than 3
    correspondences, when a point is behind the camera at ``T_init``, or when the problem is
    degenerate (rank-deficient normal equations).

    References
    ----------
    Chiodini et al., Sec. III, eq. (1); Madsen, Nielsen and Tingleff (2004), Sec. 3.2.
    """
    T = _check_pose(T_init)
    X, uv = _check_points(points_3d, points_2d)
    camera = _check_camera(camera)
    opts = LMOptions() if options is None else options
    if not isinstance(opts, LMOptions):
        raise ValueError(f"options must be an LMOptions, got {type(opts).__name__}")
    n_all = len(X)
    if mask is None:
        m = np.ones(n_all, dtype=bool)
    else:
        m = np.asarray(mask)
        if m.shape != (n_all,) or m.dtype != bool:
            raise ValueError(f"mask must be a bool array of shape ({n_all},), got {m.shape} {m.dtype}")
    if inlier_threshold_px is not None and not (inlier_threshold_px > 0):
        raise ValueError(f"inlier_threshold_px must be > 0, got {inlier_threshold_px}")
    n = int(m.sum())
    if n < 3:
        return _failure(f"too few correspondences to refine: {n}, need at least 3", n_all,
                        T_cam_model=T.copy())
    st = _levenberg_marquardt(T[:3, :3], T[:3, 3], X[m], uv[m], camera, opts)
    return _finish(st, X, uv, camera, opts, m, inlier_threshold_px, ransac_iterations=0,
                   lm_iterations=st.iterations)


def _finish(
    st: _LMState, X: Array, uv: Array, camera: CameraModel, opts: LMOptions, used: BoolArray,
    threshold: float | None, ransac_iterations: int, lm_iterations: int,
) -> PoseResult:
    T = make_transform(st.R, st.t)
    e = _pose_errors(st.R, st.t, X, uv, camera)
    inl = used.copy() if threshold is None else (e <= threshold)
    common = dict(
        T_cam_model=T, inliers=inl, residuals_px=e, num_inliers=int(inl.sum()),
        ransac_iterations=ransac_iterations, lm_iterations=lm_iterations,
    )
    if not st.in_front:
        return _failure("a correspondence is behind the camera at the initial pose: start from "
                        "a pose with the model in front of the camera", len(X), **common)
    if not np.isfinite(st.cost):
        return _failure("the reprojection error is not finite at the initial pose", len(X),
                        **common)
    cov, sigma = _covariance(st, opts)
    rms = float(np.sqrt(np.mean(e[inl] ** 2))) if inl.any() else float("nan")
    if np.isinf(cov).any():
        return _failure("degenerate configuration: the pose is not determined by these "
                        "correspondences (rank-deficient normal equations)", len(X),
                        covariance=cov, rms_px=rms, sigma_px=sigma, **common)
    return PoseResult(success=True, covariance=cov, rms_px=rms, sigma_px=sigma, **common)


# =========================================================================== generic RANSAC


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
    gen = _as_rng(rng)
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
        self.subset = (np.sort(_as_rng(rng).choice(self.num_data, m, replace=False))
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
    X, uv = _check_points(points_3d, points_2d)
    camera = _check_camera(camera)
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
    gen = _as_rng(rng)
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
