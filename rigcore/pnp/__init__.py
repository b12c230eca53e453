"""Camera resection: P3P inside RANSAC, then Levenberg-Marquardt on the reprojection error.

Composed like PoseLib: a vectorised minimal solver (:func:`p3p_batch`, Lambda Twist), a
generic RANSAC loop over an estimator (:func:`ransac`: sample, generate, score, locally
optimise the best model, adaptive number of samples), and a Levenberg-Marquardt refinement of
the reprojection error in raw (distorted) pixels (:func:`refine_pose`), with an optional robust
loss. :func:`estimate_pose_ransac` chains them; the result is a :class:`PoseResult`.

Building blocks for joint optimisations (calibration, multi-image LM):
:func:`projection_jacobian` (pixels and d(uv)/d(p_cam) of camera-frame points),
:func:`reprojection_jacobian` (one image's residuals and their Jacobian w.r.t. its pose),
:func:`reprojection_residuals`, :func:`rotvec_exp` (the update of the parametrisation below;
:func:`rigcore.geometry.so3_exp` under its older name).

The package's files: :mod:`~rigcore.pnp.options` (the options and results dataclasses,
input checks), :mod:`~rigcore.pnp.p3p` (the minimal solver), :mod:`~rigcore.pnp.projection`
(camera projection with analytic Jacobians, residuals), :mod:`~rigcore.pnp.refine` (the LM
refinement, on the least-squares core :mod:`rigcore.lsq`) and :mod:`~rigcore.pnp.ransac`
(generic RANSAC, the P3P estimator, :func:`estimate_pose_ransac`). Every public name is
importable from ``rigcore.pnp``.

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

from rigcore.geometry import so3_exp as rotvec_exp
from rigcore.pnp.options import LMOptions, PoseResult, RansacOptions
from rigcore.pnp.p3p import p3p, p3p_batch
from rigcore.pnp.projection import (
    projection_jacobian,
    reprojection_jacobian,
    reprojection_residuals,
)
from rigcore.pnp.ransac import (
    AbsolutePoseEstimator,
    Estimator,
    RansacOutcome,
    _draw_samples,  # noqa: F401 - tests draw samples through rigcore.pnp
    estimate_pose_ransac,
    num_ransac_iterations,
    ransac,
)
from rigcore.pnp.refine import refine_pose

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
