"""Stage 3 of the silhouette initializer: pose hypotheses (Chiodini et al., Sec. II-B,
Sec. III eq. (1)).

Three sources, each a list of :class:`Hypothesis`:

* :func:`resect`: the 2D-3D correspondences of a shape-context match (measured contour
  sample to the model point behind the matched view sample) through P3P-RANSAC and LM
  (:func:`rigcore.pnp.estimate_pose_ransac`); a resection that fails, or disagrees with
  its match, is replaced by the pose the match implies (:func:`similarity_pose`);
* :func:`edge_ranked`: every pre-selected view at its best rolls and ranges, placed at a
  candidate silhouette's centroid and ranked by the directional chamfer of its contour on
  the image edges (a silhouette merged with clutter misleads the shape context, the image
  edges still hold the target's outline);
* :func:`exhaustive`: every view at every roll placed where a failed pose put the target.

Poses are ``T_cam_model`` in the undistorted camera's optical frame, metres; image
coordinates are undistorted pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from poseinit.edges import shift_grid
from poseinit.silhouette.context import SilhouetteContext
from poseinit.silhouette.database import ViewDatabase
from poseinit.silhouette.matching import MatchOptions, ViewMatch, roll_hypotheses
from poseinit.silhouette.options import RangeWindow
from poseinit.silhouette.shape_context import rotate_points
from poseinit.silhouette.wireframe import DirectionalChamfer
from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.pnp import estimate_pose_ransac

__all__ = ["Hypothesis", "similarity_pose", "view_scales", "resect", "placed_templates",
           "edge_ranked", "exhaustive"]


@dataclass(eq=False)
class Hypothesis:
    """One pose hypothesis and, once verified (:mod:`.verify`), its scores.

    Attributes
    ----------
    match : the (view, roll) it came from.
    T : ``T_cam_model`` (metres).
    pnp_ok, inliers, inlier_ratio, rms_px, inlier_mask : its resection (``pnp_ok``
        False: the similarity pose of the match, or an edge-ranked placement).
    search_score, chamfer_px, support, explained, appendage_support : the verification's
        scores (:func:`~poseinit.silhouette.wireframe.wireframe_scores`).
    searched_only : the verification stopped after the local search (no hypothesis came
        near the image edges, see ``VerifyOptions.max_search_px``): never a success.
    """

    match: ViewMatch
    T: NDArray
    pnp_ok: bool
    inliers: int
    inlier_ratio: float
    rms_px: float
    inlier_mask: NDArray
    search_score: float = float("inf")
    chamfer_px: float = float("inf")
    support: float = 0.0
    explained: float = float("-inf")
    appendage_support: float = float("nan")
    searched_only: bool = False

    @classmethod
    def placed(cls, match: ViewMatch, T: NDArray) -> Hypothesis:
        """A hypothesis without resection (a placement on the image edges)."""
        return cls(match=match, T=T, pnp_ok=False, inliers=0, inlier_ratio=0.0,
                   rms_px=float("nan"), inlier_mask=np.zeros(0, bool))


def similarity_pose(db: ViewDatabase, match: ViewMatch, centroid_uv: NDArray,
                    camera: CameraModel, range_m: float | None = None) -> NDArray[np.float64]:
    """The pose a (view, roll) hypothesis implies without resection.

    The view's pose turned about the optical axis by the roll, moved away by the scale
    ratio, and turned so that the model origin projects where the similarity (roll, scale,
    centroid shift) that maps the view's silhouette onto the measured one puts it.
    ``camera`` is the pinhole camera of the undistorted image. ``range_m`` replaces the
    range the silhouette areas imply (a silhouette that lost or gained parts misleads it).
    """
    v = match.view
    Tv = db.T_cam_model[v]
    o_view = camera.project(Tv[:3, 3][None], distort=False)[0]
    o_meas = rotate_points((o_view - db.centroid[v])[None] * match.scale, match.roll_rad,
                           (0.0, 0.0))[0] + np.asarray(centroid_uv, dtype=float)
    ray = np.array([(o_meas[0] - camera.cx) / camera.fx, (o_meas[1] - camera.cy) / camera.fy,
                    1.0])
    ray /= np.linalg.norm(ray)
    axis = np.cross([0.0, 0.0, 1.0], ray)
    s = np.linalg.norm(axis)
    R_align = (Rotation.from_rotvec(axis / s * math.asin(min(s, 1.0))).as_matrix()
               if s > 1e-12 else np.eye(3))
    R = R_align @ g.rot_z(match.roll_rad)[:3, :3] @ Tv[:3, :3]
    dist = float(np.linalg.norm(Tv[:3, 3])) / match.scale if range_m is None else float(range_m)
    return g.make_transform(R, ray * dist)


def _unmatched(view: int, roll_rad: float, scale: float, range_m: float,
               signature_score: float = float("nan")) -> ViewMatch:
    """A (view, roll) without shape-context correspondences (an edge placement)."""
    return ViewMatch(view=view, roll_rad=roll_rad, scale=scale, implied_range_m=range_m,
                     signature_score=signature_score, distance=float("nan"),
                     rows=np.zeros(0, np.intp), cols=np.zeros(0, np.intp),
                     costs=np.zeros(0, np.float32))


def view_scales(ctx: SilhouetteContext, V: NDArray, area_px: NDArray | float,
                window: RangeWindow) -> NDArray[np.float64]:
    """Scale of views ``V`` to a measured silhouette of ``area_px``: the range its area
    implies for each view, brought into the range window, over the view's range."""
    rho = ctx.database.params[V, 0]
    implied = rho * np.sqrt(ctx.database.area[V] / np.asarray(area_px, dtype=float))
    return rho / window.clamp(implied)


