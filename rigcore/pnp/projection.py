"""The projection model of :mod:`rigcore.pnp` with its analytic Jacobians (pose perturbation
``(omega, v)`` of the package docstring), and reprojection residuals."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore.optics import CameraModel
from rigcore.pnp.options import _MIN_DEPTH_M, _check_camera, _check_correspondences, _check_pose

Array = NDArray[np.float64]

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
    for row, (c0, c1, c2) in enumerate(((a0, a1, a2), (b0, b1, b2))):
        Jr = J[:, row]
        Jr[:, 0] = q1 * c2 - q2 * c1
        Jr[:, 1] = q2 * c0 - q0 * c2
        Jr[:, 2] = q0 * c1 - q1 * c0
        Jr[:, 3] = c0
        Jr[:, 4] = c1
        Jr[:, 5] = c2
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
    X, uv, camera = _check_correspondences(points_3d, points_2d, camera)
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
    X, uv, camera = _check_correspondences(points_3d, points_2d, camera)
    r, _, J = _residuals(T[:3, :3], T[:3, 3], X, uv, camera, jac=True)
    return r, J


def _pose_errors(R: Array, t: Array, X: Array, uv: Array, camera: CameraModel) -> Array:
    """Per-point reprojection error norms (N,), raw pixels, inf behind the camera."""
    r, z, _ = _residuals(R, t, X, uv, camera, jac=False)
    e = np.sqrt(np.einsum("ij,ij->i", r, r))
    e[~(z > _MIN_DEPTH_M) | ~np.isfinite(e)] = np.inf
    return e
