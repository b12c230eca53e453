"""Perceptual grouping of image segments (the six kinds of :mod:`poseinit.svd.groups`).

The tests, on undistorted image segments, with every length in pixels at the reference
ROI extent times ``scale`` (see :class:`GroupingOptions` for the parameter names):

* **parallel** (segments a, b): the angle between them is at most ``parallel_angle_deg``
  (3D parallel edges converge a little in perspective); the distance of the shorter one's
  midpoint from the longer one's line is between ``parallel_min_separation_px`` (closer
  ones are the two sides of one thin part, or a rail and its inset panel) and
  ``parallel_max_separation_px``; projected on the longer one, the shorter one overlaps
  it by at least ``parallel_min_overlap`` of its length; the length ratio is at least
  ``parallel_min_length_ratio``.
* **proximate** (segments a, b, at ends i of a and j of b): the angle between them is at
  least ``proximity_min_angle_deg``; their lines intersect in a *corner* that lies within
  ``proximity_px`` of end i of a and of end j of b (a segment may stop a little short of
  its corner or run a little past it). The corner, not the end points, is the group's
  point: it is where the model vertex projects.
* **polygonal triad**: segments a-b-c, a proximate to b at one end of b and c proximate to
  b at the other end (the two corners at least ``chain_min_fraction`` of b's length
  apart), a != c.
* **polygonal tetrad**: a closed chain a-b-c-d-a of four proximate joints, each segment
  joined at both its ends, whose four corners form a convex quadrilateral of area at least
  ``tetrad_min_area_px2``.
* **parallel triad**: three segments pairwise parallel; the middle one is the one between
  the others (perpendicular offsets).
* **parallel pair**: two parallel segments.
* **proximity pair**: two proximate segments.
* **antenna**: a segment of length in ``[antenna_min_length_px, antenna_max_length_px]``
  with a free tip (no other segment within ``antenna_clear_px`` of it) and no parallel
  segment (as above, but from ``antenna_min_separation_px`` on) overlapping it by more than
  ``antenna_max_parallel_overlap`` of its length: a thin appendage stands alone, a body
  edge has the opposite edge of its face beside it. Its root is the end nearer to the
  centroid of the other segments (the body).

Groups of each kind are ranked by their total segment length and at most
``max_groups_per_kind`` are kept (time bound).

References
----------
Sharma, Ventura and D'Amico 2018, Sec. III-C (perceptual grouping: "a few geometric
constraints regarding orientation, distance, and length"); Chiodini et al., Sec. II-A.
The exact thresholds of the original are not published in the reference text; these
tests and their defaults are this implementation's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from poseinit.svd.groups import KINDS, Group
from poseinit.svd.segments import Segments, line_intersection
from rigcore.config import check_limits, limits

Array = NDArray[np.float64]


@dataclass(frozen=True)
class GroupingOptions:
    """Thresholds of the perceptual grouping (pixels at the reference extent; see module)."""

    # ranges declared with the fields, checked by rigcore.config.check_limits
    parallel_angle_deg: float = field(default=7.0, metadata=limits(ge=0, unit="deg"))
    parallel_min_separation_px: float = field(default=14.0, metadata=limits(ge=0, unit="px"))
    parallel_max_separation_px: float = field(default=260.0, metadata=limits(ge=0, unit="px"))
    parallel_min_overlap: float = field(default=0.4, metadata=limits(ge=0))
    parallel_min_length_ratio: float = field(default=0.25, metadata=limits(ge=0))
    proximity_px: float = field(default=12.0, metadata=limits(ge=0, unit="px"))
    proximity_min_angle_deg: float = field(default=25.0, metadata=limits(ge=0, unit="deg"))
    chain_min_fraction: float = field(default=0.5, metadata=limits(ge=0))
    tetrad_min_area_px2: float = field(default=600.0, metadata=limits(ge=0, unit="px^2"))
    antenna_min_length_px: float = field(default=35.0, metadata=limits(ge=0, unit="px"))
    antenna_max_length_px: float = field(default=260.0, metadata=limits(ge=0, unit="px"))
    antenna_clear_px: float = field(default=8.0, metadata=limits(ge=0, unit="px"))
    antenna_min_separation_px: float = field(default=6.0, metadata=limits(ge=0, unit="px"))
    antenna_max_parallel_overlap: float = field(default=0.35, metadata=limits(ge=0))
    max_groups_per_kind: int = field(default=60, metadata=limits(ge=1))

    def __post_init__(self) -> None:
        check_limits(self)
        if self.parallel_min_separation_px >= self.parallel_max_separation_px:
            raise ValueError("parallel_min_separation_px must be < parallel_max_separation_px")
        if self.antenna_min_length_px >= self.antenna_max_length_px:
            raise ValueError("antenna_min_length_px must be < antenna_max_length_px")


@dataclass
class GroupingResult:
    """Image groups by kind (each list strongest first) and the relations they came from.

    Attributes
    ----------
    groups : kind -> list of :class:`~poseinit.svd.groups.Group` (2D points, pixels).
    parallel : (N, N) bool, the parallel relation.
    corner : (N, 2, N, 2, 2) float, corner of segment i's end k with segment j's end l
        (NaN where not proximate).
    """

    groups: dict[str, list[Group]]
    parallel: NDArray[np.bool_]
    corner: Array

    def count(self) -> dict[str, int]:
        return {k: len(v) for k, v in self.groups.items()}


def _overlap_fraction(ends: Array, d_ref: Array, a_ref: Array, L_ref: Array, Lj: Array) -> Array:
    """Fraction of segment j's length (rows: i) overlapping i when projected on i's line."""
    s0 = np.einsum("ijk,ik->ij", ends[None, :, 0, :] - a_ref[:, None], d_ref)
    s1 = np.einsum("ijk,ik->ij", ends[None, :, 1, :] - a_ref[:, None], d_ref)
    lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
    ov = np.minimum(hi, L_ref[:, None]) - np.maximum(lo, 0.0)
    return np.clip(ov, 0.0, None) / np.maximum(Lj[None, :], 1e-9)


def parallel_relation(segs: Segments, angle_deg: float, min_sep: float, max_sep: float,
                      min_overlap: float, min_ratio: float) -> tuple[NDArray[np.bool_], Array]:
    """The parallel test of the module docstring for all pairs: (N, N) bool and (N, N)
    overlap fraction of the shorter on the longer."""
    n = len(segs)
    if n == 0:
        return np.zeros((0, 0), bool), np.zeros((0, 0))
    E, L, d = segs.ends, segs.lengths, segs.directions
    a = E[:, 0]
    ang_ok = np.abs(d @ d.T) >= np.cos(np.radians(angle_deg))
    mid = segs.midpoints
    w = mid[None, :, :] - a[:, None, :]
    sep = np.abs(w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0])  # j's mid from i's line
    ov = _overlap_fraction(E, d, a, L, L)  # j on i
    longer = L[:, None] >= L[None, :]
    sep_s = np.where(longer, sep, sep.T)
    ov_s = np.where(longer, ov, ov.T)
    ratio = np.minimum(L[:, None], L[None, :]) / np.maximum(np.maximum(L[:, None], L[None, :]), 1e-9)
    rel = ang_ok & (sep_s >= min_sep) & (sep_s <= max_sep) & (ov_s >= min_overlap) & (ratio >= min_ratio)
    np.fill_diagonal(rel, False)
    return rel, ov_s


def corner_relation(segs: Segments, proximity_px: float, min_angle_deg: float) -> Array:
    """(N, 2, N, 2, 2) corners of proximate segment ends (NaN elsewhere); see the module."""
    n = len(segs)
    out = np.full((n, 2, n, 2, 2), np.nan)
    if n < 2:
        return out
    E, d = segs.ends, segs.directions
    P, ok = line_intersection(E[:, None, 0], d[:, None], E[None, :, 0], d[None, :])  # (N, N, 2)
    ang_ok = np.abs(d @ d.T) <= np.cos(np.radians(min_angle_deg))
    ok &= ang_ok
    np.fill_diagonal(ok, False)
    # distances of the corner to each end of i and of j
    di = np.linalg.norm(P[:, :, None, :] - E[:, None, :, :], axis=-1)  # (N, N, 2): end k of i
    dj = np.linalg.norm(P[:, :, None, :] - E[None, :, :, :], axis=-1)  # (N, N, 2): end l of j
    for k in range(2):
        for m in range(2):
            sel = ok & (di[:, :, k] <= proximity_px) & (dj[:, :, m] <= proximity_px)
            out[:, k, :, m][sel] = P[sel]
    return out


def _polygon_convex_area(C: Array) -> float:
    """Area of the quadrilateral (4, 2) if convex and simple, else 0."""
    e = np.roll(C, -1, axis=0) - C
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    if not (np.all(cross > 0) or np.all(cross < 0)):
        return 0.0
    x, y = C[:, 0], C[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def group_segments(segs: Segments, scale: float = 1.0,
                   options: GroupingOptions | None = None) -> GroupingResult:
    """Perceptual groups of image segments (tests in the module docstring).

    Parameters
    ----------
    segs : merged image segments (undistorted pixels).
    scale : multiplier of every pixel threshold (``extent / reference extent``).
    options : :class:`GroupingOptions`.

    Returns
    -------
    GroupingResult with every kind present (possibly empty lists).

    References
    ----------
    Sharma, Ventura and D'Amico 2018, Sec. III-C; Chiodini et al., Sec. II-A.
    """
    o = options or GroupingOptions()
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be > 0, got {scale}")
    s = float(scale)
    n = len(segs)
    E, L = segs.ends, segs.lengths
    groups: dict[str, list[Group]] = {k: [] for k in KINDS}
    par, par_ov = parallel_relation(segs, o.parallel_angle_deg, o.parallel_min_separation_px * s,
                                    o.parallel_max_separation_px * s, o.parallel_min_overlap,
                                    o.parallel_min_length_ratio)
    corner = corner_relation(segs, o.proximity_px * s, o.proximity_min_angle_deg)
    if n == 0:
        return GroupingResult(groups, par, corner)
    d = segs.directions
    nan2 = np.full(2, np.nan)
    has = ~np.isnan(corner[..., 0])  # (N, 2, N, 2)

    # ---- proximity pairs: the corner and both free ends
    prox = []
    for i in range(n):
        for k in range(2):
            for j, m in zip(*np.nonzero(has[i, k]), strict=True):
                if j <= i:
                    continue
                c = corner[i, k, j, m]
                prox.append(Group("proximity_pair", (i, int(j)),
                                  np.array([c, E[i, 1 - k], E[j, 1 - m]]), float(L[i] + L[j]),
                                  np.array([nan2, d[i], d[int(j)]])))
    groups["proximity_pair"] = prox

    # ---- polygonal triads: a at one end of b, c at the other
    tri = []
    for b in range(n):
        ends0 = list(zip(*np.nonzero(has[b, 0]), strict=True))
        ends1 = list(zip(*np.nonzero(has[b, 1]), strict=True))
        for a, ka in ends0:
            ca = corner[b, 0, a, ka]
            for c, kc in ends1:
                if a == c:
                    continue
                cc = corner[b, 1, c, kc]
                if np.linalg.norm(cc - ca) < o.chain_min_fraction * L[b]:
                    continue
                pts = np.array([E[a, 1 - ka], ca, cc, E[c, 1 - kc]])
                tri.append(Group("polygonal_triad", (int(a), b, int(c)), pts,
                                 float(L[a] + L[b] + L[c]),
                                 np.array([d[a], nan2, nan2, d[c]])))
    groups["polygonal_triad"] = tri

    # ---- polygonal tetrads: closed chains s0-s1-s2-s3, corner i joins s_i and s_i+1
    tet = []
    seen: set[frozenset] = set()
    for s0 in range(n):
        for k0 in range(2):  # s0 meets s1 at s0's end k0
            for s1, m1 in zip(*np.nonzero(has[s0, k0]), strict=True):
                c0 = corner[s0, k0, s1, m1]
                for s2, m2 in zip(*np.nonzero(has[s1, 1 - m1]), strict=True):
                    if s2 == s0:
                        continue
                    c1 = corner[s1, 1 - m1, s2, m2]
                    for s3, m3 in zip(*np.nonzero(has[s2, 1 - m2]), strict=True):
                        if s3 in (s0, s1) or not has[s3, 1 - m3, s0, 1 - k0]:
                            continue
                        key = frozenset((s0, int(s1), int(s2), int(s3)))
                        if key in seen:
                            continue
                        c2 = corner[s2, 1 - m2, s3, m3]
                        c3 = corner[s3, 1 - m3, s0, 1 - k0]
                        C = np.array([c0, c1, c2, c3])
                        if _polygon_convex_area(C) < o.tetrad_min_area_px2 * s * s:
                            continue
                        seen.add(key)
                        # segment order so that corner i joins s_i and s_i+1
                        tet.append(Group("polygonal_tetrad", (s0, int(s1), int(s2), int(s3)), C,
                                         float(L[s0] + L[s1] + L[s2] + L[s3])))
    groups["polygonal_tetrad"] = tet

    # ---- parallel pairs and triads (directions aligned with the first segment)
    def aligned(j: int, ref: int) -> Array:
        return E[j] if d[j] @ d[ref] >= 0 else E[j, ::-1]

    pp = []
    for i, j in zip(*np.nonzero(np.triu(par, 1)), strict=True):
        pp.append(Group("parallel_pair", (int(i), int(j)),
                        np.concatenate([E[i], aligned(j, i)]), float(L[i] + L[j]),
                        np.array([d[i], d[i], d[j], d[j]])))
    groups["parallel_pair"] = pp
    pt = []
    for i in range(n):
        nb = np.nonzero(par[i])[0]
        nb = nb[nb > i]
        for x in range(len(nb)):
            for y in range(x + 1, len(nb)):
                j, k = int(nb[x]), int(nb[y])
                if not par[j, k]:
                    continue
                trio = np.array([i, j, k])
                nrm = np.array([-d[i, 1], d[i, 0]])
                off = E[trio].mean(axis=1) @ nrm
                o3 = trio[np.argsort(off)]
                pts = np.concatenate([aligned(int(o3[0]), i), aligned(int(o3[1]), i),
                                      aligned(int(o3[2]), i)])
                pt.append(Group("parallel_triad", tuple(int(x) for x in o3), pts,
                                float(L[trio].sum()), np.repeat(d[o3], 2, axis=0)))
    groups["parallel_triad"] = pt

    # ---- antennas
    ant = []
    lo, hi = o.antenna_min_length_px * s, o.antenna_max_length_px * s
    near_par, near_ov = parallel_relation(segs, o.parallel_angle_deg, o.antenna_min_separation_px * s,
                                          o.parallel_max_separation_px * s, 0.0, 0.0)
    centroid = (segs.midpoints * L[:, None]).sum(axis=0) / max(L.sum(), 1e-9)
    for i in range(n):
        if not (lo <= L[i] <= hi):
            continue
        if np.any(near_par[i] & (near_ov[i] > o.antenna_max_parallel_overlap)):
            continue
        k_root = int(np.argmin(np.linalg.norm(E[i] - centroid, axis=1)))
        tip = E[i, 1 - k_root]
        others = np.delete(np.arange(n), i)
        if len(others):
            Eo = E[others]
            do = d[others]
            t = np.einsum("ij,ij->i", tip - Eo[:, 0], do)
            Lo = L[others]
            proj = Eo[:, 0] + np.clip(t, 0, Lo)[:, None] * do
            if np.min(np.linalg.norm(proj - tip, axis=1)) <= o.antenna_clear_px * s:
                continue
        ant.append(Group("antenna", (i,), np.array([E[i, k_root], tip]), float(L[i]),
                         np.array([d[i], d[i]])))
    groups["antenna"] = ant

    cap = int(o.max_groups_per_kind)
    for k in KINDS:
        groups[k].sort(key=lambda g: -g.strength)
        del groups[k][cap:]
    return GroupingResult(groups, par, corner)


__all__ = ["GroupingOptions", "GroupingResult", "group_segments", "parallel_relation",
           "corner_relation"]