def resect(ctx: SilhouetteContext, match: ViewMatch, meas_uv: NDArray, centroid: NDArray,
           area: float, rng: np.random.Generator, window: RangeWindow) -> Hypothesis:
    """A pose for one match: the resection of its correspondences (Sec. III, eq. (1)), or
    its similarity pose when the resection fails or disagrees with the match."""
    db = ctx.database
    o = ctx.options.resection
    X = db.samples_xyz[match.view][match.cols].astype(float)
    uv = meas_uv[match.rows]
    fin = np.isfinite(X).all(axis=1)
    X, uv = X[fin], uv[fin]
    ropts = o.ransac
    if not o.fixed_threshold:
        thr = max(2.0, o.threshold_fraction * math.sqrt(area))
        ropts = replace(ropts, max_reproj_error_px=thr)
    T_sim = similarity_pose(db, match, centroid, ctx.pinhole,
                            float(window.clamp(match.implied_range_m)))
    pnp = estimate_pose_ransac(X, uv, ctx.pinhole, ropts, rng=rng)
    ok = bool(pnp.success)
    if ok:
        # a resection that flips the model far from the match, or puts it far from the
        # match's range or outside the range window, is not this view's
        d = g.rotation_error_rad(pnp.T_cam_model, T_sim)
        tol = 1 + float(o.range_tolerance)
        z = float(pnp.T_cam_model[2, 3])
        r = float(np.linalg.norm(pnp.T_cam_model[:3, 3]))
        ok = (d < math.radians(35.0) and 1 / tol < z / T_sim[2, 3] < tol
              and window.lo_m / tol <= r <= window.hi_m * tol)
    n_in = int(pnp.num_inliers) if ok else 0
    return Hypothesis(match=match, T=pnp.T_cam_model if ok else T_sim, pnp_ok=ok,
                      inliers=n_in, inlier_ratio=n_in / max(len(X), 1),
                      rms_px=float(pnp.rms_px) if ok else float("nan"),
                      inlier_mask=pnp.inliers if ok else np.zeros(len(X), dtype=bool))


def placed_templates(ctx: SilhouetteContext, V: NDArray, R: NDArray, centre: NDArray,
                     scale: NDArray, dc: DirectionalChamfer, every: int
                     ) -> tuple[NDArray, NDArray, NDArray]:
    """Contour samples of views ``V`` (every ``every``-th) turned by rolls ``R`` (rad),
    scaled by ``scale`` and put at ``centre`` (M, 2) (pixels): points (M, K, 2), normals
    (M, K, 2), their orientation bins (M, K)."""
    db = ctx.database
    q, nr = ctx.view_contours(V, every)
    d = (q - db.centroid[V][:, None]) * np.asarray(scale)[:, None, None]
    c, s_ = np.cos(R)[:, None], np.sin(R)[:, None]
    pts = np.stack([c * d[..., 0] - s_ * d[..., 1], s_ * d[..., 0] + c * d[..., 1]],
                   -1) + np.asarray(centre)[:, None]
    nn = np.stack([c * nr[..., 0] - s_ * nr[..., 1], s_ * nr[..., 0] + c * nr[..., 1]], -1)
    return pts, nn, dc.bins(nn)


