"""What every pose initializer shares: the protocol, input checks, the range hint, the
ROI-candidate loop and the quality keys the confidence model reads.

The protocol
------------
A pose initializer is built once per (nominal model, camera) and called per frame::

    init.method                                   # "svd", "silhouette"
    init.estimate(image, range_prior_m=None, debug=False) -> PoseInitResult

(:class:`PoseInitializer`, a ``typing.Protocol``). ``estimate`` NEVER raises on what a frame
or a configuration can hold: an image of the wrong size, type or with non-finite pixels, a
range prior that is not a positive number, a model without a wireframe: each is
``PoseInitResult(success=False, reason=...)`` with a reason that says what is wrong and how
to fix it, so a run over a session loses nothing. :class:`InitializerBase` does those
checks (:func:`check_image`, :func:`parse_range_prior`, :func:`model_problem`) and calls the
subclass's ``_estimate(image, hint, debug)``.

The range hint
--------------
The rig may know its camera-to-target distance roughly (a tape measure, the nominal
set-up) or not at all. :class:`RangeHint` is such a prior with a stated tolerance (default
+-25 %: the prior is within 25 % of the true range, so the true range is in
``[r / 1.25, r / 0.75]``, :meth:`RangeHint.window`). Without a hint each initializer
estimates the range from the image (the ROI's size against the model's dimensions, as the
reference paper does, then the resection). An initializer may use a hint to RANK (ROI
candidates, search order) but no gate or filter of the search may be tighter than
:meth:`RangeHint.window`.

The ROI-candidate loop
----------------------
The weak-gradient ROI step gives ranked candidate clusters (:class:`poseinit.roi.RoiResult`);
clutter of the target's size may rank first. :func:`try_candidates` runs an attempt per
candidate in order, skipping candidates inside a region already searched, until one scores
at least ``good_enough``; the best attempt wins.

Quality keys
------------
:data:`QUALITY_KEYS` (defined in :mod:`rigcore.confidence`, which reads them by default) are
the signals that mean the same in any scene, made by :func:`pose_quality` from the final
pose, the visible model edge samples and the image gradients:

``q_support``      weighted fraction of visible model edge samples with an image edge within
                   ``max(1.5 px, 1 % of the target's image size)`` whose direction agrees
                   within 25 deg (oriented chamfer test);
``q_chamfer_rel``  mean distance of the samples to the nearest edge, capped at 5 % of the
                   target's image size, divided by that size;
``q_fit_rms_rel``  RMS of the final fit's point-to-edge residuals / target image size;
``q_margin``       support of the best pose minus the best support of a distinct alternative
                   pose (small: ambiguous);
``q_edge_density`` edge pixels inside the target's image box divided by the projected length
                   of the visible model edges (about 1 on a clean scene, large in clutter);
``q_contrast``     median gradient across the model edges at the pose divided by the median
                   gradient of the edge pixels around it (about 1 when the target's edges are
                   as strong as the scene's, below when the target is dim);
``q_range_ratio``  log(range of the pose / range from the ROI's size) (0: they agree);
``q_support_chance`` the mean support of the same drawing shifted off the pose by 8 and
                   16 % of the target's image size in 8 directions: what the scene's edges
                   give by chance (near 0 on a plain backdrop, higher in clutter);
``q_support_excess`` ``(q_support - q_support_chance) / (1 - q_support_chance)``: the
                   support above chance, the edge support relative to the local edge
                   density;
``q_symmetry_margin`` support of the pose minus the best support of its symmetric twins
                   ``T @ S`` (the body looks the same; only the antennas and markers tell
                   them apart); NaN unless the initializer passes ``symmetries`` and
                   ``visible``.

The target's image size is the larger side of the box of its projected edge samples. Each
initializer adds its own method-specific signals beside these (counts, pixels,...); they
stay in the results for diagnosis but the confidence model does not read them by default.

References
----------
Chiodini et al., Sec. IV ("a preliminary estimate of the target distance can be obtained
from the size of the WGE ROI") and Sec. V (confidence without ground truth as future work).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from poseinit.edges import NearestEdgeMap, project_with_normals
from poseinit.result import PoseInitResult
from rigcore.confidence import QUALITY_KEYS
from rigcore.config import check_limits, limits
from rigcore.optics import CameraModel

__all__ = ["PoseInitializer", "InitializerBase", "RangeHint", "DEFAULT_PRIOR_TOLERANCE",
           "RANGE_LIMITS_M", "QUALITY_KEYS", "focal_px", "check_image", "parse_range_prior",
           "model_problem", "try_candidates", "pose_quality"]

#: default tolerance of a range prior: within +-25 % of the true range
DEFAULT_PRIOR_TOLERANCE = 0.25

#: the ranges (m) the initializers search at all: the rig's 1-4 m and a margin. A range
#: estimated from the size of a cluster of strong gradients is brought into them (a
#: cluster merged with clutter can be four times the target's size)
RANGE_LIMITS_M = (0.8, 5.0)

Box = tuple[int, int, int, int]


def focal_px(camera: CameraModel) -> float:
    """The one focal length (pixels) used to turn image sizes into ranges:
    ``sqrt(fx * fy)`` (an area scales with ``fx * fy``)."""
    return math.sqrt(float(camera.fx) * float(camera.fy))


@dataclass(frozen=True)
class RangeHint:
    """A coarse range prior and its tolerance (see the module docstring).

    Attributes
    ----------
    range_m : the prior, metres (> 0).
    tolerance : the prior is within this fraction of the true range (0 < tolerance < 1).
    """

    range_m: float = field(metadata=limits(gt=0, unit="m"))
    tolerance: float = field(default=DEFAULT_PRIOR_TOLERANCE, metadata=limits(gt=0, lt=1))

    def __post_init__(self) -> None:
        if self.range_m is None:  # check_limits passes None (not set): a hint needs a range
            raise TypeError("RangeHint.range_m: expected a number of metres, got None")
        check_limits(self)

    def window(self, margin: float = 1.0) -> tuple[float, float]:
        """True ranges (m) compatible with the prior, ``[r / (1 + tol), r / (1 - tol)]``,
        widened by the factor ``margin`` (>= 1) on each side."""
        m = max(1.0, float(margin))
        return (self.range_m / (1.0 + self.tolerance) / m,
                self.range_m / (1.0 - self.tolerance) * m)

    def contains(self, range_m: float, margin: float = 1.0) -> bool:
        """Whether ``range_m`` is inside :meth:`window`."""
        lo, hi = self.window(margin)
        return lo <= range_m <= hi


@runtime_checkable
class PoseInitializer(Protocol):
    """What the processing runner needs from a pose initializer (see the module docstring)."""

    method: str

    def estimate(self, image: NDArray | None, range_prior_m: float | None = None,
                 debug: bool = False) -> PoseInitResult:
        """``T_cam_model`` of one raw image, or the reason why there is none."""
        ...


def parse_range_prior(value: Any, tolerance: float = DEFAULT_PRIOR_TOLERANCE
                      ) -> tuple[RangeHint | None, str]:
    """``(hint, reason)``: the hint of a prior given in metres (None: no prior), or
    ``(None, reason)`` when it is not a positive finite number."""
    if value is None:
        return None, ""
    try:
        r = float(value)
    except (TypeError, ValueError):
        return None, (f"range prior {value!r} is not a number: give the camera-to-target "
                      "distance in metres, or none (acquisition.range_prior_mm: null)")
    if not (math.isfinite(r) and r > 0):
        return None, (f"range prior {value!r} is not a positive distance: give the "
                      "camera-to-target distance in metres, or none "
                      "(acquisition.range_prior_mm: null)")
    return RangeHint(r, tolerance), ""


def check_image(image: Any, camera: CameraModel) -> str:
    """Why ``image`` cannot be a raw frame of ``camera`` ("" when it can): missing or empty,
    not a numeric array, not grey (H, W) or colour (H, W, 1|3|4), another size than the
    camera's, or non-finite pixels."""
    if image is None:
        return "empty image: no image was given"
    try:
        arr = np.asarray(image)
    except Exception as e:  # an object numpy cannot read as an array
        return f"the image is not an array ({type(image).__name__}: {e})"
    if arr.size == 0:
        return "empty image: it has no pixels"
    if arr.dtype.kind not in "uifb":
        return f"the image has dtype {arr.dtype}: pass a numeric (uint8, uint16, float) image"
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] in (1, 3, 4))):
        return (f"the image has shape {arr.shape}: pass a grey (H, W) or BGR (H, W, 3) image")
    W, H = camera.width, camera.height
    if arr.shape[:2] != (H, W):
        return (f"the image is {arr.shape[1]}x{arr.shape[0]} but the camera model is {W}x{H}: "
                "pass the camera model of this video mode (CameraModel.scaled) or the "
                "left-eye image of the calibrated mode")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        return "the image has non-finite pixels (NaN or inf): pass the camera's raw image"
    return ""


