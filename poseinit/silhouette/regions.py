"""Stages 1 and 2 of the silhouette initializer: the region, its silhouette, and the
silhouette's matches in the view database (Chiodini et al., Sec. II-B, Sec. IV).

The weak-gradient-elimination ROI (:func:`poseinit.roi.weak_gradient_roi`) is found on the
grey image; the ROI is undistorted (the camera model's remap, only over the ROI: the rest
of the frame is never needed), and the silhouette extracted from it
(:mod:`poseinit.silhouette.extract`). The candidate silhouettes are ranked by how much
they look like a view (polar-signature correlation, area at the range) and then by how
well their best views, placed at their centroids, lie on the image edges (directional
chamfer): a blob of clutter can look like a view, it rarely has the target's edges around
it. The chosen one's contour is described like the database views and matched: range and
moment pre-selection, roll by signature correlation, shape-context matching
(:mod:`.matching`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from poseinit.edges import shift_grid
from poseinit.roi import RoiResult, to_gray, weak_gradient_roi
from poseinit.silhouette.context import Box, SilhouetteContext
from poseinit.silhouette.database import describe_contour
from poseinit.silhouette.extract import ExtractionOptions, Silhouette, extract_in_roi
from poseinit.silhouette.hypotheses import placed_templates, view_scales
from poseinit.silhouette.matching import MatchOptions, match_views
from poseinit.silhouette.options import RangeWindow
from poseinit.silhouette.refine import MeasuredEdges
from poseinit.silhouette.signature import roll_correlation
from poseinit.silhouette.wireframe import DirectionalChamfer

__all__ = ["RegionStages", "region_of_interest", "choose_silhouette", "edge_evidence",
           "silhouette_and_matches", "complete_matches"]


@dataclass
class RegionStages:
    """What stages 1 and 2 found in one region (``reason`` non-empty: why they stopped).

    Attributes
    ----------
    roi, box : the region of interest (raw pixels) and its undistorted box.
    crop : the undistorted image over ``box``.
    silhouette, description : the chosen silhouette and its contour's description.
    matches : its best (view, roll) matches, best first.
    quality : the stages' quality signals.
    descriptions : the candidate silhouettes' descriptions, the chosen one first.
    pairs : the chosen silhouette's roll hypotheses.
    match_options : the matching options used (the pre-selection widened to the window).
    chamfer, measured : the region's directional chamfer maps and measured edges.
    window : the range window searched.
    deferred : the shape-context matches are not computed yet (``matches`` is empty until
        :func:`complete_matches`); ``pairs`` is never empty then.
    """

    reason: str = ""
    roi: RoiResult | None = None
    box: Box | None = None
    crop: NDArray | None = None
    silhouette: Silhouette | None = None
    description: Any = None
    matches: list = field(default_factory=list)
    quality: dict = field(default_factory=dict)
    descriptions: list = field(default_factory=list)
    pairs: list = field(default_factory=list)
    match_options: MatchOptions | None = None
    chamfer: DirectionalChamfer | None = None
    measured: MeasuredEdges | None = None
    window: RangeWindow | None = None
    deferred: bool = False


def region_of_interest(ctx: SilhouetteContext, gray: NDArray,
                       range_prior_m: float | None) -> RoiResult:
    """The weak-gradient-elimination ROI of a grey image, its expected size from the range
    prior (m) when there is one."""
    f = math.sqrt(ctx.pinhole.fx * ctx.pinhole.fy)
    expected = (f * ctx.typical_extent_m / range_prior_m) if range_prior_m else None
    return weak_gradient_roi(gray, ctx.options.extraction.roi, expected_extent_px=expected,
                             focal_px=f, target_size_m=ctx.typical_extent_m)


def choose_silhouette(ctx: SilhouetteContext, sil: Silhouette,
                      expected_area: float | None) -> list[tuple[float, Silhouette, Any]]:
    """The candidate silhouettes ranked by how much they look like a view of the target
    (polar-signature correlation with the database at the best roll, and area
    plausibility): ``[(score, silhouette, description)]``, best first."""
    o = ctx.options.regions
    ranked = []
    for i in range(min(len(sil.candidates), int(o.max_silhouettes))):
        s_i = sil.select(i) if i else sil
        if len(s_i.contour) < 8:
            continue
        try:
            desc = describe_contour(s_i.contour, ctx.database.options)
        except ValueError:
            continue
        corr = roll_correlation(desc.signature, spectra=ctx.shell_spectra()).max()
        score = 1.0 - float(corr)
        if expected_area:
            score += o.area_weight * abs(math.log(desc.moments.area / expected_area))
        ranked.append((score, i, s_i, desc))
    if not ranked:
        return []
    ranked.sort(key=lambda r: (r[0], r[1]))
    return [(r[0], r[2], r[3]) for r in ranked]


def edge_evidence(ctx: SilhouetteContext, desc: Any, dc: DirectionalChamfer,
                  window: RangeWindow, mopts: MatchOptions) -> tuple[float, list]:
    """How well the best views of a candidate silhouette, at their rolls, lie on the
    image edges near it: the smallest mean capped directional chamfer (px) of the
    ``regions.choice_templates`` best (view, roll) pairs by signature, over shifts of
    ``+-edge_ranking.shift_px`` (lower is better), and the candidate's roll hypotheses."""
    er = ctx.options.edge_ranking
    pairs = ctx.roll_pairs(desc, mopts, window.centre_m, max(int(mopts.roll_peaks),
                                                             int(er.peaks)))
    top = pairs[: int(ctx.options.regions.choice_templates)]
    if not top:
        return float("inf"), pairs
    V = np.array([p[1] for p in top])
    R = np.array([p[2] for p in top])
    scale = view_scales(ctx, V, float(desc.moments.area), window)
    centre = np.repeat(np.asarray(desc.moments.centroid, dtype=float)[None], len(V), 0)
    pts, _, bins = placed_templates(ctx, V, R, centre, scale, dc, 6)
    grid = shift_grid(int(er.shift_px), 10)
    sc = dc.score_shifted(pts, None, grid, bins=bins).mean(axis=-1)
    return float(sc.min()), pairs


