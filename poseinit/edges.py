"""Image edges and how a projected model meets them: the pieces both pose initializers share.

One implementation per idea, used by :mod:`poseinit.roi`, :mod:`poseinit.svd` and
:mod:`poseinit.silhouette`:

Gradients and thin edges
------------------------
* :func:`sobel_gradients` ``(img, sigma_px=0) -> (gx, gy)``: 3x3 Sobel derivatives of a
  grey (h, w) or colour (h, w, c) image after an optional Gaussian, float32, divided by 8
  so that a unit step gives 1 per grey level (every gradient threshold in the package is
  then in grey levels per pixel). Colour: each pixel takes the channel with the strongest
  gradient there.
* :func:`gradient_magnitude` ``(gray, sigma_px) -> (h, w)``: the magnitude of the above.
* :func:`canny_edges` ``(gx, gy, low, high) -> uint8 (h, w)``: one-pixel edges by
  non-maximum suppression along the gradient and hysteresis (OpenCV's Canny on the given
  derivatives), thresholds in grey levels per pixel.
* :func:`thin_edges` ``(gx, gy, threshold, offset) -> EdgeSet``: non-maximum suppression
  with sub-pixel positions (points, unit normals, strength), for point-based matching.

Oriented chamfer (distance of projected model points to image edges of the right direction)
--------------------------------------------------------------------------------------------
* :class:`NearestEdgeMap` ``.build(box, edges, gx, gy)``: one distance transform of an edge
  map with the unit gradient direction of the nearest edge pixel of every pixel;
  :meth:`NearestEdgeMap.lookup` ``(uv) -> (distance, direction, inside)``. The oriented
  test is "the nearest edge is near AND parallel": one transform, cheap for many poses.
* :class:`DirectionalChamfer` ``(edges, n_bins=6, cap_px=6)`` over an edge point set
  (anything with ``points``, ``normals`` and ``box``): one capped distance transform per
  orientation bin, :meth:`DirectionalChamfer.score` ``(uv, normals) -> distance`` is the
  distance to the nearest edge OF THE SAMPLE'S ORIENTATION (Liu et al.'s fast directional
  chamfer): a parallel edge behind a nearer crossing one is still found, at ``n_bins``
  times the build cost.
* :func:`shift_grid` ``(half_px, step_px=1) -> (G, 2)``: the square grid of integer image
  shifts that the many-shift scorings search (read-only, made once per size).
* :func:`pair_edges` ``(y, ny, measured, gate, agreement)``: each predicted point paired
  with the nearest parallel edge point of a k-d tree (``measured.tree``) and the signed
  point-to-line distance along that edge's normal (Chen and Medioni's point-to-plane).

Projection of model segments
----------------------------
* :func:`project_pinhole` ``(P_cam, camera) -> uv``: undistorted pixels of camera-frame
  points (..., 3), NaN behind the camera.
* :func:`project_with_normals` ``(R, t, X, D, camera) -> (P, uv, n)``: model points X (N, 3)
  on segments of unit direction D (N, 3) under K poses ``R (K, 3, 3), t (K, 3)`` at once:
  camera-frame points (K, N, 3), pixels (K, N, 2) and the unit image normals of their
  segments (K, N, 2).
* :func:`segment_normals` ``(segments, R, t, camera) -> (K, S, 2)``: image normals of model
  segments (S, 2, 3) given by their end points, at K poses.

Conventions: pixels ``(u, v)`` = (column, row), pixel centres at integer coordinates, arrays
indexed ``[row, col]``; a box is ``(u0, v0, w, h)`` in the full (undistorted) image; model
points in metres in the model frame; poses ``T_cam_model``.

References
----------
Canny, "A Computational Approach to Edge Detection", IEEE TPAMI 8(6), 1986; Devernay,
"A Non-Maxima Suppression Method for Edge Detection with Sub-Pixel Accuracy", INRIA
RR-2724, 1995.
Barrow et al., "Parametric correspondence and chamfer matching", IJCAI 1977; Borgefors,
"Hierarchical Chamfer Matching", IEEE TPAMI 10(6), 1988; Liu, Tuzel, Veeraraghavan and
Chellappa, "Fast Directional Chamfer Matching", CVPR 2010.
Chen and Medioni, "Object Modelling by Registration of Multiple Range Images", Image and
Vision Computing 10(3), 1992.
Chiodini et al., Sec. II-A and II-B (Sobel edges in both initializers).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from rigcore.optics import CameraModel

__all__ = ["EdgeSet", "NearestEdgeMap", "DirectionalChamfer", "sobel_gradients",
           "gradient_magnitude", "canny_edges", "thin_edges", "pair_edges", "project_pinhole",
           "project_with_normals", "segment_normals", "segment_samples", "shift_grid"]

Array = NDArray[np.float64]
Box = tuple[int, int, int, int]


# =========================================================================== gradients
def sobel_gradients(img: NDArray, sigma_px: float = 0.0) -> tuple[NDArray[np.float32],
                                                                  NDArray[np.float32]]:
    """Sobel derivatives ``(gx, gy)``, float32 (h, w), grey levels per pixel.

    ``img`` is grey (h, w) or colour (h, w, c); it is smoothed by a Gaussian of
    ``sigma_px`` first (0: not). The kernels are divided by 8 (a unit step gives 1). For
    colour, each pixel takes the derivatives of the channel with the strongest gradient
    there (an edge between two colours of equal brightness is still an edge).
    """
    s = np.asarray(img, dtype=np.float32)
    if sigma_px > 0:
        s = cv2.GaussianBlur(s, (0, 0), float(sigma_px))
    gx = cv2.Sobel(s, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(s, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    if gx.ndim == 3:
        k = np.argmax(gx * gx + gy * gy, axis=2)[..., None]
        gx = np.take_along_axis(gx, k, axis=2)[..., 0]
        gy = np.take_along_axis(gy, k, axis=2)[..., 0]
    return np.ascontiguousarray(gx), np.ascontiguousarray(gy)


def gradient_magnitude(gray: NDArray, smooth_sigma_px: float = 1.0) -> NDArray[np.float32]:
    """Sobel gradient magnitude (h, w) float32 of a grey image, grey levels per pixel
    (:func:`sobel_gradients` after a Gaussian of ``smooth_sigma_px``)."""
    gx, gy = sobel_gradients(gray, smooth_sigma_px)
    return cv2.magnitude(gx, gy)


def canny_edges(gx: NDArray, gy: NDArray, low: float, high: float) -> NDArray[np.uint8]:
    """One-pixel edges (uint8, 255 on an edge): non-maximum suppression along the gradient
    and hysteresis between ``low`` and ``high`` (grey levels per pixel), OpenCV's Canny on
    the given derivatives (passed as int16 at 1/16 grey level).

    References: Canny 1986.
    """
    k = 16.0
    dx = np.clip(np.rint(np.asarray(gx) * k), -32767, 32767).astype(np.int16)
    dy = np.clip(np.rint(np.asarray(gy) * k), -32767, 32767).astype(np.int16)
    return cv2.Canny(dx, dy, float(low * k), float(high * k), L2gradient=True)


@dataclass
class EdgeSet:
    """Thin image edges with sub-pixel positions (:func:`thin_edges`).

    Attributes
    ----------
    points : (N, 2) edge positions ``(u, v)``, pixels.
    normals : (N, 2) unit gradient directions (towards brighter).
    strength : (N,) gradient magnitude, grey levels per pixel.
    """

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    strength: NDArray[np.float32]

    def __len__(self) -> int:
        return len(self.points)


def thin_edges(gx: NDArray, gy: NDArray, threshold: float,
               offset: tuple[float, float] = (0.0, 0.0)) -> EdgeSet:
    """Non-maximum suppression of the gradient along its direction, sub-pixel positions.

    A pixel is an edge when its magnitude exceeds ``threshold`` and both neighbours along
    the gradient direction (quantised to 0, 45, 90, 135 deg); the position is refined by a
    parabola through the three magnitudes. ``offset`` is added to the positions (the crop's
    origin in the full image).

    References: Canny 1986; Devernay 1995.
    """
    mag = cv2.magnitude(gx, gy)
    M = np.pad(mag, 1)
    r, c = np.nonzero(mag > threshold)
    m1 = mag[r, c]
    q = (np.round(np.arctan2(gy[r, c], gx[r, c]) / (np.pi / 4)).astype(np.int64)) % 4
    steps = np.array([(1, 0), (1, 1), (0, 1), (-1, 1)])  # (du, dv): u, diagonal, v, anti
    du, dv = steps[q, 0], steps[q, 1]
    m2 = M[1 + r + dv, 1 + c + du]  # ahead along the gradient
    m0 = M[1 + r - dv, 1 + c - du]  # behind
    keep = (m1 >= m2) & (m1 > m0)
    r, c, m0, m1, m2, q = r[keep], c[keep], m0[keep], m1[keep], m2[keep], q[keep]
    den = m0 - 2 * m1 + m2
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den < 0, 0.5 * (m0 - m2) / den, 0.0)
    s = np.clip(s, -0.5, 0.5)
    pts = (np.column_stack([c, r]).astype(float) + s[:, None] * steps[q]
           + np.asarray(offset, float))
    nrm = np.column_stack([gx[r, c], gy[r, c]]).astype(float) / np.maximum(m1, 1e-12)[:, None]
    return EdgeSet(points=pts, normals=nrm, strength=m1.astype(np.float32))


# =========================================================================== oriented chamfer
@dataclass
class NearestEdgeMap:
    """Distance to the nearest edge pixel and that pixel's gradient direction, over a crop.

    Attributes
    ----------
    box : (u0, v0, w, h) of the crop in the full image.
    edges : (h, w) uint8 edge map (255 on edges).
    distance : (h, w) float32 distance (px) to the nearest edge pixel (1e6 with no edge).
    nearest_dir : (h, w, 2) float32 unit gradient direction at the nearest edge pixel.
    gx, gy : (h, w) float32 crop gradients (grey levels per pixel).
    """

    box: Box
    edges: NDArray[np.uint8]
    distance: NDArray[np.float32]
    nearest_dir: NDArray[np.float32]
    gx: NDArray[np.float32]
    gy: NDArray[np.float32]

    @classmethod
    def build(cls, box: Box, edges: NDArray[np.uint8], gx: NDArray[np.float32],
              gy: NDArray[np.float32]) -> NearestEdgeMap:
        """Distance transform (``cv2.DIST_L2``, mask 5) with nearest-edge labels."""
        h, w = edges.shape
        src = np.where(edges > 0, 0, 255).astype(np.uint8)
        if not (edges > 0).any():
            return cls(tuple(box), edges, np.full((h, w), 1e6, np.float32),
                       np.zeros((h, w, 2), np.float32), gx, gy)
        dist, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5,
                                                       labelType=cv2.DIST_LABEL_PIXEL)
        rr, cc = np.nonzero(edges > 0)
        # labels number the zero pixels of src 1..K in row-major order, as np.nonzero does
        g = np.stack([gx[rr, cc], gy[rr, cc]], axis=1)
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-9)
        lut = np.zeros((len(rr) + 1, 2), np.float32)
        lut[1:] = g
        ndir = lut[np.clip(labels, 0, len(rr))]
        return cls(tuple(box), edges, dist.astype(np.float32), ndir, gx, gy)

    def lookup(self, uv: NDArray) -> tuple[Array, NDArray[np.float32], NDArray[np.bool_]]:
        """``(distance, nearest_dir, inside)`` at full-image pixels ``uv`` (..., 2), nearest
        pixel; outside the crop (or NaN) the distance is ``inf`` and ``inside`` False."""
        u0, v0, W, H = self.box
        cu = np.rint(uv[..., 0] - u0)
        cv_ = np.rint(uv[..., 1] - v0)
        inside = (np.isfinite(cu) & np.isfinite(cv_) & (cu >= 0) & (cu < W) & (cv_ >= 0)
                  & (cv_ < H))
        ci = np.where(inside, cu, 0).astype(np.intp)
        ri = np.where(inside, cv_, 0).astype(np.intp)
        h, w = self.distance.shape
        if W > w or H > h:  # a box larger than the maps: index them as they are (IndexError)
            dist = np.where(inside, self.distance[ri, ci], np.inf)
            return dist, self.nearest_dir[ri, ci], inside
        # one flat index for both maps: the same elements as [ri, ci], gathered at a
        # fraction of the cost of 2-D fancy indexing (this runs for every scored pose)
        flat = ri * w + ci
        dist = np.where(inside, self.distance.reshape(-1).take(flat), np.inf)
        return dist, self.nearest_dir.reshape(-1, 2).take(flat, axis=0), inside

    def edge_density(self) -> float:
        """Fraction of the crop's pixels that are edges (a clutter measure, scale-free)."""
        return float(np.count_nonzero(self.edges)) / max(1, self.edges.size)


