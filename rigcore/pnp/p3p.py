"""The minimal solver of :mod:`rigcore.pnp`: Lambda Twist P3P, vectorised over many problems.

References
----------
Persson and Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective Three Point (P3P)
Solver", ECCV 2018; PoseLib ``solvers/p3p``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_C1, _C2 = [1, 2, 0], [2, 0, 1]


def _cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis (twice as fast as ``np.cross`` on small stacks)."""
    return a[..., _C1] * b[..., _C2] - a[..., _C2] * b[..., _C1]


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
    RtR = np.swapaxes(R, -1, -2) @ R
    orth = np.abs(RtR - np.eye(3)).max(axis=(-2, -1)) < 1e-6
    # one Newton-Schulz step towards the nearest rotation, R (3 I - R^T R) / 2: a poorly
    # conditioned triangle leaves R orthonormal only to about 1e-8, the step squares that
    # (the Newton-Schulz iteration for the polar factor: Higham, Functions of Matrices,
    # SIAM 2008, ch. 8)
    R = R @ (1.5 * np.eye(3) - 0.5 * RtR)
    t = p1 - np.einsum("mkij,mj->mki", R, X[:, 0])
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