def silhouette_and_matches(ctx: SilhouetteContext, image: NDArray,
                           range_prior_m: float | None, timings: dict[str, float],
                           roi: RoiResult | None = None, gray: NDArray | None = None,
                           fixed_range_m: float | None = None,
                           with_matches: bool = True,
                           extraction: ExtractionOptions | None = None) -> RegionStages:
    """Stages 1 and 2: ROI (or the given one), undistorted crop, silhouette, its
    description, matches. ``range_prior_m`` is the prior (m) or None;
    ``fixed_range_m`` takes the range as known (the first search of a prior). Stage
    times (s) are added to ``timings``. ``with_matches`` False leaves the shape-context
    matching, the costly part of stage 2, to :func:`complete_matches` (``deferred``):
    of the further ROI regions only the most promising are verified."""
    o = ctx.options
    t0 = time.perf_counter()
    gray = to_gray(image) if gray is None else gray
    if roi is None:
        roi = region_of_interest(ctx, gray, range_prior_m)
    if not roi.ok:
        timings["extract"] = time.perf_counter() - t0
        return RegionStages(reason=f"no region of interest: {roi.reason}", roi=roi)
    box = ctx.undistorted_box(roi.box)
    window = (RangeWindow.fixed(fixed_range_m) if fixed_range_m is not None
              else RangeWindow.make(o.ranges, range_prior_m, roi.range_m))
    rng_ref = window.centre_m
    exp_area = ctx.expected_area_px(rng_ref)
    # the two searches of a prior (its range, its window) extract the same region with
    # the same expected area: the second takes the first's silhouettes (one frame's)
    memo = ctx.frame_memo if ctx.frame_memo is not None else {}
    eo = extraction or o.extraction
    key = (tuple(int(x) for x in box), float(exp_area), eo.edge_levels)
    hit = key in memo
    if not hit:
        crop, valid = ctx.undistort_crop(gray, box)
        sil = extract_in_roi(crop, box, ctx.camera.size, eo, valid=valid,
                             expected_area_px=exp_area, roi=roi)
        memo[key] = (crop, sil, choose_silhouette(ctx, sil, exp_area) if sil.ok else [])
    crop, sil, ranked = memo[key]
    ranked = list(ranked)
    # a frame's extraction time is that of the search that did it
    if not hit or "extract" not in timings:
        timings["extract"] = time.perf_counter() - t0
    if not sil.ok:
        return RegionStages(reason=sil.reason, roi=roi, box=box, crop=crop, silhouette=sil,
                            window=window)
    t0 = time.perf_counter()
    if not ranked:
        timings["match"] = time.perf_counter() - t0
        return RegionStages(reason="no candidate silhouette has a contour that can be "
                                   "described (too few points or degenerate): no target "
                                   "outline in the ROI",
                            roi=roi, box=box, crop=crop, silhouette=sil, window=window)
    mopts = o.matching
    # the view pre-selection is never tighter than the range window
    tol = o.ranges.roi_tolerance if range_prior_m is None else o.ranges.tolerance
    mopts = replace(mopts, range_tolerance=max(float(mopts.range_tolerance), float(tol)))
    ie = sil.image_edges
    me = MeasuredEdges(points=ie.points, normals=ie.normals, mask=sil.mask, box=sil.box,
                       contour=sil.edges)
    # the thin image edges do not depend on the silhouette's edge levels: the fallback
    # extraction (RegionOptions.fallback_edge_levels) reuses the region's chamfer maps
    edge_key = ("chamfer", key[0], eo.edge_sigma_px, eo.edge_noise_k, eo.min_edge_gradient,
                eo.image_edge_level)
    dc = (ctx.memo(edge_key,
                   lambda: DirectionalChamfer(me, cap_px=o.verify.body_fit.cap_px + 2.0))
          if len(ie) >= 20 else None)
    # the candidate whose best views lie best on the image edges is the target: a
    # clutter blob can look like a view, it rarely has the target's edges around it
    # (one roll search per candidate also serves the matching and the edge ranking)
    edge_scores: list[float] = []
    pairs = None
    if dc is not None and len(ranked) > 1 and o.regions.choice_templates > 0:
        ev = [edge_evidence(ctx, r[2], dc, window, mopts) for r in ranked]
        edge_scores = [e[0] for e in ev]
        k = int(np.argmin(edge_scores))
        ranked = [ranked[k]] + ranked[:k] + ranked[k + 1:]
        pairs = ev[k][1]
    cand_score, sil, desc = ranked[0]
    # the image edges are the ROI's, whichever candidate: only the silhouette changes
    me.mask, me.contour = sil.mask, sil.edges
    descs = [r[2] for r in ranked]
    peaks = max(int(mopts.roll_peaks), int(o.edge_ranking.peaks))
    if pairs is None:
        pairs = ctx.roll_pairs(desc, mopts, rng_ref, peaks)
    # match_views gives one match per pair: with none, there is nothing to defer
    deferred = not with_matches and bool(pairs)
    matches = [] if deferred else _matches(ctx, desc, mopts, rng_ref, pairs, peaks)
    timings["match"] = time.perf_counter() - t0
    quality: dict[str, float] = {"silhouette_area_px": float(desc.moments.area),
                                 "range_roi_m": float(roi.range_m or float("nan")),
                                 "candidates": float(len(matches)),
                                 "silhouette_score": cand_score,
                                 "silhouette_edge_score": (min(edge_scores) if edge_scores
                                                           else float("nan"))}
    reason = "" if matches or deferred else ("no database view is compatible with the "
                                             "silhouette's size and range")
    return RegionStages(reason=reason, roi=roi, box=box, crop=crop, silhouette=sil,
                        description=desc, matches=matches, quality=quality,
                        descriptions=descs, pairs=pairs, match_options=mopts, chamfer=dc,
                        measured=me, window=window, deferred=deferred)