class DirectionalChamfer:
    """Distance transforms of edge points per orientation, for fast pose scoring.

    ``edges`` is any object with ``points`` (N, 2) full-image pixels, ``normals`` (N, 2)
    unit gradient directions and ``box`` (u0, v0, w, h). The edge orientations (modulo pi:
    the sign of a silhouette's contrast is unknown) are binned into ``n_bins``; each bin's
    distance transform is computed over the edges of that bin and its two neighbours (so an
    orientation error of up to 1.5 bins is tolerated). A sample at pixel (u, v) with normal
    angle theta scores the distance to the nearest edge of its orientation, capped at
    ``cap_px``.

    References
    ----------
    Liu, Tuzel, Veeraraghavan and Chellappa, CVPR 2010; Borgefors, IEEE TPAMI 10(6), 1988.
    """

    #: largest image shift (px, per axis) that :meth:`score_shifted` takes as an index offset
    MAX_SHIFT_PX = 32
    # a capped border this wide lets an index clipped to ``MAX_SHIFT_PX`` inside the padded
    # array move by up to ``MAX_SHIFT_PX`` and still land on the border when it started
    # outside the box (see score_shifted)
    _PAD = 2 * MAX_SHIFT_PX + 1

    def __init__(self, edges: Any, n_bins: int = 6, cap_px: float = 6.0) -> None:
        u0, v0, w, h = (int(x) for x in edges.box)
        self.box = (u0, v0, w, h)
        self.n_bins = int(n_bins)
        self.cap = float(cap_px)
        P = np.asarray(edges.points, dtype=float).reshape(-1, 2)
        b = self.bins(np.asarray(edges.normals, dtype=float).reshape(-1, 2))
        # nearest pixel as floor(x + 0.5), the rounding of the lookups in score()
        c = np.clip(np.floor(P[:, 0] - u0 + 0.5).astype(np.int64), 0, w - 1)
        r = np.clip(np.floor(P[:, 1] - v0 + 0.5).astype(np.int64), 0, h - 1)
        # a border of capped distances around the box: a lookup anywhere needs only a clip
        # to the border, no test of being inside
        pad = self._PAD
        dts = np.full((self.n_bins, h + 2 * pad, w + 2 * pad), self.cap, dtype=np.float32)
        for k in range(self.n_bins):
            sel = (b == k) | (b == (k + 1) % self.n_bins) | (b == (k - 1) % self.n_bins)
            img = np.full((h, w), 255, dtype=np.uint8)
            img[r[sel], c[sel]] = 0
            dts[k, pad:pad + h, pad:pad + w] = np.minimum(
                cv2.distanceTransform(img, cv2.DIST_L2, 3), self.cap)
        self.dts = dts[:, pad:pad + h, pad:pad + w]
        self._flat = dts.reshape(-1)
        self._shape = dts.shape[1:]

    def bins(self, normals: NDArray) -> NDArray[np.intp]:
        """Orientation bin of normals (..., 2)."""
        ang = np.arctan2(normals[..., 1], normals[..., 0]) % np.pi
        return np.minimum((ang * (self.n_bins / np.pi)).astype(np.intp), self.n_bins - 1)

    def score(self, uv: NDArray, normals: NDArray, bins: NDArray | None = None) -> NDArray:
        """Capped distances (..., K) of samples uv (..., K, 2) with normals (K, 2) or
        (..., K, 2) (or their precomputed ``bins``); samples outside the box score the cap."""
        u0, v0, w, h = self.box
        H2, W2 = self._shape
        b = self.bins(normals) if bins is None else bins
        pad = self._PAD
        # floor(x + 0.5) is the nearest pixel; anything outside lands on the capped border
        c = np.clip(np.floor(uv[..., 0] - (u0 - 0.5 - pad)), 0, W2 - 1).astype(np.intp)
        r = np.clip(np.floor(uv[..., 1] - (v0 - 0.5 - pad)), 0, H2 - 1).astype(np.intp)
        return self._flat[(b * H2 + r) * W2 + c]

    def score_shifted(self, uv: NDArray, normals: NDArray | None, shifts: NDArray,
                      bins: NDArray | None = None) -> NDArray:
        """Capped distances (..., G, K) of samples uv (..., K, 2) moved by each of the
        integer image shifts (G, 2) or (..., G, 2) (px): the same values as
        ``score(uv[..., None, :, :] + shifts[..., :, None, :], ...)``, computed as index
        offsets into the distance transforms (the costly rounding and clipping is done
        once per sample, not once per sample and shift). Normals (..., K, 2) or their
        ``bins`` (..., K) as in :meth:`score`. Shifts beyond ``MAX_SHIFT_PX`` or not whole
        pixels go through :meth:`score`."""
        shifts = np.asarray(shifts, dtype=float)
        S = self.MAX_SHIFT_PX
        if not (np.all(np.abs(shifts) <= S) and np.all(shifts == np.rint(shifts))):
            nb = None if normals is None else np.asarray(normals)[..., None, :, :]
            bb = None if bins is None else np.asarray(bins)[..., None, :]
            return self.score(np.asarray(uv)[..., None, :, :] + shifts[..., :, None, :],
                              nb, bb)
        u0, v0, w, h = self.box
        H2, W2 = self._shape
        b = self.bins(normals) if bins is None else np.asarray(bins)
        pad = self._PAD
        # an index clipped to [S, size - 1 - S] and moved by at most S stays within the
        # array; one that was clipped (it lay more than pad - S px outside the box) stays on
        # the capped border, where the exact position would also be
        c = np.clip(np.floor(uv[..., 0] - (u0 - 0.5 - pad)), S, W2 - 1 - S).astype(np.intp)
        r = np.clip(np.floor(uv[..., 1] - (v0 - 0.5 - pad)), S, H2 - 1 - S).astype(np.intp)
        base = (b * H2 + r) * W2 + c
        off = (shifts[..., 1] * W2 + shifts[..., 0]).astype(np.intp)
        # ndarray.take: the values of self._flat[index], a gather at less cost (this runs
        # thousands of times per frame over (G, K) indices)
        return self._flat.take(base[..., None, :] + off[..., :, None])


