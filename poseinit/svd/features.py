"""SVD feature detection: two streams of Hough line segments, merged.

* **Stream 1 (WGE)**: the weak-gradient-eliminated gradient image of the ROI (only the
  gradients the WGE step kept survive, :attr:`Preprocessed.wge_mask`), thinned to
  one-pixel ridges by non-maximum suppression along the gradient, then the probabilistic
  Hough transform
  (``cv2.HoughLinesP``). It sees the strong, long edges: the silhouette, the antennas.
* **Stream 2 (Sobel)**: the Sobel gradients of the unfiltered (only denoised) crop, edges
  by non-maximum suppression and hysteresis at thresholds relative to the crop's own
  gradient distribution (``cv2.Canny`` on the Sobel derivatives), then Hough again. It
  also sees the weaker edges between lit faces that WGE drops.
* Each Hough segment is refitted to the edge pixels that support it (total least squares,
  sub-pixel) and trimmed to them; then near-collinear, overlapping (or nearly touching)
  segments are merged, within and across the streams (:func:`merge_segments`).

Every length threshold is in pixels at the reference ROI extent and is multiplied by the
pre-processing's ``scale``.

References
----------
Chiodini et al., Sec. II-A ("a feature extraction architecture based on merging two
separate streams of data": Hough on the filtered gradient image; Sobel on the undistorted
unfiltered image, then Hough again; merging the two streams).
Sharma, Ventura and D'Amico 2018, Sec. III-B.
Matas, Galambos and Kittler, "Robust Detection of Lines Using the Progressive Probabilistic
Hough Transform", CVIU 78(1), 2000 (``cv2.HoughLinesP``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.edges import canny_edges
from poseinit.svd.preprocess import Preprocessed
from poseinit.svd.segments import (
    STREAM_SOBEL,
    STREAM_WGE,
    Segments,
    angle_between,
    fit_line,
    point_line_distance,
)
from rigcore.config import check_limits, limits

Array = NDArray[np.float64]


@dataclass(frozen=True)
class FeatureOptions:
    """Options of :func:`detect_segments` (pixels at the reference extent, see the module).

    Attributes
    ----------
    hough_rho_px, hough_theta_deg : Hough accumulator resolution.
    hough_votes : accumulator votes needed for a line (scaled).
    min_length_px : shortest Hough segment and shortest merged segment kept (scaled).
    max_gap_px : largest gap bridged inside one Hough segment (scaled).
    sobel_high_percentile : the Sobel stream's high hysteresis threshold is this percentile
        of the crop's gradient magnitude ...
    sobel_high_min : ... but at least this (grey levels per pixel), so a flat crop gives
        no edges from noise;
    sobel_low_ratio : low hysteresis threshold as a fraction of the high one.
    fit_band_px : edge pixels within this distance of a Hough segment support its refit.
    merge_angle_deg : largest angle between two segments that merge.
    merge_distance_px : largest distance of one segment's end points from the other's line
        for a merge (scaled).
    merge_gap_px : largest gap along the line between two merging segments (scaled;
        overlapping segments always qualify).
    join_angle_deg, join_distance_px, join_gap_px : the second, long-gap merge of the
        merged segments (same tests, tighter angle and distance, wider gap: an edge broken
        by an occluder).
    max_segments : the longest this many merged segments are kept (time bound).
    """

    # ranges declared with the fields, checked by rigcore.config.check_limits
    hough_rho_px: float = field(default=1.0, metadata=limits(gt=0, unit="px"))
    hough_theta_deg: float = field(default=0.5, metadata=limits(gt=0, unit="deg"))
    hough_votes: int = field(default=14, metadata=limits(ge=1))
    min_length_px: float = field(default=14.0, metadata=limits(gt=0, unit="px"))
    max_gap_px: float = field(default=3.0, metadata=limits(ge=0, unit="px"))
    sobel_high_percentile: float = field(default=88.0, metadata=limits(gt=0, lt=100))
    sobel_high_min: float = field(default=3.0, metadata=limits(ge=0))
    sobel_low_ratio: float = field(default=0.45, metadata=limits(gt=0, le=1))
    fit_band_px: float = field(default=1.6, metadata=limits(gt=0, unit="px"))
    merge_angle_deg: float = field(default=2.5, metadata=limits(gt=0, unit="deg"))
    merge_distance_px: float = field(default=2.2, metadata=limits(gt=0, unit="px"))
    merge_gap_px: float = field(default=6.0, metadata=limits(ge=0, unit="px"))
    join_angle_deg: float = field(default=1.5, metadata=limits(gt=0, unit="deg"))
    join_distance_px: float = field(default=1.5, metadata=limits(gt=0, unit="px"))
    join_gap_px: float = field(default=35.0, metadata=limits(ge=0, unit="px"))
    max_segments: int = field(default=90, metadata=limits(ge=1))

    def __post_init__(self) -> None:
        check_limits(self)


@dataclass
class FeatureResult:
    """Segments of both streams and the merged set (full undistorted image pixels).

    Attributes
    ----------
    wge, sobel : the refitted segments of stream 1 and stream 2.
    merged : the merged segments (their ``stream`` bits say which streams found them).
    edges : (h, w) uint8 edge map of the crop (255 on an edge: the union of both
        streams' thinned edges), for the scoring.
    wge_edges, sobel_edges : (h, w) uint8 each stream's thinned edge map.
    """

    wge: Segments
    sobel: Segments
    merged: Segments
    edges: NDArray[np.uint8]
    wge_edges: NDArray[np.uint8]
    sobel_edges: NDArray[np.uint8]


def _hough(edges: NDArray[np.uint8], opts: FeatureOptions, scale: float) -> Array:
    lines = cv2.HoughLinesP(
        edges, opts.hough_rho_px, np.radians(opts.hough_theta_deg),
        threshold=max(4, int(round(opts.hough_votes * scale))),
        minLineLength=max(4.0, opts.min_length_px * scale),
        maxLineGap=max(1.0, opts.max_gap_px * scale),
    )
    if lines is None:
        return np.zeros((0, 2, 2))
    return lines.reshape(-1, 2, 2).astype(float)


def refit_segments(ends: Array, edges: NDArray[np.uint8], weight: NDArray[np.float32],
                   band_px: float, min_length_px: float) -> Array:
    """Refit each segment (N, 2, 2) to the edge pixels within ``band_px`` of it.

    Total least squares weighted by ``weight`` (the gradient magnitude), then trimmed to
    the extreme supporting pixels. Segments with fewer than 4 supporting pixels or shorter
    than ``min_length_px`` after the refit are dropped. Coordinates of ``ends`` are crop
    pixels (``edges[v, u]``).
    """
    out = []
    h, w = edges.shape
    pad = int(np.ceil(band_px)) + 1
    for e in ends:
        d = e[1] - e[0]
        L = float(np.hypot(*d))
        if L < 1e-6:
            continue
        d = d / L
        u0 = max(0, int(np.floor(e[:, 0].min())) - pad)
        u1 = min(w, int(np.ceil(e[:, 0].max())) + pad + 1)
        v0 = max(0, int(np.floor(e[:, 1].min())) - pad)
        v1 = min(h, int(np.ceil(e[:, 1].max())) + pad + 1)
        vv, uu = np.nonzero(edges[v0:v1, u0:u1])
        if len(uu) < 4:
            continue
        P = np.empty((len(uu), 2))
        P[:, 0] = uu + u0
        P[:, 1] = vv + v0
        s = (P - e[0]) @ d
        near = (point_line_distance(P, e[0], d) <= band_px) & (s >= -pad) & (s <= L + pad)
        if near.sum() < 4:
            continue
        P = P[near]
        wts = weight[P[:, 1].astype(int), P[:, 0].astype(int)].astype(float)
        c, dn = fit_line(P, np.maximum(wts, 1e-3))
        if dn @ d < 0:
            dn = -dn
        t = (P - c) @ dn
        a, b = c + t.min() * dn, c + t.max() * dn
        if np.hypot(*(b - a)) >= min_length_px:
            out.append([a, b])
    return np.array(out, dtype=float).reshape(-1, 2, 2)


def _pairwise_mergeable(ends: Array, cos_tol: float, distance_px: float, gap_px: float) -> NDArray:
    """(N, N) bool: which pairs of segments pass the merge tests of :func:`merge_segments`."""
    a, b = ends[:, 0], ends[:, 1]
    L = np.linalg.norm(b - a, axis=1)
    d = (b - a) / np.maximum(L, 1e-12)[:, None]
    parallel = np.abs(d @ d.T) >= cos_tol
    # distance of j's end points from i's line, and j's extent along i's line; the
    # (N, N) components of w = end_j - a_i directly (the same values as the (N, N, 2)
    # differences, without their strided component views)
    ax, ay = a[:, None, 0], a[:, None, 1]
    dx, dy = d[:, None, 0], d[:, None, 1]
    w0x, w0y = ends[None, :, 0, 0] - ax, ends[None, :, 0, 1] - ay
    w1x, w1y = ends[None, :, 1, 0] - ax, ends[None, :, 1, 1] - ay
    cross0 = np.abs(w0x * dy - w0y * dx)
    cross1 = np.abs(w1x * dy - w1y * dx)
    dist = np.maximum(cross0, cross1)
    # the dot products with d written out (the values einsum gives, at less cost)
    s0 = w0x * dx + w0y * dy
    s1 = w1x * dx + w1y * dy
    lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
    gap = np.maximum(lo - L[:, None], -hi)
    # the longer segment's line decides (a short one's direction is less certain)
    longer = L[:, None] >= L[None, :]
    ok_ij = parallel & (dist <= distance_px) & (gap <= gap_px)
    ok = np.where(longer, ok_ij, ok_ij.T)
    np.fill_diagonal(ok, False)
    return ok


def merge_segments(segs: Segments, angle_deg: float, distance_px: float, gap_px: float,
                   min_length_px: float = 0.0) -> Segments:
    """Merge near-collinear segments that overlap or nearly touch.

    Two segments are mergeable when the angle between them is at most ``angle_deg``, the
    end points of the shorter lie within ``distance_px`` of the longer one's line, and
    along that line they overlap or leave a gap of at most ``gap_px``. The connected
    components of the mergeable relation are merged (twice, so that merged lines can
    merge again): each into the length-weighted total-least-squares line of its end
    points, spanning all of them; the stream bits are OR-ed. Segments shorter than
    ``min_length_px`` after merging are dropped.

    References
    ----------
    Chiodini et al., Sec. II-A ("merging the two streams of features"); Sharma, Ventura
    and D'Amico 2018, Sec. III-B.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    cos_tol = float(np.cos(np.radians(angle_deg)))
    ends, stream = segs.ends, segs.stream
    for _ in range(2):
        n = len(ends)
        if n < 2:
            break
        ok = _pairwise_mergeable(ends, cos_tol, distance_px, gap_px)
        if not ok.any():
            break
        i, j = np.nonzero(ok)
        ncomp, label = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)),
                                            directed=False)
        L = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
        new_ends = np.empty((ncomp, 2, 2))
        new_stream = np.zeros(ncomp, np.uint8)
        # each component's members in ascending order (what np.nonzero(label == c) gives),
        # from one stable sort instead of a scan of all labels per component
        members = np.argsort(label, kind="stable")
        size = np.bincount(label, minlength=ncomp)
        first = np.concatenate(([0], np.cumsum(size)[:-1]))
        single = size == 1
        new_ends[single] = ends[members[first[single]]]
        new_stream[single] = stream[members[first[single]]]
        for c in np.nonzero(~single)[0].tolist():
            idx = members[first[c]:first[c] + size[c]]
            P = ends[idx].reshape(-1, 2)
            cen, dn = fit_line(P, np.repeat(L[idx], 2))
            t = (P - cen) @ dn
            new_ends[c] = [cen + t.min() * dn, cen + t.max() * dn]
            new_stream[c] = np.bitwise_or.reduce(stream[idx])
        ends, stream = new_ends, new_stream
    keep = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1) >= min_length_px
    return Segments(ends[keep], stream[keep])


