"""Options of the silhouette-matching initializer, one record per stage, and the range
window a region is searched over (Chiodini et al., Sec. II-B and Sec. IV).

:class:`SilhouetteOptions` nests one record per stage of
:class:`~poseinit.silhouette.initializer.SilhouetteInitializer` (as
:class:`poseinit.svd.initializer.SvdOptions` does): the ranges searched, the choice of the
region and silhouette, the resection, the edge ranking, the verification and the quality
gates, beside the extraction's and the matching's own records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from poseinit.base import RANGE_LIMITS_M
from poseinit.silhouette.extract import ExtractionOptions
from poseinit.silhouette.matching import MatchOptions
from poseinit.silhouette.wireframe import WireframeOptions
from rigcore.config import check_limits, limits
from rigcore.pnp import RansacOptions

__all__ = ["RangeOptions", "RegionOptions", "ResectionOptions", "EdgeRankOptions",
           "VerifyOptions", "GateOptions", "SilhouetteOptions", "RangeWindow"]

PRIOR_MODES = ("both", "window_first", "fixed_first")


@dataclass(frozen=True)
class RangeOptions:
    """The ranges searched, with a range prior or from the ROI size.

    Attributes
    ----------
    tolerance : relative tolerance of a range prior: the prior is a hint, off by at most
        this fraction of the true range, so the range is searched in
        ``[prior / (1 + tol), prior / (1 - tol)]`` (no gate or candidate filter is
        tighter), and a pose outside that window is not a success.
    roi_spread : without a prior, the range window is the ROI-size estimate times and
        divided by this factor (the ROI box holds antennas, shadows and padding), within
        ``limits_m``.
    limits_m : the ranges the initializer searches at all (the rig's 1-4 m and a margin),
        metres.
    roi_tolerance : range tolerance of the view pre-selection when the range comes from the
        ROI size rather than from a prior (it is coarser).
    step, search_span : the edge ranking places each (view, roll) at the range its
        silhouette area implies, at the window's centre, and at the window's ranges in
        geometric steps of ``1 + step`` within ``1 +- search_span`` of the implied one;
        the best range of each goes on.
    prior_modes : with a range prior, the two searches run: the prior taken as the range,
        and the range searched over the prior's window. ``"both"`` runs both and keeps the
        success closer to the image edges; ``"fixed_first"`` stops after the first when it
        succeeds, ``"window_first"`` runs the window first and the fixed range only when
        it fails: each about twice as fast with a prior. Measured on the tuning labs
        (seeds 0-4, every 16th frame): with the exact prior (seed 0) both 92.6 % (2 wrong
        poses of 27), fixed_first 88.9 % (3), window_first 85.2 % (4); with priors 20 %
        off (six labs) both 38.9 % (10 wrong of 162), fixed_first 35.8 % (15),
        window_first 39.5 % (9). Neither shortcut is as good on both, so the default runs
        both.
    confirm_in_region : with ``"both"``, when the first search succeeds the second looks
        again only at the ROI cluster where the first found the target (its exhaustive
        round included), not at every cluster from the best one on: it can only replace
        that pose with a success closer to the image edges, and trying the other clusters
        was the costly part of a second search that fails. Measured on the tuning labs
        (seeds 0-4, every 16th frame, 270 frames): the same 147 poses within 30 cm and 6 beyond, each
        the same pose; dropping the exhaustive round too lost 3 right poses to wrong ones
        (labs 5 and 9, priors 20 % long).
    settled_chamfer_rel : with ``"both"``, a first search's success whose wireframe lies
        on the image edges within this fraction of the target's image size on average
        (its ``q_chamfer_rel``, :func:`poseinit.base.pose_quality`) is the answer: the
        window search does not run. A prior that is too long leaves, at times, a wrong
        pose at its range (the model too small for the target's outline, fitted to the
        panels' lines), and that lies farther from the edges. Chosen on the tuning labs
        (seeds 0-4, every 8th frame; labs 5 and 9 with their priors, 20 % long; labs 1,
        3, 5, 7 and 10 with the exact range, labs 1, 4, 6 and 7 with it 20 % long as
        the prior): none of the 71 wrong first-search poses with a long prior lay below
        0.0027; 5 of the 13 wrong ones with an exact prior lay below 0.0025, and the
        window search left them wrong too; 40 of the 143 right ones lay below 0.0025 (15
        of 44 on seed 0). A prior 20 % short gave no first-search success on labs 3, 7
        and 8 (every 16th frame). 0.0035 was tried (f2a3d4c) and reverted: on the tuning
        labs (all ten, each with the exact, a 20 % long and a 20 % short prior, every 16th
        frame) it changed no frame's outcome, but the held-out report (seeds 100-109,
        every 16th frame) showed that a right pose settled at a long prior's range keeps
        that range's error, which the window search removes: mean E_T of the successes in
        cell 6 (1.2 m, +20 %) 0.71 -> 2.72 cm and in cell 3 (1.63 m, +20 %) 3.00 -> 5.87
        cm, every frame's outcome the same. 0 turns it off.
    """

    tolerance: float = field(default=0.25, metadata=limits(gt=0, lt=1))
    roi_spread: float = field(default=1.6, metadata=limits(ge=1))
    limits_m: tuple[float, float] = RANGE_LIMITS_M
    roi_tolerance: float = 0.6
    step: float = 0.05
    search_span: float = 0.2
    prior_modes: str = "both"
    confirm_in_region: bool = True
    settled_chamfer_rel: float = field(default=0.0025, metadata=limits(ge=0, lt=1))

    def __post_init__(self) -> None:
        check_limits(self)
        if self.prior_modes not in PRIOR_MODES:
            raise ValueError(f"prior_modes must be 'both', 'window_first' or 'fixed_first', "
                             f"got {self.prior_modes!r}")
        lo, hi = self.limits_m
        if not (0 < lo < hi):
            raise ValueError(f"limits_m must be 0 < lo < hi, got {self.limits_m}")


@dataclass(frozen=True)
class RegionOptions:
    """The choice of the region of interest and of the silhouette in it.

    Attributes
    ----------
    max_silhouettes : candidate silhouettes compared with the database.
    choice_templates : the candidate silhouettes are told apart by how well their best
        (view, roll) pairs by signature, this many, lie on the image edges around them
        (0: by the signature and the area alone).
    area_weight : weight of the area's log-ratio to the expected area in that choice.
    max_candidates, max_verified : when the best cluster of strong gradients found by the
        ROI step gives no pose that passes the quality gates (or no silhouette), the next
        clusters, up to ``max_candidates`` in all, get their silhouettes, and the
        ``max_verified`` whose silhouettes have the target's edges around them best are
        verified in turn (``max_candidates`` 1: the best cluster only); the first
        cluster's reason is reported when none succeeds.
    fallback_edge_levels : when no region gives a pose that passes the gates, the best
        cluster's silhouette is extracted again with these edge thresholds (fractions of
        the ROI's 99th-percentile gradient, :attr:`ExtractionOptions.edge_levels`) and
        verified once more (empty: no fallback). A high threshold separates a silhouette
        merged with clutter of fainter edges (a shelf behind the target), but offered
        among the regular levels it is chosen wrongly where the low ones were right: on
        the tuning labs (seeds 0-4, every 16th frame, 270 frames; ``bench/generalization.py
        --tuning-only --methods silhouette --train-step 16``) the regular levels (0.15,
        0.3, 0.5) gave 152 right / 34 wrong against 147 / 24 with (0.15, 0.3), losing
        frames in five labs; as a fallback, (0.5,) gave 161 / 29, (0.5, 0.7) 165 / 30 and
        (0.4, 0.55, 0.7) 167 / 31, no lab losing a frame (lab 7, 1.2 m in front of
        shelves: 3 -> 10), for about 40 % more CPU time over the labs (the failed frames
        pay it); two edge ranking silhouettes instead (``EdgeRankOptions.n_silhouettes``
        2) gave 148 / 27.
    """

    max_silhouettes: int = field(default=4, metadata=limits(ge=1))
    choice_templates: int = field(default=48, metadata=limits(ge=0))
    area_weight: float = 0.1
    max_candidates: int = field(default=6, metadata=limits(ge=1))
    max_verified: int = field(default=2, metadata=limits(ge=1))
    fallback_edge_levels: tuple[float, ...] = (0.5, 0.7)

    def __post_init__(self) -> None:
        check_limits(self)
        levels = tuple(float(x) for x in np.atleast_1d(self.fallback_edge_levels))
        if any(not (0.0 < x < 1.0) for x in levels):
            raise ValueError("fallback_edge_levels must be fractions in (0, 1), got "
                             f"{self.fallback_edge_levels}")
        object.__setattr__(self, "fallback_edge_levels", levels)


@dataclass(frozen=True)
class ResectionOptions:
    """The resection of the best matches (Chiodini et al., Sec. III, eq. (1)).

    Attributes
    ----------
    n_hypotheses : shape-context matches turned into pose hypotheses (resected and
        searched).
    ransac : P3P-RANSAC + LM options; the inlier threshold is set per image from
        ``threshold_fraction`` unless ``fixed_threshold``.
    threshold_fraction : inlier threshold as a fraction of the silhouette's linear size
        (sqrt of its area): the correspondences of a view up to 5 deg away are a few
        pixels off.
    fixed_threshold : use ``ransac.max_reproj_error_px`` as given.
    range_tolerance : a resection whose range differs from its match's similarity pose by
        more than this fraction is rejected (the similarity pose is used).
    seed : seed of the RANSAC sampling (results are reproducible).
    """

    n_hypotheses: int = field(default=2, metadata=limits(ge=1))
    ransac: RansacOptions = field(default_factory=lambda: RansacOptions(
        max_reproj_error_px=8.0, min_inliers=8, max_iterations=100, lo_iterations=2))
    threshold_fraction: float = field(default=0.05, metadata=limits(gt=0, lt=1))
    fixed_threshold: bool = False
    range_tolerance: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        check_limits(self)


@dataclass(frozen=True)
class EdgeRankOptions:
    """Hypotheses from the image edges rather than from the silhouette's shape.

    Attributes
    ----------
    n_hypotheses : more hypotheses from the edge ranking: every pre-selected view at its
        ``peaks`` best rolls, placed at the range (prior) and scored by the directional
        chamfer of its contour against the image edges over shifts of ``+-shift_px``; the
        best go on (a silhouette merged with clutter misleads the shape context, the image
        edges still hold the target's outline).
    n_silhouettes : candidate silhouettes (best first) whose views, rolls and centroids
        feed the edge ranking (one that is clutter misplaces them all; on the simulated
        sweep more than one finds a few more targets but lets in more false positives).
    peaks, shift_px : see ``n_hypotheses``.
    n_exhaustive, exhaustive_roll_deg : when the best pose fails the quality gates, every
        view of the range shell at every roll (this step) is placed with the model origin
        where that pose put it and ranked by the directional chamfer of its contour; this
        many of the best are verified in turn (0: no second round). A silhouette merged
        with clutter misleads the roll and view search, the image edges around the located
        target do not.
    exhaustive_refs, exhaustive_range_steps : where the exhaustive round places the
        views, in turn until a verified pose passes the gates: where the best pose put
        the model origin; then where up to ``exhaustive_refs - 1`` other verified
        hypotheses put it (the nearest to the image edges after their local search first,
        each more than 3 % of its range from those taken); then at the best pose's range
        times ``1 + step`` for each step. A silhouette merged with clutter, or missing a
        dark face, puts the best pose's origin or range off by more than the exhaustive
        round's shifts (+-6 px) and the verification's range steps correct: placed at the
        true model origin with no rotation known, the round finds 8 of the 13 misses of
        tuning lab 7 (seed 1, every 32nd frame, most with a merged silhouette), placed 5 %
        farther and 1 cm aside 5 (``bench/diagnose.py --tuning --cells 7 --step 32
        --methods silhouette --placement``, at this code). Chosen on the tuning labs
        (seeds 0-4, every 16th frame, 270 frames; ``bench/generalization.py --tuning-only
        --methods silhouette --train-step 16``): one reference (before) 132 right / 21
        wrong, four 144 / 24, four and the steps +-7 % 147 / 24 (CPU 168 -> 272 s), six
        and the steps 151 / 25 (295 s); ranking all placements' views together and
        verifying the best ten once found none more (131 / 19), and verifying only the
        references whose best view lies best on the edges found fewer (139 / 23 for
        three of eight).
    """

    n_hypotheses: int = field(default=14, metadata=limits(ge=0))
    n_silhouettes: int = field(default=1, metadata=limits(ge=0))
    peaks: int = 4
    shift_px: int = field(default=20, metadata=limits(ge=0, unit='px'))
    n_exhaustive: int = field(default=10, metadata=limits(ge=0))
    exhaustive_roll_deg: float = field(default=10.0, metadata=limits(gt=0, unit='deg'))
    exhaustive_refs: int = field(default=4, metadata=limits(ge=1))
    exhaustive_range_steps: tuple[float, ...] = (-0.07, 0.07)

    def __post_init__(self) -> None:
        check_limits(self)
        steps = tuple(float(x) for x in np.atleast_1d(self.exhaustive_range_steps))
        if any(not (-1.0 < x < 1.0) or x == 0.0 for x in steps):
            raise ValueError("exhaustive_range_steps must be relative range changes in "
                             f"(-1, 1) other than 0, got {self.exhaustive_range_steps}")
        object.__setattr__(self, "exhaustive_range_steps", steps)


@dataclass(frozen=True)
class VerifyOptions:
    """Verification and refinement of the hypotheses on the image edges.

    Attributes
    ----------
    enabled : run the verification; without it the best match's resection is the answer.
    n_refined : hypotheses aligned by LM after the search (the best-scoring ones), at least.
    n_refined_max, good_chamfer_px : more are aligned, up to ``n_refined_max``, while none
        reaches an oriented chamfer distance of ``good_chamfer_px`` (effort where needed).
    search_step_deg, search_shift_px : the local search's rotation step and shift range.
    search_range_steps : the local search's relative range changes when the range is
        searched (the edge ranking's range grid is a few per cent apart; the alignment's
        gates need the range closer); none when a prior is tried as the range.
    body_fit, final_fit : wireframe alignments before and after the symmetric variant is
        chosen (:class:`poseinit.silhouette.wireframe.WireframeOptions`).
    final_fit_margin : after the body alignment and the choice of the symmetric variant,
        the hypothesis that explains most of the wireframe gets the final alignment, and
        the runner-up too when it explains at most this much less (in samples, see
        :func:`~poseinit.silhouette.wireframe.wireframe_scores`).
    polish_steps_deg : rotation steps of the final searches around the best pose (each
        followed by an alignment, kept when the fit improves).
    reveal_steps_deg : rotation steps of the searches that score every pose by the
        wireframe it shows (:func:`~poseinit.silhouette.wireframe.explained_search`), each
        followed by an alignment, kept when the explained edge grows: they bring back a
        face with faint edges that the fit turned out of view.
    max_search_px : a verification whose best hypothesis, after the local search, still
        lies farther than this from the image edges (its mean capped directional chamfer
        distance, px) stops there: that verification fails without the alignments (the
        exhaustive second round, when enabled, still runs after it). A measured choice,
        not a bound: on the tuning labs (seeds 0-4) every verification that passed had a
        best search score of at most 1.52 px (1.74 px before an exhaustive round rescued
        it), the median failing one 2.5 px, and the alignments of the failures were half
        of all the CPU time.
    """

    enabled: bool = True
    n_refined: int = field(default=2, metadata=limits(ge=1))
    n_refined_max: int = 4
    good_chamfer_px: float = 1.0
    search_step_deg: float = 5.0
    search_shift_px: int = 12
    search_range_steps: tuple[float, ...] = (-0.06, -0.03, 0.03, 0.06)
    body_fit: WireframeOptions = field(default_factory=lambda: WireframeOptions(
        gates_px=(6.0, 4.0, 2.5), iterations_per_gate=1))
    final_fit: WireframeOptions = field(default_factory=lambda: WireframeOptions(
        gates_px=(3.0, 2.0, 1.5), iterations_per_gate=2))
    final_fit_margin: float = 40.0
    polish_steps_deg: tuple[float, ...] = (2.0,)
    reveal_steps_deg: tuple[float, ...] = (6.0,)
    max_search_px: float = field(default=2.0, metadata=limits(gt=0))

    def __post_init__(self) -> None:
        check_limits(self)
        if int(self.n_refined_max) < int(self.n_refined):
            raise ValueError("n_refined_max must be >= n_refined")


@dataclass(frozen=True)
class GateOptions:
    """The quality gates of a success.

    Attributes
    ----------
    max_chamfer_px : largest oriented chamfer distance of the wireframe for a success.
    min_support : smallest fraction of the wireframe within 1.5 px of an image edge.
    min_appendage_support : smallest fraction of the antenna and marker test points with an
        image edge (a body fitted in the wrong one of its symmetric poses puts them where
        the image has none).
    """

    max_chamfer_px: float = field(default=1.45, metadata=limits(gt=0, unit='px'))
    min_support: float = field(default=0.6, metadata=limits(ge=0, le=1))
    min_appendage_support: float = 0.6

    def __post_init__(self) -> None:
        check_limits(self)


@dataclass(frozen=True)
class SilhouetteOptions:
    """All options of :class:`~poseinit.silhouette.initializer.SilhouetteInitializer`, one
    record per stage.

    Attributes
    ----------
    extraction : silhouette extraction (ROI, edges, morphology).
    matching : view matching (pre-selection, roll search, shape context).
    ranges, regions, resection, edge_ranking, verify, gates : the stages' options
        (:class:`RangeOptions`, :class:`RegionOptions`, :class:`ResectionOptions`,
        :class:`EdgeRankOptions`, :class:`VerifyOptions`, :class:`GateOptions`).
    """

    extraction: ExtractionOptions = field(default_factory=ExtractionOptions)
    matching: MatchOptions = field(default_factory=MatchOptions)
    ranges: RangeOptions = field(default_factory=RangeOptions)
    regions: RegionOptions = field(default_factory=RegionOptions)
    resection: ResectionOptions = field(default_factory=ResectionOptions)
    edge_ranking: EdgeRankOptions = field(default_factory=EdgeRankOptions)
    verify: VerifyOptions = field(default_factory=VerifyOptions)
    gates: GateOptions = field(default_factory=GateOptions)


@dataclass(frozen=True)
class RangeWindow:
    """The ranges (metres) a region is searched over: from a prior and its tolerance, or
    from the ROI size (Chiodini et al., Sec. IV) when there is none.

    Attributes
    ----------
    lo_m, hi_m : the window, metres.
    centre_m : the best single guess (the prior, or the ROI estimate), metres.
    from_prior : whether a prior set it (only then is the window a success gate).
    """

    lo_m: float
    hi_m: float
    centre_m: float
    from_prior: bool

    @classmethod
    def fixed(cls, range_m: float) -> RangeWindow:
        """One range (an attempt that takes the range as known)."""
        return cls(float(range_m), float(range_m), float(range_m), False)

    @classmethod
    def make(cls, options: RangeOptions, range_prior_m: float | None,
             roi_range_m: float | None) -> RangeWindow:
        """The window of a prior (``options.tolerance``), else of the ROI's range estimate
        (``options.roi_spread``), else ``options.limits_m``."""
        lim_lo, lim_hi = (float(x) for x in options.limits_m)
        if range_prior_m is not None:
            # the prior is off by at most ``tol`` of the true range r: p = r (1 + e),
            # |e| <= tol, so r lies in [p / (1 + tol), p / (1 - tol)]
            p, t = float(range_prior_m), float(options.tolerance)
            return cls(p / (1 + t), p / (1 - t), p, True)
        if roi_range_m is not None and math.isfinite(roi_range_m) and roi_range_m > 0:
            c = min(max(float(roi_range_m), lim_lo), lim_hi)
            k = float(options.roi_spread)
            return cls(max(lim_lo, c / k), min(lim_hi, c * k), c, False)
        return cls(lim_lo, lim_hi, math.sqrt(lim_lo * lim_hi), False)

    def clamp(self, range_m: NDArray | float) -> NDArray:
        """Ranges brought into the window (metres)."""
        return np.clip(np.asarray(range_m, dtype=float), self.lo_m, self.hi_m)

    def grid(self, step: float) -> NDArray[np.float64]:
        """Ranges from ``lo_m`` to ``hi_m`` in geometric steps of ``1 + step`` (metres)."""
        n = max(1, int(math.ceil(math.log(self.hi_m / self.lo_m) / math.log1p(step))))
        return self.lo_m * (self.hi_m / self.lo_m) ** (np.arange(n + 1) / n)

    def contains(self, range_m: float) -> bool:
        """Whether ``range_m`` (metres) lies in the window."""
        return bool(self.lo_m <= range_m <= self.hi_m)
