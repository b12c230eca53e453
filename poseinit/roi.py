"""Region of interest by weak gradient elimination (WGE), shared by the pose initializers.

Both initializers of the reference experiment start from the same pre-processing: the
undistorted image's gradient magnitude is thresholded to drop the weakest gradients, and
the target's region of interest is the box around the strong gradients that remain. The
size of that box gives a first range estimate. The SVD method then works on the filtered
gradient image (Hough lines), the silhouette method on the box (its silhouette extraction).

How the box is found
--------------------
1. Gradient magnitude with the Sobel operator on a lightly smoothed image (the smoothing
   keeps pixel noise from dominating the strongest percentile).
2. Keep the strongest ``keep_percent`` of the pixels (the weak-gradient elimination proper),
   never below ``min_gradient`` (a uniform or black image keeps nothing).
3. A strong pixel alone is noise, and a cable or a table edge is a thin line of them; the
   target is a compact cluster. The strong pixels are counted in ``cell_px`` cells and the
   counts summed over a window of about half the target's expected size (from
   ``expected_extent_px`` when known, else ``window_px``): the target is the peak of this
   density, lines are far below it. The core region is the set of cells, connected to the
   peak, whose density is at least ``core_fraction`` of the peak.
4. The tight box is the box of the strong pixels inside the core region; padded by
   ``pad_fraction`` of its larger side plus ``pad_px`` (room for thin appendages such as
   antennas, whose density is low) and clipped to the image, it is the ROI. The next peaks,
   outside the regions already found, give alternative candidates.

Pixels are ``(u, v)`` = (column, row), pixel centres at integer coordinates; images are
indexed ``[row, col]``. A box is ``(u0, v0, w, h)``: columns ``u0 .. u0 + w - 1``.

References
----------
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for Relative
Navigation Between Non-Cooperative Satellites", Sec. II-A (WGE ROI, shared pre-processing)
and Sec. IV ("a preliminary estimate of the target distance can be obtained from the size
of the WGE ROI").
Sharma, Ventura and D'Amico, "Robust Model-Based Monocular Pose Initialization for
Noncooperative Spacecraft Rendezvous", J. Spacecraft and Rockets 55(6), 2018, Sec. III-A
(weak gradient elimination).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.edges import gradient_magnitude
from rigcore.config import check_limits, limits

__all__ = ["RoiOptions", "RoiResult", "gradient_magnitude", "roi_of_candidate", "to_gray",
           "weak_gradient_roi"]

Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class RoiOptions:
    """Options of :func:`weak_gradient_roi`.

    Attributes
    ----------
    keep_percent : percentage of the pixels kept as strong gradients (the rest is eliminated).
    min_gradient : absolute floor of the kept gradient magnitude (grey levels per pixel,
        Sobel normalised to a unit step): below it nothing is an edge, whatever the
        percentile says (a black or flat image has no ROI).
    smooth_sigma_px : Gaussian smoothing before the Sobel operator (0: none).
    cell_px : side of the density cells, pixels.
    window_px : side of the density window when the target's size is not known, pixels.
    min_density : fewest strong pixels, as a fraction of the window's area, at the density
        peak for a cluster to count as a target (scattered noise stays below it).
    core_fraction : cells whose density is at least this fraction of the peak's (and
        connected to it) form the cluster's core region.
    pad_fraction : padding of the ROI, as a fraction of the tight box's larger side.
    pad_px : extra padding, pixels.
    min_extent_px : clusters smaller than this (larger side) are not targets.
    max_candidates : how many clusters (density peaks) to return at most.
    max_extent_factor, window_factor, max_windows : with an expected extent, a cluster
        whose larger side exceeds ``max_extent_factor`` times it is followed in the
        candidates by up to ``max_windows`` windows of ``window_factor`` times it around
        its densest places (the target merged with clutter of the same density);
        ``max_extent_factor`` 0: clusters only.
    core_levels, core_shrink : for each level, the cells around a cluster's peak with a
        density of at least ``level`` times the peak's also make a candidate (after the
        cluster) when their box is at most ``core_shrink`` of the cluster's: the target
        merged with less dense clutter, found without knowing its size.
    downsample : work on the image reduced by this factor (area averaging): the ROI is
        a coarse box, and a 1920 x 1080 frame costs four times less at half size. Boxes
        are returned in full-resolution pixels, ``gradient`` and ``mask`` at the working
        resolution (``RoiResult.scale``); use 1 for full-resolution ones.
    """

    # ranges declared with the fields, checked by rigcore.config.check_limits
    keep_percent: float = field(default=1.0, metadata=limits(gt=0, lt=100))
    min_gradient: float = field(default=4.0, metadata=limits(ge=0))
    smooth_sigma_px: float = field(default=1.0, metadata=limits(ge=0, unit="px"))
    cell_px: int = field(default=8, metadata=limits(ge=2, unit="px"))
    window_px: int = 150
    min_density: float = field(default=0.04, metadata=limits(gt=0, le=1))
    core_fraction: float = field(default=0.3, metadata=limits(gt=0, le=1))
    pad_fraction: float = field(default=0.35, metadata=limits(ge=0))
    pad_px: int = field(default=8, metadata=limits(ge=0, unit="px"))
    min_extent_px: int = field(default=12, metadata=limits(ge=1, unit="px"))
    max_candidates: int = field(default=3, metadata=limits(ge=1))
    downsample: int = field(default=2, metadata=limits(ge=1))
    max_extent_factor: float = field(default=2.0, metadata=limits(ge=0))
    window_factor: float = field(default=1.5, metadata=limits(gt=0))
    max_windows: int = field(default=2, metadata=limits(ge=0))
    core_levels: tuple[float, ...] = ()
    core_shrink: float = field(default=0.75, metadata=limits(gt=0, le=1))

    def __post_init__(self) -> None:
        check_limits(self)
        if int(self.window_px) < int(self.cell_px):
            raise ValueError(f"need window_px >= cell_px, got {self.window_px} < {self.cell_px}")
        if any(not (self.core_fraction < lv <= 1.0) for lv in self.core_levels):
            raise ValueError(f"core_levels must be in (core_fraction, 1], got {self.core_levels}")


@dataclass
class RoiResult:
    """Outcome of :func:`weak_gradient_roi`.

    Attributes
    ----------
    ok : a region of interest was found (else ``reason`` says why and ``box`` is None).
    box : the padded ROI ``(u0, v0, w, h)``, inside the image.
    tight_box : the unpadded box of the chosen cluster's strong gradients.
    candidates : tight boxes of every cluster found, best first (``candidates[0]`` is
        ``tight_box``), for callers that want to try the next one.
    kinds : what each candidate is: ``cluster`` (a whole cluster), ``window`` (a window of
        the expected size inside an oversized cluster) or ``core`` (a cluster's dense core,
        ``RoiOptions.core_levels``: usually a part of the target, so its size is a lower
        bound of the target's); empty when not known.
    gradient : (H/scale, W/scale) float32 gradient magnitude with the eliminated (weak)
        gradients set to 0: the filtered gradient image, at the working resolution.
    mask : (H/scale, W/scale) bool, the strong (kept) gradients.
    threshold : the gradient magnitude threshold that was applied.
    extent_px : larger side of ``tight_box``, pixels.
    range_m : first range estimate ``focal_px * target_size_m / extent_px`` (None when the
        focal length or the target size was not given, or there is no box).
    touches_border : the tight box touches the image border or an invalid (``valid``
        mask) region: the target may be cut.
    reason : why there is no ROI ("" when ok).
    scale : full-resolution pixels per pixel of ``gradient`` and ``mask``.
    """

    ok: bool
    box: Box | None = None
    tight_box: Box | None = None
    candidates: list[Box] = field(default_factory=list)
    kinds: list[str] = field(default_factory=list)
    gradient: NDArray[np.float32] | None = None
    mask: NDArray[np.bool_] | None = None
    threshold: float = float("nan")
    extent_px: float = float("nan")
    range_m: float | None = None
    touches_border: bool = False
    reason: str = ""
    scale: int = 1


def to_gray(image: NDArray) -> NDArray[np.float32]:
    """Grey float32 copy of a grey (H, W) or BGR/BGRA (H, W, 3|4) image, any numeric dtype.

    Raises ``ValueError`` for other shapes and non-finite values.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            img = img.astype(np.float32)
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(np.ascontiguousarray(img), code)
    if img.ndim != 2:
        raise ValueError(f"image must be grey (H, W) or BGR (H, W, 3), got shape {img.shape}")
    if img.dtype.kind not in "uif" and img.dtype != np.bool_:
        raise ValueError(f"image must be numeric, got dtype {img.dtype}")
    out = img.astype(np.float32, copy=True)
    if img.dtype.kind == "f" and not np.all(np.isfinite(out)):
        raise ValueError("image contains non-finite values (NaN or inf)")
    return out


def _percentile_threshold(mag: NDArray[np.float32], keep_percent: float) -> float:
    # a regular subsample is as good as all pixels for a percentile and 16x cheaper
    sub = mag[::4, ::4].ravel()
    return float(np.percentile(sub, 100.0 - keep_percent))


def _cell_extent(region: NDArray[np.bool_]) -> int:
    """Larger side, in cells, of the box of a region of density cells."""
    rows, cols = np.nonzero(region)
    return int(max(rows.max() - rows.min() + 1, cols.max() - cols.min() + 1)) if len(rows) else 0


def _strong_box(region: NDArray[np.bool_], strong: NDArray[np.bool_], c: int, d: int,
                work_shape: tuple[int, int], full_size: tuple[int, int]) -> Box | None:
    """Full-resolution box of the strong pixels in the density cells ``region``."""
    Hs, Ws = work_shape
    W, H = full_size
    rows, cols = np.nonzero(region)
    if len(rows) == 0:
        return None
    r0, r1 = rows.min() * c, min((rows.max() + 1) * c, Hs)
    c0, c1 = cols.min() * c, min((cols.max() + 1) * c, Ws)
    cell_mask = np.repeat(np.repeat(region[rows.min():rows.max() + 1,
                                           cols.min():cols.max() + 1], c, 0), c, 1)
    rr, cc = np.nonzero(strong[r0:r1, c0:c1] & cell_mask[: r1 - r0, : c1 - c0])
    if len(rr) == 0:
        return None
    # back to full-resolution pixels: a working pixel covers d x d of them
    bu0, bv0 = d * int(c0 + cc.min()), d * int(r0 + rr.min())
    bu1 = min(W, d * int(c0 + cc.max() + 1))
    bv1 = min(H, d * int(r0 + rr.max() + 1))
    return (bu0, bv0, bu1 - bu0, bv1 - bv0)


def weak_gradient_roi(
    image: NDArray,
    options: RoiOptions | None = None,
    *,
    focal_px: float | None = None,
    target_size_m: float | None = None,
    expected_extent_px: float | None = None,
    valid: NDArray[np.bool_] | None = None,
) -> RoiResult:
    """The target's region of interest by weak gradient elimination.

    Parameters
    ----------
    image : (H, W) grey or (H, W, 3) BGR image, any numeric dtype, normally undistorted
        (the reference pre-processing undistorts first).
    options : :class:`RoiOptions` (defaults if None).
    focal_px : focal length in pixels (for the range estimate).
    target_size_m : the target's typical extent in the image direction, metres (e.g. the
        median projected extent over viewpoints); with ``focal_px`` gives ``range_m``.
    expected_extent_px : the target's expected larger side in pixels (from a range prior),
        used to rank clusters; None ranks by strength only.
    valid : (H, W) bool, the pixels that carry image data (False where undistortion left
        no data); strong gradients at its edge are ignored and a box reaching an invalid
        pixel ``touches_border``.

    Returns
    -------
    RoiResult (``ok=False`` with a reason for an empty, flat or black image, or when no
    dense cluster of strong gradients exists). Raises ``ValueError`` for a bad image shape,
    non-finite values, or a ``valid`` mask of another shape.

    References
    ----------
    Chiodini et al., Sec. II-A and IV; Sharma, Ventura and D'Amico 2018, Sec. III-A.
    """
    opts = options or RoiOptions()
    if image is None or np.asarray(image).size == 0:
        return RoiResult(ok=False, reason="empty image: no pixels to search")
    gray = to_gray(image)
    H, W = gray.shape
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != (H, W):
            raise ValueError(f"valid mask has shape {valid.shape}, image is {(H, W)}")
    d = max(1, min(int(opts.downsample), H // 8, W // 8)) if min(H, W) >= 16 else 1
    if d > 1:
        gray = cv2.resize(gray, (W // d, H // d), interpolation=cv2.INTER_AREA)
        if valid is not None:
            valid = cv2.resize(valid.astype(np.float32), (W // d, H // d),
                               interpolation=cv2.INTER_AREA) > 0.999
    Hs, Ws = gray.shape
    mag = gradient_magnitude(gray, opts.smooth_sigma_px / d)
    if valid is not None and not valid.all():
        # the edge of the valid region is a step to the fill value, not a scene edge
        inner = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        mag[~inner] = 0.0
    thr = max(_percentile_threshold(mag, opts.keep_percent), float(opts.min_gradient))
    strong = mag >= thr
    if thr <= 0 or not strong.any():
        return RoiResult(ok=False, threshold=thr, scale=d, reason=(
            f"no gradient above {thr:.3g} grey levels/px: the image is flat or black "
            "(lamp off, lens cap, exposure too short?)"))
    filtered = np.where(strong, mag, np.float32(0.0))

    # density: strong pixels per cell, summed over a window of half the target's size
    c = max(2, int(opts.cell_px) // d)
    Hc, Wc = -(-Hs // c), -(-Ws // c)
    pad = np.zeros((Hc * c, Wc * c), dtype=np.uint8)
    pad[:Hs, :Ws] = strong
    counts = pad.reshape(Hc, c, Wc, c).sum(axis=(1, 3), dtype=np.int32).astype(np.float32)
    win_px = (0.5 * expected_extent_px if expected_extent_px and expected_extent_px > 0
              else float(opts.window_px)) / d
    B = max(3, int(round(win_px / c)) | 1)  # odd, so the window is centred on its cell
    density = cv2.boxFilter(counts, -1, (B, B), normalize=False,
                            borderType=cv2.BORDER_CONSTANT)
    min_peak = opts.min_density * (B * c) ** 2
    cands: list[tuple[float, Box, str]] = []
    taken = np.zeros((Hc, Wc), dtype=bool)
    work = density.copy()
    for _ in range(int(opts.max_candidates)):
        peak = float(work.max())
        if peak < min_peak:
            break
        core = (density >= opts.core_fraction * peak) & ~taken
        _, lab = cv2.connectedComponents(core.astype(np.uint8), connectivity=8)
        pr, pc = np.unravel_index(int(np.argmax(work)), work.shape)
        region = lab == lab[pr, pc]
        regions = [region]
        cores: list[NDArray[np.bool_]] = []
        # scale-free sub-clusters: the cells of a higher density around the peak (the
        # target is the densest thing in view; what merged with it is less dense), for a
        # search without any idea of the target's size
        ext_all = _cell_extent(region)
        for level in opts.core_levels:
            _, lab2 = cv2.connectedComponents(
                ((density >= level * peak) & region).astype(np.uint8), connectivity=8)
            sub = lab2 == lab2[pr, pc]
            if sub.any() and _cell_extent(sub) <= opts.core_shrink * ext_all:
                cores.append(sub)
        if expected_extent_px and expected_extent_px > 0 and opts.max_extent_factor > 0:
            # a cluster much larger than the target may be the target merged with clutter
            # of the same density (shelves, cables behind it): a window of about the
            # target's size around the density peak is a candidate too
            rows, cols = np.nonzero(region)
            ext_cells = max(rows.max() - rows.min() + 1, cols.max() - cols.min() + 1)
            if ext_cells * c * d > opts.max_extent_factor * expected_extent_px:
                half = max(1, int(round(0.5 * opts.window_factor * expected_extent_px
                                        / (c * d))))
                # windows at the cluster's densest places, a window's width apart
                dens = np.where(region, density, -1.0)
                for _ in range(int(opts.max_windows)):
                    wr, wc = np.unravel_index(int(np.argmax(dens)), dens.shape)
                    if dens[wr, wc] < opts.core_fraction * peak:
                        break
                    win = np.zeros_like(region)
                    win[max(0, wr - half):wr + half + 1, max(0, wc - half):wc + half + 1] = True
                    regions.append(region & win)
                    dens[max(0, wr - 2 * half):wr + 2 * half + 1,
                         max(0, wc - 2 * half):wc + 2 * half + 1] = -1.0
        taken |= cv2.dilate(region.astype(np.uint8), np.ones((B, B), np.uint8)).astype(bool)
        work[taken] = 0.0
        score = None
        for k, reg in enumerate(regions + cores):
            box = _strong_box(reg, strong, c, d, (Hs, Ws), (W, H))
            if box is None or max(box[2], box[3]) < opts.min_extent_px:
                continue
            if score is not None and (k < len(regions) or not expected_extent_px):
                # the window (or, without a size, the dense core) comes right after its
                # whole cluster: a cluster that ranks first as a whole is usually the
                # target alone
                cands.append((score * (1 - 1e-9), box, "window" if k < len(regions) else "core"))
                continue
            s_k = peak
            if expected_extent_px is not None and expected_extent_px > 0:
                # with a size, a core is ranked on its own size like any cluster
                ratio = max(box[2], box[3]) / float(expected_extent_px)
                s_k *= float(np.exp(-0.5 * (np.log(ratio) / np.log(1.6)) ** 2))
            if score is None:
                score = s_k
            cands.append((s_k * (1 - 1e-9) if k else s_k, box,
                          "cluster" if k == 0 else ("window" if k < len(regions) else "core")))
    if not cands:
        return RoiResult(ok=False, gradient=filtered, mask=strong, threshold=thr, scale=d,
                         reason=(
            "strong gradients are scattered (noise, texture or thin lines), no compact "
            "cluster: the target is not in view or the image is too noisy"))
    cands.sort(key=lambda sb: -sb[0])
    boxes = [b for _, b, _ in cands]
    base = RoiResult(ok=True, candidates=boxes, kinds=[k for _, _, k in cands],
                     gradient=filtered, mask=strong, threshold=thr, scale=d)
    return roi_of_candidate(base, 0, opts, (W, H), focal_px=focal_px,
                            target_size_m=target_size_m, valid=valid)


def roi_of_candidate(roi: RoiResult, index: int, options: RoiOptions | None,
                     image_size: tuple[int, int], *, focal_px: float | None = None,
                     target_size_m: float | None = None,
                     valid: NDArray[np.bool_] | None = None) -> RoiResult:
    """The ROI result for cluster ``index`` of ``roi.candidates`` (0 is the best one): its
    tight box padded as :func:`weak_gradient_roi` pads the best, with its extent, range
    estimate and border test. For callers that try the next cluster when the first was
    clutter. ``valid`` is the working-resolution data mask (``roi.scale``), if any."""
    opts = options or RoiOptions()
    if not roi.candidates or not (0 <= index < len(roi.candidates)):
        raise ValueError(f"no ROI candidate {index}: there are {len(roi.candidates)}")
    W, H = (int(x) for x in image_size)
    d = int(roi.scale)
    if valid is not None and roi.mask is not None and np.shape(valid) != roi.mask.shape:
        raise ValueError(f"valid has shape {np.shape(valid)}: pass the data mask at the ROI's "
                         f"working resolution {roi.mask.shape} (scale {d})")
    u0, v0, w, h = roi.candidates[index]
    ext = float(max(w, h))
    p = int(round(opts.pad_fraction * ext)) + int(opts.pad_px)
    U0, V0 = max(0, u0 - p), max(0, v0 - p)
    U1, V1 = min(W, u0 + w + p), min(H, v0 + h + p)
    touches = u0 <= d or v0 <= d or u0 + w >= W - d or v0 + h >= H - d
    if valid is not None and not touches:
        ring = valid[max(0, v0 // d - 2):(v0 + h) // d + 2, max(0, u0 // d - 2):(u0 + w) // d + 2]
        touches = not bool(ring.all())
    rng_m = None
    if focal_px is not None and target_size_m is not None and ext > 0:
        rng_m = float(focal_px) * float(target_size_m) / ext
    return RoiResult(
        ok=True, box=(U0, V0, U1 - U0, V1 - V0), tight_box=roi.candidates[index],
        candidates=roi.candidates, kinds=roi.kinds, gradient=roi.gradient, mask=roi.mask,
        threshold=roi.threshold, extent_px=ext, range_m=rng_m, touches_border=bool(touches),
        scale=d,
    )
