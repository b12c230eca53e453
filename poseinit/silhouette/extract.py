"""Silhouette extraction from an undistorted camera image (Chiodini et al., Sec. II-B).

Inside the region of interest found by weak gradient elimination (:mod:`poseinit.roi`):

1. edges with the Sobel operator (on a lightly smoothed image), thresholded above the
   image noise (estimated from the median gradient, a Rayleigh law for pure noise) and
   above a fraction of the ROI's strongest gradients;
2. dilation of the edge map (closes small gaps where a dark face meets the dark background);
3. flood fill of the background from the ROI's frame: what it cannot reach is inside;
4. removal of the structures touching the ROI border (clutter crossing the ROI). A cable
   that crosses the ROI and touches the target would take the target with it, so thick
   and thin structures are told apart first (an opening separates the solid body from
   lines a few pixels wide): thick blobs touching the border go, and thin lines touching
   the border go, while thin appendages that end inside the ROI (antennas) stay;
5. erosion by the same radius as the dilation;
6. the largest connected region is the target; its outer contour, outward normals, and
   each contour point moved to the sub-pixel position of the strongest nearby edge along
   its normal (the silhouette mask's boundary sits up to a pixel or two off the real edge;
   the refinement stage fits the model to these edge points).

Every failure returns a :class:`Silhouette` with ``ok=False`` and a reason: no ROI (flat,
black or noise-only image), no closed region, a region too small, a target cut by the
image border (or by the region that undistortion leaves without data).

Pixels are ``(u, v)`` = (column, row), pixel centres at integer coordinates, in the
undistorted image; masks are indexed ``[row, col]`` over the ROI box ``(u0, v0, w, h)``.

References
----------
Chiodini et al., Sec. II-B ("edge detection with Sobel operator and morphological
operations (black and white dilation, flood-fill operation, light structures connected to
image border suppression, and image erosion) are used to extract the SC silhouette from
the ROI"); the MATLAB operations ``edge(..., 'sobel')``, ``imdilate``, ``imfill``,
``imclearborder``, ``imerode`` they name.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.edges import EdgeSet, thin_edges
from poseinit.edges import sobel_gradients as _sobel
from poseinit.roi import RoiOptions, RoiResult, weak_gradient_roi
from poseinit.silhouette.contour import contour_normals, fill_holes, outer_contour
from poseinit.silhouette.database import closing_kernel
from rigcore.config import check_limits, limits

__all__ = ["ExtractionOptions", "EdgeSet", "Silhouette", "extract_silhouette", "extract_in_roi",
           "refine_edges", "thin_edges"]

Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class ExtractionOptions:
    """Options of :func:`extract_silhouette`.

    Attributes
    ----------
    roi : options of the weak-gradient-elimination ROI. Its padding is tighter than the
        shared default: every pixel of clutter the ROI takes in is a chance for the
        silhouette to merge with it (on the simulated sweep a padding of 0.2 instead of
        0.35 of the box found 90 % of the targets instead of 86 %, and is faster).
    edge_sigma_px : Gaussian smoothing before the Sobel edges.
    edge_noise_k : edge threshold floor in units of the gradient noise sigma.
    edge_levels : edge thresholds tried, as fractions of the ROI's 99th-percentile gradient
        (a cluttered ROI needs a high one, a dim target a low one); each gives a candidate
        silhouette and the most plausible is kept.
    min_edge_gradient : absolute floor of the edge threshold (grey levels per pixel).
    dilate_px, erode_px : radii of the dilation and the erosion.
    thin_px : lines up to about ``2 * thin_px`` pixels wide count as thin structures; each
        radius gives candidates (a thick pole behind the target needs a large one).
    max_cell_factor : an enclosed region larger than this times the expected silhouette
        area is background (a framed panel behind the target) during the fill; the target's
        own large faces, enclosed by its outline, are filled again once the clutter
        touching the border is gone.
    min_area_px : smallest silhouette area accepted, pixels.
    border_margin_px : a silhouette this close to the image border (or to pixels without
        data) is cut by it.
    edge_search_px : how far along the normal the silhouette's sub-pixel edge is searched.
    image_edge_level : threshold of the thin image edges kept for the pose refinement, as a
        fraction of the ROI's 99th-percentile gradient.
    body_fraction : radius of the opening that finds the solid body, as a fraction of the
        expected silhouette's linear size (sqrt of the expected area); 0 disables the
        body-and-appendages cleaning.
    max_candidates : candidate silhouettes kept (the most plausible by area, distinct).
    appendage_px : structures narrower than about twice this (antennas, posts) are kept as
        appendages of the body; wider ones that are not part of the body (a pole or a shelf
        behind the target, enclosed by its outline) are dropped.
    """

    roi: RoiOptions = field(default_factory=lambda: RoiOptions(pad_fraction=0.2))
    # ranges declared with the fields, checked by rigcore.config.check_limits
    edge_sigma_px: float = field(default=0.8, metadata=limits(ge=0, unit="px"))
    edge_noise_k: float = field(default=4.0, metadata=limits(ge=0))
    edge_levels: tuple[float, ...] = (0.15, 0.3)
    min_edge_gradient: float = field(default=1.5, metadata=limits(ge=0))
    dilate_px: int = field(default=1, metadata=limits(ge=0, unit="px"))
    erode_px: int = field(default=1, metadata=limits(ge=0, unit="px"))
    thin_px: tuple[int, ...] = (8, 16)
    max_cell_factor: float = field(default=1.3, metadata=limits(ge=0))
    min_area_px: int = field(default=400, metadata=limits(ge=0, unit="px^2"))
    border_margin_px: int = field(default=2, metadata=limits(ge=0, unit="px"))
    edge_search_px: float = field(default=2.5, metadata=limits(ge=0, unit="px"))
    image_edge_level: float = field(default=0.08, metadata=limits(ge=0))
    body_fraction: float = 0.25
    appendage_px: int = 5
    max_candidates: int = 4

    def __post_init__(self) -> None:
        check_limits(self)
        levels = tuple(float(x) for x in self.edge_levels)
        if not levels or min(levels) <= 0 or max(levels) >= 1:
            raise ValueError(f"edge_levels must be fractions in (0, 1), got {self.edge_levels}")
        object.__setattr__(self, "edge_levels", levels)
        thin = tuple(int(x) for x in np.atleast_1d(self.thin_px))
        if not thin or min(thin) < 1:
            raise ValueError(f"thin_px must be radii >= 1, got {self.thin_px}")
        object.__setattr__(self, "thin_px", thin)


@dataclass
class Silhouette:
    """The measured silhouette (undistorted pixels).

    Attributes
    ----------
    ok : a silhouette was found; else ``reason`` says why.
    reason : short human-readable cause of a failure.
    roi : the :class:`poseinit.roi.RoiResult` it was searched in.
    box : the ROI box ``(u0, v0, w, h)``.
    mask : (h, w) bool silhouette over the box.
    contour : (K, 2) dense outer contour, pixels (boundary pixels of ``mask``).
    normals : (K, 2) outward unit normals.
    edges : (K, 2) sub-pixel edge points (contour moved along its normal).
    edge_found : (K,) whether a strong edge was found near each contour point (else the
        edge point is the boundary pixel moved out by half a pixel).
    edge_threshold : the Sobel edge threshold of the chosen candidate.
    image_edges : the ROI's thin edges (:class:`EdgeSet`, full-image pixels), what the pose
        refinement aligns the model with.
    cut : the silhouette touches the image border or pixels without data.
    candidates : masks (over ``box``) of every candidate silhouette, the most plausible
        first (``mask`` is ``candidates[0]``); :meth:`select` makes another the silhouette.
    """

    ok: bool
    reason: str = ""
    roi: RoiResult | None = None
    box: Box | None = None
    mask: NDArray[np.bool_] | None = None
    contour: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    normals: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    edges: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    edge_found: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    edge_threshold: float = float("nan")
    image_edges: EdgeSet | None = None
    cut: bool = False
    candidates: list[NDArray[np.bool_]] = field(default_factory=list)
    _grad: tuple | None = field(default=None, repr=False)

    @property
    def area(self) -> float:
        return float(self.mask.sum()) if self.mask is not None else 0.0

    def select(self, i: int) -> Silhouette:
        """The silhouette made of candidate ``i`` (contour, normals, sub-pixel edges)."""
        if not (0 <= i < len(self.candidates)) or self._grad is None:
            raise IndexError(f"no candidate {i}: there are {len(self.candidates)}")
        gx, gy, thr, search = self._grad
        mask = self.candidates[i]
        u0, v0 = self.box[:2]
        contour = outer_contour(mask)
        normals = contour_normals(contour)
        edges_px, found = refine_edges(gx, gy, contour, normals, search, thr)
        off = np.array([u0, v0], dtype=float)
        return dataclasses.replace(self, mask=mask, contour=contour + off, normals=normals,
                                   edges=edges_px + off, edge_found=found)


def _erode_disc(mask: NDArray, radius: float, pad: bool = False) -> NDArray[np.bool_]:
    """Erosion by a disc, through the distance transform (cost independent of the radius).

    ``pad``: pixels outside the array count as inside the mask (the default treats them
    as outside, like a constant-zero border).
    """
    m = np.asarray(mask).astype(np.uint8)
    if pad:
        p = int(np.ceil(radius)) + 1
        m = cv2.copyMakeBorder(m, p, p, p, p, cv2.BORDER_REPLICATE)
        return (cv2.distanceTransform(m, cv2.DIST_L2, 3) > radius)[p:-p, p:-p]
    m = cv2.copyMakeBorder(m, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    return (cv2.distanceTransform(m, cv2.DIST_L2, 3) > radius)[1:-1, 1:-1]


def _dilate_disc(mask: NDArray, radius: float) -> NDArray[np.bool_]:
    """Dilation by a disc, through the distance transform."""
    inv = (~np.asarray(mask).astype(bool)).astype(np.uint8)
    if not inv.all():
        return cv2.distanceTransform(inv, cv2.DIST_L2, 3) <= radius
    return np.zeros(inv.shape, dtype=bool)


def _open_disc(mask: NDArray, radius: float) -> NDArray[np.bool_]:
    """Opening by a disc of the given radius (erosion then dilation)."""
    return _dilate_disc(_erode_disc(mask, radius), radius)


def _touching(labels: NDArray, n: int, sides: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Which of the labels 0..n-1 have a pixel where ``sides`` is True."""
    t = np.zeros(n, dtype=bool)
    t[np.unique(labels[sides])] = True
    t[0] = False
    return t


