"""The silhouette-matching pose initializer (Chiodini et al., Sec. II-B).

:class:`SilhouetteInitializer` estimates ``T_cam_model`` from one raw camera image, the
camera's intrinsics, the nominal target model (through its view database) and, optionally,
a coarse range prior: never from ground truth. The stages are functions in their own
modules (:mod:`.regions`, :mod:`.hypotheses`, :mod:`.verify`) over a small typed context
(:class:`~poseinit.silhouette.context.SilhouetteContext`: the inputs and what is derived
from them once), with one options record per stage
(:class:`~poseinit.silhouette.options.SilhouetteOptions`); this class checks the input
and runs them:

1. **Pre-processing.** The weak-gradient-elimination ROI (:func:`poseinit.roi.weak_gradient_roi`)
   is found on the grey image; the ROI is undistorted (the camera model's remap, only
   over the ROI: the rest of the frame is never needed), and the silhouette extracted
   from it (:mod:`poseinit.silhouette.extract`: Sobel edges, dilation, flood fill,
   removal of the structures touching the border, erosion). The candidate silhouettes
   are ranked by how much they look like a view (polar-signature correlation, area at
   the range) and then by how well their best views, placed at their centroids, lie on
   the image edges (directional chamfer): a blob of clutter can look like a view, it
   rarely has the target's edges around it.
2. **Matching.** Its contour is described like the database views (arc-length samples,
   moments, polar signature) and matched: range and moment pre-selection, roll by
   signature correlation, shape-context matching (:mod:`.matching`).
3. **Resection.** Each of the best matches gives 2D-3D correspondences (measured contour
   sample to the model point behind the matched view sample), and P3P-RANSAC with
   Levenberg-Marquardt (:func:`rigcore.pnp.estimate_pose_ransac`) gives a pose. A resection
   that fails, or disagrees with its match (rotation, range prior), is replaced by the
   pose the match implies directly (:func:`similarity_pose`).
4. **Verification and refinement** (:mod:`.wireframe`, :mod:`.symmetry`, :mod:`.refine`).
   More hypotheses come from the edge ranking: every pre-selected view at its best rolls,
   at the range, scored by the directional chamfer of its contour on the image edges.
   Every hypothesis is moved to the best nearby pose by directional chamfer matching of
   the body's wireframe against the image edges (a search over small shifts and
   rotations), the best few are aligned on the image edges by LM, the symmetric variant
   of the body that the antennas and markers support best is chosen, the hypothesis that
   explains most of the wireframe (:func:`~poseinit.silhouette.wireframe.wireframe_scores`:
   the mean chamfer would reward hiding a face with faint edges) is aligned once more,
   and searches around it (one of them scoring each pose by what it shows) keep what
   explains more.
5. **Second chances.** When the best pose fails the quality gates, every view at every
   roll is placed where that pose put the target and the best of them are verified; then,
   until one passes, where other verified hypotheses put it and at the best pose's range
   +-7 % (a silhouette merged with clutter, or missing a dark face, misplaces the best
   pose; :func:`~poseinit.silhouette.hypotheses.exhaustive_references`); if that fails
   too, the ROI step's next clusters get their silhouettes, and the ones with the best
   edge evidence go through stages 2 to 4; if none passes, the best cluster's silhouette
   is extracted again at higher edge thresholds (``RegionOptions.fallback_edge_levels``:
   an outline merged with clutter of fainter edges comes apart) and goes through them
   once more.
6. **Result.** Accepted if the fit passes the quality gates (oriented chamfer distance,
   edge support, antenna and marker support); the quality signals (resection inliers and
   ratio, reprojection RMS, shape distance, overlap of the rendered and measured
   silhouettes, chamfer, support, the regions tried) are reported either way.

The pose is in the camera's optical frame (undistortion keeps the frame and ``K``), metres.

References
----------
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for Relative
Navigation Between Non-Cooperative Satellites", Sec. II-B (silhouette matching), Sec. III,
eq. (1) (P3P-RANSAC + LM), Sec. IV (view grid, range from the ROI size).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from poseinit.base import InitializerBase, check_image, parse_range_prior
from poseinit.result import PoseInitResult
from poseinit.roi import RoiResult, roi_of_candidate, to_gray
from poseinit.silhouette import debug as dbg
from poseinit.silhouette.context import Box, SilhouetteContext
from poseinit.silhouette.database import ViewDatabase, database_key
from poseinit.silhouette.extract import Silhouette
from poseinit.silhouette.hypotheses import (
    Hypothesis,
    edge_ranked,
    exhaustive,
    exhaustive_references,
    resect,
    similarity_pose,
)
from poseinit.silhouette.matching import ViewMatch
from poseinit.silhouette.options import RangeWindow, SilhouetteOptions
from poseinit.silhouette.refine import MeasuredEdges, render_contour, score_pose
from poseinit.silhouette.regions import (
    RegionStages,
    complete_matches,
    edge_evidence,
    region_of_interest,
    silhouette_and_matches,
)
from poseinit.silhouette.shape_context import rotate_points
from poseinit.silhouette.verify import passes, shared_quality, verify
from poseinit.silhouette.wireframe import DirectionalChamfer
from rigcore.optics import CameraModel
from rigcore.target import TargetModel

__all__ = ["SilhouetteOptions", "SilhouetteInitializer", "similarity_pose"]

METHOD = "silhouette"


#: the key under which an attempt's result holds its shared quality keys, to be computed
#: (:func:`~poseinit.silhouette.verify.shared_quality`) for the result returned only
_DEFERRED = "_deferred_quality"


def _with_shared_quality(r: PoseInitResult) -> PoseInitResult:
    """``r`` with its deferred shared quality keys computed (once: the closure is removed)."""
    deferred = r.quality.pop(_DEFERRED, None)
    if deferred is not None:
        r.quality.update(deferred())
    return r


class SilhouetteInitializer(InitializerBase):
    """Pose initialization by silhouette matching (see the module docstring).

    The input checks (image, range prior, model) are the shared ones
    (:class:`poseinit.base.InitializerBase`): a bad frame or prior gives a failed result with
    its reason, never an exception; a model without a wireframe gives that reason per frame.

    Parameters
    ----------
    model : the NOMINAL target model.
    camera : the camera's intrinsics (with its distortion: the image is raw).
    database : the view database of this model and camera
        (:func:`poseinit.silhouette.database.build_database`).
    options : :class:`~poseinit.silhouette.options.SilhouetteOptions`.

    Raises ``ValueError`` when the database was built for another model, camera, or with
    incompatible options (rebuild it; its key says what it was made from).

    Attributes
    ----------
    context : the :class:`~poseinit.silhouette.context.SilhouetteContext` the stages read
        (None for a model without a wireframe).
    """

    method = METHOD

    def __init__(self, model: TargetModel, camera: CameraModel, database: ViewDatabase,
                 options: SilhouetteOptions | None = None) -> None:
        options = options or SilhouetteOptions()
        super().__init__(model, camera, options.ranges.tolerance)
        if not isinstance(database, ViewDatabase):
            raise ValueError(f"database must be a ViewDatabase, got {type(database).__name__}")
        self.model = model
        self.database = database
        self._options = options
        self.context: SilhouetteContext | None = None
        if self.problem:
            return  # reported per frame by estimate()
        key = database_key(model, camera, database.grid, database.options)
        if database.key != key:
            raise ValueError(
                f"the view database (key {database.key}) was not built for this model and "
                f"camera (key {key}): rebuild it with build_database(model, camera, ...)")
        self.context = SilhouetteContext.build(model, camera, self.pinhole, database, options)

    @property
    def options(self) -> SilhouetteOptions:
        """The options (setting them also sets the stages' context's)."""
        return self._options

    @options.setter
    def options(self, options: SilhouetteOptions) -> None:
        self._options = options
        if self.context is not None:
            self.context.options = options

    def _roi(self, gray: NDArray, range_prior_m: float | None) -> RoiResult:
        """The frame's region of interest (:func:`~poseinit.silhouette.regions.
        region_of_interest`; a subclass may give another)."""
        return region_of_interest(self.context, gray, range_prior_m)

    def expected_area_px(self, range_m: float) -> float:
        """Median silhouette area (pixels) of the database views moved to ``range_m`` (m)."""
        return self.context.expected_area_px(range_m)

    def undistorted_box(self, box: Box, margin_px: int = 4) -> Box:
        """The box of the undistorted image that holds a box of the raw image (pixels)."""
        return self.context.undistorted_box(box, margin_px)

    def undistort_crop(self, gray: NDArray, box: Box) -> tuple[NDArray, NDArray[np.bool_]]:
        """The undistorted image over ``box`` (undistorted pixels) and its data mask."""
        return self.context.undistort_crop(gray, box)

    def match(self, image: NDArray, range_prior_m: float | None = None
              ) -> tuple[object, list[ViewMatch], str]:
        """Stages 1 and 2 alone: ``(description, matches, reason)`` of an image.

        The measured silhouette's :class:`~poseinit.silhouette.database.ContourDescription`
        (None on failure) and its best (view, roll) matches, best first; ``reason`` says why
        there are none. For benchmarks and diagnostics (the shape-context comparison).
        """
        hint, why = parse_range_prior(range_prior_m, self.prior_tolerance)
        why = self.problem or why or check_image(image, self.camera)
        if why:
            return None, [], why
        self.context.frame_memo = {}
        try:
            st = silhouette_and_matches(self.context, image, None if hint is None else hint.range_m, {})
        finally:
            self.context.frame_memo = None
        return st.description, st.matches, st.reason

    # ------------------------------------------------------------------ the method
    def _estimate(self, image: NDArray, hint, debug: bool = False) -> PoseInitResult:
        self.context.frame_memo = {}
        try:
            # the shared quality keys of the result returned, not of the searches it beat
            return _with_shared_quality(self._estimate_frame(image, hint, debug))
        finally:
            self.context.frame_memo = None  # one frame's images: not kept between frames

    def _estimate_frame(self, image: NDArray, hint, debug: bool = False) -> PoseInitResult:
        """Estimate ``T_cam_model`` from one raw (distorted) grey or BGR image (checked by
        :meth:`poseinit.base.InitializerBase.estimate`, which calls this).

        Parameters
        ----------
        image : (H, W) grey or (H, W, 3) BGR image of the camera's size, any numeric dtype.
        hint : :class:`poseinit.base.RangeHint` (the coarse range, metres, within
            ``options.ranges.tolerance`` of the true one) or None (from the ROI size).
        debug : fill ``result.debug`` with the debug images.

        Returns
        -------
        PoseInitResult (``method="silhouette"``). ``success=False`` with a reason for an
        empty or black image, no target in view, a target cut by the image border, no
        view that matches, or a fit below the quality gates.
        """
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        range_prior_m = None if hint is None else float(hint.range_m)
        o = self.options
        dbg_imgs: dict[str, NDArray] = {}

        def failed(reason: str, quality: dict | None = None) -> PoseInitResult:
            r = PoseInitResult.failure(METHOD, reason, **(quality or {}))
            r.debug, r.timings_s = dbg_imgs, timings
            timings["total"] = time.perf_counter() - t_start
            return r

        gray = to_gray(image)
        roi = self._roi(gray, range_prior_m)
        prior_window = (RangeWindow.make(o.ranges, range_prior_m, None) if range_prior_m is not None
                        else None)
        # a prior is tried as the range (when it is right, the fit needs nothing else), and
        # the range is searched over the prior's window, as over the ROI's without one
        window_first = o.ranges.prior_modes == "window_first"
        modes: list[float | None] = (([None, range_prior_m] if window_first
                                      else [range_prior_m, None]) if range_prior_m else [None])
        result = None
        for k, fixed in enumerate(modes):
            # after a success, the second search confirms it in its region (RangeOptions)
            region = (int(result.quality.get("roi_rank", 0.0))
                      if result is not None and result.success and o.ranges.confirm_in_region
                      else None)
            r = self._regions(image, gray, roi, range_prior_m, fixed, timings, dbg_imgs,
                              debug and k == 0, failed, t_start, only_region=region)
            rng_fit = r.quality.get("range_fit_m", float("nan"))
            if r.success and prior_window is not None and not prior_window.contains(rng_fit):
                r = failed(f"the best pose is at {rng_fit:.2f} m, outside the range prior's "
                           f"window {prior_window.lo_m:.2f}-{prior_window.hi_m:.2f} m "
                           f"(tolerance {o.ranges.tolerance:.0%}): the prior is off by more, "
                           "or the fit is wrong", r.quality)
            r.quality["range_mode"] = float(k)
            if o.ranges.prior_modes != "both" and r.success:
                return r
            if k == 0 and r.success and fixed is not None and self._settled(r):
                return r  # the fit at the prior lies on the edges: nothing to confirm
            # both modes run: a prior that is off still lets the fit at its range pass the
            # gates at times (the panels' grid lines parallel the outline); the fit that
            # lies closer to the image edges wins
            if r.success and result is not None and result.success:
                return r if r.quality["chamfer_px"] < result.quality["chamfer_px"] else result
            if result is None or (r.success and not result.success):
                result = r
        return result

    def _settled(self, r: PoseInitResult) -> bool:
        """Whether a fixed-range success lies on the image edges so closely that the window
        search is not run (``RangeOptions.settled_chamfer_rel``). Its shared quality keys
        are computed here (they are the answer's if it is returned)."""
        lim = float(self.options.ranges.settled_chamfer_rel)
        if lim <= 0:
            return False
        return bool(_with_shared_quality(r).quality.get("q_chamfer_rel", math.inf) < lim)

    def _regions(self, image: NDArray, gray: NDArray, roi: RoiResult,
                 range_prior_m: float | None, fixed_range_m: float | None, timings: dict,
                 dbg_imgs: dict, debug: bool, failed, t_start: float,
                 only_region: int | None = None) -> PoseInitResult:
        """Stages 1 to 5 on the best ROI cluster, then on the next ones when it fails;
        ``only_region`` (an ROI candidate's rank): on that region alone (the confirmation
        of a first search's success, :meth:`_confirm`)."""
        o = self.options
        ctx = self.context
        if only_region is not None:
            return self._confirm(image, gray, roi, range_prior_m, fixed_range_m, only_region,
                                 timings, failed, t_start)
        first = self._attempt(image, gray, roi, range_prior_m, timings, dbg_imgs, debug,
                              failed, fixed_range_m=fixed_range_m)
        # a fit that fails may have looked at clutter: the next clusters of strong
        # gradients get their turn (the target's own cluster can rank below a dense patch
        # of clutter of about its size)
        tried = 1
        if not first.success and roi.ok and int(o.regions.max_candidates) > 1:
            # each stage's time summed over the regions tried
            rt: dict[str, float] = {}

            def add_times() -> None:
                for k, v in rt.items():
                    timings[k] = timings.get(k, 0.0) + v
                rt.clear()

            staged = []
            for i in range(1, min(len(roi.candidates), int(o.regions.max_candidates))):
                roi_i = self._candidate_roi(roi, i)
                if roi_i.touches_border:
                    continue
                st = silhouette_and_matches(self.context, image, range_prior_m, rt, roi=roi_i,
                                            gray=gray, fixed_range_m=fixed_range_m,
                                            with_matches=False)
                add_times()
                if st.reason or st.chamfer is None:
                    continue
                ev = st.quality.get("silhouette_edge_score", float("nan"))
                if not math.isfinite(ev):
                    ev = edge_evidence(ctx, st.description, st.chamfer, st.window,
                                             st.match_options or o.matching)[0]
                staged.append((ev, i, roi_i, st))
            # the regions whose silhouettes have the target's edges around them first;
            # the costly verification for the most promising ones only
            staged.sort(key=lambda x: (x[0], x[1]))
            for _, i, roi_i, st in staged[: max(1, int(o.regions.max_verified))]:
                tried += 1
                st = complete_matches(self.context, st, rt)
                r = self._attempt(image, gray, roi_i, range_prior_m, rt, {}, False,
                                  failed, stages=st, fixed_range_m=fixed_range_m)
                add_times()
                if r.success:
                    r.timings_s = timings
                    r.quality["roi_rank"] = float(i)
                    r.quality["regions_tried"] = float(tried)
                    if debug:
                        r.debug = {**dbg_imgs, **r.debug}
                    timings["total"] = time.perf_counter() - t_start
                    return r
        # no region gave a pose: the best region's outline may have merged with clutter
        # of fainter edges, which higher edge thresholds cut away (RegionOptions)
        if not first.success and roi.ok and o.regions.fallback_edge_levels:
            eo = replace(o.extraction, edge_levels=o.regions.fallback_edge_levels)
            rt2: dict[str, float] = {}
            st = silhouette_and_matches(self.context, image, range_prior_m, rt2, roi=roi,
                                        gray=gray, fixed_range_m=fixed_range_m, extraction=eo)
            r = (None if st.reason else
                 self._attempt(image, gray, roi, range_prior_m, rt2, {}, False, failed,
                               stages=st, fixed_range_m=fixed_range_m))
            for k, v in rt2.items():
                timings[k] = timings.get(k, 0.0) + v
            # the same region again: not counted among the regions tried
            if r is not None and r.success:
                r.timings_s = timings
                r.quality["regions_tried"] = float(tried)
                r.quality["fallback_extraction"] = 1.0
                if debug:
                    r.debug = {**dbg_imgs, **r.debug}
                timings["total"] = time.perf_counter() - t_start
                return r
        first.quality["regions_tried"] = float(tried)
        timings["total"] = time.perf_counter() - t_start
        return first

    def _candidate_roi(self, roi: RoiResult, i: int) -> RoiResult:
        """The region of interest of the ROI step's candidate cluster of rank ``i``."""
        return roi_of_candidate(roi, i, self.options.extraction.roi, self.camera.size,
                                focal_px=math.sqrt(self.pinhole.fx * self.pinhole.fy),
                                target_size_m=self.context.typical_extent_m)

    def _confirm(self, image: NDArray, gray: NDArray, roi: RoiResult,
                 range_prior_m: float | None, fixed_range_m: float | None, region: int,
                 timings: dict, failed, t_start: float) -> PoseInitResult:
        """The search of ``_regions`` on the ROI candidate of rank ``region`` alone (0: the
        ROI itself), its exhaustive round included: with a prior that is off, the first
        search's success can be a wrong pose at the prior's range, and the exhaustive round
        of the window search is what finds the right one (the tuning labs' figures in the
        README)."""
        roi_i = self._candidate_roi(roi, region) if region > 0 else roi
        r = self._attempt(image, gray, roi_i, range_prior_m, timings, {}, False, failed,
                          fixed_range_m=fixed_range_m)
        if r.success and region > 0:
            r.quality["roi_rank"] = float(region)
        r.quality["regions_tried"] = 1.0
        timings["total"] = time.perf_counter() - t_start
        return r

    def _attempt(self, image: NDArray, gray: NDArray, roi: RoiResult,
                 range_prior_m: float | None, timings: dict, dbg_imgs: dict, debug: bool,
                 failed, stages: RegionStages | None = None,
                 fixed_range_m: float | None = None) -> PoseInitResult:
        """Stages 1 to 5 on one region of interest (``stages``: 1 and 2 already done)."""
        o = self.options
        ctx = self.context
        db = self.database
        st = stages or silhouette_and_matches(self.context, image, range_prior_m, timings, roi=roi,
                                                    gray=gray, fixed_range_m=fixed_range_m)
        sil, crop, box, roi = st.silhouette, st.crop, st.box, st.roi
        if debug and roi is not None and roi.ok:
            dbg_imgs["roi"] = dbg.draw_roi(gray, roi.box, roi.candidates)
        if debug and crop is not None:
            dbg_imgs["silhouette"] = dbg.draw_silhouette(crop, (0, 0, box[2], box[3]),
                                                         sil.mask if sil else None, None)
        if st.reason:
            return failed(st.reason, st.quality)
        desc, matches, quality = st.description, st.matches, st.quality
        window = st.window
        area = float(desc.moments.area)

        # 3. resection of the best matches
        t0 = time.perf_counter()
        gen = np.random.default_rng(o.resection.seed)
        hyps = []
        for m in matches[: int(o.resection.n_hypotheses)]:
            h = resect(ctx, m, desc.samples, desc.moments.centroid, area, gen,
                                 window)
            hyps.append(h)
            if h.pnp_ok:
                # the match's own pose competes with its resection (wrong correspondences
                # can pull a resection off)
                T_sim = similarity_pose(db, m, desc.moments.centroid, self.pinhole,
                                        float(window.clamp(m.implied_range_m)))
                hyps.append(replace(h, T=T_sim, pnp_ok=False, inliers=0, inlier_ratio=0.0,
                                    rms_px=float("nan"),
                                    inlier_mask=np.zeros_like(h.inlier_mask)))
        timings["pose"] = time.perf_counter() - t0

        # 4. verification and refinement on the image edges
        t0 = time.perf_counter()
        ie = sil.image_edges
        meas = st.measured or MeasuredEdges(points=ie.points, normals=ie.normals,
                                            mask=sil.mask, box=sil.box, contour=sil.edges)
        if o.verify.enabled and len(ie) >= 20:
            dc = st.chamfer or DirectionalChamfer(meas, cap_px=o.verify.body_fit.cap_px + 2.0)
            hyps += edge_ranked(ctx, st.descriptions[: max(1, int(o.edge_ranking.n_silhouettes))], dc,
                                      window, st.match_options or o.matching, st.pairs)
            best = verify(ctx, hyps, meas, dc, window)
            if o.edge_ranking.n_exhaustive > 0 and not passes(ctx, best):
                # every view at every roll, placed where the best pose put the target,
                # then where other hypotheses put it, and at the best one's range +- a
                # step (EdgeRankOptions.exhaustive_refs): the first that passes is kept
                for T_ref in exhaustive_references(ctx, best, hyps):
                    alt = exhaustive(ctx, T_ref, dc, window)
                    if alt:
                        b2 = verify(ctx, alt, meas, dc, window)
                        hyps += alt
                        if passes(ctx, b2) or b2.explained > best.explained:
                            best = b2
                    if passes(ctx, best):
                        break
        else:
            best = hyps[0]
        T = best.T
        fit_reason = self._fit_reason(best, len(ie))
        if stages is not None and fit_reason:
            # a further region that fails is not reported (the first region's failure is):
            # its rendering and quality signals would be thrown away
            timings["refine"] = time.perf_counter() - t0
            return failed(fit_reason, quality)
        rc = render_contour(ctx.render_model, T, self.pinhole, db.options.closing_px)
        sc = score_pose(rc, meas, 5.0) if rc is not None else {}
        timings["refine"] = time.perf_counter() - t0
        m = best.match
        quality.update({
            "inliers": float(best.inliers), "inlier_ratio": best.inlier_ratio,
            "reprojection_rms_px": best.rms_px, "shape_distance": m.distance,
            "signature_score": m.signature_score, "view_index": float(m.view),
            "roll_deg": math.degrees(m.roll_rad), "implied_range_m": m.implied_range_m,
            "hypothesis_rank": float(next(i for i, h in enumerate(hyps) if h is best)), "resection_ok": float(best.pnp_ok),
            "chamfer_px": best.chamfer_px, "edge_support": best.support, "explained": best.explained,
            "appendage_support": best.appendage_support, "search_score": best.search_score,
            "iou": float(sc.get("iou", 0.0)), "contour_coverage": float(sc.get("coverage", 0.0)),
            "range_fit_m": float(np.linalg.norm(T[:3, 3])),
            "range_window_lo_m": window.lo_m, "range_window_hi_m": window.hi_m,
        })
        # computed once the frame's answer is chosen (see _estimate): with a prior two
        # searches run and one result is thrown away
        quality[_DEFERRED] = lambda: shared_quality(ctx, T, best, hyps, crop, box, sil, roi)
        if debug:
            self._debug_matches(dbg_imgs, crop, box, sil, desc, best, rc, T)
        reason = ("the best pose puts the model out of the image or behind the camera"
                  if rc is None else fit_reason)
        return PoseInitResult(method=METHOD, success=not reason,
                              T_cam_model=None if reason else T, reason=reason,
                              quality=quality, debug=dbg_imgs, timings_s=timings)

    def _fit_reason(self, best: Hypothesis, n_edges: int) -> str:
        """Why the verified hypothesis ``best`` (on a region with ``n_edges`` thin image
        edges) is no success, "" when it passes the quality gates."""
        o = self.options
        reason = ""
        if o.verify.enabled and n_edges < 20:
            reason = (f"too few image edges in the ROI ({n_edges}) to verify the pose: the "
                      "target is too small, too dim or blurred")
        elif o.verify.enabled and best.searched_only:
            reason = (f"no pose hypothesis comes near the image edges: the best one, after "
                      f"the local search, is {best.search_score:.2f} px from them on "
                      f"average (max {o.verify.max_search_px:.2f}); wrong region, clutter "
                      "merged with the target, or no target")
        elif o.verify.enabled and (best.chamfer_px > o.gates.max_chamfer_px
                                   or best.support < o.gates.min_support):
            reason = (f"the best pose fits the image edges poorly (chamfer "
                      f"{best.chamfer_px:.2f} px, max {o.gates.max_chamfer_px:.2f}; support "
                      f"{best.support:.2f}, min {o.gates.min_support:.2f}): wrong view, clutter "
                      "merged with the target, or no target")
        elif o.verify.enabled and best.appendage_support < o.gates.min_appendage_support:
            reason = (f"the antennas and markers find too few edges at the best pose "
                      f"(support {best.appendage_support:.2f}, min "
                      f"{o.gates.min_appendage_support:.2f}): the body fits, but which of its "
                      "symmetric poses it is stays uncertain")
        elif not o.verify.enabled and not best.pnp_ok:
            reason = "the resection of the best view's correspondences failed"
        return reason

    def _debug_matches(self, out: dict, crop: NDArray, box: Box, sil: Silhouette, desc,
                       best: Hypothesis, rc, T: NDArray) -> None:
        db = self.database
        m = best.match
        local = (0, 0, box[2], box[3])
        off = np.array(box[:2], dtype=float)
        out["silhouette"] = dbg.draw_silhouette(crop, local, sil.mask, sil.edges - off)
        vs = db.samples_uv[m.view][m.cols].astype(float)
        # view samples brought into the image by the similarity of the match
        vs = rotate_points((vs - db.centroid[m.view]) * m.scale, m.roll_rad, (0.0, 0.0))
        vs = vs + desc.moments.centroid
        inl = np.zeros(len(m.rows), dtype=bool)
        fin = np.isfinite(db.samples_xyz[m.view][m.cols]).all(axis=1)
        if best.pnp_ok:
            inl[np.nonzero(fin)[0][best.inlier_mask]] = True
        out["matches"] = dbg.draw_matches(crop, local, desc.samples[m.rows] - off, vs - off, inl)
        cam = replace(self.pinhole, cx=self.pinhole.cx - box[0], cy=self.pinhole.cy - box[1])
        out["model"] = dbg.draw_model(crop, local, cam, T, self.model.segments,
                                      rc.edges - off if rc is not None else None)