def model_problem(model: Any) -> str:
    """Why ``model`` cannot serve an edge-based initializer ("" when it can): not a target
    model, or no wireframe segments (body edges or antennas)."""
    seg = getattr(model, "segments", None)
    if seg is None or getattr(model, "vertices", None) is None:
        return (f"the target model is a {type(model).__name__}, not a rigcore.target.TargetModel: "
                "load it with rigcore.target.load_target")
    if len(np.asarray(seg).reshape(-1, 6)) == 0:
        return ("the target model has no wireframe (no edge or antenna segments): add a "
                "wireframe section to its YAML description")
    return ""


class InitializerBase:
    """The shared front door of the initializers: checks, then ``_estimate``.

    Subclasses set ``method``, call ``super().__init__(model, camera, prior_tolerance)``
    BEFORE building anything from the model (a model problem is kept and reported per
    frame, see the module docstring) and implement ``_estimate(image, hint, debug)``.
    """

    method: str = ""

    def __init__(self, model: Any, camera: CameraModel,
                 prior_tolerance: float = DEFAULT_PRIOR_TOLERANCE) -> None:
        if not isinstance(camera, CameraModel):
            raise ValueError(f"camera must be a rigcore.optics.CameraModel, got "
                             f"{type(camera).__name__}")
        if not (0 < prior_tolerance < 1):
            raise ValueError(f"prior_tolerance must be in (0, 1), got {prior_tolerance}")
        self.camera = camera
        self.pinhole = camera.without_distortion()
        self.prior_tolerance = float(prior_tolerance)
        self.problem = model_problem(model)

    def estimate(self, image: NDArray | None, range_prior_m: float | None = None,
                 debug: bool = False) -> PoseInitResult:
        """Estimate ``T_cam_model`` from one raw (distorted) image.

        Parameters
        ----------
        image : (H, W, 3) BGR or (H, W) grey image of the camera's size, any numeric dtype.
        range_prior_m : coarse range to the target (m), a hint within ``prior_tolerance``
            (default +-25 %), or None (the range comes from the image).
        debug : fill ``debug`` with the debug images.

        Returns
        -------
        PoseInitResult; ``success=False`` with a reason for bad input (see the module
        docstring) and when no pose is found. Never raises for a frame's content.
        """
        if self.problem:
            return PoseInitResult.failure(self.method, self.problem)
        hint, why = parse_range_prior(range_prior_m, self.prior_tolerance)
        if why:
            return PoseInitResult.failure(self.method, why)
        why = check_image(image, self.camera)
        if why:
            return PoseInitResult.failure(self.method, why)
        return self._estimate(image, hint, debug)

    def _estimate(self, image: NDArray, hint: RangeHint | None,
                  debug: bool) -> PoseInitResult:  # pragma: no cover - abstract
        raise NotImplementedError