def refine_edges(gx: NDArray, gy: NDArray, points: NDArray, normals: NDArray,
                 search_px: float, threshold: float) -> tuple[NDArray, NDArray]:
    """Move contour points (K, 2) to the sub-pixel edge along their normals.

    The directional derivative along the normal is sampled (bilinear) every half pixel
    within ``+-search_px``; the extremum of its magnitude nearest the point among those at
    least half as strong as the strongest is refined by a parabola. Points without an
    extremum above ``threshold`` move out by half a pixel (a boundary pixel's centre lies
    half a pixel inside the region's edge on average).

    Parameters
    ----------
    gx, gy : (h, w) image derivatives (the contour's coordinates index them directly).
    points, normals : (K, 2) contour points and outward unit normals, pixels.

    Returns
    -------
    (edges (K, 2), found (K,) bool).
    """
    P = np.asarray(points, dtype=np.float32)
    N = np.asarray(normals, dtype=np.float32)
    K = len(P)
    if K == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=bool)
    steps = np.arange(-search_px, search_px + 1e-9, 0.5, dtype=np.float32)
    S = len(steps)
    q = P[:, None, :] + steps[None, :, None] * N[:, None, :]  # (K, S, 2)
    mx = np.ascontiguousarray(q[..., 0])
    my = np.ascontiguousarray(q[..., 1])
    sx = cv2.remap(gx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    sy = cv2.remap(gy, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    D = np.abs(sx * N[:, None, 0] + sy * N[:, None, 1])  # (K, S)
    peak = D.max(axis=1)
    # local maxima at least half as strong as the strongest, nearest to offset 0
    loc = np.zeros_like(D, dtype=bool)
    loc[:, 1:-1] = (D[:, 1:-1] >= D[:, :-2]) & (D[:, 1:-1] >= D[:, 2:])
    loc &= D >= 0.5 * peak[:, None]
    dist = np.where(loc, np.abs(steps)[None, :], np.inf)
    j = np.argmin(dist, axis=1)
    ar = np.arange(K)
    found = np.isfinite(dist[ar, j]) & (peak >= threshold)
    jj = np.clip(j, 1, S - 2)
    dm, d0, dp = D[ar, jj - 1], D[ar, jj], D[ar, jj + 1]
    den = dm - 2 * d0 + dp
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < 0, 0.5 * (dm - dp) / den, 0.0)
    s = steps[jj] + 0.5 * np.clip(off, -1.0, 1.0)
    s = np.where(found, s, 0.5)
    return (P + s[:, None] * N).astype(np.float64), found


def _sides(box: Box, shape: tuple[int, int], vcrop: NDArray | None,
           margin: int) -> tuple[NDArray, NDArray]:
    """The ROI's frame, and its parts that lie on the image border or next to no-data."""
    u0, v0, w, h = box
    H, W = shape
    frame = np.zeros((h, w), dtype=bool)
    frame[0, :] = frame[-1, :] = frame[:, 0] = frame[:, -1] = True
    img_side = np.zeros((h, w), dtype=bool)
    if v0 <= margin:
        img_side[: margin + 1 - v0, :] = True
    if u0 <= margin:
        img_side[:, : margin + 1 - u0] = True
    if v0 + h >= H - margin:
        img_side[h - (v0 + h - (H - margin - 1)):, :] = True
    if u0 + w >= W - margin:
        img_side[:, w - (u0 + w - (W - margin - 1)):] = True
    if vcrop is not None and not vcrop.all():
        k = 2 * margin + 3
        img_side |= cv2.dilate((~vcrop).astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    return frame | img_side, img_side


def _candidate(mag: NDArray, thr: float, o: ExtractionOptions, border: NDArray,
               img_side: NDArray, max_cell: float) -> tuple[list[NDArray], int]:
    """Silhouette candidates at one edge threshold: masks (largest first, over every thin
    radius) and the largest area that was dropped for touching the image border."""
    edges = (mag > thr).astype(np.uint8)
    if o.dilate_px > 0:
        edges = cv2.dilate(edges, closing_kernel(o.dilate_px))
    # flood fill of the background: the non-edge regions that reach the ROI frame, and
    # those too large to be part of the target, are background; the rest is inside
    n, lab, st, _ = cv2.connectedComponentsWithStats(1 - edges, connectivity=4)
    bg = np.zeros(n, dtype=bool)
    bg[np.unique(lab[border & (edges == 0)])] = True
    bg |= st[:, cv2.CC_STAT_AREA] > max_cell
    filled = np.where(edges > 0, True, ~bg[lab]).astype(np.uint8)
    cands: list[NDArray] = []
    cut_area = 0
    # one distance transform serves the erosions of every radius
    fp = cv2.copyMakeBorder(filled, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    dist_in = cv2.distanceTransform(fp, cv2.DIST_L2, 3)[1:-1, 1:-1]
    for radius in o.thin_px:
        # light structures touching the border: thick blobs touching it go; thin lines
        # touching it go; thin appendages ending inside the ROI stay
        opened = _dilate_disc(dist_in > radius, radius).astype(np.uint8)
        thin = (filled > 0) & (opened == 0)
        n_thick, lab_thick, st_thick, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
        n_th, lab_th = cv2.connectedComponents(thin.astype(np.uint8), connectivity=8)
        drop_thick = _touching(lab_thick, n_thick, border)
        drop_thin = _touching(lab_th, n_th, border)
        if img_side.any():
            cut_thick = _touching(lab_thick, n_thick, img_side)
            if cut_thick.any():
                cut_area = max(cut_area, int(st_thick[cut_thick, cv2.CC_STAT_AREA].max()))
        keep_thick = (opened > 0) & ~drop_thick[lab_thick]
        keep = keep_thick | (thin & ~drop_thin[lab_th])
        # the target's own large faces were dropped with the background cells: what its
        # outline encloses is inside
        keep = fill_holes(keep).astype(np.uint8)
        if o.erode_px > 0:
            keep = cv2.erode(keep, closing_kernel(o.erode_px))
        nk, lab_k, st_k, _ = cv2.connectedComponentsWithStats(keep, connectivity=8)
        # the components with a thick part, from one pass over the image (a tangle of thin
        # lines is no silhouette)
        thick = np.zeros(nk, dtype=bool)
        thick[lab_k[keep_thick & (keep > 0)]] = True
        for k in np.argsort(-st_k[1:, cv2.CC_STAT_AREA]) + 1:
            if st_k[k, cv2.CC_STAT_AREA] < o.min_area_px:
                break
            if thick[k]:
                cands.append(lab_k == k)
    return cands, cut_area


def _bounding_box(mask: NDArray[np.bool_]) -> tuple[int, int, int, int]:
    """``(column, row, width, height)`` of a boolean mask's set pixels (zeros when none):
    ``cv2.boundingRect`` on the mask's bytes, without the index arrays of ``np.nonzero``."""
    return tuple(int(x) for x in cv2.boundingRect(np.ascontiguousarray(mask).view(np.uint8)))


def _body_and_appendages(mask: NDArray[np.bool_], body_radius: int,
                         appendage_px: int) -> NDArray[np.bool_]:
    """The solid body plus the thin appendages attached to it (see ``ExtractionOptions``).

    The body is the largest component of the opening by a disc of ``body_radius`` (its
    corners, rounded by the opening, are restored from the mask within a band of
    ``0.45 * body_radius``); appendages are the parts that an opening of ``appendage_px``
    removes (narrow lines) and that touch the body.
    """
    # everything happens within the mask's box (the opening only shrinks it): work on
    # that box, a small part of the ROI, and put the result back
    bc, br, bw, bh = _bounding_box(mask)
    if bw == 0:
        return mask
    m = int(appendage_px) + 2  # the opening's border handling must see zeros
    r0, r1 = max(br - m, 0), min(br + bh + m, mask.shape[0])
    c0, c1 = max(bc - m, 0), min(bc + bw + m, mask.shape[1])
    if (r1 - r0) * (c1 - c0) < mask.size:
        out = np.zeros(mask.shape, dtype=bool)
        out[r0:r1, c0:c1] = _body_and_appendages(mask[r0:r1, c0:c1], body_radius,
                                                 appendage_px)
        return out
    core = _open_disc(mask, body_radius).astype(np.uint8)
    n, lab, st, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
    if n <= 1:
        return mask
    core = lab == 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))
    band = max(1, int(round(0.45 * body_radius)))
    body = mask & _dilate_disc(core, band)
    # a small radius: the structuring element is cheap, and exact
    k = closing_kernel(appendage_px)
    narrow = mask & ~cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, k).astype(bool)
    out = body | narrow
    n, lab = cv2.connectedComponents(out.astype(np.uint8), connectivity=8)
    keep = np.unique(lab[body])
    keep = keep[keep > 0]
    return np.isin(lab, keep)