def complete_matches(ctx: SilhouetteContext, st: RegionStages,
                     timings: dict[str, float]) -> RegionStages:
    """``st`` with its deferred shape-context matches (:func:`silhouette_and_matches`
    with ``with_matches=False``) computed; ``st`` itself when nothing is deferred. The
    matching time (s) is added to ``timings["match"]``."""
    if not st.deferred:
        return st
    t0 = time.perf_counter()
    o = ctx.options
    peaks = max(int(st.match_options.roll_peaks), int(o.edge_ranking.peaks))
    matches = _matches(ctx, st.description, st.match_options, st.window.centre_m, st.pairs,
                       peaks)
    timings["match"] = timings.get("match", 0.0) + time.perf_counter() - t0
    return replace(st, matches=matches, quality={**st.quality,
                                                  "candidates": float(len(matches))},
                   deferred=False)


def _matches(ctx: SilhouetteContext, desc: Any, mopts: MatchOptions, rng_ref: float,
             pairs: list, peaks: int) -> list:
    """The shape-context matches of a candidate's roll hypotheses ``pairs``, memoised with
    them when they are the candidate's own at ``rng_ref`` (they are whenever the window's
    centre is it): the matches depend on the pairs alone."""
    if pairs is ctx.roll_pairs(desc, mopts, rng_ref, peaks):
        return ctx.memo(("matches", id(desc), float(rng_ref), float(mopts.range_tolerance),
                         peaks),
                        lambda: match_views(desc, ctx.database, mopts, rng_ref, pairs=pairs))
    return match_views(desc, ctx.database, mopts, rng_ref, pairs=pairs)
