"""SVD pre-processing: undistortion, denoising, the WGE region of interest, a first range.

The raw (distorted) camera image is turned grey, undistorted to the pinhole model of the
same intrinsics (:meth:`rigcore.optics.CameraModel.without_distortion`: straight 3D edges
are straight image lines from here on), and the weak gradients are eliminated by the
shared ROI step (:func:`poseinit.roi.weak_gradient_roi`), which also gives a first range
estimate from the ROI size. The crop around the ROI is smoothed (denoising) and its
gradients (Sobel) are computed once for every later step.

Pixels ``(u, v)`` = (column, row), pixel centres at integer coordinates; arrays are
indexed ``[row, col]``. Every coordinate handed on is in the FULL undistorted image; the
crop's offset is ``box[:2]``.

References
----------
Chiodini et al., Sec. II-A: "an initial pre-processing procedure is performed on the raw
images to correct them for lens distortion and the noise magnitude", then the WGE block.
Sharma, Ventura and D'Amico 2018, Sec. III-A (weak gradient elimination).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.base import RangeHint, focal_px
from poseinit.edges import sobel_gradients
from poseinit.roi import RoiOptions, RoiResult, to_gray, weak_gradient_roi
from rigcore.config import check_limits, limits
from rigcore.optics import CameraModel

Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class PreprocessOptions:
    """Options of :func:`preprocess`.

    Attributes
    ----------
    denoise_sigma_px : Gaussian smoothing of the undistorted crop before its gradients
        (pixel noise would otherwise break the edges into short pieces).
    roi : options of the weak gradient elimination (:class:`poseinit.roi.RoiOptions`); the
        dense core of a cluster (65 % of its peak density) is a candidate too.
    reference_extent_px : ROI extent at which the pixel thresholds of the later steps hold
        as given; they scale with ``extent / reference_extent_px`` (the default is the
        2U CubeSat with its antennas at 1.63 m seen by a ZED at 1080p).
    crop_factor : with a range hint, the crop is this many expected extents wide (the
        candidate's extent clipped to the hint's window), centred on the ROI's tight box
        (clutter beside the target may widen the ROI; the crop stays of the target's size).
    min_scale, max_scale : bounds of that scale factor.
    max_crop_px : the crop is at most this large per side (centred on the ROI) so the time
        per frame stays bounded when clutter inflates the ROI.
    rank_by_prior : a range hint sizes the ROI step's density window and ranks its clusters
        by the expected size. Off by default: the ROI step works as without a hint and the
        hint bounds the crop and the search only (on the tuning seeds a prior 20 % off
        then ranked clutter of the wrong size first: 67 % against 93 % success).
    core_pad_fraction : without a range hint, the padding of a dense-core candidate (a part
        of the target) as a fraction of its larger side.
    hint_extent_margin : with a range hint, the candidate's extent is clipped to the
        target's median image extent (``target_size_m``) anywhere in the hint's window
        widened by this factor on each side: the image extent of a view is up to 1.22 times
        the median (over 2000 random orientations of the 2U model), the cluster of strong
        gradients holds the markers' and edges' blur beside it, and a cluster merged with
        clutter is centred off the target, so a crop cut to the median extent at the
        window's near end loses the target's edges (and its pixel thresholds shrink with
        it). Chosen on the tuning labs
        (seeds 0-4, every 16th frame) each with its prior 20 % short and 20 % long (540
        frames; ``bench/priors.py --methods svd --factors 0.8,1.2``): 489 right / 30 wrong
        at 1.0 (the window itself), 500 / 20 at 1.1, 522 / 11 at 1.3, 515 / 14 at 1.5; at
        1.0 the 2.5 m dim cluttered lab with the prior 20 % long had 0 of 27 right, at 1.3
        25. With the exact prior (270 frames): 254 / 11 at 1.0, 262 / 5 at 1.3.
    """

    # ranges declared with the fields, checked by rigcore.config.check_limits
    denoise_sigma_px: float = field(default=1.0, metadata=limits(ge=0, unit="px"))
    roi: RoiOptions = field(default_factory=lambda: RoiOptions(core_levels=(0.65,)))
    reference_extent_px: float = field(default=290.0, metadata=limits(gt=0, unit="px"))
    crop_factor: float = 1.6
    min_scale: float = field(default=0.35, metadata=limits(gt=0))
    max_scale: float = 3.0
    max_crop_px: int = field(default=720, metadata=limits(ge=32, unit="px"))
    core_pad_fraction: float = 0.6
    hint_extent_margin: float = field(default=1.3, metadata=limits(ge=1))
    rank_by_prior: bool = False

    def __post_init__(self) -> None:
        check_limits(self)
        if not self.min_scale <= self.max_scale:
            raise ValueError(f"need min_scale <= max_scale, got {self.min_scale} > {self.max_scale}")


@dataclass
class Preprocessed:
    """The pre-processed image (see the module docstring).

    Attributes
    ----------
    ok : a region of interest was found (else ``reason`` says why).
    gray : (H, W) float32 undistorted grey image (full size).
    roi : the weak-gradient-elimination result (full undistorted image).
    box : the crop ``(u0, v0, w, h)`` the later steps work in.
    crop : (h, w) float32 denoised crop of ``gray``.
    gx, gy : (h, w) float32 Sobel gradients of ``crop`` (grey levels per pixel).
    magnitude : (h, w) float32 gradient magnitude of ``crop``.
    wge_mask : (h, w) bool, the gradients the weak gradient elimination kept (crop).
    range_roi_m : first range estimate from the ROI size (None when it cannot be made).
    extent_px : expected target extent in the image, pixels (the ROI candidate's, clipped
        to the range hint's window when there is one).
    scale : pixel-threshold scale factor ``extent_px / reference_extent_px`` (clipped).
    candidate : which of the ROI step's candidates the crop is around.
    kind : that candidate's kind (:attr:`poseinit.roi.RoiResult.kinds`).
    reason : why there is no ROI.
    """

    ok: bool
    gray: NDArray[np.float32] | None = None
    roi: RoiResult | None = None
    box: Box | None = None
    crop: NDArray[np.float32] | None = None
    gx: NDArray[np.float32] | None = None
    gy: NDArray[np.float32] | None = None
    magnitude: NDArray[np.float32] | None = None
    wge_mask: NDArray[np.bool_] | None = None
    range_roi_m: float | None = None
    extent_px: float = float("nan")
    scale: float = 1.0
    candidate: int = 0
    kind: str = "cluster"
    reason: str = ""


_VALID_CACHE: dict[tuple, NDArray[np.bool_] | None] = {}


def valid_mask(camera: CameraModel) -> NDArray[np.bool_] | None:
    """Pixels of the undistorted image that carry data (None: all of them); cached."""
    key = tuple(sorted(camera.to_dict().items()))
    if key not in _VALID_CACHE:
        valid = None
        if camera.has_distortion:
            ones = np.ones((camera.height, camera.width), np.uint8)
            valid = camera.undistort_image(ones, cv2.INTER_NEAREST) > 0
            if valid.all():
                valid = None
        if len(_VALID_CACHE) > 8:
            _VALID_CACHE.clear()
        _VALID_CACHE[key] = valid
    return _VALID_CACHE[key]


def undistort_gray(image: NDArray, camera: CameraModel) -> NDArray[np.float32]:
    """Grey, undistorted float32 copy of a raw BGR or grey image taken by ``camera``.

    Raises ``ValueError`` when the image is not ``camera``'s size, not an image, or holds
    non-finite values.
    """
    img = np.asarray(image)
    if img.dtype == np.uint8 and img.ndim in (2, 3):
        # 8-bit images stay 8-bit through the remap (three times cheaper than float)
        if img.ndim == 3 and img.shape[2] in (3, 4):
            code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            img = cv2.cvtColor(np.ascontiguousarray(img), code)
        elif img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        g = img if img.ndim == 2 else to_gray(img)
    else:
        g = to_gray(img)
    if g.shape != (camera.height, camera.width):
        raise ValueError(f"image is {g.shape[1]}x{g.shape[0]} but the camera model is "
                         f"{camera.width}x{camera.height}: pass the camera model of this "
                         "video mode (CameraModel.scaled)")
    return camera.undistort_image(np.ascontiguousarray(g)).astype(np.float32)


def preprocess(
    image: NDArray,
    camera: CameraModel,
    target_size_m: float,
    hint: RangeHint | None = None,
    options: PreprocessOptions | None = None,
) -> Preprocessed:
    """Undistort, find the WGE ROI and its range, crop, denoise and differentiate.

    Parameters
    ----------
    image : (H, W, 3) BGR or (H, W) grey raw (distorted) image of ``camera``.
    camera : the camera model (with its distortion).
    target_size_m : the target's typical image extent per unit range, metres (the larger
        side of its image box times range / focal length, a median over views).
    hint : coarse range prior with its tolerance (:class:`poseinit.base.RangeHint`), or
        None. It bounds the crop's size to the target's size anywhere in the hint's
        window, never tighter (and ranks the ROI step's clusters with ``rank_by_prior``).
    options : :class:`PreprocessOptions`.

    Returns
    -------
    Preprocessed (``ok=False`` with the ROI step's reason when there is no target-like
    cluster of strong gradients).

    References
    ----------
    Chiodini et al., Sec. II-A and IV; Sharma, Ventura and D'Amico 2018, Sec. III-A.
    """
    opts = options or PreprocessOptions()
    gray = undistort_gray(image, camera)
    f = focal_px(camera)
    expected = (None if hint is None or not opts.rank_by_prior
                else f * target_size_m / hint.range_m)
    # the undistorted image has no data where the distorted one is not sampled
    valid = valid_mask(camera)
    roi = weak_gradient_roi(gray, opts.roi, focal_px=f, target_size_m=target_size_m,
                            expected_extent_px=expected, valid=valid)
    if not roi.ok or roi.box is None:
        return Preprocessed(ok=False, gray=gray, roi=roi, reason=roi.reason)
    return crop_candidate(gray, roi, 0, camera, target_size_m, hint, opts)


#: below this expected extent (pixels) the target is too small for line features
_MIN_EXPECTED_EXTENT_PX = 16.0


def crop_candidate(gray: NDArray[np.float32], roi: RoiResult, index: int, camera: CameraModel,
                   target_size_m: float, hint: RangeHint | None = None,
                   options: PreprocessOptions | None = None) -> Preprocessed:
    """The pre-processed crop around ROI candidate ``index`` (0: the ROI step's best).

    The ROI step ranks its clusters of strong gradients by density and size; clutter of
    the target's size can outrank the target (:attr:`RoiResult.candidates` lists the
    others "for callers that want to try the next one"). The target's expected extent is
    the candidate's own; with a range hint it is clipped to the extents the target can
    have anywhere in the hint's window (a cluster merged with clutter is larger than the
    target), and the crop is ``crop_factor`` of it wide, centred on the candidate; without
    a hint the crop is the candidate padded as the ROI step pads its best box. Either way
    at most ``max_crop_px`` wide.
    """
    opts = options or PreprocessOptions()
    H, W = gray.shape
    if not (0 <= index < len(roi.candidates)):
        raise ValueError(f"ROI candidate {index} does not exist ({len(roi.candidates)} found)")
    f = focal_px(camera)
    tu, tv, tw, th = roi.candidates[index]
    kind = roi.kinds[index] if index < len(roi.kinds) else "cluster"
    ext_i = float(max(tw, th))
    m = int(opts.max_crop_px)
    if hint is not None:
        near, far = hint.window(opts.hint_extent_margin)
        e_max, e_min = f * target_size_m / near, f * target_size_m / far
        if e_max < _MIN_EXPECTED_EXTENT_PX:
            # a crop of a few pixels holds no line to group: say that the prior is the cause
            return Preprocessed(ok=False, gray=gray, roi=roi, reason=(
                f"the range prior ({hint.range_m:g} m) makes the target at most {e_max:.1f} px "
                f"across, too small to find its edges (the ROI's cluster is {ext_i:.0f} px): "
                "check acquisition.range_prior_mm"))
        extent = float(np.clip(ext_i, e_min, e_max))
    else:
        extent = ext_i
    scale = float(np.clip(extent / opts.reference_extent_px, opts.min_scale, opts.max_scale))
    cu, cv = tu + tw / 2, tv + th / 2
    if hint is not None:
        # a dense core is a part of the target, off its centre: room for the largest target
        # the hint allows
        side = int(min(m, round(opts.crop_factor * (e_max if kind == "core" else extent))))
        w, h = min(side, W), min(side, H)
    else:
        # a dense core is usually a part of the target: padded more
        frac = opts.core_pad_fraction if kind == "core" else opts.roi.pad_fraction
        pad = frac * ext_i + opts.roi.pad_px
        w, h = int(min(m, W, round(tw + 2 * pad))), int(min(m, H, round(th + 2 * pad)))
    u0 = int(np.clip(round(cu - w / 2), 0, W - w))
    v0 = int(np.clip(round(cv - h / 2), 0, H - h))
    box = (int(u0), int(v0), int(w), int(h))
    crop = gray[v0:v0 + h, u0:u0 + w]
    if opts.denoise_sigma_px > 0:
        crop = cv2.GaussianBlur(crop, (0, 0), opts.denoise_sigma_px)
    else:
        crop = crop.copy()
    gx, gy = sobel_gradients(crop)
    range_m = f * target_size_m / ext_i if ext_i > 0 else None
    return Preprocessed(
        ok=True, gray=gray, roi=roi, box=box, crop=crop, gx=gx, gy=gy,
        magnitude=cv2.magnitude(gx, gy), wge_mask=_wge_mask(roi, box),
        range_roi_m=range_m, extent_px=extent, scale=scale, candidate=index, kind=kind,
    )


def _wge_mask(roi: RoiResult, box: Box) -> NDArray[np.bool_]:
    """The ROI step's strong-gradient mask over the crop, at full resolution.

    The ROI step may work on a reduced image (``roi.scale`` full pixels per mask pixel):
    its mask is enlarged (nearest neighbour) and dilated by one pixel so that the thin
    full-resolution edges inside its strong pixels are all kept.
    """
    u0, v0, w, h = box
    mask = roi.mask
    k = int(getattr(roi, "scale", 1) or 1)
    if mask is None:
        return np.ones((h, w), bool)
    if k == 1:
        sub = mask[v0:v0 + h, u0:u0 + w]
    else:
        a0, b0 = u0 // k, v0 // k
        a1, b1 = -(-(u0 + w) // k), -(-(v0 + h) // k)
        small = mask[b0:b1, a0:a1].astype(np.uint8)
        big = np.repeat(np.repeat(small, k, axis=0), k, axis=1)
        sub = big[v0 - b0 * k:v0 - b0 * k + h, u0 - a0 * k:u0 - a0 * k + w]
    out = np.zeros((h, w), np.uint8)
    out[:sub.shape[0], :sub.shape[1]] = sub
    return cv2.dilate(out, np.ones((3, 3), np.uint8)) > 0


__all__ = ["PreprocessOptions", "Preprocessed", "preprocess", "crop_candidate", "undistort_gray",
           "valid_mask"]