def _edges_at_side(edges: EdgeSet, img_side: NDArray[np.bool_], offset: tuple[int, int],
                   reach_px: int = 6) -> int:
    """How many thin edges lie within ``reach_px`` of the image border (or of no-data)."""
    if not img_side.any() or not len(edges):
        return 0
    near = cv2.dilate(img_side.astype(np.uint8), np.ones((2 * reach_px + 1,) * 2, np.uint8))
    h, w = img_side.shape
    c = np.clip(np.rint(edges.points[:, 0] - offset[0]).astype(int), 0, w - 1)
    r = np.clip(np.rint(edges.points[:, 1] - offset[1]).astype(int), 0, h - 1)
    return int(near[r, c].sum())


def _plausibility(area: float, expected_area: float | None) -> float:
    """Lower is better: log-distance of an area to the expected one (or prefer large)."""
    if expected_area is None or expected_area <= 0:
        return -float(np.log(max(area, 1.0)))
    return abs(float(np.log(max(area, 1.0) / expected_area)))


def extract_silhouette(
    gray: NDArray,
    options: ExtractionOptions | None = None,
    *,
    valid: NDArray[np.bool_] | None = None,
    expected_extent_px: float | None = None,
    expected_area_px: float | None = None,
    roi: RoiResult | None = None,
) -> Silhouette:
    """The target's silhouette in an undistorted grey image (see the module docstring).

    Parameters
    ----------
    gray : (H, W) undistorted grey image (float32 or uint8).
    options : :class:`ExtractionOptions`.
    valid : (H, W) bool, pixels that carry data (False where undistortion left none).
    expected_extent_px : the target's expected larger side in pixels (ranks ROI clusters).
    expected_area_px : the target's expected silhouette area in pixels (chooses among the
        candidate silhouettes, bounds the enclosed regions that can be part of it).
    roi : a precomputed ROI (skips the WGE step).
    """
    o = options or ExtractionOptions()
    g_img = np.asarray(gray)
    H, W = g_img.shape[:2]
    if roi is None:
        roi = weak_gradient_roi(g_img, o.roi, expected_extent_px=expected_extent_px,
                                valid=valid)
    if not roi.ok:
        return Silhouette(ok=False, reason=f"no region of interest: {roi.reason}", roi=roi)
    u0, v0, w, h = roi.box
    crop = g_img[v0:v0 + h, u0:u0 + w]
    vcrop = None if valid is None else np.asarray(valid, dtype=bool)[v0:v0 + h, u0:u0 + w]
    return extract_in_roi(crop, roi.box, (W, H), o, valid=vcrop,
                          expected_area_px=expected_area_px, roi=roi)