def _inside(u: float, v: float, box: Box) -> bool:
    return box[0] <= u < box[0] + box[2] and box[1] <= v < box[1] + box[3]


def try_candidates(candidates: Sequence[Box], attempt: Callable[[int], Any],
                   score: Callable[[Any], float], *, max_candidates: int,
                   good_enough: float, searched_box: Callable[[Any], Box | None] | None = None
                   ) -> tuple[Any, list[Any]]:
    """The ROI-candidate loop (see the module docstring).

    Parameters
    ----------
    candidates : the ROI step's tight boxes, best first.
    attempt : ``attempt(i)`` searches candidate ``i`` and returns an attempt object.
    score : higher is better (``-inf`` for an attempt without a pose).
    max_candidates : how many candidates to try at most.
    good_enough : stop at the first attempt scoring at least this.
    searched_box : the box an attempt searched (a later candidate whose centre lies in
        one is skipped: already seen).

    Returns
    -------
    (best attempt, all attempts in order). ``candidates`` must not be empty.
    """
    if not candidates:
        raise ValueError("try_candidates needs at least one ROI candidate")
    attempts: list[Any] = []
    for i in range(min(int(max_candidates), len(candidates))):
        if i > 0 and searched_box is not None:
            c = candidates[i]
            cu, cv = c[0] + c[2] / 2, c[1] + c[3] / 2
            boxes = [searched_box(a) for a in attempts]
            if any(b is not None and _inside(cu, cv, b) for b in boxes):
                continue
        attempts.append(attempt(i))
        if score(attempts[-1]) >= good_enough:
            break
    best = max(attempts, key=score)
    return best, attempts