def detect_segments(pre: Preprocessed, options: FeatureOptions | None = None) -> FeatureResult:
    """Both feature streams on the pre-processed crop, refitted and merged.

    Parameters
    ----------
    pre : the output of :func:`poseinit.svd.preprocess.preprocess` (``ok`` must be True).
    options : :class:`FeatureOptions`.

    Returns
    -------
    FeatureResult, segment coordinates in the full undistorted image.

    References
    ----------
    Chiodini et al., Sec. II-A; Sharma, Ventura and D'Amico 2018, Sec. III-B.
    """
    if not pre.ok or pre.crop is None or pre.box is None:
        raise ValueError("detect_segments needs a successful pre-processing (pre.ok)")
    opts = options or FeatureOptions()
    s = pre.scale
    mag = pre.magnitude
    high = max(float(np.percentile(mag[::2, ::2], opts.sobel_high_percentile)), opts.sobel_high_min)
    sobel_edges = canny_edges(pre.gx, pre.gy, opts.sobel_low_ratio * high, high)
    # stream 1: the ridges (non-maximum suppression) of the WGE-filtered gradient image
    ridges = canny_edges(pre.gx, pre.gy, opts.sobel_high_min, opts.sobel_high_min)
    wge_edges = np.where(pre.wge_mask, ridges, 0).astype(np.uint8)
    min_len = opts.min_length_px * s
    streams = []
    for edges, bit in ((wge_edges, STREAM_WGE), (sobel_edges, STREAM_SOBEL)):
        raw = Segments.from_array(_hough(edges, opts, s), bit)
        # Hough gives several overlapping pieces of one edge: merge them, refit the
        # result to its edge pixels, then merge what the refit made collinear
        raw = merge_segments(raw, opts.merge_angle_deg, opts.merge_distance_px * s,
                             opts.merge_gap_px * s)
        fit = refit_segments(raw.ends, edges, mag, opts.fit_band_px, min_len)
        segs = merge_segments(Segments.from_array(fit, bit), opts.merge_angle_deg,
                              opts.merge_distance_px * s, opts.merge_gap_px * s, min_len)
        streams.append(segs)
    merged = merge_segments(streams[0].concat(streams[1]), opts.merge_angle_deg,
                            opts.merge_distance_px * s, opts.merge_gap_px * s, min_len)
    # pieces of one edge broken by an occluder (a marker, an antenna crossing it) lie on
    # one line across a wider gap: join them when they are collinear to a tighter tolerance
    merged = merge_segments(merged, opts.join_angle_deg, opts.join_distance_px * s,
                            opts.join_gap_px * s, min_len)
    if len(merged) > opts.max_segments:
        merged = merged.subset(np.argsort(-merged.lengths)[: opts.max_segments])
    du, dv = pre.box[0], pre.box[1]
    edges = cv2.bitwise_or(wge_edges, sobel_edges)
    return FeatureResult(
        wge=streams[0].shifted(du, dv), sobel=streams[1].shifted(du, dv),
        merged=merged.shifted(du, dv), edges=edges, wge_edges=wge_edges,
        sobel_edges=sobel_edges,
    )


__all__ = ["FeatureOptions", "FeatureResult", "detect_segments", "merge_segments",
           "refit_segments", "angle_between"]
