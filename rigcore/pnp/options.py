"""Options and results of the resection (:mod:`rigcore.pnp`): plain dataclasses, units in the
field docs; and the input checks every entry point shares."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore.config import check_limits, limits
from rigcore.geometry import check_rigid
from rigcore.lsq import LOSSES
from rigcore.optics import CameraModel

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: smallest depth (m) at which a point counts as in front of the camera
_MIN_DEPTH_M = 1e-9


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

    # ranges declared with the fields, checked by rigcore.config.check_limits
    max_iterations: int = field(default=50, metadata=limits(ge=0))
    loss: Literal["squared", "huber", "cauchy"] = "squared"
    loss_scale_px: float = field(default=2.0, metadata=limits(gt=0, unit="px"))
    gradient_tol: float = field(default=1e-12, metadata=limits(ge=0))
    step_tol: float = field(default=1e-12, metadata=limits(ge=0))
    cost_tol: float = field(default=1e-7, metadata=limits(ge=0))
    initial_damping: float = field(default=1e-4, metadata=limits(ge=0))
    sigma_px: float | None = field(default=None, metadata=limits(gt=0, unit="px"))

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be 'squared', 'huber' or 'cauchy', got {self.loss!r}")
        check_limits(self)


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

    # ranges declared with the fields, checked by rigcore.config.check_limits
    max_reproj_error_px: float = field(default=4.0, metadata=limits(gt=0, unit="px"))
    confidence: float = field(default=0.999, metadata=limits(gt=0, lt=1))
    max_iterations: int = field(default=10000, metadata=limits(ge=1))
    min_iterations: int = field(default=16, metadata=limits(ge=0))
    batch_size: int = field(default=64, metadata=limits(ge=1))
    min_inliers: int = field(default=6, metadata=limits(ge=4, doc="P3P plus one check"))
    local_optimization: bool = True
    lo_iterations: int = field(default=2, metadata=limits(ge=0))
    final_rounds: int = field(default=3, metadata=limits(ge=1))
    lm: LMOptions = field(default_factory=LMOptions)

    def __post_init__(self) -> None:
        check_limits(self)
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


def _check_correspondences(points_3d: ArrayLike, points_2d: ArrayLike,
                           camera: Any) -> tuple[Array, Array, CameraModel]:
    """The checked inputs of every resection entry point: ``X`` (N, 3), ``uv`` (N, 2), camera."""
    return (*_check_points(points_3d, points_2d), _check_camera(camera))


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
    return check_rigid(T, name)