def _oriented_support(uv: NDArray, nrm: NDArray, w: NDArray, edges: NearestEdgeMap,
                      tol_px: float, cos_min: float) -> float:
    """Weighted fraction of projected samples ``uv`` (normals ``nrm``, weights ``w``) with
    an image edge within ``tol_px`` whose direction agrees (``|cos| >= cos_min``)."""
    dist, ndir, inside = edges.lookup(uv)
    align = np.abs(np.sum(ndir * nrm, axis=-1))
    ok = inside & (dist <= tol_px) & (align >= cos_min)
    return float((w * ok).sum() / max(float(w.sum()), 1e-12))


#: offsets (fractions of the target's image size) of the shifted copies of the projected
#: model whose support is what the scene's edges give by chance (q_support_excess)
CHANCE_SHIFTS = tuple((a * math.cos(t), a * math.sin(t)) for a in (0.08, 0.16)
                      for t in np.linspace(0.0, 2 * math.pi, 8, endpoint=False))


def pose_quality(T_cam_model: NDArray, points: NDArray, dirs: NDArray, weights: NDArray,
                 camera: CameraModel, edges: NearestEdgeMap, *, fit_rms_px: float,
                 margin: float, range_roi_m: float | None,
                 angle_deg: float = 25.0, symmetries: Sequence[NDArray] | NDArray | None = None,
                 visible: Callable[[NDArray], NDArray] | None = None) -> dict[str, float]:
    """The shared quality keys (:data:`QUALITY_KEYS`) of a pose (see the module docstring).

    Parameters
    ----------
    T_cam_model : (4, 4) the pose.
    points, dirs : (N, 3) model edge samples (m) and their segments' unit directions.
    weights : (N,) visibility weights of the samples at the pose (0: hidden).
    camera : pinhole camera of the undistorted image.
    edges : the nearest-edge map of the crop around the target (with its gradients).
    fit_rms_px : RMS of the final fit's point-to-edge residuals, pixels (NaN if none).
    margin : the method's support margin to the best distinct alternative pose.
    range_roi_m : the range from the ROI's size (None: unknown).
    symmetries : (Q, 3|4, 3|4) rigid motions ``S`` of the model frame under which the body
        looks the same (identity among them or not); with ``visible`` they give
        ``q_symmetry_margin`` (NaN without).
    visible : ``visible(T) -> (N,)`` visibility weights of the samples at a pose ``T``.
    """
    nan = float("nan")
    out = {k: nan for k in QUALITY_KEYS}
    out["q_margin"] = float(margin)
    w = np.asarray(weights, dtype=float).reshape(-1)
    vis = w > 0
    if vis.sum() < 3:
        return out
    R, t = T_cam_model[:3, :3], T_cam_model[:3, 3]
    _, uv, nrm = project_with_normals(R, t, np.asarray(points)[vis], np.asarray(dirs)[vis],
                                      camera)
    w = w[vis]
    fin = np.isfinite(uv).all(axis=1)
    if fin.sum() < 3:
        return out
    lo, hi = uv[fin].min(axis=0), uv[fin].max(axis=0)
    size = float(max(hi - lo))
    if not size > 0:
        return out
    dist, ndir, inside = edges.lookup(uv)
    tol = max(1.5, 0.01 * size)
    cos_min = math.cos(math.radians(angle_deg))
    wsum = max(float(w.sum()), 1e-12)
    support = _oriented_support(uv, nrm, w, edges, tol, cos_min)
    out["q_support"] = support
    # what the scene's edges give by chance: the same drawing shifted off the pose
    chance = float(np.mean([_oriented_support(uv + size * np.asarray(d), nrm, w, edges, tol,
                                              cos_min) for d in CHANCE_SHIFTS]))
    out["q_support_chance"] = chance
    out["q_support_excess"] = (support - chance) / max(1.0 - chance, 1e-6)
    if symmetries is not None and visible is not None:
        alts = []
        for S in np.asarray(symmetries, dtype=float):
            S4 = np.eye(4)
            S4[:S.shape[0], :S.shape[1]] = S
            if np.allclose(S4, np.eye(4), atol=1e-9):
                continue
            Ta = np.asarray(T_cam_model, dtype=float) @ S4
            wa = np.asarray(visible(Ta), dtype=float).reshape(-1)
            va = wa > 0
            if va.sum() < 3:
                alts.append(0.0)
                continue
            _, uva, nrma = project_with_normals(Ta[:3, :3], Ta[:3, 3], np.asarray(points)[va],
                                                np.asarray(dirs)[va], camera)
            alts.append(_oriented_support(uva, nrma, wa[va], edges, tol, cos_min))
        if alts:
            out["q_symmetry_margin"] = support - max(alts)
    cap = 0.05 * size
    out["q_chamfer_rel"] = float((w * np.where(inside, np.minimum(dist, cap), cap)).sum()
                                 / wsum / size)
    out["q_fit_rms_rel"] = float(fit_rms_px) / size if math.isfinite(fit_rms_px) else nan
    # the projected length of the visible edges: the samples' spacing in pixels, summed
    u0, v0, W, H = edges.box
    if len(uv) > 1:
        step = np.linalg.norm(np.diff(uv, axis=0), axis=1)
        step = step[np.isfinite(step)]
        length = float(np.median(step) * fin.sum()) if len(step) else nan
    else:
        length = nan
    a0, b0 = int(max(0, np.floor(lo[0] - u0))), int(max(0, np.floor(lo[1] - v0)))
    a1, b1 = int(min(W, np.ceil(hi[0] - u0) + 1)), int(min(H, np.ceil(hi[1] - v0) + 1))
    if a1 > a0 and b1 > b0 and length and math.isfinite(length):
        out["q_edge_density"] = float(np.count_nonzero(edges.edges[b0:b1, a0:a1])) / length
    # contrast: the gradient across the model edges against the edge pixels around them
    ci = np.clip(np.rint(uv[fin & inside][:, 0] - u0).astype(np.intp), 0, W - 1)
    ri = np.clip(np.rint(uv[fin & inside][:, 1] - v0).astype(np.intp), 0, H - 1)
    if len(ci) >= 3:
        g = np.hypot(edges.gx, edges.gy)
        # the strongest gradient within a pixel of each sample (the edge may be off by one)
        gmax = np.max(np.stack([g[np.clip(ri + dr, 0, H - 1), np.clip(ci + dc, 0, W - 1)]
                                for dr in (-1, 0, 1) for dc in (-1, 0, 1)]), axis=0)
        er, ec = np.nonzero(edges.edges)
        ref = float(np.median(g[er, ec])) if len(er) else nan
        if ref > 0:
            out["q_contrast"] = float(np.median(gmax)) / ref
    if range_roi_m is not None and math.isfinite(range_roi_m) and range_roi_m > 0 and t[2] > 0:
        out["q_range_ratio"] = float(math.log(float(t[2]) / float(range_roi_m)))
    return out
