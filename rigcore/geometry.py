"""Rigid transforms, frames, pose interpolation and the paper's error metrics.

Conventions (see ``docs/architecture.md``):

* ``T_a_b`` is a 4x4 homogeneous matrix (float64) that maps points expressed in
  frame ``b`` into frame ``a``: ``p_a = T_a_b @ p_b``; compose ``T_a_c = T_a_b @ T_b_c``.
* Translations are in metres, angles in radians.
* Quaternions cross boundaries in **(x, y, z, w)** order (scipy's and NatNet's).

References
----------
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for
Relative Navigation Between Non-Cooperative Satellites", Sec. IV (metrics, eqs. 2-3).
Kisantal et al., "Satellite Pose Estimation Challenge", 2020 (SPEED score).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

Array = NDArray[np.float64]


def _check_T(T: ArrayLike, name: str = "T") -> Array:
    T = np.asarray(T, dtype=float)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains non-finite values")
    return T


def check_rigid(T: ArrayLike, name: str = "T", tol: float = 1e-6) -> Array:
    """``T`` as a float (4, 4) array if it is a finite rigid transform, else ValueError.

    Rigid: the rotation block is orthonormal (``max |R^T R - I| <= tol``) with determinant
    +1 (within ``tol``: no reflection) and the last row is ``(0, 0, 0, 1)``. The message
    names ``name`` and says which condition fails; callers that know where the matrix came
    from re-raise it with that context.
    """
    M = np.asarray(T, dtype=float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"{name} must be a finite 4x4 transform, got shape {M.shape}"
                         + ("" if M.shape != (4, 4) else " with non-finite values"))
    R = M[:3, :3]
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    if dev > tol:
        raise ValueError(f"{name} is not a rigid transform: its rotation block is not "
                         f"orthonormal (max |R^T R - I| = {dev:.3g})")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        raise ValueError(f"{name} is not a rigid transform: its rotation block has "
                         f"determinant {det:.6g} (a reflection), not +1")
    if np.abs(M[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-12:
        raise ValueError(f"{name} is not a rigid transform: its last row is {M[3].tolist()}, "
                         "not [0, 0, 0, 1]")
    return M


def make_transform(R: ArrayLike | None = None, t: ArrayLike | None = None) -> Array:
    """Build a 4x4 ``T_a_b`` from a 3x3 rotation ``R`` and a translation ``t`` (metres)."""
    T = np.eye(4)
    if R is not None:
        R = np.asarray(R, dtype=float)
        if R.shape != (3, 3):
            raise ValueError(f"R must be 3x3, got {R.shape}")
        T[:3, :3] = R
    if t is not None:
        t = np.asarray(t, dtype=float).reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"t must have 3 elements, got {t.shape}")
        T[:3, 3] = t
    return T


def invert(T: ArrayLike) -> Array:
    """Inverse of a rigid transform (or a stack of them): ``T_b_a`` from ``T_a_b``."""
    T = _check_T(T)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    Ti[..., 3, 3] = 1.0
    return Ti


def compose(*Ts: ArrayLike) -> Array:
    """Compose transforms left to right: ``compose(T_a_b, T_b_c) == T_a_c``."""
    if not Ts:
        return np.eye(4)
    out = _check_T(Ts[0])
    for T in Ts[1:]:
        out = out @ _check_T(T)
    return out


def transform_points(T_a_b: ArrayLike, points_b: ArrayLike) -> Array:
    """Map points (N, 3) or (3,) expressed in frame b into frame a."""
    T = _check_T(T_a_b, "T_a_b")
    P = np.asarray(points_b, dtype=float)
    single = P.ndim == 1
    P = np.atleast_2d(P)
    if P.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {P.shape}")
    out = P @ T[:3, :3].T + T[:3, 3]
    return out[0] if single else out


def from_quat_xyzw(q_xyzw: ArrayLike, t: ArrayLike | None = None) -> Array:
    """4x4 transform from a quaternion in (x, y, z, w) order and a translation (metres)."""
    q = np.asarray(q_xyzw, dtype=float)
    if q.shape[-1] != 4 or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion must be 4 finite values (x, y, z, w), got {q!r}")
    n = np.linalg.norm(q, axis=-1)
    if np.any(n < 1e-9):
        raise ValueError("quaternion has zero norm")
    R = Rotation.from_quat(q).as_matrix()
    if q.ndim == 1:
        return make_transform(R, t if t is not None else np.zeros(3))
    T = np.tile(np.eye(4), q.shape[:-1] + (1, 1))
    T[..., :3, :3] = R
    if t is not None:
        T[..., :3, 3] = np.asarray(t, dtype=float)
    return T


def to_quat_xyzw(T: ArrayLike) -> tuple[Array, Array]:
    """Translation (metres) and unit quaternion (x, y, z, w, with w >= 0) of a transform."""
    T = _check_T(T)
    q = Rotation.from_matrix(T[..., :3, :3]).as_quat()
    q = np.where(q[..., 3:4] < 0, -q, q)
    return T[..., :3, 3].copy(), q


def skew(a: ArrayLike) -> Array:
    """Skew matrices (..., 3, 3) of vectors (..., 3): ``skew(a) @ b == cross(a, b)``."""
    a = np.asarray(a, dtype=float)
    S = np.zeros(a.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -a[..., 2], a[..., 1]
    S[..., 1, 0], S[..., 1, 2] = a[..., 2], -a[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -a[..., 1], a[..., 0]
    return S


def so3_exp(omega: ArrayLike) -> Array:
    """Rotation matrices ``exp([omega]x)`` of rotation vectors (..., 3), radians (Rodrigues).

    ``(3,)`` gives ``(3, 3)``, ``(N, 3)`` gives ``(N, 3, 3)``. Exact to machine precision also
    for tiny angles (Taylor terms below 1e-4 rad), which matters inside Levenberg-Marquardt,
    where steps are small. A single vector takes a scalar path (a few microseconds: it runs
    in every LM step of the resection).
    """
    w = np.asarray(omega, dtype=float)
    if w.shape[-1:] != (3,):
        raise ValueError(f"omega must have shape (..., 3), got {w.shape}")
    if w.shape == (3,):
        wx, wy, wz = float(w[0]), float(w[1]), float(w[2])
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
    th2 = np.einsum("...i,...i->...", w, w)[..., None, None]
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    K = skew(w)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: ArrayLike) -> Array:
    """Rotation vectors (..., 3), radians, of rotation matrices (..., 3, 3): the inverse of
    :func:`so3_exp` (angle in [0, pi]; robust near pi)."""
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {R.shape}")
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def from_rotvec(rotvec: ArrayLike, t: ArrayLike | None = None) -> Array:
    """4x4 transform from an axis-angle vector (radians) and a translation (metres).

    scipy's conversion, as before :func:`so3_exp` existed: the simulated worlds draw their
    perturbations through here, and keep the same bits with it.
    """
    R = Rotation.from_rotvec(np.asarray(rotvec, dtype=float).reshape(3)).as_matrix()
    return make_transform(R, t if t is not None else np.zeros(3))


def to_rotvec(T: ArrayLike) -> tuple[Array, Array]:
    """Axis-angle vector (radians) and translation (metres) of a transform."""
    T = _check_T(T)
    return so3_log(T[:3, :3]), T[:3, 3].copy()


def _axis_rotation(axis: int, angle_rad: float) -> Array:
    """``Rotation.from_euler("xyz"[axis], angle_rad).as_matrix()`` as a 4x4 transform, bit for bit.

    The same numbers as scipy's (its unit quaternion, ``sin(a/2)`` on the axis and
    ``cos(a/2)``, through its quaternion-to-matrix formula, term by term, signed zeros
    included; tests/rigcore/test_geometry.py holds the two equal bitwise) without the
    tens of microseconds of its array machinery: the simulated world turns the stage
    through here for every mocap datagram and every camera exposure.
    """
    a = float(angle_rad)
    if not math.isfinite(a):
        return make_transform(Rotation.from_euler("xyz"[axis], a).as_matrix())
    h = 0.5 * a
    q = [0.0, 0.0, 0.0]
    q[axis] = math.sin(h)
    x, y, z = q
    w = math.cos(h)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    T = np.eye(4)
    T[:3, :3] = [[x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
                 [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
                 [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2]]
    return T


def rot_x(angle_rad: float) -> Array:
    """Rotation about x as a 4x4 transform."""
    return _axis_rotation(0, angle_rad)


def rot_y(angle_rad: float) -> Array:
    """Rotation about y as a 4x4 transform."""
    return _axis_rotation(1, angle_rad)


def rot_z(angle_rad: float) -> Array:
    """Rotation about z as a 4x4 transform."""
    return _axis_rotation(2, angle_rad)


def translation(t: ArrayLike) -> Array:
    """Pure translation (metres) as a 4x4 transform."""
    return make_transform(None, t)


def look_at(eye_w: ArrayLike, target_w: ArrayLike, up_w: ArrayLike = (0.0, 0.0, 1.0)) -> Array:
    """``T_cam_world`` of an optical frame (x right, y down, z forward) at ``eye_w`` looking at ``target_w``.

    ``up_w`` is the world direction that should appear upwards in the image
    (towards negative image v).
    """
    eye = np.asarray(eye_w, dtype=float)
    z = np.asarray(target_w, dtype=float) - eye
    nz = np.linalg.norm(z)
    if nz < 1e-12:
        raise ValueError("eye and target coincide")
    z /= nz
    up = np.asarray(up_w, dtype=float)
    # y (image down) is -up projected, and x = y cross z = z cross up
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        # Looking along the up direction: any perpendicular will do.
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.column_stack([x, y, z])
    return invert(make_transform(R_world_cam, eye))



def cone_rays(axes: ArrayLike, half_angle_rad: ArrayLike, n: int) -> Array:
    """Unit rays (N, n, 3) on the cones of half-angle ``half_angle_rad`` (scalar or (N,))
    around the unit ``axes`` (N, 3), ``n`` evenly spaced in azimuth.

    The image of a sphere is bounded by its tangent cone from the camera centre
    (:func:`sphere_rim`); projecting the cone's rays through the lens model gives the
    sphere's outline in distorted pixels (the simulated camera's marker boxes, the marker
    detector's projection correction, the synthetic calibration's truth radii).
    """
    c = np.asarray(axes, dtype=float).reshape(-1, 3)
    alpha = np.broadcast_to(np.asarray(half_angle_rad, dtype=float), (len(c),))
    ref = np.where(np.abs(c[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    a = np.cross(c, ref)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(c, a)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ca, sa = np.cos(alpha)[:, None, None], np.sin(alpha)[:, None, None]
    return ca * c[:, None, :] + sa * (np.cos(phi)[None, :, None] * a[:, None, :]
                                      + np.sin(phi)[None, :, None] * b[:, None, :])


def sphere_rim(centre: ArrayLike, radius: float, n: int = 32) -> Array | None:
    """Unit rays (n, 3) of the tangent cone from the origin (the camera centre) to the
    sphere of ``radius`` at ``centre`` (same frame and unit); None when the origin is
    inside the sphere."""
    C = np.asarray(centre, dtype=float).reshape(3)
    D = float(np.linalg.norm(C))
    if D <= radius:
        return None
    return cone_rays(C / D, math.asin(radius / D), n)[0]


# --------------------------------------------------------------------------- metrics


def position_error(t_est: ArrayLike, t_true: ArrayLike) -> Array | float:
    """Absolute trajectory error: L2 norm of the position difference (same unit as inputs).

    Reference: Chiodini et al., Sec. IV, eq. (2).
    """
    d = np.asarray(t_est, dtype=float) - np.asarray(t_true, dtype=float)
    e = np.linalg.norm(d, axis=-1)
    return float(e) if e.ndim == 0 else e


def rotation_error_rad(R_est: ArrayLike, R_true: ArrayLike) -> Array | float:
    """Rotation error arccos((tr(R^T R*) - 1) / 2) in radians, in [0, pi].

    Computed as ``2 asin(||R - R*||_F / sqrt(8))``, which equals the arccos form
    but keeps full precision near 0 (where arccos loses half the digits) and
    never leaves the domain for slightly non-orthonormal inputs. Accepts 3x3 or
    4x4 (rotation taken from the upper-left block) or stacks of either.

    Reference: Chiodini et al., Sec. IV, eq. (3).
    """
    A = np.asarray(R_est, dtype=float)[..., :3, :3]
    B = np.asarray(R_true, dtype=float)[..., :3, :3]
    fro = np.linalg.norm(A - B, axis=(-2, -1))
    e = 2.0 * np.arcsin(np.clip(fro / np.sqrt(8.0), 0.0, 1.0))
    return float(e) if e.ndim == 0 else e


def speed_score(T_est: ArrayLike, T_true: ArrayLike) -> float:
    """SPEED score of one pose: |t - t*| / |t*| + 2 arccos |<q, q*>| (dimensionless + radians).

    Reference: Kisantal et al., "Satellite Pose Estimation Challenge", 2020, eq. (1)-(3).
    """
    t_e, q_e = to_quat_xyzw(T_est)
    t_t, q_t = to_quat_xyzw(T_true)
    nt = np.linalg.norm(t_t)
    if nt < 1e-12:
        raise ValueError("true translation is zero: the SPEED score is undefined")
    dot = abs(float(np.dot(q_e, q_t)))
    return float(np.linalg.norm(t_e - t_t) / nt + 2.0 * np.arccos(min(1.0, dot)))


# --------------------------------------------------------------------------- interpolation


def interpolate_poses(
    times_s: ArrayLike,
    T_stack: ArrayLike,
    query_s: ArrayLike,
    max_extrapolation_s: float = 0.0,
    max_gap_s: float = np.inf,
) -> tuple[Array, NDArray[np.bool_]]:
    """Poses at query times by SLERP (rotation) and linear interpolation (translation).

    Parameters
    ----------
    times_s : (N,) strictly increasing sample times (seconds).
    T_stack : (N, 4, 4) sampled transforms.
    query_s : (M,) or scalar query times (seconds).
    max_extrapolation_s : how far before the first / after the last sample a
        query may lie; the nearest end pose is held there. Beyond it, invalid.
    max_gap_s : a query between two samples further apart than this is invalid
        (no interpolation across a tracking gap).

    Returns
    -------
    T_query : (M, 4, 4) poses (identity where invalid).
    valid : (M,) boolean mask.
    """
    t = np.asarray(times_s, dtype=float).reshape(-1)
    T = _check_T(T_stack, "T_stack").reshape(-1, 4, 4)
    q = np.atleast_1d(np.asarray(query_s, dtype=float))
    if len(t) != len(T):
        raise ValueError(f"{len(t)} times for {len(T)} poses")
    if max_extrapolation_s < 0 or max_gap_s <= 0:
        raise ValueError("max_extrapolation_s must be >= 0 and max_gap_s > 0")
    out = np.tile(np.eye(4), (len(q), 1, 1))
    valid = np.zeros(len(q), dtype=bool)
    if len(t) == 0:
        return out, valid
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("sample times must be strictly increasing")
    if len(t) == 1:
        ok = np.abs(q - t[0]) <= max_extrapolation_s
        out[ok] = T[0]
        return out, ok
    before = q < t[0]
    after = q > t[-1]
    inside = ~before & ~after & np.isfinite(q)
    out[before & (t[0] - q <= max_extrapolation_s)] = T[0]
    valid |= before & (t[0] - q <= max_extrapolation_s)
    out[after & (q - t[-1] <= max_extrapolation_s)] = T[-1]
    valid |= after & (q - t[-1] <= max_extrapolation_s)
    if np.any(inside):
        qi = q[inside]
        k = np.clip(np.searchsorted(t, qi, side="right") - 1, 0, len(t) - 2)
        gap_ok = (t[k + 1] - t[k]) <= max_gap_s
        # exact hits on a sample are always valid, whatever the gap
        gap_ok |= (qi == t[k]) | (qi == t[k + 1])
        slerp = Slerp(t, Rotation.from_matrix(T[:, :3, :3]))
        R = slerp(qi).as_matrix()
        a = ((qi - t[k]) / (t[k + 1] - t[k]))[:, None]
        p = (1 - a) * T[k, :3, 3] + a * T[k + 1, :3, 3]
        Ti = np.tile(np.eye(4), (len(qi), 1, 1))
        Ti[:, :3, :3] = R
        Ti[:, :3, 3] = p
        idx = np.flatnonzero(inside)
        out[idx[gap_ok]] = Ti[gap_ok]
        valid[idx[gap_ok]] = True
    return out, valid


def interpolate_scalar(
    times_s: ArrayLike,
    values: ArrayLike,
    query_s: ArrayLike,
    max_extrapolation_s: float = 0.0,
) -> tuple[Array, NDArray[np.bool_]]:
    """Linear interpolation of a scalar series with the same extrapolation bound as poses."""
    t = np.asarray(times_s, dtype=float).reshape(-1)
    v = np.asarray(values, dtype=float).reshape(-1)
    q = np.atleast_1d(np.asarray(query_s, dtype=float))
    if len(t) == 0:
        return np.full(len(q), np.nan), np.zeros(len(q), dtype=bool)
    valid = (q >= t[0] - max_extrapolation_s) & (q <= t[-1] + max_extrapolation_s)
    out = np.interp(q, t, v)
    out[~valid] = np.nan
    return out, valid


def mean_rotation(Rs: Sequence[ArrayLike]) -> Array:
    """Chordal L2 mean of rotation matrices (3x3 or 4x4 upper-left), as a 3x3 matrix."""
    M = np.asarray(Rs, dtype=float)[..., :3, :3]
    return Rotation.from_matrix(M).mean().as_matrix()


@dataclass(frozen=True)
class PoseMean:
    """The robust mean of pose samples and their spread (:func:`robust_mean_pose`).

    Attributes
    ----------
    T : (4, 4) the mean pose (e.g. ``T_world_body`` of a static body).
    n_samples, n_used : samples given, samples kept (the others were far from the median).
    n_effective : ``n_used`` corrected for the samples' serial correlation (lag-1
        autocorrelation ``rho``: ``n (1 - rho) / (1 + rho)``, at most ``n_used``).
    position_std_m, rotation_std_rad : (3,) spread of the kept samples per world axis (1
        sigma): positions, and rotation vectors of ``R_k R_mean^T`` (left, world axes).
    position_sem_m, rotation_sem_rad : standard error of the mean per axis (RMS over the
        three axes of ``std / sqrt(n_effective)``): what the jitter leaves in the mean.
    kept : (n_samples,) which samples the mean is of.
    """

    T: Array
    n_samples: int
    n_used: int
    n_effective: float
    position_std_m: Array
    rotation_std_rad: Array
    position_sem_m: float
    rotation_sem_rad: float
    kept: NDArray[np.bool_] | None = None


def robust_mean_pose(T_samples: ArrayLike, reject: float = 3.0, iterations: int = 3, *,
                     max_position_m: float | None = None, max_rotation_rad: float | None = None
                     ) -> PoseMean:
    """Robust mean of pose samples (K, 4, 4): SO(3) mean, spread, standard error, kept mask.

    Start from the chordal mean rotation and the median position. Samples are then dropped
    by one of two rules:

    * relative (the default; a body held still): those whose rotation or position deviation
      is more than ``reject`` times the median deviation (for Gaussian jitter about 4.6 sigma
      of a 3-axis norm: a mislabelled marker, a tracking glitch), with at least 5 samples;
      if fewer than ``max(3, K // 2)`` would stay the spread is degenerate and all are kept;
    * absolute (``max_position_m`` and ``max_rotation_rad`` given; e.g. the per-image
      ``T_support_cam`` of a calibration, where a wrong image is off by centimetres): those
      further than the limits from the start, then, once more, from the mean of those kept.
      None may be kept (``n_used`` 0; ``T`` is then the centre they were tested against:
      the start, or the first pass's mean when the second keeps none).

    Then the Karcher (geodesic) mean of the kept rotations, found by ``iterations``
    Gauss-Newton steps ``R <- exp(mean_k log(R_k R^T)) R``, and the mean of the kept
    positions. The spread of the kept samples about the mean and their serial correlation
    give the standard error of the mean (:class:`PoseMean`).

    Raises
    ------
    ValueError : no samples, samples that are not finite (4, 4) transforms, or only one of
        the two absolute limits.

    References
    ----------
    Hartley, Trumpf, Dai and Li, "Rotation averaging", IJCV 103, 2013 (Sec. 5, the
    geodesic L2 mean); Bartlett, 1946 (effective sample size of a correlated series).
    """
    T = np.asarray(T_samples, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0 or not np.all(np.isfinite(T)):
        raise ValueError(f"T_samples must be (K >= 1, 4, 4) finite transforms, got {T.shape}")
    if (max_position_m is None) != (max_rotation_rad is None):
        raise ValueError("give both max_position_m and max_rotation_rad, or neither")
    R, t = T[:, :3, :3], T[:, :3, 3]
    R_m = mean_rotation(R)
    t_m = np.median(t, axis=0)
    keep = np.ones(len(T), dtype=bool)
    if max_position_m is not None:
        for _ in range(2):
            dr = np.linalg.norm(so3_log(R @ R_m.T), axis=1)
            dt = np.linalg.norm(t - t_m, axis=1)
            keep = (dt <= max_position_m) & (dr <= max_rotation_rad)
            if not keep.any():
                return PoseMean(make_transform(R_m, t_m), len(T), 0, 0.0, np.full(3, np.nan),
                                np.full(3, np.nan), float("nan"), float("nan"), keep)
            R_m, t_m = mean_rotation(R[keep]), t[keep].mean(axis=0)
    elif len(T) >= 5:
        dr = np.linalg.norm(so3_log(R @ R_m.T), axis=1)
        dt = np.linalg.norm(t - t_m, axis=1)
        lim_r = reject * max(float(np.median(dr)), 1e-12)
        lim_t = reject * max(float(np.median(dt)), 1e-12)
        keep = (dr <= lim_r) & (dt <= lim_t)
        if keep.sum() < max(3, len(T) // 2):  # a degenerate spread: keep everything
            keep[:] = True
    Rk, tk = R[keep], t[keep]
    for _ in range(iterations):
        R_m = so3_exp(so3_log(Rk @ R_m.T).mean(axis=0)) @ R_m
    t_m = tk.mean(axis=0)
    n = int(keep.sum())
    dev = np.column_stack([tk - t_m, so3_log(Rk @ R_m.T)])  # (n, 6), in time order
    if n >= 2:
        std = dev.std(axis=0, ddof=1)
    else:
        std = np.zeros(6)
    n_eff = float(n)
    if n >= 8:
        z = dev - dev.mean(axis=0)
        den = np.sum(z * z, axis=0)
        ok = den > 0
        if ok.any():
            rho = float(np.mean(np.sum(z[1:] * z[:-1], axis=0)[ok] / den[ok]))
            if rho > 0:
                n_eff = max(1.0, n * (1.0 - rho) / (1.0 + rho))
    sem = std / math.sqrt(n_eff)
    return PoseMean(make_transform(R_m, t_m), len(T), n, n_eff, std[:3], std[3:],
                    float(np.sqrt(np.mean(sem[:3] ** 2))), float(np.sqrt(np.mean(sem[3:] ** 2))),
                    keep)
