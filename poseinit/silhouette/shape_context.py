"""Shape contexts: log-polar point histograms, chi-square costs, optimal matching.

The shape context of point ``p_i`` of a sampled contour is the histogram of the relative
positions ``p_j - p_i`` of the other points in log-polar bins. The binning is that of
Belongie's reference implementation (``sc_compute.m``) and of OpenCV's
``ShapeContextDistanceExtractor``: distances are divided by the mean of all ``N^2``
pairwise distances of the shape (the zero diagonal included: scale invariance), the
``n_radial`` radial bin edges are spaced logarithmically from ``r_inner`` to ``r_outer``
(a normalised distance below ``r_inner`` falls in the innermost bin, one of ``r_outer``
or more in none), and the angle is split into ``n_angular`` equal bins.

Two shapes are compared through the chi-square cost between every pair of histograms.
Their **distance** is the symmetric nearest-neighbour cost: the larger of the mean over
the first shape's points of the cost to the best histogram of the second, and the same
the other way round (Belongie et al. 2002, eq. 6, which sums the two terms; OpenCV takes
their maximum, and so do we, so that the two rank views alike). The **correspondences**
come from the optimal one-to-one assignment of the costs (Hungarian method,
:func:`scipy.optimize.linear_sum_assignment`).

Angles are measured from the image's +u axis towards +v (``atan2(dv, du)``), so the
descriptors are *not* rotation invariant: the silhouette initializer rotates the measured
points by the roll hypothesis first (see :mod:`poseinit.silhouette.matching`). The same
function computes the database's descriptors, so both sides are binned identically.

References
----------
Belongie, Malik and Puzicha, "Shape Matching and Object Recognition Using Shape Contexts",
IEEE TPAMI 24(4), 2002, Sec. 3.1 (log-polar histograms, 5 x 12 bins, r from 1/8 to 2 of
the mean distance; chi-square cost, eq. 2), Sec. 3.2 (bipartite matching), eq. 6 (the
shape-context distance). OpenCV ``modules/shape`` (``SCD``, ``SCDMatcher``): the same
binning and the maximum of the two nearest-neighbour terms.
Chiodini et al., Sec. II-B (the silhouette matching uses the shape context).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from rigcore.config import check_limits, limits

__all__ = [
    "ShapeContextParams",
    "ShapeContextMatch",
    "shape_context",
    "chi2_cost",
    "match_shape_contexts",
    "shape_context_distance",
    "nearest_neighbour_distance",
    "rotate_points",
]

_EDGE_NUDGE_RAD = 1e-9


@dataclass(frozen=True)
class ShapeContextParams:
    """Binning of the shape context (Belongie et al. 2002, Sec. 3.1).

    Attributes
    ----------
    n_radial, n_angular : number of log-distance and angle bins.
    r_inner, r_outer : radial range, in units of the shape's mean pairwise distance.
    """

    # ranges declared with the fields, checked by rigcore.config.check_limits
    n_radial: int = field(default=5, metadata=limits(ge=2))
    n_angular: int = field(default=12, metadata=limits(ge=1))
    r_inner: float = field(default=0.125, metadata=limits(gt=0))
    r_outer: float = 2.0

    def __post_init__(self) -> None:
        check_limits(self)
        if not self.r_inner < self.r_outer:
            raise ValueError(f"need 0 < r_inner < r_outer, got {self.r_inner}, {self.r_outer}")

    @property
    def n_bins(self) -> int:
        return int(self.n_radial) * int(self.n_angular)


def rotate_points(points: ArrayLike, angle_rad: float, centre: ArrayLike) -> NDArray:
    """Points (N, 2) rotated by ``angle_rad`` about ``centre`` (from +u towards +v)."""
    P = np.asarray(points, dtype=float)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    R = np.array([[c, -s], [s, c]])
    ctr = np.asarray(centre, dtype=float)
    return (P - ctr) @ R.T + ctr


def shape_context(points: ArrayLike, params: ShapeContextParams | None = None,
                  counts: bool = False) -> NDArray:
    """Shape-context histograms of a sampled contour.

    Parameters
    ----------
    points : (N, 2) contour samples, pixels.
    params : binning (:class:`ShapeContextParams`, Belongie's 5 x 12 by default).
    counts : return the raw counts (uint8 for N <= 256) instead of normalised histograms.

    Returns
    -------
    (N, n_radial * n_angular) histograms, bin ``r * n_angular + a``; normalised rows
    (float32, summing to 1 over the points that fall in range) unless ``counts``.
    """
    p = params or ShapeContextParams()
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {P.shape}")
    n = len(P)
    if n < 2:
        raise ValueError(f"a shape context needs at least 2 points, got {n}")
    if not np.all(np.isfinite(P)):
        raise ValueError("points must be finite")
    d = P[None, :, :] - P[:, None, :]  # d[i, j] = p_j - p_i
    r2 = d[..., 0] ** 2 + d[..., 1] ** 2
    mean = float(np.sqrt(r2).sum()) / (n * n)  # over all N^2 pairs, as sc_compute.m
    if mean <= 0:
        raise ValueError("all points coincide: no shape")
    # radial bin = how many edges the normalised distance reaches (squared: no sqrt, no log)
    edges = mean * np.geomspace(p.r_inner, p.r_outer, int(p.n_radial))
    rb = np.searchsorted(edges ** 2, r2, side="right")
    # a pixel contour has many pairs exactly on a bin edge (0 or 90 deg): the nudge puts
    # them in the upper bin whatever the rounding of atan2 (as OpenCV's FLT_EPSILON does)
    th = (np.arctan2(d[..., 1], d[..., 0]) + _EDGE_NUDGE_RAD) % (2 * np.pi)
    ab = np.minimum((th * (p.n_angular / (2 * np.pi))).astype(np.int64), p.n_angular - 1)
    ok = rb < p.n_radial
    np.fill_diagonal(ok, False)
    rows = np.broadcast_to(np.arange(n)[:, None], (n, n))[ok]
    flat = rows * p.n_bins + rb[ok] * p.n_angular + ab[ok]
    h = np.bincount(flat, minlength=n * p.n_bins).reshape(n, p.n_bins)
    if counts:
        return h.astype(np.uint8 if n <= 256 else np.int32)
    tot = h.sum(axis=1, keepdims=True)
    return (h / np.maximum(tot, 1)).astype(np.float32)


def chi2_cost(h1: ArrayLike, h2: ArrayLike) -> NDArray[np.float32]:
    """Chi-square costs (N, M) between normalised histograms h1 (N, B) and h2 (M, B).

    ``C_ij = 1/2 sum_k (h1_ik - h2_jk)^2 / (h1_ik + h2_jk)`` (0/0 = 0), in [0, 1] for
    normalised rows. Computed as ``1/2 (sum_k h1_ik + sum_k h2_jk) - 2 sum_k h1 h2 / (h1 + h2)``
    where the last sum runs over the bins that both histograms fill: shape contexts are
    sparse (about a quarter of the 60 bins of a 100-point contour are filled), so the
    pairs of filled bins are enumerated bin by bin instead of forming the dense (N, M, B)
    arrays (three times faster for 100 x 100 histograms).

    References
    ----------
    Belongie et al. 2002, eq. (2).
    """
    a = np.asarray(h1, dtype=np.float32)
    b = np.asarray(h2, dtype=np.float32)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"histograms must be (N, B) and (M, B), got {a.shape}, {b.shape}")
    N, B = a.shape
    M = b.shape[0]
    ka, ia = np.nonzero(a.T)  # filled bins, bin-major
    kb, ib = np.nonzero(b.T)
    va, vb = a[ia, ka], b[ib, kb]
    nb = np.bincount(kb, minlength=B)
    first_b = np.cumsum(nb) - nb  # where each bin's entries of b start
    reps = nb[ka]  # each filled bin of a meets every filled bin of b in that bin
    pa = np.repeat(np.arange(len(ka)), reps)
    within = np.arange(len(pa)) - np.repeat(np.cumsum(reps) - reps, reps)
    pb = first_b[ka[pa]] + within
    x, y = va[pa], vb[pb]
    q = np.bincount(ia[pa] * M + ib[pb], weights=x * y / (x + y),
                    minlength=N * M).reshape(N, M)
    sa = a.sum(axis=1, dtype=np.float64)[:, None]
    sb = b.sum(axis=1, dtype=np.float64)[None, :]
    return np.maximum(0.5 * (sa + sb) - 2.0 * q, 0.0).astype(np.float32)


def nearest_neighbour_distance(cost: ArrayLike) -> float:
    """The shape-context distance of a cost matrix (N, M): the larger of the mean row
    minimum and the mean column minimum (Belongie et al. 2002, eq. 6, with OpenCV's maximum
    of the two terms in place of their sum)."""
    C = np.asarray(cost)
    if C.ndim != 2 or 0 in C.shape:
        raise ValueError(f"cost must be a non-empty (N, M) matrix, got shape {C.shape}")
    return float(max(C.min(axis=1).mean(), C.min(axis=0).mean()))


@dataclass(frozen=True)
class ShapeContextMatch:
    """Two sampled shapes compared: their distance and their optimal assignment.

    Attributes
    ----------
    rows, cols : (K,) assigned indices into the first and second shape's points.
    costs : (K,) chi-square cost of each assigned pair.
    distance : the shape-context distance (:func:`nearest_neighbour_distance`), in [0, 1].
    assignment_cost : mean cost of the assigned pairs, in [0, 1].
    """

    rows: NDArray[np.intp]
    cols: NDArray[np.intp]
    costs: NDArray[np.float32]
    distance: float
    assignment_cost: float


def match_shape_contexts(h1: ArrayLike, h2: ArrayLike,
                         cost: NDArray | None = None) -> ShapeContextMatch:
    """Distance and optimal one-to-one matching of two sets of shape contexts.

    ``cost`` may pass a precomputed :func:`chi2_cost` matrix. With unequal sizes the
    smaller set is fully assigned.

    References
    ----------
    Belongie et al. 2002, Sec. 3.2 and eq. 6; Kuhn 1955 / Jonker and Volgenant 1987 (the
    solver in :func:`scipy.optimize.linear_sum_assignment`).
    """
    C = chi2_cost(h1, h2) if cost is None else np.asarray(cost)
    r, c = linear_sum_assignment(C)
    costs = C[r, c].astype(np.float32)
    return ShapeContextMatch(rows=r.astype(np.intp), cols=c.astype(np.intp), costs=costs,
                             distance=nearest_neighbour_distance(C),
                             assignment_cost=float(costs.mean()))


def shape_context_distance(points_a: ArrayLike, points_b: ArrayLike,
                           params: ShapeContextParams | None = None) -> float:
    """Shape-context distance between two sampled contours (N, 2) and (M, 2), pixels
    (:func:`nearest_neighbour_distance` of their chi-square costs)."""
    return nearest_neighbour_distance(chi2_cost(shape_context(points_a, params),
                                                shape_context(points_b, params)))
