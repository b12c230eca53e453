"""The Sharma-Ventura-D'Amico (SVD) pose initializer: the whole chain on one image.

``SvdInitializer(model, camera, options).estimate(image, range_prior_m=None, debug=False)``
returns a :class:`poseinit.result.PoseInitResult` with ``T_cam_model`` or the reason why
there is none. The chain (each step in its module):

1. pre-processing (:mod:`~poseinit.svd.preprocess`): undistort, denoise, weak gradient
   elimination ROI (:mod:`poseinit.roi`, shared with the silhouette method), a first
   range estimate from the ROI size;
2. features (:mod:`~poseinit.svd.features`): Hough segments of the WGE stream and of the
   Sobel stream, merged;
3. perceptual grouping (:mod:`~poseinit.svd.grouping`) into the six kinds;
4. the model's groups (:mod:`~poseinit.svd.model`), precomputed once per target;
5. hypotheses (:mod:`~poseinit.svd.hypotheses`): seeds of the most complex kinds first,
   combined with partner groups into hypotheses of at least two groups, LM on the
   reprojection error, scored by edge support (:mod:`~poseinit.svd.scoring`); the best
   few of each seed kind are refined against the image edges (quick, wide search), the
   body's symmetric poses (a box looks the same turned by 90 or 180 deg) are told apart
   by the antennas and the marker spheres, and the best candidates get the final fine
   refinement; the best refined one wins (edge support plus the markers' support, the
   rank that told the symmetric poses apart); the search stops early on a strong fit and
   is capped;
6. the result with quality signals that need no ground truth and, on request, debug
   images (both streams' lines, the selected groups, the model at the estimate).

Inputs are what the rig has: the raw (distorted) left-eye image, the camera model, the
NOMINAL target model and, optionally, a coarse range prior. Never ground truth. Bad input
(image size or type, prior, a model without wireframe) is a failed result with a reason
(:class:`poseinit.base.InitializerBase`), never an exception.

Quality signals (``PoseInitResult.quality``)
--------------------------------------------
``edge_support`` (weighted fraction of visible model edge points with an image edge of
the right orientation within ``support_px``), ``chamfer_px``, ``edge_rms_px`` (point-to-
edge RMS of the final refinement), ``edge_matched_fraction``, ``reprojection_rms_px``
(of the winning hypothesis's group points), ``matched_groups``, ``hypotheses``,
``segments``, ``groups_<kind>`` (image groups of each kind), ``support_margin`` (best
minus the best support of a refined candidate more than 10 deg / 2 cm away: small or
negative means ambiguous; equal to ``edge_support`` when no other candidate was refined), ``range_m``,
``range_roi_m``, ``roi_extent_px``, ``roi_candidate`` (which ROI candidate the pose is
in) and ``roi_candidates_tried``: method-specific, for diagnosis. Beside them the shared,
scene-independent keys of :func:`poseinit.base.pose_quality` (``q_support``,
``q_chamfer_rel``, ``q_fit_rms_rel``, ``q_margin``, ``q_edge_density``, ``q_contrast``,
``q_range_ratio``), which the confidence model reads.

Range prior
-----------
Optional: a hint within ``prior_tolerance`` (+-25 %, :class:`poseinit.base.RangeHint`). It
bounds the crop (room for the largest target the hint allows) and the search window (the
hint's window widened by ``prior_margin``); the ROI step works without it. Without a
prior the window comes from the ROI candidate's size; clusters more elongated than the
target's image can be are searched last, after a square window of their shorter side
around their densest place (the target merged with a band of clutter such as a shelf: it
fills the band's width; the window replaces the band's dense core), a cluster's dense
core is a candidate too (the target merged with clutter), and a pose much smaller than
its cluster is searched again in a crop of its own size. The search ends at the first
seed kind whose refined hypotheses reach ``strong_support``.

References
----------
Sharma, Ventura and D'Amico, "Robust Model-Based Monocular Pose Initialization for
Noncooperative Spacecraft Rendezvous", J. Spacecraft and Rockets 55(6), 2018.
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for Relative
Navigation Between Non-Cooperative Satellites", Sec. II-A and Fig. 1a, 2b.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.base import (
    DEFAULT_PRIOR_TOLERANCE,
    RANGE_LIMITS_M,
    InitializerBase,
    RangeHint,
    pose_quality,
    try_candidates,
)
from poseinit.edges import project_pinhole
from poseinit.result import PoseInitResult
from poseinit.roi import RoiResult
from poseinit.svd.features import FeatureOptions, FeatureResult, detect_segments
from poseinit.svd.grouping import GroupingOptions, GroupingResult, group_segments
from poseinit.svd.hypotheses import (
    Hypothesis,
    HypothesisOptions,
    combine,
    seed_poses,
)
from poseinit.svd.model import SvdModel
from poseinit.svd.preprocess import Preprocessed, PreprocessOptions, crop_candidate, preprocess
from poseinit.svd.scoring import (
    EdgeEvidence,
    ScoreOptions,
    marker_support,
    refine_edges,
    score_poses,
)
from rigcore.config import check_limits, limits
from rigcore.geometry import make_transform, rotation_error_rad
from rigcore.optics import CameraModel
from rigcore.target import TargetModel

Array = NDArray[np.float64]
METHOD = "svd"


@dataclass(frozen=True)
class SvdOptions:
    """All options of the SVD initializer (each step's own dataclass, plus the search).

    Attributes
    ----------
    preprocess, features, grouping, hypotheses, score : the steps' options.
    refine_top : hypotheses quickly refined against the image edges per seed kind.
    final_top : candidates given the final (fine) edge refinement.
    quick_coarse, quick_steps : the quick refinement uses the coarse model samples and
        this many Gauss-Newton steps per search range (time).
    strong_support : a refined hypothesis with at least this edge support ends the search
        after its seed kind (0.85; 0.75 saved a quarter of the seed kinds' searches but
        let a 5.5 deg pose of the test scene stop the search).
    min_support : the winner needs at least this edge support, else no pose is returned.
    roi_range_below, roi_range_above : without a range prior, the plausible ranges are
        ``[r / roi_range_below, r * roi_range_above]`` around the ROI's range estimate
        ``r``: clutter joined to the target makes its box too large and ``r`` too short,
        hardly ever too long, so the window reaches further out.
    max_roi_candidates : ROI candidates (clusters of strong gradients, best first) searched
        until one gives a fit of at least ``candidate_support`` (clutter rarely explains
        the model's edges that well); the best fit of those searched wins.
    prior_tolerance : a range prior is taken to be within this fraction of the true range
        (:class:`poseinit.base.RangeHint`; default +-25 %).
    prior_margin : with a prior, the plausible ranges are the hint's window widened by this
        factor on each side (so no gate is tighter than the tolerance).
    aspect_tolerance : ROI clusters whose box is more elongated than the model's image can
        be (:attr:`SvdModel.max_aspect` times this) are searched last.
    marker_weight : weight of the marker spheres' support (:func:`~poseinit.svd.scoring.
        marker_support`) beside the edge support when the body's symmetric poses are told
        apart (0: the antennas alone). 0.6, chosen on the tuning labs (seeds 0-4, every
        16th frame): 244 right / 18 wrong at 0.3, 246 / 16 at 0.6, 246 / 17 at 1.0.
    rank_by_markers : the same sum (edge support plus ``marker_weight`` times the markers'
        support) also chooses which refined candidates get the final refinement and which
        of them wins; off, the edge support alone does (as before). A pose fitted to a
        rectangle of clutter, or to the end face of the body at a wrong range, can explain
        the image edges as well as the right one, but not the marker spheres around the
        body. On the tuning labs (seeds 0-4, every 16th frame, 270 frames): 246 right / 16
        wrong without, 253 / 11 with (the winner alone by the sum: 250 / 12; also the
        ROI candidates ranked by it: 249 / 13).
    core_range_below : without a prior, the plausible ranges of a dense-core ROI candidate
        (a part of the target, :attr:`poseinit.roi.RoiResult.kinds`) are ``[r /
        core_range_below, r * roi_range_below]``.
    range_limits_m : without a prior, the cluster's range estimate ``r`` is first brought
        into these ranges (m; :data:`poseinit.base.RANGE_LIMITS_M`, as the silhouette
        method's ``RangeOptions.limits_m``): a cluster merged with clutter can be four times
        the target's size, and the window around its range (0.6 m for a target at 2.5 m)
        then ends short of the target. On the tuning labs without a prior (seeds 0-4, every
        16th frame; ``bench/priors.py --methods svd --factors 0``): 234 right / 20 wrong
        without the limits, 248 / 12 with them, no lab losing a frame (the three at 2.5 m
        48 / 17 -> 62 / 9, the dim cluttered one 12 -> 25); a lower limit of 1.0 m gave the
        same on the 2.5 m labs.
    roi_consistency : without a prior, a pose whose range exceeds this many times its
        cluster's range estimate explains only a part of the cluster: it ranks below
        consistent fits, and the search is repeated in a crop of the pose's size around
        it, its range a hint (the target merged with clutter).
    max_chamfer_rel : a pose whose model edges lie farther from the image edges than this
        fraction of its image size on average (``q_chamfer_rel``,
        :func:`poseinit.base.pose_quality`) fits clutter or a wrong view: its ROI
        candidate ranks below the others (the next ones are searched) and it is never
        returned. Chosen on the tuning labs (seeds 0-4, every 16th frame): the right poses
        reached 0.0126, 14 of the 31 wrong ones lay above 0.013.
    """

    preprocess: PreprocessOptions = field(default_factory=PreprocessOptions)
    features: FeatureOptions = field(default_factory=FeatureOptions)
    grouping: GroupingOptions = field(default_factory=GroupingOptions)
    hypotheses: HypothesisOptions = field(default_factory=HypothesisOptions)
    score: ScoreOptions = field(default_factory=ScoreOptions)
    # ranges declared with the fields, checked by rigcore.config.check_limits
    refine_top: int = field(default=2, metadata=limits(ge=1))
    final_top: int = field(default=2, metadata=limits(ge=1))
    quick_coarse: bool = True
    quick_steps: int = 2
    strong_support: float = 0.85
    min_support: float = 0.45
    roi_range_below: float = field(default=1.5, metadata=limits(ge=1))
    roi_range_above: float = field(default=3.5, metadata=limits(ge=1))
    max_roi_candidates: int = field(default=3, metadata=limits(ge=1))
    candidate_support: float = field(default=0.68, metadata=limits(ge=0, le=1))
    prior_tolerance: float = field(default=DEFAULT_PRIOR_TOLERANCE, metadata=limits(gt=0, lt=1))
    prior_margin: float = field(default=1.1, metadata=limits(ge=1))
    aspect_tolerance: float = field(default=1.6, metadata=limits(ge=1))
    marker_weight: float = 0.6
    rank_by_markers: bool = True
    core_range_below: float = 2.5
    range_limits_m: tuple[float, float] = RANGE_LIMITS_M
    roi_consistency: float = field(default=1.8, metadata=limits(gt=1))
    max_chamfer_rel: float = field(default=0.013, metadata=limits(gt=0))

    def __post_init__(self) -> None:
        check_limits(self)
        if not (0 < self.min_support <= self.strong_support <= 1):
            raise ValueError("need 0 < min_support <= strong_support <= 1")
        lim = tuple(float(x) for x in np.atleast_1d(self.range_limits_m))
        if len(lim) != 2 or not (0 < lim[0] < lim[1]):
            raise ValueError(f"range_limits_m must be (lo, hi) metres with 0 < lo < hi, got "
                             f"{self.range_limits_m}")
        object.__setattr__(self, "range_limits_m", lim)


@dataclass
class _Refined:
    T: Array
    support: float
    chamfer: float
    edge_rms: float
    matched: float
    hyp: Hypothesis
    runner_up: float = 0.0
    #: edge support plus ``marker_weight`` times the markers' support (``_disambiguate``)
    rank: float = 0.0


def _distinct(T: Array, others: list[Array], rot_deg: float = 10.0, pos_m: float = 0.02) -> bool:
    for S in others:
        if (np.linalg.norm(T[:3, 3] - S[:3, 3]) < pos_m
                and np.degrees(rotation_error_rad(T[:3, :3], S[:3, :3])) < rot_deg):
            return False
    return True


@dataclass
class _Attempt:
    """The search in one ROI candidate's crop."""

    pre: Preprocessed
    feats: FeatureResult
    grouping: GroupingResult
    best: _Refined | None
    hyps: list[Hypothesis]
    reason: str
    ev: EdgeEvidence | None = None
    quality: dict[str, float] | None = None  # the best pose's shared quality keys, once

    @property
    def support(self) -> float:
        return -1.0 if self.best is None else self.best.support


class SvdInitializer(InitializerBase):
    """The SVD pose initializer (see the module docstring).

    Parameters
    ----------
    model : the NOMINAL target model (``rigcore.target.load_target("cubesat_2u")``).
    camera : the camera model of the images (with its distortion).
    options : :class:`SvdOptions`.

    Raises
    ------
    ValueError
        ``camera`` is not a CameraModel or ``options`` not SvdOptions. A model without
        edge segments is not raised: every frame then says so
        (:class:`poseinit.base.InitializerBase`).
    """

    method = METHOD

    def __init__(self, model: TargetModel, camera: CameraModel,
                 options: SvdOptions | None = None) -> None:
        self.options = options or SvdOptions()
        if not isinstance(self.options, SvdOptions):
            raise ValueError(f"options must be SvdOptions, got {type(self.options).__name__}")
        super().__init__(model, camera, self.options.prior_tolerance)
        self.model: SvdModel | None = None
        if not self.problem:
            try:
                self.model = SvdModel(model)
            except ValueError as e:  # a wireframe the groups cannot be made of
                self.problem = f"the target model cannot serve the SVD method: {e}"
        # the marker spheres (model frame, m) and their radius: they break the symmetry
        self._markers: tuple[Array, float] | None = None
        mk = getattr(model, "markers_target", None)
        if self.model is not None and mk is not None and len(mk):
            T_model_target = np.linalg.inv(model.T_target_model)
            self._markers = (mk @ T_model_target[:3, :3].T + T_model_target[:3, 3],
                             float(model.marker_radius_m))
        if self.model is not None:
            d = self.model.segments[:, 1] - self.model.segments[:, 0]
            d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            self._sample_dirs = d[self.model.samples.segment]

    # ------------------------------------------------------------------ the chain
    def _estimate(self, image: NDArray, hint: RangeHint | None,
                  debug: bool) -> PoseInitResult:
        """The chain on one checked image (:meth:`InitializerBase.estimate` is the entry)."""
        o = self.options
        assert self.model is not None
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        pre = preprocess(image, self.camera, self.model.size_per_range, hint, o.preprocess)
        timings["preprocess"] = time.perf_counter() - t0
        if not pre.ok:
            res = PoseInitResult.failure(METHOD, f"no region of interest: {pre.reason}")
            res.timings_s = timings
            return res

        # the ROI step's best cluster may be clutter of the target's size: the next
        # candidates are tried until one gives a good fit; the best fit wins
        roi, parents = self._with_windows(pre.roi)
        pre0 = dataclasses.replace(pre, roi=roi)
        cands = roi.candidates
        order = self._candidate_order(roi, parents)

        def attempt(k: int) -> _Attempt:
            i = order[k]
            pre_i = pre0 if i == 0 else crop_candidate(
                pre0.gray, pre0.roi, i, self.camera, self.model.size_per_range, hint,
                o.preprocess)
            return self._attempt(pre_i, hint, timings)

        def score(a: _Attempt) -> float:
            # a pose much smaller than its cluster explains a part of it only (clutter, or
            # the target merged with clutter), and one far from the edges for its size fits
            # clutter: they rank below every consistent fit
            return (a.support if self._consistent(a, hint) and self._close_to_edges(a)
                    else a.support - 1.0)

        best_a, attempts = try_candidates(
            [cands[i] for i in order], attempt, score,
            max_candidates=o.max_roi_candidates, good_enough=o.candidate_support,
            searched_box=lambda a: a.pre.box)
        if best_a.best is not None and not self._consistent(best_a, hint):
            # the pose says where the target is and how large: search a crop of its size
            # there, its range a hint with the default tolerance
            again = self._attempt_at_pose(pre0, best_a.best.T, timings)
            if again is not None:
                attempts.append(again)
                best_a = max(attempts, key=score)
        pre, feats, grouping, best = best_a.pre, best_a.feats, best_a.grouping, best_a.best
        quality: dict[str, float] = {
            "segments": float(len(feats.merged)),
            "range_roi_m": float("nan") if pre.range_roi_m is None else float(pre.range_roi_m),
            "roi_extent_px": float(max(pre.roi.candidates[pre.candidate][2:])),
            "roi_candidate": float(pre.candidate),
            "roi_candidates_tried": float(len(attempts)),
            "hypotheses": float(sum(len(a.hyps) for a in attempts)),
        }
        for k, v in grouping.count().items():
            quality[f"groups_{k}"] = float(v)
        dbg = self._debug(pre, feats, best) if debug else {}
        if best is None:
            timings["total"] = time.perf_counter() - t0
            return PoseInitResult(METHOD, False, None, best_a.reason, quality, dbg, timings)
        quality.update({
            "edge_support": best.support,
            "chamfer_px": best.chamfer,
            "edge_rms_px": best.edge_rms,
            "edge_matched_fraction": best.matched,
            "reprojection_rms_px": best.hyp.rms_px,
            "matched_groups": float(len(best.hyp.matches)),
            "range_m": float(best.T[2, 3]),
        })
        quality["support_margin"] = float(best.support - best.runner_up)
        quality.update(self._shared_quality(best_a))
        timings["total"] = time.perf_counter() - t0
        if best.support < o.min_support:
            return PoseInitResult(METHOD, False, None, (
                f"best pose explains too few image edges: edge support {best.support:.2f} "
                f"< min_support {o.min_support:.2f} (target not seen well enough, or not in "
                "the ROI)"), quality, dbg, timings)
        if not self._close_to_edges(best_a):
            return PoseInitResult(METHOD, False, None, (
                f"the best pose lies far from the image edges for its size (q_chamfer_rel "
                f"{quality['q_chamfer_rel']:.4f} > max_chamfer_rel {o.max_chamfer_rel:.4f}): "
                "it fits clutter or a wrong view"), quality, dbg, timings)
        return PoseInitResult(METHOD, True, best.T, "", quality, dbg, timings)

    def _shared_quality(self, a: _Attempt) -> dict[str, float]:
        """The shared quality keys (:func:`poseinit.base.pose_quality`) of an attempt's
        best pose, computed once; ``q_margin`` is its support margin to the runner-up."""
        if a.quality is None:
            best = a.best
            assert best is not None and self.model is not None
            smp = self.model.samples
            vis = self.model.visible(best.T[None, :3, :3], best.T[None, :3, 3], smp)[0]
            a.quality = pose_quality(
                best.T, smp.points, self._sample_dirs, vis * smp.weight, self.pinhole, a.ev,
                fit_rms_px=best.edge_rms, margin=float(best.support - best.runner_up),
                range_roi_m=a.pre.range_roi_m, symmetries=self.model.symmetries,
                visible=lambda T: self.model.visible(T[None, :3, :3], T[None, :3, 3], smp)[0]
                * smp.weight)
        return a.quality

    def _close_to_edges(self, a: _Attempt) -> bool:
        """Whether an attempt's best pose lies on the image edges closely enough for its
        image size (``q_chamfer_rel <= max_chamfer_rel``; True without a pose, or when
        the pose is too far out of view to tell)."""
        if a.best is None:
            return True
        c = self._shared_quality(a).get("q_chamfer_rel", float("nan"))
        return not (c > self.options.max_chamfer_rel)

    # ------------------------------------------------------------------ the search
    def _attempt(self, pre: Preprocessed, hint: RangeHint | None,
                 timings: dict[str, float]) -> _Attempt:
        """Features, grouping and search in one crop; ``timings`` accumulates the stages'
        seconds."""
        o = self.options
        t1 = time.perf_counter()
        feats = detect_segments(pre, o.features)
        t2 = time.perf_counter()
        grouping = group_segments(feats.merged, pre.scale, o.grouping)
        t3 = time.perf_counter()
        ev = EdgeEvidence.build(pre.box, feats.edges, pre.gx, pre.gy, pre.scale)
        best, hyps, reason = self._search(pre, feats, grouping, ev, hint)
        t4 = time.perf_counter()
        for name, dt in (("features", t2 - t1), ("grouping", t3 - t2), ("search", t4 - t3)):
            timings[name] = timings.get(name, 0.0) + dt
        return _Attempt(pre, feats, grouping, best, hyps, reason, ev)

    def _search(self, pre: Preprocessed, feats: FeatureResult, grouping: GroupingResult,
                ev: EdgeEvidence, hint: RangeHint | None
                ) -> tuple[_Refined | None, list[Hypothesis], str]:
        o = self.options
        ho = o.hypotheses
        if len(feats.merged) < 3:
            return None, [], (f"only {len(feats.merged)} line segments in the ROI: the target's "
                              "edges are not visible (too dark, blurred or too small?)")
        window = self._window(pre, hint)
        cam = self.pinhole
        mg = self.model.groups
        all_hyps: list[Hypothesis] = []
        cands: list[_Refined] = []
        budget = int(ho.max_hypotheses)
        for kind in ho.seed_kinds:
            if budget <= 0:
                break
            seeds = seed_poses(kind, grouping.groups[kind], mg[kind], self.model, cam, ev,
                               window, ho, o.score)
            if not seeds:
                continue
            hyps = combine(seeds, grouping.groups, mg, self.model, cam, ev, window, ho,
                           o.score, budget)
            budget -= len(hyps)
            all_hyps.extend(hyps)
            cands.extend(self._refine_top(hyps, cam, ev, window, o.score.quick_radii_px,
                                          [c.T for c in cands]))
            if cands and max(c.support for c in cands) >= o.strong_support:
                break
        if not cands:
            if not any(grouping.groups[k] for k in ho.seed_kinds):
                return None, all_hyps, (
                    "no seed groups (polygonal tetrads or triads, parallel pairs) among the "
                    "line segments: the target's edges do not form its shape")
            if not all_hyps:
                return None, all_hyps, (
                    "no hypothesis of two or more matched groups at a plausible range "
                    f"({window[0]:.2f}-{window[1]:.2f} m): the groups do not match the model")
            return None, all_hyps, "no hypothesis survived the edge refinement"
        cands.sort(key=lambda c: -self._rank(c))
        # the final refinement of the best few, then the best wins
        final = [self._finish(c, cam, ev, window) for c in cands[: o.final_top]]
        final = [f for f in final if f is not None] or cands[:1]
        best = max(final, key=self._rank)
        others = [c for c in cands + final if _distinct(c.T, [best.T])]
        best.runner_up = max((c.support for c in others), default=0.0)
        return best, all_hyps, ""

    def _rank(self, c: _Refined) -> float:
        """How refined candidates are ranked (``SvdOptions.rank_by_markers``)."""
        return c.rank if self.options.rank_by_markers else c.support

    def _elongated(self, box: tuple[int, int, int, int]) -> bool:
        """Whether a box is more elongated than the target's image can be
        (:attr:`SvdModel.max_aspect` times ``aspect_tolerance``)."""
        assert self.model is not None
        lim = self.model.max_aspect * self.options.aspect_tolerance
        return max(box[2], box[3]) > lim * max(1, min(box[2], box[3]))

    def _with_windows(self, roi: RoiResult) -> tuple[RoiResult, dict[int, int]]:
        """The ROI candidates plus, for each elongated cluster among the first
        ``max_roi_candidates + 1``, a square window of its shorter side around its densest
        place (kind ``window``).

        A cluster more elongated than the target's image can be is the target merged with
        a band of clutter (a shelf, a cable run) or the band alone; the target then fills
        the band's width, and it is usually where the band's strong gradients are densest
        (the target's edges and panels beside the band's two lines). The window's size
        comes from the cluster, never from a range prior. Returns the candidates and, for
        each window, the index of its cluster.
        """
        n = min(len(roi.candidates), int(self.options.max_roi_candidates) + 1)
        parents: dict[int, int] = {}
        if self.model is None or roi.mask is None or n == 0:
            return roi, parents
        k = max(1, int(roi.scale or 1))
        kinds = list(roi.kinds) or ["cluster"] * len(roi.candidates)
        boxes = list(roi.candidates)
        mask = roi.mask.astype(np.float32)
        for i in range(n):
            u, v, w, h = roi.candidates[i]
            if kinds[i] != "cluster" or not self._elongated((u, v, w, h)):
                continue
            side = int(min(w, h))
            sub = mask[v // k:-(-(v + h) // k), u // k:-(-(u + w) // k)]
            b = max(3, int(round(side / k)) | 1)
            if sub.size == 0 or sub.shape[0] < 2 or sub.shape[1] < 2:
                continue
            dens = cv2.boxFilter(sub, -1, (b, b), normalize=False,
                                 borderType=cv2.BORDER_CONSTANT)
            r, c = np.unravel_index(int(np.argmax(dens)), dens.shape)
            cu, cv_ = u + c * k + k / 2, v + r * k + k / 2
            wu = int(np.clip(round(cu - side / 2), u, u + w - side))
            wv = int(np.clip(round(cv_ - side / 2), v, v + h - side))
            parents[len(boxes)] = i
            boxes.append((wu, wv, side, side))
            kinds.append("window")
        if not parents:
            return roi, parents
        return dataclasses.replace(roi, candidates=boxes, kinds=kinds), parents

    def _candidate_order(self, roi: RoiResult, parents: dict[int, int]) -> list[int]:
        """The order the ROI candidates are searched in: the ROI step's (with a hint it
        ranked them by the expected size too), but clusters more elongated than the
        target's image can be (a shelf, a cable run, or the target merged with one) go
        last, after the windows of :meth:`_with_windows`; a window replaces its cluster's
        dense core (the band's densest cells, a part of the band rather than the whole
        target)."""
        cands = roi.candidates
        n0 = min(len(cands), int(self.options.max_roi_candidates) + 1)
        if self.model is None:
            return list(range(n0))
        kinds = list(roi.kinds) or ["cluster"] * len(cands)
        banded = set(parents.values())
        keys: dict[int, tuple[int, float]] = {}
        for i in range(n0):
            if kinds[i] == "core" and self._parent(roi, i) in banded:
                continue
            keys[i] = (2 if self._elongated(cands[i]) else 0, float(i))
        keys.update({j: (1, float(i)) for j, i in parents.items()})
        return sorted(keys, key=lambda i: keys[i])

    @staticmethod
    def _parent(roi: RoiResult, i: int) -> int:
        """The cluster a dense core ``i`` belongs to: the nearest cluster before it in the
        ROI step's ranking whose box holds it (-1: none)."""
        u, v, w, h = roi.candidates[i]
        for j in range(i - 1, -1, -1):
            if j < len(roi.kinds) and roi.kinds[j] == "cluster":
                U, V, W, H = roi.candidates[j]
                if U <= u and V <= v and u + w <= U + W and v + h <= V + H:
                    return j
        return -1

    def _consistent(self, a: _Attempt, hint: RangeHint | None) -> bool:
        """Whether an attempt's pose is about the size of the cluster it was found in
        (without a hint; with one the crop is of the target's size anyway)."""
        if hint is not None or a.best is None or not a.pre.range_roi_m:
            return True
        # the cluster's own estimate, not brought into range_limits_m as the window's is: a
        # pose far beyond a merged cluster's size is searched again in a crop of its own size
        return float(a.best.T[2, 3]) <= self.options.roi_consistency * a.pre.range_roi_m

    def _attempt_at_pose(self, pre: Preprocessed, T: Array,
                         timings: dict[str, float]) -> _Attempt | None:
        """The search again in a crop around the image of pose ``T``, its range a hint."""
        assert self.model is not None
        seg = self.model.segments.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
        uv = project_pinhole(seg, self.pinhole)
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) < 2 or not (T[2, 3] > 0):
            return None
        H, W = pre.gray.shape
        lo = np.clip(np.floor(uv.min(axis=0)), 0, [W - 1, H - 1]).astype(int)
        hi = np.clip(np.ceil(uv.max(axis=0)), 0, [W - 1, H - 1]).astype(int)
        if np.any(hi - lo < 8):
            return None
        box = (int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))
        roi = dataclasses.replace(pre.roi, candidates=[*pre.roi.candidates, box])
        hint = RangeHint(float(T[2, 3]), self.options.prior_tolerance)
        pre_p = crop_candidate(pre.gray, roi, len(roi.candidates) - 1, self.camera,
                               self.model.size_per_range, hint, self.options.preprocess)
        if not pre_p.ok:
            return None
        return self._attempt(pre_p, hint, timings)

    def _window(self, pre: Preprocessed, hint: RangeHint | None) -> tuple[float, float]:
        """Plausible ranges (m) of a pose: the hint's window widened by ``prior_margin``
        (never tighter than the hint's tolerance), else around the ROI's range estimate
        brought into ``range_limits_m``."""
        o = self.options
        if hint is not None:
            return hint.window(o.prior_margin)
        r = pre.range_roi_m
        if not r:
            return 0.0, float("inf")
        # a cluster four times the target's size (merged with clutter) says 0.6 m for 2.5 m
        r = min(max(r, o.range_limits_m[0]), o.range_limits_m[1])
        if pre.kind == "core":
            # a dense core is a part of the target: the target is nearer than its size says
            return r / o.core_range_below, r * o.roi_range_below
        return r / o.roi_range_below, r * o.roi_range_above

    def _disambiguate(self, R: Array, t: Array, cam: CameraModel,
                      ev: EdgeEvidence) -> tuple[Array, Array, float, float, float]:
        """The best of the body's symmetric poses ``T @ S`` (they differ only in the
        antennas and the marker spheres): (R, t, support, chamfer, rank). The edge support
        ranks them, plus ``marker_weight`` times the markers' support where markers are
        seen (the rank; the support alone without markers)."""
        T = make_transform(R, t)
        Ts = T[None] @ self.model.symmetries
        sup, cham, _ = score_poses(Ts[:, :3, :3], Ts[:, :3, 3], self.model, cam, ev,
                                   self.options.score)
        rank = sup
        if self._markers is not None and self.options.marker_weight > 0:
            ms = marker_support(Ts[:, :3, :3], Ts[:, :3, 3], self._markers[0],
                                self._markers[1], self.model, cam, ev)
            rank = sup + self.options.marker_weight * np.nan_to_num(ms, nan=0.0)
        j = int(np.argmax(rank))
        return Ts[j, :3, :3], Ts[j, :3, 3], float(sup[j]), float(cham[j]), float(rank[j])

    def _refine_top(self, hyps: list[Hypothesis], cam: CameraModel, ev: EdgeEvidence,
                    window: tuple[float, float], radii: tuple[float, ...],
                    taken: list[Array]) -> list[_Refined]:
        """Quick edge refinement of the best distinct hypotheses, symmetric poses resolved."""
        o = self.options
        out: list[_Refined] = []
        taken = list(taken)
        for h in hyps:
            if len(out) >= o.refine_top:
                break
            if not _distinct(h.T_cam_model, taken):
                continue
            taken.append(h.T_cam_model)
            fit = refine_edges(h.T_cam_model[:3, :3], h.T_cam_model[:3, 3], self.model, cam, ev,
                               o.score, radii, coarse=o.quick_coarse, steps=o.quick_steps)
            if not (window[0] <= fit.t[2] <= window[1]):
                continue
            R, t, sup, cham, rank = self._disambiguate(fit.R, fit.t, cam, ev)
            T = make_transform(R, t)
            taken.append(T)
            out.append(_Refined(T, sup, cham, fit.rms_px, fit.matched_fraction, h, rank=rank))
        return out

    def _finish(self, c: _Refined, cam: CameraModel, ev: EdgeEvidence,
                window: tuple[float, float]) -> _Refined | None:
        """The final (fine) edge refinement of a candidate, symmetry resolved."""
        o = self.options
        fit = refine_edges(c.T[:3, :3], c.T[:3, 3], self.model, cam, ev, o.score)
        if not (window[0] <= fit.t[2] <= window[1]):
            return None
        R, t, sup, cham, rank = self._disambiguate(fit.R, fit.t, cam, ev)
        return _Refined(make_transform(R, t), sup, cham, fit.rms_px, fit.matched_fraction, c.hyp,
                        rank=rank)

    # ------------------------------------------------------------------ debug images
    def _debug(self, pre: Preprocessed, feats: FeatureResult,
               best: _Refined | None) -> dict[str, NDArray]:
        assert self.model is not None
        from poseinit.svd.debug import draw_groups, draw_model, draw_streams

        out = {"lines": draw_streams(pre, feats)}
        if best is not None:
            out["groups"] = draw_groups(pre, best.hyp)
            out["model"] = draw_model(pre, self.model, self.pinhole, best.T)
        return out


__all__ = ["SvdInitializer", "SvdOptions"]