def extract_in_roi(
    crop: NDArray,
    box: Box,
    image_size: tuple[int, int],
    options: ExtractionOptions | None = None,
    *,
    valid: NDArray[np.bool_] | None = None,
    expected_area_px: float | None = None,
    roi: RoiResult | None = None,
) -> Silhouette:
    """The silhouette steps after the ROI, on the undistorted ROI crop alone.

    Parameters
    ----------
    crop : (h, w) undistorted grey pixels, or (h, w, 3) colour ones, of the ROI
        ``box = (u0, v0, w, h)`` (colour edges separate equally bright colours).
    image_size : ``(W, H)`` of the whole undistorted image (for the border tests).
    options : :class:`ExtractionOptions`.
    valid : (h, w) bool, the crop's pixels that carry data.
    expected_area_px : the target's expected silhouette area in pixels.
    roi : the ROI result, kept in the output.
    """
    o = options or ExtractionOptions()
    u0, v0, w, h = (int(x) for x in box)
    W, H = (int(x) for x in image_size)
    crop = np.asarray(crop, dtype=np.float32)
    if crop.shape[:2] != (h, w) or crop.ndim not in (2, 3):
        raise ValueError(f"crop has shape {crop.shape}, the box is {w}x{h}")
    gx, gy = _sobel(crop, o.edge_sigma_px)
    mag = cv2.magnitude(gx, gy)
    vcrop = None if valid is None else np.asarray(valid, dtype=bool)
    if vcrop is not None and not vcrop.all():
        # the step to the fill value where undistortion has no data is not an edge
        inner = cv2.erode(vcrop.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        mag = np.where(inner, mag, np.float32(0.0))
        gx = np.where(inner, gx, np.float32(0.0))
        gy = np.where(inner, gy, np.float32(0.0))
    # a regular subsample gives the same statistics as all pixels, four times cheaper
    sub = mag[::2, ::2]
    noise = float(np.median(sub)) / 1.1774  # Rayleigh: median = 1.1774 sigma
    p99 = float(np.percentile(sub, 99.0))
    floor = max(o.min_edge_gradient, o.edge_noise_k * noise)
    border, img_side = _sides((u0, v0, w, h), (H, W), vcrop, int(o.border_margin_px))
    max_cell = (o.max_cell_factor * float(expected_area_px) if expected_area_px
                else float(w * h))
    scored: list[tuple[float, float, NDArray]] = []
    cut_area = 0
    for level in o.edge_levels:
        thr = max(floor, level * p99)
        cands, cut = _candidate(mag, thr, o, border, img_side, max_cell)
        cut_area = max(cut_area, cut)
        for m in cands:
            scored.append((_plausibility(float(m.sum()), expected_area_px), thr, m))
    image_edges = thin_edges(gx, gy, max(floor, o.image_edge_level * p99), (u0, v0))
    base = {"roi": roi, "box": (u0, v0, w, h), "image_edges": image_edges}
    if not scored:
        if (cut_area >= o.min_area_px or (roi is not None and roi.touches_border)
                or _edges_at_side(image_edges, img_side, (u0, v0)) >= 15):
            return Silhouette(ok=False, cut=True, **base,
                              reason="target cut by the image border: the only large region "
                                     "touches the border of the image (or of its "
                                     "undistorted area)")
        return Silhouette(ok=False, **base, reason=(
            f"no closed silhouette of at least min_area_px={o.min_area_px} px in the ROI "
            "(target absent, or its outline is open)"))
    size = math.sqrt(expected_area_px) if expected_area_px else None
    scored.sort(key=lambda s: s[0])
    cands: list[tuple[float, float, NDArray]] = []
    seen: set[tuple] = set()
    for _, thr, m in scored:
        if len(cands) >= o.max_candidates:
            break
        c0, r0, bw, bh = _bounding_box(m)
        key = (int(m.sum()) // 50, r0 // 4, c0 // 4, (r0 + bh - 1) // 4, (c0 + bw - 1) // 4)
        if key in seen:
            continue
        seen.add(key)
        if o.body_fraction > 0:
            sz = size or math.sqrt(m.sum())
            m = _body_and_appendages(m, max(2, int(round(o.body_fraction * sz))),
                                     int(o.appendage_px))
        cands.append((_plausibility(float(m.sum()), expected_area_px), thr, m))
    cands.sort(key=lambda s: s[0])
    # the largest region reaching the image border: the target is cut (what is left
    # inside, a panel or a face, would be matched as if it were the whole target)
    largest = max(cands, key=lambda c: int(c[2].sum()))
    whole = [c for c in cands if not (c[2] & img_side).any()]
    # ... or a larger region was dropped for touching the image border, or the strong edges
    # reach the border and what is left is much smaller than the target should be (an
    # outline cut open by the border cannot be filled)
    dropped_larger = cut_area >= max(o.min_area_px, int(largest[2].sum()))
    too_small = expected_area_px is not None and largest[2].sum() < 0.5 * expected_area_px
    roi_cut = too_small and ((roi is not None and roi.touches_border)
                             or _edges_at_side(image_edges, img_side, (u0, v0)) >= 15)
    if (largest[2] & img_side).any() or not whole or dropped_larger or roi_cut:
        return Silhouette(ok=False, mask=largest[2], edge_threshold=largest[1], cut=True,
                          **base, reason="target cut by the image border: its silhouette "
                                         "reaches the border of the image (or of its "
                                         "undistorted area)")
    _, thr, _ = whole[0]
    masks = [m for _, _, m in whole]
    sil = Silhouette(ok=True, edge_threshold=thr, cut=False, candidates=masks,
                     _grad=(gx, gy, thr, o.edge_search_px), **base)
    return sil.select(0)
