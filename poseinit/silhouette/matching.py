"""Matching a measured silhouette against the view database.

Three stages, from cheap and loose to costly and sharp (Chiodini et al., Sec. II-B: "the
correspondence between the current silhouette and the database is retrieved with a greedy
search based on silhouette similarity ... computing the shape context"):

1. **Range and moments.** Of the views that look from the same direction at different
   ranges, only the one whose range is nearest the range estimate is kept (the prior, or
   the range the view implies from the ratio of the silhouette areas); views whose implied
   range disagrees with a given prior by more than ``range_tolerance`` are dropped. The
   rest are ranked by the distance between rotation-invariant moment features (Hu's first
   invariant, elongation, compactness), normalised by their spread over the database, and
   the ``n_moment_candidates`` nearest go on.
2. **Roll.** The polar signatures of the candidates are correlated with the measured one at
   every in-plane rotation (:mod:`poseinit.silhouette.signature`): each view gets its best
   roll hypotheses, and the ``n_sc_candidates`` best (view, roll) pairs go on.
3. **Shape context.** The measured samples, rotated back by the roll hypothesis, are
   described by shape contexts and compared with the view's by their chi-square costs;
   pairs are ranked by the shape-context distance (the symmetric nearest-neighbour cost,
   :func:`~poseinit.silhouette.shape_context.nearest_neighbour_distance`), and the
   optimal assignment of the costs gives each pair's sample correspondences.

Each :class:`ViewMatch` carries its assignment: measured sample ``rows[k]`` corresponds to
view sample ``cols[k]``, whose 3D model point is known: the 2D-3D correspondences of the
resection.

References
----------
Chiodini et al., Sec. II-B; Belongie, Malik and Puzicha 2002, Sec. 3 (shape contexts and
bipartite matching); Hu 1962 (moment invariants).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from poseinit.silhouette.database import ContourDescription, ViewDatabase
from poseinit.silhouette.shape_context import (
    chi2_cost,
    match_shape_contexts,
    rotate_points,
    shape_context,
)
from poseinit.silhouette.signature import best_rolls, roll_correlation
from rigcore.config import check_limits, limits

__all__ = ["MatchOptions", "ViewMatch", "select_candidates", "roll_hypotheses", "match_views"]


@dataclass(frozen=True)
class MatchOptions:
    """Options of :func:`match_views`.

    Attributes
    ----------
    range_tolerance : relative disagreement between a view's implied range and the range
        prior above which the view is dropped (only when a prior is given).
    n_moment_candidates : views kept by the moment pre-selection. The default keeps every
        direction of the default grid (396): a silhouette merged with clutter has moments
        far from its view's, and a tighter cut lost the true view on the simulated sweep
        (69 % success with 120, 76 % with all); the moments still order the views, and cut
        on denser grids.
    roll_peaks : roll hypotheses per view (a nearly symmetric silhouette has two).
    n_sc_candidates : (view, roll) pairs matched by shape context.
    """

    # ranges declared with the fields, checked by rigcore.config.check_limits
    range_tolerance: float = field(default=0.3, metadata=limits(gt=0))
    n_moment_candidates: int = field(default=400, metadata=limits(ge=1))
    roll_peaks: int = field(default=2, metadata=limits(ge=1))
    n_sc_candidates: int = field(default=10, metadata=limits(ge=1))

    def __post_init__(self) -> None:
        check_limits(self)


@dataclass(frozen=True)
class ViewMatch:
    """One (view, roll) hypothesis and its shape-context assignment.

    Attributes
    ----------
    view : index into the database.
    roll_rad : in-plane rotation taking the view's silhouette to the measured one (from
        +u towards +v), radians.
    scale : ratio of the measured silhouette's linear size to the view's (sqrt of areas).
    implied_range_m : the view's range divided by ``scale``.
    signature_score : polar-signature correlation at ``roll_rad`` (1 is identical).
    distance : shape-context distance (symmetric nearest-neighbour chi-square cost), in
        [0, 1].
    rows, cols : assigned measured-sample and view-sample indices.
    costs : chi-square cost of each assigned pair.
    """

    view: int
    roll_rad: float
    scale: float
    implied_range_m: float
    signature_score: float
    distance: float
    rows: NDArray[np.intp]
    cols: NDArray[np.intp]
    costs: NDArray[np.float32]


def select_candidates(measured: ContourDescription, db: ViewDatabase,
                      options: MatchOptions | None = None,
                      range_prior_m: float | None = None) -> NDArray[np.intp]:
    """Stage 1: the views that survive the range and moment pre-selection (indices)."""
    o = options or MatchOptions()
    A = float(measured.moments.area)
    rho = db.params[:, 0]
    implied = rho * np.sqrt(db.area / A)
    ref = implied if range_prior_m is None else np.full(len(db), float(range_prior_m))
    # one range shell per direction: the view whose range is nearest the reference
    direction = np.round(db.params[:, 1:] * 1e6).astype(np.int64)
    _, dir_id = np.unique(direction, axis=0, return_inverse=True)
    dir_id = dir_id.reshape(-1)
    gap = np.abs(rho - ref)
    order = np.lexsort((gap, dir_id))
    first = np.ones(len(order), dtype=bool)
    first[1:] = dir_id[order[1:]] != dir_id[order[:-1]]
    keep = np.zeros(len(db), dtype=bool)
    keep[order[first]] = True
    if range_prior_m is not None:
        ok = np.abs(implied - range_prior_m) <= o.range_tolerance * range_prior_m
        if (keep & ok).any():
            keep &= ok
    idx = np.nonzero(keep)[0]
    F = db.features()
    spread = F.std(axis=0)
    spread = np.where(spread > 1e-12, spread, 1.0)
    d = np.linalg.norm((F[idx] - measured.moments.features()) / spread, axis=1)
    n = min(int(o.n_moment_candidates), len(idx))
    return idx[np.argsort(d, kind="stable")[:n]]


def roll_hypotheses(measured: ContourDescription, db: ViewDatabase,
                    options: MatchOptions | None = None, range_prior_m: float | None = None,
                    peaks: int | None = None) -> list[tuple[float, int, float]]:
    """Stages 1 and 2: ``(signature score, view, roll_rad)`` of every pre-selected view at
    its best ``peaks`` rolls (``options.roll_peaks`` by default), best score first."""
    o = options or MatchOptions()
    cand = select_candidates(measured, db, o, range_prior_m)
    if len(cand) == 0:
        return []
    corr = roll_correlation(measured.signature, spectra=db.signature_spectra()[cand])
    rolls, scores = best_rolls(corr, db.options.signature.bin_rad,
                               peaks=int(peaks or o.roll_peaks))
    ok = np.isfinite(scores)
    sc, vi, rl = scores[ok], np.broadcast_to(cand[:, None], scores.shape)[ok], rolls[ok]
    order = np.argsort(-sc, kind="stable")
    return list(zip(sc[order].tolist(), vi[order].tolist(), rl[order].tolist(), strict=True))


def match_views(measured: ContourDescription, db: ViewDatabase,
                options: MatchOptions | None = None,
                range_prior_m: float | None = None,
                pairs: list[tuple[float, int, float]] | None = None) -> list[ViewMatch]:
    """The best (view, roll) hypotheses for a measured silhouette, best first.

    Parameters
    ----------
    measured : the measured silhouette's description (same :class:`DatabaseOptions` as the
        database: same number of samples, same binning).
    db : the view database.
    options : :class:`MatchOptions`.
    range_prior_m : a coarse range prior (metres), or None.
    pairs : the :func:`roll_hypotheses` of ``measured`` if already computed (best first).

    Returns
    -------
    Up to ``n_sc_candidates`` :class:`ViewMatch`, sorted by shape-context distance.
    """
    o = options or MatchOptions()
    if measured.signature.shape != db.signature.shape[1:]:
        raise ValueError("the measured silhouette was described with other options than the "
                         "database: use the database's DatabaseOptions")
    if pairs is None:
        pairs = roll_hypotheses(measured, db, o, range_prior_m)
    pairs = pairs[: int(o.n_sc_candidates)]
    if not pairs:
        return []
    S = measured.samples
    centre = measured.moments.centroid
    H_db = db.shape_contexts()
    A = float(measured.moments.area)
    out = []
    for score, v, roll in pairs:
        h = shape_context(rotate_points(S, -roll, centre), db.options.shape_context)
        C = chi2_cost(h, H_db[v])
        m = match_shape_contexts(h, H_db[v], cost=C)
        scale = float(np.sqrt(A / db.area[v]))
        out.append(ViewMatch(view=v, roll_rad=roll, scale=scale,
                             implied_range_m=float(db.params[v, 0]) / scale,
                             signature_score=score, distance=m.distance, rows=m.rows,
                             cols=m.cols, costs=m.costs))
    out.sort(key=lambda mt: mt.distance)
    return out
