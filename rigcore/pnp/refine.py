"""Levenberg-Marquardt refinement of a pose on the reprojection error in raw pixels.

The resection's problem (residuals, Jacobian, robust weights of one pose) on the
least-squares core :func:`rigcore.lsq.levenberg_marquardt`; the covariance from
:func:`rigcore.lsq.covariance_from_normal`.

References
----------
Chiodini et al., Sec. III, eq. (1); Madsen, Nielsen and Tingleff (2004), Sec. 3.2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore.geometry import make_transform, so3_exp
from rigcore.lsq import covariance_from_normal, levenberg_marquardt, robust_loss
from rigcore.optics import CameraModel
from rigcore.pnp.options import (
    _MIN_DEPTH_M,
    LMOptions,
    PoseResult,
    _check_correspondences,
    _check_pose,
    _failure,
)
from rigcore.pnp.projection import _pose_errors, _residuals

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass
class _LMState:
    """A pose and what the problem computed there: residuals (n, 2) px, Jacobian (n, 2, 6),
    robust weights (n,); after the LM also its cost, iterations and whether it converged."""

    R: Array
    t: Array
    cost: float
    r: Array
    J: Array
    w: Array
    iterations: int = 0
    converged: bool = False
    in_front: bool = True


class _PoseProblem:
    """``sum_j rho(||pi(R X_j + t) - uv_j||^2)`` for :func:`rigcore.lsq.levenberg_marquardt`.

    The state is an :class:`_LMState`; its update is the module's perturbation
    ``R <- exp([omega]x) R``, ``t <- t + v``. A pose that puts a point behind the camera has
    an infinite cost.
    """

    def __init__(self, X: Array, uv: Array, camera: CameraModel, opts: LMOptions) -> None:
        self.X, self.uv, self.camera, self.opts = X, uv, camera, opts
        self.weighted = opts.loss != "squared"

    def state(self, R: Array, t: Array) -> _LMState:
        r, z, J = _residuals(R, t, self.X, self.uv, self.camera, jac=True)
        rho, w = robust_loss(np.einsum("ij,ij->i", r, r), self.opts.loss, self.opts.loss_scale_px)
        return _LMState(R, t, float(rho.sum()), r, J, w, in_front=bool(np.all(z > _MIN_DEPTH_M)))

    def cost(self, s: _LMState) -> float:
        return s.cost if s.in_front else math.inf

    def normal_equations(self, s: _LMState) -> tuple[Array, Array]:
        Jf = s.J.reshape(-1, 6)
        rf = s.r.reshape(-1)
        if self.weighted:
            wf = np.repeat(s.w, 2)
            return Jf.T @ (Jf * wf[:, None]), Jf.T @ (wf * rf)
        return Jf.T @ Jf, Jf.T @ rf

    def retract(self, s: _LMState, step: Array) -> _LMState:
        return self.state(so3_exp(step[:3]) @ s.R, s.t + step[3:])

    @staticmethod
    def step_scale(s: _LMState) -> float:
        return math.sqrt(float(s.t @ s.t))


def _levenberg_marquardt(
    R: Array, t: Array, X: Array, uv: Array, camera: CameraModel, opts: LMOptions,
    max_iterations: int | None = None,
) -> _LMState:
    """Minimise sum_j rho(||pi(R X_j + t) - uv_j||^2) over the pose (module parametrisation).

    Robust losses by IRLS (weights from the current residuals). Returns the initial state
    (``in_front`` False) when a point is behind the camera at the start.
    """
    prob = _PoseProblem(X, uv, camera, opts)
    s0 = prob.state(R, t)
    if not s0.in_front or not np.isfinite(s0.cost):
        return s0
    res = levenberg_marquardt(
        prob, s0, max_iterations=opts.max_iterations if max_iterations is None else max_iterations,
        gradient_tol=opts.gradient_tol, step_tol=opts.step_tol, cost_tol=opts.cost_tol,
        initial_damping=opts.initial_damping, cost0=s0.cost)
    st = res.x
    st.iterations, st.converged = res.iterations, res.converged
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
    # a rank-deficient H (e.g. colinear points) has no covariance: covariance_from_normal says so with inf
    return covariance_from_normal(H, sigma2), math.sqrt(sigma2)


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
    X, uv, camera = _check_correspondences(points_3d, points_2d, camera)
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