@functools.lru_cache(maxsize=32)
def shift_grid(half_px: int, step_px: int = 1) -> NDArray[np.float64]:
    """The integer image shifts ``(du, dv)`` (G, 2), px, of a square grid: on each axis the
    multiples of ``step_px`` within ``+-half_px`` (symmetric, and the unshifted 0 always in
    it, also when ``step_px`` does not divide ``half_px``), ``du`` varying fastest
    (``np.meshgrid``'s order).
    Read-only and made once per size: the scorings of
    :meth:`DirectionalChamfer.score_shifted` ask for the same few grids thousands of times
    per frame."""
    step = max(1, int(step_px))
    k = int(half_px) // step
    s = np.arange(-k, k + 1, dtype=float) * step
    grid = np.stack(np.meshgrid(s, s), axis=-1).reshape(-1, 2)
    grid.setflags(write=False)
    return grid


_NEIGHBOURS = 6


def pair_edges(y: NDArray, ny: NDArray, measured: Any, gate: float,
               agreement: float) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Pair predicted edge points ``y`` (K, 2) with normals ``ny`` with parallel image edges.

    ``measured`` has ``points`` (N, 2), unit ``normals`` (N, 2) and a k-d tree of the points
    (``tree``, ``scipy.spatial.cKDTree``). Among the few nearest image edges within
    ``1.5 gate``, the nearest whose direction agrees (``|cos| >= agreement``) is taken.
    Returns ``(ok, index, signed distance along the image edge's normal, distance)``.

    References: Chen and Medioni 1992 (point-to-plane pairing).
    """
    k = min(_NEIGHBOURS, len(measured.points))
    dist, j = measured.tree.query(y, k=k, distance_upper_bound=1.5 * gate)
    dist = np.asarray(dist).reshape(len(y), k)
    j = np.asarray(j).reshape(len(y), k)
    fin = np.isfinite(dist)
    jj = np.where(fin, j, 0)
    nj = measured.normals[jj]
    cos = np.abs(nj[..., 0] * ny[:, None, 0] + nj[..., 1] * ny[:, None, 1])
    good = fin & (cos >= agreement)
    first = np.argmax(good, axis=1)
    ar = np.arange(len(y))
    ok = good[ar, first]
    idx = jj[ar, first]
    m = measured.normals[idx]
    e = measured.points[idx] - y
    d = m[:, 0] * e[:, 0] + m[:, 1] * e[:, 1]
    ok &= np.abs(d) <= gate
    return ok, idx, d, np.where(ok, dist[ar, first], np.inf)


# =========================================================================== model samples
def segment_samples(a: NDArray, b: NDArray, spacing_m: float) -> tuple[Array, Array] | None:
    """``(points, direction)`` sampled along the model segment ``a``-``b`` (metres):
    ``k = max(2, floor(L / spacing_m))`` points at the centres of ``k`` equal parts (half a
    part short of the ends, where two edges meet) and the unit direction ``(b - a) / L``;
    None for a segment of zero length."""
    L = float(np.linalg.norm(b - a))
    if L <= 0:
        return None
    k = max(2, int(L / spacing_m))
    t = (np.arange(k) + 0.5) / k
    return a + t[:, None] * (b - a), (b - a) / L


# =========================================================================== projection
def project_pinhole(P_cam: NDArray, camera: CameraModel) -> Array:
    """Undistorted pixels (..., 2) of camera-frame points (..., 3), metres; NaN at or behind
    the camera (z <= 1 um). ``camera``'s distortion is ignored (pinhole)."""
    P_cam = np.asarray(P_cam, dtype=float)
    z = P_cam[..., 2]
    # written into the output (the values of fx x / z + cx, without np.stack's copy: this
    # runs thousands of times per frame)
    uv = np.empty(P_cam.shape[:-1] + (2,))
    u, v = uv[..., 0], uv[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(camera.fx * P_cam[..., 0], z, out=u)
        np.divide(camera.fy * P_cam[..., 1], z, out=v)
    u += camera.cx
    v += camera.cy
    uv[z <= 1e-6] = np.nan
    return uv


def _unit_normals(d: Array) -> Array:
    # np.linalg.norm's and np.stack's values, without their overhead (runs per scored pose)
    d = d / np.maximum(np.sqrt(np.add.reduce(d * d, axis=-1, keepdims=True)), 1e-12)
    out = np.empty_like(d)
    np.negative(d[..., 1], out=out[..., 0])
    out[..., 1] = d[..., 0]
    return out


def project_with_normals(R: NDArray, t: NDArray, X: NDArray, D: NDArray,
                         camera: CameraModel, step_m: float = 0.005
                         ) -> tuple[Array, Array, Array]:
    """Model points on segments under K poses at once, with their segments' image normals.

    Parameters
    ----------
    R : (K, 3, 3) or (3, 3), t : (K, 3) or (3,) the poses ``T_cam_model`` (one ``t`` may
        serve all ``R``).
    X : (N, 3) model points (m); D : (N, 3) unit directions of their segments.
    camera : pinhole model (distortion ignored).
    step_m : the normal is that of the image of ``X -> X + step_m D`` (a tangent).

    Returns
    -------
    P : (K, N, 3) camera-frame points (m); uv : (K, N, 2) pixels (NaN behind the camera);
    n : (K, N, 2) unit image normals of the segments. Without a leading K in ``R`` the
    outputs have none either.
    """
    R = np.asarray(R, dtype=float)
    single = R.ndim == 2
    Rk = R[None] if single else R
    tk = np.asarray(t, dtype=float).reshape(-1, 3)
    # matmul, not einsum: einsum's generic loop is several times slower at these sizes
    RkT = np.swapaxes(Rk, -1, -2)
    P = np.matmul(np.asarray(X, dtype=float), RkT) + tk[:, None, :]
    Q = P + step_m * np.matmul(np.asarray(D, dtype=float), RkT)
    uv = project_pinhole(P, camera)
    n = _unit_normals(project_pinhole(Q, camera) - uv)
    if single:
        return P[0], uv[0], n[0]
    return P, uv, n


def segment_normals(segments: NDArray, R: NDArray, t: NDArray,
                    camera: CameraModel) -> Array:
    """(K, S, 2) unit image normals of model segments (S, 2, 3) (end points, m) at K poses
    ``R (K, 3, 3), t (K, 3)`` (pinhole)."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=float).reshape(-1, 3)
    S = len(segments)
    P = (np.matmul(np.asarray(segments, float).reshape(1, -1, 3), np.swapaxes(R, -1, -2))
         + t[:, None, :]).reshape(len(R), S, 2, 3)
    uv = project_pinhole(P, camera)  # (K, S, 2, 2)
    return _unit_normals(uv[:, :, 1] - uv[:, :, 0])