def edge_ranked(ctx: SilhouetteContext, descs: list, dc: DirectionalChamfer,
                window: RangeWindow, mopts: MatchOptions, first_pairs: list | None = None
                ) -> list[Hypothesis]:
    """Hypotheses from the views whose contour, placed by the roll and the range, lies
    best on the image edges (see :class:`~poseinit.silhouette.options.EdgeRankOptions`).

    ``descs`` are the descriptions of the candidate silhouettes: each proposes its views
    and rolls, placed at its centroid, and the best placements of all compete (a
    silhouette that is clutter, or merged with it, still leaves the target's outline on
    the image edges near another candidate). ``first_pairs`` are the roll hypotheses of
    ``descs[0]`` if already computed.

    Two passes: every (view, roll) at coarse shifts with a sparse sampling of its contour,
    then the best of them with a denser one and a finer shift."""
    o = ctx.options.edge_ranking
    db = ctx.database
    if int(o.n_hypotheses) < 1:
        return []
    V_, R_, S_, C_, A_ = [], [], [], [], []
    for i, desc in enumerate(descs):
        pairs = first_pairs if (i == 0 and first_pairs is not None) else roll_hypotheses(
            desc, db, mopts, window.centre_m, peaks=int(o.peaks))
        V_ += [p[1] for p in pairs]
        R_ += [p[2] for p in pairs]
        S_ += [p[0] for p in pairs]
        C_ += [desc.moments.centroid] * len(pairs)
        A_ += [float(desc.moments.area)] * len(pairs)
    if not V_:
        return []
    V, R, sig = np.array(V_), np.array(R_), np.array(S_)
    centre = np.array(C_, dtype=float)
    # the range is searched too: each (view, roll) at the range its silhouette area
    # implies, at the window's centre, and at the window's grid ranges near the implied
    # one (a silhouette merged with clutter, or missing a part, misleads its area)
    rho = db.params[V, 0]
    implied = window.clamp(rho * np.sqrt(db.area[V] / np.array(A_)))
    ranges = window.grid(float(ctx.options.ranges.step))
    near = np.abs(np.log(ranges[None] / implied[:, None])) <= math.log(
        1.0 + float(ctx.options.ranges.search_span))
    cand = np.column_stack([implied, np.full(len(V), window.centre_m),
                            np.where(near, ranges[None], np.nan)])
    pair, col = np.nonzero(np.isfinite(cand))
    V, R, sig, centre = V[pair], R[pair], sig[pair], centre[pair]
    scale = db.params[V, 0] / cand[pair, col]

    def placed(sel: NDArray, every: int) -> tuple[NDArray, NDArray, NDArray]:
        return placed_templates(ctx, V[sel], R[sel], centre[sel], scale[sel], dc, every)

    coarse = 10
    grid = shift_grid(int(o.shift_px), coarse)
    # pass 1: every template, coarse shifts, a sixth of its samples
    everyone = np.arange(len(V))
    keep = max(8 * int(o.n_hypotheses), 64)
    if len(V) > keep:
        pts, _, bins = placed(everyone, 6)
        sc = dc.score_shifted(pts, None, grid, bins=bins).mean(axis=-1)
        sel = np.argsort(sc.min(axis=1), kind="stable")[:keep]
    else:
        sel = everyone
    # pass 2: the best, a third of the samples, coarse then finer shifts around the best
    pts, _, bins = placed(sel, 3)
    sc = dc.score_shifted(pts, None, grid, bins=bins).mean(axis=-1)
    g0 = grid[np.argmin(sc, axis=1)]  # (K, 2)
    fine = shift_grid(coarse // 2, coarse // 2)
    offs = g0[:, None] + fine[None]  # (K, 9, 2)
    sc = dc.score_shifted(pts, None, offs, bins=bins).mean(axis=-1)
    gi = np.argmin(sc, axis=1)
    best = np.full(len(V), np.inf)
    best[sel] = sc[np.arange(len(sel)), gi]
    shift = np.zeros((len(V), 2))
    shift[sel] = offs[np.arange(len(sel)), gi]
    # one range per (view, roll): its best
    order = np.lexsort((best, pair))
    first = np.ones(len(order), dtype=bool)
    first[1:] = pair[order[1:]] != pair[order[:-1]]
    uniq = order[first]
    out = []
    for m in uniq[np.argsort(best[uniq], kind="stable")][: int(o.n_hypotheses)]:
        v = int(V[m])
        rng = float(db.params[v, 0] / scale[m])
        mt = _unmatched(v, float(R[m]), float(scale[m]), rng, float(sig[m]))
        T = similarity_pose(db, mt, centre[m] + shift[m], ctx.pinhole, rng)
        out.append(Hypothesis.placed(mt, T))
    return out


def exhaustive(ctx: SilhouetteContext, T_ref: NDArray, dc: DirectionalChamfer,
               window: RangeWindow) -> list[Hypothesis]:
    """Hypotheses from every view at every roll with the model origin where ``T_ref``
    projects it, at T_ref's range (brought into the window): the best
    ``edge_ranking.n_exhaustive`` by the directional chamfer of their contours over small
    shifts. For an image whose silhouette misled the view and roll search."""
    o = ctx.options.edge_ranking
    db = ctx.database
    rng = float(window.clamp(np.linalg.norm(T_ref[:3, 3])))
    V, rolls, pts, nn, bins = ctx.roll_templates(rng, dc)
    o_ref = ctx.pinhole.project(T_ref[:3, 3][None], distort=False)[0]
    scale = (db.params[V, 0] / rng)[:, None, None, None]
    P = pts * scale + o_ref  # (V, R, K, 2)
    grid = shift_grid(6, 6)
    sc = dc.score_shifted(P, None, grid, bins=bins).mean(axis=-1)  # (V, R, G)
    best = sc.min(axis=-1).reshape(-1)  # (V * R)
    gi = sc.reshape(len(best), -1).argmin(axis=1)
    out = []
    for m in np.argsort(best)[: int(o.n_exhaustive)]:
        vi, ri = divmod(int(m), len(rolls))
        v = int(V[vi])
        mt = _unmatched(v, float(rolls[ri]), float(db.params[v, 0] / rng), rng)
        # the centroid that puts the view's origin at o_ref (+ the best shift)
        o_view = ctx.pinhole.project(db.T_cam_model[v, :3, 3][None], distort=False)[0]
        off = rotate_points((o_view - db.centroid[v])[None] * mt.scale, mt.roll_rad,
                            (0.0, 0.0))[0]
        T = similarity_pose(db, mt, o_ref + grid[gi[m]] - off, ctx.pinhole, rng)
        out.append(Hypothesis.placed(mt, T))
    return out


def exhaustive_references(ctx: SilhouetteContext, best: Hypothesis,
                          hyps: list[Hypothesis]) -> list[NDArray]:
    """The placements (``T_cam_model``, metres) the exhaustive round searches around, in
    turn (``edge_ranking.exhaustive_refs``, ``exhaustive_range_steps``): the best verified
    pose; the verified hypotheses nearest the image edges after their local search whose
    model origins lie more than 3 % of their range from those taken (a silhouette merged
    with clutter puts the best pose's origin, or its range, off; another hypothesis may
    have it right); then the best pose at its range times ``1 + step``."""
    o = ctx.options.edge_ranking
    refs = [best.T]
    for h in sorted(hyps, key=lambda h: h.search_score):
        if len(refs) >= int(o.exhaustive_refs):
            break
        t = h.T[:3, 3]
        if np.isfinite(h.search_score) and all(
                np.linalg.norm(t - r[:3, 3]) > 0.03 * np.linalg.norm(t) for r in refs):
            refs.append(h.T)
    for f in o.exhaustive_range_steps:
        T2 = best.T.copy()
        T2[:3, 3] = best.T[:3, 3] * (1.0 + float(f))
        refs.append(T2)
    return refs
