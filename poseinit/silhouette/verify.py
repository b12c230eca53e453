"""Stage 4 of the silhouette initializer: verification and refinement of the hypotheses on
the image edges (:mod:`.wireframe`, :mod:`.symmetry`).

Every hypothesis is moved to the best nearby pose by directional chamfer matching of the
body's wireframe against the image edges (a search over small shifts and rotations), the
best few are aligned on the image edges by LM, the symmetric variant of the body that the
antennas and markers support best is chosen, the hypothesis that explains most of the
wireframe (:func:`~poseinit.silhouette.wireframe.wireframe_scores`: the mean chamfer would
reward hiding a face with faint edges) is aligned once more, and searches around it (one
of them scoring each pose by what it shows) keep what explains more. A verification whose
best hypothesis is still far from the image edges after the search
(``VerifyOptions.max_search_px``) stops before the alignments and fails.

Poses are ``T_cam_model`` (metres) in the undistorted camera's frame.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from poseinit.base import pose_quality
from poseinit.edges import NearestEdgeMap, sobel_gradients
from poseinit.roi import RoiResult
from poseinit.silhouette.context import Box, SilhouetteContext
from poseinit.silhouette.extract import Silhouette
from poseinit.silhouette.hypotheses import Hypothesis
from poseinit.silhouette.options import RangeWindow
from poseinit.silhouette.refine import MeasuredEdges
from poseinit.silhouette.symmetry import appendage_score, appendage_support
from poseinit.silhouette.wireframe import (
    DirectionalChamfer,
    explained_search,
    fit_wireframe,
    local_search,
    wireframe_scores,
)
from rigcore import geometry as g

__all__ = ["passes", "verify", "shared_quality"]


def passes(ctx: SilhouetteContext, h: Hypothesis) -> bool:
    """Whether a verified hypothesis passes the quality gates of a success
    (:class:`~poseinit.silhouette.options.GateOptions`)."""
    o = ctx.options.gates
    return bool(not h.searched_only and h.chamfer_px <= o.max_chamfer_px
                and h.support >= o.min_support
                and h.appendage_support >= o.min_appendage_support)


def verify(ctx: SilhouetteContext, hyps: list[Hypothesis], meas: MeasuredEdges,
           dc: DirectionalChamfer, window: RangeWindow) -> Hypothesis:
    """Search, align, choose the symmetric variant, align again: the best hypothesis
    (see the module docstring; the hypotheses' poses and scores are updated in place)."""
    o = ctx.options.verify
    wf = ctx.wireframe
    body = ~wf.antenna
    sw = ctx.search_wireframe
    for h in hyps:
        h.T, h.search_score = local_search(h.T, sw, ctx.pinhole, dc, use=~sw.antenna,
                                           step_deg=o.search_step_deg,
                                           shift_px=int(o.search_shift_px),
                                           range_steps=(o.search_range_steps
                                                        if window.hi_m > window.lo_m
                                                        else ()))
    ranked = sorted(hyps, key=lambda h: h.search_score)
    if ranked and ranked[0].search_score > o.max_search_px:
        # nothing lies near the image edges: the alignments (the costly part) are not
        # tried; the best searched pose is scored for the report and fails
        best = ranked[0]
        best.chamfer_px, best.support, best.explained = wireframe_scores(
            best.T, wf, ctx.pinhole, meas, o.final_fit.cap_px, o.final_fit.agreement)
        best.appendage_support = appendage_support(best.T, ctx.appendages, ctx.pinhole, meas)
        best.searched_only = True
        return best
    done: list[Hypothesis] = []
    for h in ranked:
        # adaptive effort: the first hypotheses always, more only while none fits well
        if len(done) >= int(o.n_refined) and (
                len(done) >= int(o.n_refined_max)
                or min(d.chamfer_px for d in done) <= o.good_chamfer_px):
            break
        fb = fit_wireframe(h.T, wf, ctx.pinhole, meas, o.body_fit, use=body)
        variants = [fb.T_cam_model @ g.make_transform(S) for S in ctx.symmetries]
        app = [appendage_score(Tv, ctx.appendages, ctx.pinhole, dc) for Tv in variants]
        k = int(np.argmin(app))
        h.T = variants[k]
        h.chamfer_px, h.support, h.explained = wireframe_scores(
            h.T, wf, ctx.pinhole, meas, o.final_fit.cap_px, o.final_fit.agreement)
        done.append(h)
    # the explained edge, not the mean chamfer, decides: a pose that hides a face with
    # faint edges has the lower mean (see wireframe_scores); the final alignment, the
    # costly one, is for the best alone (and the runner-up, when it is close)
    done.sort(key=lambda h: -h.explained)
    for h in done[: 1 + (len(done) > 1 and done[1].explained
                         >= done[0].explained - o.final_fit_margin)]:
        ff = fit_wireframe(h.T, wf, ctx.pinhole, meas, o.final_fit)
        h.T, h.chamfer_px, h.support = ff.T_cam_model, ff.chamfer_px, ff.support
        h.explained = ff.explained
    best = max(done[:2], key=lambda h: h.explained)
    # polish: the LM stops in the nearest minimum; a finer search around it (rotations
    # of a few degrees, shifts of a few pixels) with the whole wireframe finds deeper ones
    for step in o.polish_steps_deg:
        Ts, _ = local_search(best.T, sw, ctx.pinhole, dc, step_deg=step, shift_px=4,
                             shift_step_px=2)
        ff = fit_wireframe(Ts, wf, ctx.pinhole, meas, o.final_fit)
        if ff.explained > best.explained:
            best.T, best.chamfer_px, best.support = ff.T_cam_model, ff.chamfer_px, ff.support
            best.explained = ff.explained
    # a face that the fit turned out of view (its edges faint) comes back only through a
    # search that scores every pose by what it shows (see explained_search)
    for step in o.reveal_steps_deg:
        Ts, _ = explained_search(best.T, sw, ctx.pinhole, dc, step_deg=step)
        if np.allclose(Ts, best.T):
            continue
        ff = fit_wireframe(Ts, wf, ctx.pinhole, meas, o.final_fit)
        if ff.explained > best.explained:
            best.T, best.chamfer_px, best.support = ff.T_cam_model, ff.chamfer_px, ff.support
            best.explained = ff.explained
    best.appendage_support = appendage_support(best.T, ctx.appendages, ctx.pinhole, meas)
    return best


def shared_quality(ctx: SilhouetteContext, T: NDArray, best: Hypothesis,
                   hyps: list[Hypothesis], crop: NDArray, box: Box, sil: Silhouette,
                   roi: RoiResult | None) -> dict[str, float]:
    """The scene-independent quality keys (:func:`poseinit.base.pose_quality`) of the
    final pose: the wireframe samples visible at T against the ROI's thin image edges.
    The margin is the best pose's edge support minus the best support of a verified
    hypothesis more than 10 deg away from it (up to the body's symmetries)."""
    ie = sil.image_edges

    def edge_map() -> NearestEdgeMap:
        gx, gy = sobel_gradients(np.asarray(crop, np.float32),
                                 ctx.options.extraction.edge_sigma_px)
        em = np.zeros(crop.shape[:2], np.uint8)
        if len(ie):
            c = np.clip(np.rint(ie.points[:, 0] - box[0]).astype(np.intp), 0, crop.shape[1] - 1)
            r = np.clip(np.rint(ie.points[:, 1] - box[1]).astype(np.intp), 0, crop.shape[0] - 1)
            em[r, c] = 255
        return NearestEdgeMap.build(box, em, gx, gy)

    # the two searches of a prior end on the same region's edges: one map per frame
    nem = ctx.memo(("quality_edges", tuple(int(x) for x in box), id(ie)), edge_map)
    wf = ctx.wireframe
    others = [h.support for h in hyps if h is not best and h.support > 0
              and min(g.rotation_error_rad(h.T @ g.make_transform(S), T)
                      for S in ctx.symmetries) > math.radians(10.0)]
    margin = best.support - (max(others) if others else 0.0)
    return pose_quality(T, wf.points, wf.dirs, wf.visible(T).astype(float), ctx.pinhole,
                        nem, fit_rms_px=float("nan"), margin=margin,
                        range_roi_m=roi.range_m if roi is not None else None,
                        symmetries=ctx.symmetries,
                        visible=lambda Ta: wf.visible(Ta).astype(float))
