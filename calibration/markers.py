"""Detection of retro-reflective calibration markers with sub-pixel centres.

The circular Hough transform (``cv2.HoughCircles``) proposes candidates; its
centres are quantised to the accumulator grid (about 0.4 px RMS), so each one is
refined on the image itself:

1. **Local background** - a plane fitted robustly to an annulus around the
   candidate (lab illumination gradients and nearby clutter are not flat) is
   subtracted from the window.
2. **Intensity centroid** - the first moment of the background-subtracted
   brightness inside a circular mask that contains the whole blurred disc,
   iterated with the mask re-centred until it moves less than 1e-3 px. For a
   uniformly bright silhouette blurred by a symmetric point-spread function the
   centroid is the centroid of the silhouette's area (convolution keeps the
   first moment).
3. **Projection correction** (when the camera model is given) - the area
   centroid of a sphere's image is not the image of its centre: perspective
   stretches off-axis silhouettes outward and lens distortion bends them. The
   silhouette is modelled as the cone of half-angle ``alpha`` around the ray
   through the sphere's centre, projected through the lens model; ``alpha`` and
   the ray are solved so that the modelled area and centroid match the measured
   ones, and the centre is reported as the projection of that ray. This
   matters in the outer field of a wide-angle lens (several pixels for a 30 px
   marker at 55 deg off-axis) and is below 0.01 px near the centre.

Each candidate is then verified (contrast over the local background and its
noise, axis ratio of the second moments, agreement of the flux radius with the
moment radius) so that dim rings, streaks and clutter that Hough proposes are
rejected with a counted reason.

Pixels are ``(u, v)`` = (column, row), pixel centres at integer coordinates
(OpenCV); images are indexed ``[row, col]``.

References
----------
Chiodini et al., Sec. III (circular Hough transform for the markers);
Shortis, Clarke, Short, "A comparison of some techniques for the subpixel
location of discrete target images", SPIE 2350, 1994 (centroid methods);
Matsuoka & Maruyama, "Eccentricity on an image caused by projection of a
circle and a sphere", ISPRS Annals III-5, 2016 (the projection bias corrected here).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore.config import check_limits, limits
from rigcore.geometry import cone_rays
from rigcore.optics import CameraModel

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MarkerDetectorOptions:
    """Settings of :func:`detect_markers` (pixels and DN).

    Attributes
    ----------
    refine : "ellipse" (ellipse fitted to sub-pixel edge points, robust to
        background steps; the default) or "centroid" (half-level thresholded
        intensity centroid only). Both start from the centroid.
    min_radius_px, max_radius_px : expected range of marker image radii.
    hough_dp : inverse accumulator resolution of ``cv2.HoughCircles``.
    hough_canny_high : upper Canny threshold (``param1``), DN.
    hough_votes : accumulator threshold (``param2``); low on purpose (verification follows).
    pre_blur_px : Gaussian sigma applied before Hough (not before refinement).
    min_contrast_dn : minimum brightness of the disc over its local background, DN.
    min_snr : minimum contrast over the local background noise (1 sigma).
    min_axis_ratio : minimum minor/major axis ratio of the second moments.
    max_radius_mismatch : allowed relative mismatch of flux radius and moment radius.
    max_edge_rms_px : an ellipse fit worse than this (and than 3x the image's median)
        rejects the marker.
    mask_margin_px : margin of the centroid mask beyond the radius (covers the blur).
    correct_projection : apply the sphere projection correction when a camera is given.
    max_candidates : at most this many candidates are refined (strongest first, at most
        three per blob).
    """

    refine: Literal["ellipse", "centroid"] = "ellipse"
    # ranges declared with the fields, checked by rigcore.config.check_limits
    min_radius_px: float = field(default=3.0, metadata=limits(gt=0, unit="px"))
    max_radius_px: float = 30.0
    hough_dp: float = field(default=1.0, metadata=limits(ge=1))
    hough_canny_high: float = 60.0
    hough_votes: float = 9.0
    pre_blur_px: float = 0.8
    min_contrast_dn: float = 40.0
    min_snr: float = 10.0
    min_axis_ratio: float = 0.55
    max_radius_mismatch: float = 0.3
    mask_margin_px: float = 2.5
    max_edge_rms_px: float = 0.1
    correct_projection: bool = True
    max_candidates: int = field(default=2000, metadata=limits(ge=1))

    def __post_init__(self) -> None:
        check_limits(self)
        if not self.min_radius_px <= self.max_radius_px:
            raise ValueError(
                f"need min_radius_px <= max_radius_px, got {self.min_radius_px}, {self.max_radius_px}"
            )


@dataclass
class MarkerDetections:
    """Markers found in one image.

    Attributes
    ----------
    centres_uv : (N, 2) refined centres, distorted pixels. With a camera model and
        ``correct_projection`` they estimate the projection of each sphere's centre.
    hough_uv : (N, 2) the raw Hough centres of the same markers.
    radii_px : (N,) area-equivalent image radius (of the fitted ellipse, or of the
        half-level area with ``refine="centroid"``), pixels.
    contrast_dn : (N,) disc brightness over the local background, DN.
    snr : (N,) contrast over the local background noise.
    axis_ratio : (N,) minor / major axis of the second moments.
    edge_rms_px : (N,) RMS distance of the edge points from the fitted ellipse
        (0 with ``refine="centroid"``); large when clutter touches the rim.
    n_candidates : Hough candidates examined.
    rejected : reason -> number of candidates rejected for it.
    """

    centres_uv: Array
    hough_uv: Array
    radii_px: Array
    contrast_dn: Array
    snr: Array
    axis_ratio: Array
    edge_rms_px: Array = field(default_factory=lambda: np.zeros(0))
    n_candidates: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.centres_uv)

    @classmethod
    def empty(cls, n_candidates: int = 0, rejected: dict[str, int] | None = None) -> MarkerDetections:
        z2, z = np.zeros((0, 2)), np.zeros(0)
        return cls(z2, z2.copy(), z, z.copy(), z.copy(), z.copy(), z.copy(), n_candidates,
                   dict(rejected or {}))


def _to_gray(image: NDArray) -> NDArray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {np.asarray(image).shape}")
    return img


def _top_hat(gray: NDArray, options: MarkerDetectorOptions) -> NDArray[np.uint8]:
    """Bright compact structure only: white top-hat (kernel wider than the largest marker)."""
    img8 = gray
    if img8.dtype != np.uint8:
        lo, hi = float(np.min(img8)), float(np.max(img8))
        img8 = np.clip((img8 - lo) * (255.0 / max(hi - lo, 1e-9)), 0, 255).astype(np.uint8)
    k = int(2 * np.ceil(options.max_radius_px * 1.15) + 5)
    return cv2.morphologyEx(img8, cv2.MORPH_TOPHAT, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))


def hough_candidates(gray: NDArray, options: MarkerDetectorOptions) -> Array:
    """Candidates (K, 3): u, v, radius in pixels.

    ``cv2.HoughCircles`` runs on the white top-hat of the image, thresholded at
    half ``min_contrast_dn``: illumination gradients, large furniture and dim
    clutter vanish, so the circles it votes for are bright compact blobs. The
    smallest discs (radius 3-4 px) have too few edge pixels for reliable votes,
    so local maxima of the top-hat above ``min_contrast_dn`` are added as
    candidates too; all candidates go through the same verification.
    """
    th = _top_hat(gray, options)
    pre = np.clip((th.astype(np.int16) - int(0.5 * options.min_contrast_dn)) * 2, 0, 255).astype(np.uint8)
    if options.pre_blur_px > 0:
        pre = cv2.GaussianBlur(pre, (0, 0), options.pre_blur_px)
    c = cv2.HoughCircles(
        pre, cv2.HOUGH_GRADIENT, options.hough_dp,
        minDist=max(2.0, 1.5 * options.min_radius_px),
        param1=options.hough_canny_high, param2=options.hough_votes,
        minRadius=max(1, int(np.floor(options.min_radius_px * 0.8))),
        maxRadius=int(np.ceil(options.max_radius_px * 1.15)),
    )
    hough = np.zeros((0, 3)) if c is None else c.reshape(-1, 3).astype(float)
    # a tiny ramp breaks the ties of flat plateaus (a saturated cable), which would
    # otherwise make every one of their pixels a "maximum"; in float64, since a ramp step
    # of 1e-3 / (H W) is below float32's resolution at 255 for any full-HD frame
    H, W = th.shape
    ramp = (np.arange(W, dtype=np.float64)[None, :] + W * np.arange(H, dtype=np.float64)[:, None])
    sm = cv2.GaussianBlur(th.astype(np.float64), (0, 0), 1.0) + ramp * (1e-3 / (H * W))
    peak = (sm == cv2.dilate(sm, np.ones((5, 5), np.uint8))) & (sm >= options.min_contrast_dn)
    v, u = np.nonzero(peak)
    maxima = np.column_stack([u, v, np.full(len(u), options.min_radius_px)]).astype(float)
    return np.vstack([hough, maxima])


def _robust_plane(x: Array, y: Array, z: Array) -> Array:
    """Plane z = a + b x + c y fitted with two rounds of 3-sigma (MAD) rejection (coefficients)."""
    A = np.column_stack([np.ones_like(x), x, y])
    keep = np.ones(len(z), dtype=bool)
    coef = np.array([np.median(z), 0.0, 0.0])
    for _ in range(2):
        if keep.sum() < 6:
            break
        Ak = A[keep]
        try:
            coef = np.linalg.solve(Ak.T @ Ak, Ak.T @ z[keep])
        except np.linalg.LinAlgError:
            break
        res = z - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(res[keep])))
        keep = np.abs(res) <= 3.0 * max(sigma, 0.5)
    return coef


def _pixel_noise(patch: Array, region: NDArray[np.bool_]) -> float:
    """Pixel noise (1 sigma) in ``region`` from the MAD of horizontal neighbour differences.

    Differences cancel the background's shape, and the MAD ignores the few that
    straddle an edge of the clutter, so a step in the background does not count as noise.
    """
    both = region[:, 1:] & region[:, :-1]
    d = np.diff(patch, axis=1)[both]
    if d.size < 8:
        return 1.0
    return max(1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2.0), 0.5)


@dataclass
class _Refined:
    centre: Array
    radius: float
    contrast: float
    snr: float
    axis_ratio: float
    moment_radius: float
    edge_rms: float = 0.0


def refine_centroid(
    gray: NDArray, u: float, v: float, r: float, options: MarkerDetectorOptions,
    tol_px: float = 1e-3,
) -> _Refined | str:
    """Background-subtracted, half-level-thresholded intensity centroid around (u, v), radius guess r.

    The weights are ``max(S - P/2, 0)`` where ``S`` is the brightness over the
    fitted background plane and ``P`` the disc's plateau: symmetric about the
    edge of a blurred disc (so unbiased), and blind to dim clutter (a cable
    crossing behind the marker) that a plain centroid would average in. The
    mask is re-centred until the centroid moves less than ``tol_px``.
    Returns the refined marker or the reason it was rejected.
    """
    H, W = gray.shape
    half = int(np.ceil(2.2 * r + options.mask_margin_px + 6))
    u0, v0 = int(round(u)) - half, int(round(v)) - half
    if u0 < 0 or v0 < 0 or u0 + 2 * half >= W or v0 + 2 * half >= H:
        return "touches the image border"
    patch = gray[v0:v0 + 2 * half + 1, u0:u0 + 2 * half + 1].astype(float)
    yy, xx = np.mgrid[0:patch.shape[0], 0:patch.shape[1]].astype(float)
    xx += u0
    yy += v0
    cu, cv = float(u), float(v)
    rad = float(r)
    fit_at = None
    S = patch
    bg_sigma = 1.0
    P = 0.0
    n_fits = 0
    for _ in range(8):
        if fit_at is None or (n_fits < 2 and np.hypot(cu - fit_at[0], cv - fit_at[1]) > 1.0):
            n_fits += 1
            d2 = (xx - cu) ** 2 + (yy - cv) ** 2
            ring = (d2 >= (1.4 * rad + 3.0) ** 2) & (d2 <= (2.2 * rad + 6) ** 2)
            if ring.sum() < 12:
                return "no background around the candidate"
            coef = _robust_plane(xx[ring] - cu, yy[ring] - cv, patch[ring])
            bg_sigma = _pixel_noise(patch, ring)
            S = patch - (coef[0] + coef[1] * (xx - cu) + coef[2] * (yy - cv))
            fit_at = (cu, cv)
        d2 = (xx - cu) ** 2 + (yy - cv) ** 2
        inner = d2 <= max(0.5 * rad, 1.0) ** 2
        P = float(np.median(S[inner]))
        if P <= 0:
            return "no bright disc"
        if P < options.min_contrast_dn:
            return "too faint over the local background"
        mask = d2 <= (rad + options.mask_margin_px) ** 2
        w = np.clip(S[mask] - 0.5 * P, 0.0, None)
        flux = float(w.sum())
        if flux <= 0:
            return "no bright disc"
        nu = float((w * xx[mask]).sum() / flux)
        nv = float((w * yy[mask]).sum() / flux)
        area = float(np.clip((S[mask] - 0.25 * P) / (0.5 * P), 0.0, 1.0).sum())
        shift = np.hypot(nu - cu, nv - cv)
        if shift > 2.0 * rad + 2:
            return "centroid ran away (not a disc)"
        cu, cv = nu, nv
        rad = float(np.clip(np.sqrt(area / np.pi), 0.5 * options.min_radius_px,
                            1.5 * options.max_radius_px))
        if shift < tol_px:
            break
    d2 = (xx - cu) ** 2 + (yy - cv) ** 2
    mask = d2 <= (rad + options.mask_margin_px) ** 2
    w = np.clip(S[mask] - 0.5 * P, 0.0, None)
    flux = float(w.sum())
    if flux <= 0:
        return "no bright disc"
    dx, dy = xx[mask] - cu, yy[mask] - cv
    cxx = float((w * dx * dx).sum() / flux)
    cyy = float((w * dy * dy).sum() / flux)
    cxy = float((w * dx * dy).sum() / flux)
    ev = np.linalg.eigvalsh(np.array([[cxx, cxy], [cxy, cyy]]))
    if ev[0] <= 0:
        return "not a disc (negative second moment)"
    # the half-level weights of a uniform disc of radius r fall off linearly over
    # the blurred edge; their variance per axis is close to r^2 / 4, so twice the
    # root of the mean eigenvalue is an equivalent radius (elliptic discs too)
    moment_radius = float(2.0 * np.sqrt(ev.mean()))
    return _Refined(np.array([cu, cv]), rad, P, P / bg_sigma,
                    float(np.sqrt(ev[0] / ev[1])), moment_radius)


def refine_ellipse(
    gray: NDArray, centre: ArrayLike, r: float, options: MarkerDetectorOptions,
    noise_dn: float = 2.0, n_rays: int = 0,
) -> tuple[Array, float, float] | str:
    """Ellipse fitted to sub-pixel edge points of a disc; returns (centre, area px^2, rms px).

    Along rays from ``centre`` the brightness profile is sampled (bilinear); on
    each ray the edge is where the profile crosses the midpoint between the
    disc's plateau and *that ray's* background just outside the disc, so a step
    in the background (the edge of a table behind the marker) moves no edge
    point. Rays whose edge point is off the fitted ellipse by more than 3 MADs
    (a cable crossing the rim) are dropped and the ellipse refitted
    (``cv2.fitEllipse``, algebraic least squares); so are rays whose background
    band varies by more than 6 ``noise_dn`` (DN, 1 sigma).
    """
    H, W = gray.shape
    c = np.asarray(centre, dtype=float).reshape(2)
    n = n_rays or int(np.clip(2 * np.pi * r, 24, 96))
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    d = np.column_stack([np.cos(phi), np.sin(phi)])
    rho = np.arange(0.0, r + options.mask_margin_px + 1.5, 0.25)
    pts = c[None, None, :] + rho[None, :, None] * d[:, None, :]  # (n, k, 2) as (u, v)
    if pts[..., 0].min() < 0 or pts[..., 1].min() < 0 or pts[..., 0].max() > W - 2 or pts[..., 1].max() > H - 2:
        return "touches the image border"
    x, y = pts[..., 0], pts[..., 1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    # sample the image's own dtype (converting the whole frame per marker costs more than the fit)
    f00, f01 = gray[y0, x0].astype(float), gray[y0, x0 + 1].astype(float)
    f10, f11 = gray[y0 + 1, x0].astype(float), gray[y0 + 1, x0 + 1].astype(float)
    prof = (1 - fy) * ((1 - fx) * f00 + fx * f01) + fy * ((1 - fx) * f10 + fx * f11)
    plateau = float(np.median(prof[:, rho <= 0.5 * r]))
    outside = rho >= r + options.mask_margin_px
    bg = np.median(prof[:, outside], axis=1)
    # a ray whose background band is not flat (a cable or an edge of the clutter
    # right at the rim) has no single background level: leave it out
    spread = prof[:, outside].max(axis=1) - prof[:, outside].min(axis=1)
    flat = spread <= 6.0 * noise_dn + 0.1 * max(plateau - float(np.median(bg)), 0.0)
    level = 0.5 * (plateau + bg)
    above = prof >= level[:, None]
    # the first sample below the level, searching outwards from the inside
    below = ~above & (rho[None, :] > 0.3 * r)
    k = np.argmax(below, axis=1)
    ok = below[np.arange(n), k] & (k > 0) & flat
    if plateau - np.median(bg) <= 0 or ok.sum() < 8:
        return "no disc edge"
    i = np.arange(n)[ok]
    kk = k[ok]
    p1, p0 = prof[i, kk], prof[i, kk - 1]
    t = (p0 - level[ok]) / np.maximum(p0 - p1, 1e-9)
    edge_r = rho[kk - 1] + t * (rho[kk] - rho[kk - 1])
    E = c + edge_r[:, None] * d[ok]
    keep = np.ones(len(E), dtype=bool)
    ell = None
    rms = np.inf
    for _ in range(3):
        if keep.sum() < 6:
            return "no disc edge"
        ell = cv2.fitEllipse(E[keep].astype(np.float32))
        res = _ellipse_residuals(E, ell)
        mad = 1.4826 * float(np.median(np.abs(res[keep])))
        new = np.abs(res) <= max(3.0 * mad, 0.1)
        rms = float(np.sqrt(np.mean(res[keep] ** 2)))
        if np.array_equal(new, keep):
            break
        keep = new
    assert ell is not None
    (eu, ev), (da, db), _ = ell
    return np.array([eu, ev], dtype=float), float(np.pi * da * db / 4.0), rms


def _ellipse_residuals(E: Array, ell: tuple) -> Array:
    """Approximate signed distances (px) of points (N, 2) from an OpenCV RotatedRect ellipse."""
    (eu, ev), (da, db), ang = ell
    a, b = max(da, 1e-6) / 2.0, max(db, 1e-6) / 2.0
    t = np.radians(ang)
    ct, st = np.cos(t), np.sin(t)
    du, dv = E[:, 0] - eu, E[:, 1] - ev
    xr, yr = ct * du + st * dv, -st * du + ct * dv
    rad = np.hypot(xr, yr)
    # radius of the ellipse in the direction of each point
    re = a * b / np.maximum(np.hypot(b * xr, a * yr), 1e-12) * rad
    return rad - re


def prescreen(gray: NDArray, cands: Array, min_contrast_dn: float) -> tuple[NDArray[np.bool_], Array]:
    """Cheap vectorised test: is the candidate's centre brighter than a ring around it?

    Compares the brightest of the 3x3 pixels at each centre with the ring of 16
    samples on a circle of radius ``1.5 r + 3``: with the upper quartile of the
    ring (a marker is brighter than nearly all of its surroundings), and with the
    brighter of every pair of opposite samples taken as the dimmer of the two (a
    straight cable or edge through the centre lights both samples of one pair; a
    neighbour on one side lights only one). Keeps candidates whose difference
    reaches ``min_contrast_dn`` (refinement tests the plateau again). Returns the
    mask and the differences (DN).
    """
    if len(cands) == 0:
        return np.zeros(0, dtype=bool), np.zeros(0)
    H, W = gray.shape
    g = gray.astype(np.float32) if gray.dtype != np.float32 else gray
    u = np.rint(cands[:, 0]).astype(int)
    v = np.rint(cands[:, 1]).astype(int)
    centre = np.full(len(cands), -np.inf)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            centre = np.maximum(centre, g[np.clip(v + dv, 0, H - 1), np.clip(u + du, 0, W - 1)])
    phi = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rr = 1.5 * cands[:, 2:3] + 3.0
    ru = np.clip(np.rint(cands[:, 0:1] + rr * np.cos(phi)), 0, W - 1).astype(int)
    rv = np.clip(np.rint(cands[:, 1:2] + rr * np.sin(phi)), 0, H - 1).astype(int)
    ring = g[rv, ru]
    through = np.minimum(ring[:, :8], ring[:, 8:]).max(axis=1)
    contrast = centre - np.maximum(np.percentile(ring, 75, axis=1), through)
    return contrast >= min_contrast_dn, contrast


def group_duplicates(cands: Array, score: Array) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Candidates (K, 3) in order of decreasing ``score`` and the group of each (greedy NMS).

    A candidate closer than ``max(2, r / 2)`` px to a better group leader (radius
    ``r`` of the leader) joins that leader's group: Hough votes several circles
    per disc and a cable gives a local maximum every few pixels. Returns
    ``(order, group)``: indices into ``cands`` best first, and for each of them
    the position in ``order`` of its group's leader.
    """
    order = np.argsort(-score, kind="stable")
    c = cands[order]
    group = np.full(len(c), -1, dtype=np.intp)
    for k in range(len(c)):
        if group[k] >= 0:
            continue
        group[k] = k
        d2 = (c[k + 1:, 0] - c[k, 0]) ** 2 + (c[k + 1:, 1] - c[k, 1]) ** 2
        free = group[k + 1:] < 0
        group[k + 1:][free & (d2 < max(2.0, 0.5 * c[k, 2]) ** 2)] = k
    return order.astype(np.intp), group


def _cone_outlines(camera: CameraModel, rays: Array, alpha: Array, n: int = 48) -> Array:
    """Distorted outlines (N, n, 2) of cones of half-angle ``alpha`` (N,) around unit ``rays`` (N, 3)."""
    cone = cone_rays(rays, alpha, n)
    return camera.project(cone.reshape(-1, 3)).reshape(len(rays), n, 2)


def _polygon_area_centroid(P: Array) -> tuple[Array, Array]:
    """Area (N,) and area centroid (N, 2) of closed polygons (N, n, 2)."""
    x, y = P[..., 0], P[..., 1]
    x1, y1 = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * y1 - x1 * y
    A = 0.5 * cross.sum(axis=1)
    cx = ((x + x1) * cross).sum(axis=1) / (6 * A)
    cy = ((y + y1) * cross).sum(axis=1) / (6 * A)
    return np.abs(A), np.column_stack([cx, cy])


def projection_offsets(camera: CameraModel, centroids_uv: ArrayLike, areas_px: ArrayLike,
                       iterations: int = 4, centre_model: str = "area") -> Array:
    """Offset (N, 2) from the image of each sphere's centre to its silhouette's area centroid.

    Solves for the ray and the cone half-angle whose projected silhouette has the
    measured area (px^2) and centroid (px); subtract the result from the
    centroids to get the projections of the centres (see the module docstring).
    ``centre_model`` is how the measured centre was obtained: "area" (intensity
    centroid: the silhouette's area centroid) or "ellipse" (centre of an ellipse
    fitted to the outline: a distorted silhouette is not an exact ellipse, and
    the two centres differ by tenths of a pixel at the edge of a wide field).
    """
    m = np.asarray(centroids_uv, dtype=float).reshape(-1, 2)
    area = np.asarray(areas_px, dtype=float).reshape(-1)
    if len(m) == 0:
        return np.zeros((0, 2))
    f = 0.5 * (camera.fx + camera.fy)
    alpha = np.sqrt(area / np.pi) / f
    offset = np.zeros_like(m)
    for _ in range(iterations):
        centre = m - offset
        rays = camera.bearing(centre)
        outl = _cone_outlines(camera, rays, alpha)
        a_mod, c_mod = _polygon_area_centroid(outl)
        if centre_model == "ellipse":
            for k in range(len(outl)):
                if np.all(np.isfinite(outl[k])):
                    c_mod[k] = cv2.fitEllipse(outl[k].astype(np.float32))[0]
        ok = np.isfinite(c_mod).all(axis=1) & (a_mod > 0)
        offset = np.where(ok[:, None], c_mod - camera.project(rays), 0.0)
        alpha = np.where(ok, alpha * np.sqrt(area / np.where(ok, a_mod, 1.0)), alpha)
    return offset


def detect_markers(
    image: NDArray,
    camera: CameraModel | None = None,
    options: MarkerDetectorOptions | None = None,
) -> MarkerDetections:
    """Find the bright circular markers in one image and locate their centres to sub-pixel accuracy.

    Parameters
    ----------
    image : (H, W) grayscale or (H, W, 3) BGR image, any integer or float dtype.
    camera : the camera model of the image (distorted). When given, the image
        size is checked against it and the sphere projection correction is
        applied (see the module docstring).
    options : detector settings.

    Returns
    -------
    MarkerDetections, strongest contrast first; ``rejected`` counts the Hough
    candidates that failed verification, by reason.

    Raises
    ------
    ValueError : on an image of the wrong shape or with non-finite values.
    """
    options = options or MarkerDetectorOptions()
    gray = _to_gray(image)
    if gray.size == 0:
        raise ValueError("image is empty")
    if gray.dtype.kind == "f" and not np.all(np.isfinite(gray)):
        raise ValueError("image contains non-finite values")
    if camera is not None and (gray.shape[1], gray.shape[0]) != camera.size:
        raise ValueError(
            f"image is {gray.shape[1]}x{gray.shape[0]} but the camera model is "
            f"{camera.width}x{camera.height}"
        )
    cands = hough_candidates(gray, options)
    rejected: dict[str, int] = {}

    def reject(why: str, n: int = 1) -> None:
        if n:
            rejected[why] = rejected.get(why, 0) + n

    ok, pre_contrast = prescreen(gray, cands, options.min_contrast_dn)
    reject("too faint over the local background", int(np.sum(~ok)))
    passed = np.flatnonzero(ok)
    order, group = group_duplicates(cands[passed], pre_contrast[passed])
    order = passed[order]
    # one blob gets at most this many refinements (its best candidates): a wrong radius
    # or a clipped background ring can fail where a neighbouring proposal succeeds, but
    # clutter must not cost a refinement per local maximum
    tries_per_blob = 3
    tried = np.zeros(len(order), dtype=np.intp)
    done = np.zeros(len(order), dtype=bool)
    n_refined = 0
    found: list[tuple[_Refined, Array]] = []
    for k, (u, v, r) in enumerate(cands[order]):
        gk = group[k]
        # Hough proposes several circles per blob: one refinement serves them all
        if done[gk] or tried[gk] >= tries_per_blob or any(
                np.hypot(u - f.centre[0], v - f.centre[1]) < max(f.radius, 2.0) for f, _ in found):
            reject("duplicate of a stronger detection")
            continue
        if n_refined >= options.max_candidates:
            reject("beyond max_candidates")
            continue
        tried[gk] += 1
        n_refined += 1
        # the ellipse fit starts from the centroid but does not depend on its last decimals
        res = refine_centroid(gray, u, v, max(r, options.min_radius_px), options,
                              tol_px=0.02 if options.refine == "ellipse" else 1e-3)
        if isinstance(res, str):
            reject(res)
            continue
        if res.contrast < options.min_contrast_dn or res.snr < options.min_snr:
            reject("too faint over the local background")
        elif res.axis_ratio < options.min_axis_ratio:
            reject("elongated (not a disc)")
        elif abs(res.moment_radius / res.radius - 1.0) > options.max_radius_mismatch:
            reject("not a filled disc (ring or blob)")
        elif not (0.7 * options.min_radius_px <= res.radius <= 1.3 * options.max_radius_px):
            reject("radius out of range")
        else:
            if options.refine == "ellipse":
                ell = refine_ellipse(gray, res.centre, res.radius, options, res.contrast / res.snr)
                if isinstance(ell, str):
                    reject(ell)
                    continue
                if np.hypot(*(ell[0] - res.centre)) > 0.5 * res.radius + 1.0:
                    reject("edge fit disagrees with the centroid (not a clean disc)")
                    continue
                res.centre = ell[0]
                res.radius = float(np.sqrt(ell[1] / np.pi))
                res.edge_rms = ell[2]
            found.append((res, np.array([u, v])))
            done[gk] = True
    if not found:
        return MarkerDetections.empty(len(cands), rejected)
    found.sort(key=lambda t: -t[0].contrast)
    keep: list[tuple[_Refined, Array]] = []
    for res, h in found:
        if any(np.hypot(*(res.centre - k.centre)) < max(res.radius, k.radius) for k, _ in keep):
            reject("duplicate of a stronger detection")
            continue
        keep.append((res, h))
    if options.refine == "ellipse" and len(keep) > 0:
        # a rim disturbed by clutter (a bright cable touching the disc) fits the
        # ellipse visibly worse than the image's clean discs do
        rms = np.array([k.edge_rms for k, _ in keep])
        rad = np.array([k.radius for k, _ in keep])
        # small discs have few, pixelated edge points, and large off-axis ones are not
        # exact ellipses: allow both a proportionally larger scatter
        limit = np.maximum(max(options.max_edge_rms_px, 3.0 * float(np.median(rms))),
                           np.maximum(0.6 / rad, 0.01 * rad))
        bad = rms > limit
        if np.any(bad):
            rejected["rim disturbed by clutter (poor edge fit)"] = int(bad.sum())
            keep = [kh for kh, b in zip(keep, bad, strict=True) if not b]
        if not keep:
            return MarkerDetections.empty(len(cands), rejected)
    centres = np.array([k.centre for k, _ in keep])
    radii = np.array([k.radius for k, _ in keep])
    if camera is not None and options.correct_projection:
        centres = centres - projection_offsets(camera, centres, np.pi * radii**2,
                                               centre_model="ellipse" if options.refine == "ellipse" else "area")
    return MarkerDetections(
        centres_uv=centres,
        hough_uv=np.array([h for _, h in keep]),
        radii_px=radii,
        contrast_dn=np.array([k.contrast for k, _ in keep]),
        snr=np.array([k.snr for k, _ in keep]),
        axis_ratio=np.array([k.axis_ratio for k, _ in keep]),
        edge_rms_px=np.array([k.edge_rms for k, _ in keep]),
        n_candidates=len(cands),
        rejected=rejected,
    )


def match_to_truth(detected_uv: ArrayLike, true_uv: ArrayLike, max_px: float = 3.0) -> tuple[NDArray, NDArray]:
    """Nearest-neighbour pairs (i_detected, j_true) closer than ``max_px`` (for evaluation only)."""
    D = np.asarray(detected_uv, dtype=float).reshape(-1, 2)
    T = np.asarray(true_uv, dtype=float).reshape(-1, 2)
    if len(D) == 0 or len(T) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d = np.linalg.norm(D[:, None, :] - T[None, :, :], axis=2)
    d = np.where(np.isfinite(d), d, np.inf)
    j = np.argmin(d, axis=1)
    ok = d[np.arange(len(D)), j] < max_px
    return np.flatnonzero(ok), j[ok]
