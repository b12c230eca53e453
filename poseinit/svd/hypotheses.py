"""Pose hypotheses from matched perceptual groups, and the bounded search over them.

A hypothesis is a set of at least two image groups, each matched to a model group of the
same kind in one of its relabelings (:func:`poseinit.svd.groups.relabelings`); the
matched groups' points are 2D-3D correspondences, and the pose is the resection of all
of them. The search is bounded and goes from the most complex groups to the simplest:

1. **Seeds** (:func:`seed_poses`). For one kind of *seed group* (polygonal tetrads, then
   polygonal triads, parallel triads, parallel pairs: the kinds with at least four
   points), every image group x every model group of the kind x every relabeling gives a
   minimal problem: P3P (Lambda Twist, :func:`rigcore.pnp.p3p_batch`, all problems in one
   vectorised call) on three of its points, the remaining points choosing among the P3P
   roots and gating the seed (``seed_gate_px``). Seeds at an absurd range (outside the
   range prior's window) or whose matched model edges face away are dropped; the rest are
   ranked by edge support and the best ``max_seeds`` go on.
2. **Combinations** (:func:`combine`). For each seed, every other image group (any kind,
   at least one segment not in the seed) is compared with the projections of the model
   groups of its kind at the seed pose; the closest matches within ``partner_gate_px`` are
   its partners. Seed + partner (and seed + all partners) are hypotheses of two or more
   groups, solved by Levenberg-Marquardt on the reprojection error of all their points
   (:func:`rigcore.pnp.refine_pose`, Huber loss: free segment ends are less reliable than
   corners).
3. The hypotheses are scored by edge support; the search stops early once a refined
   hypothesis reaches ``strong_support`` (see :mod:`poseinit.svd.initializer`), and never
   solves more than ``max_hypotheses``.

References
----------
Sharma, Ventura and D'Amico 2018, Sec. III-D (combinations of perceptual groups give the
2D-3D correspondences; EPnP per hypothesis; the most complex groups first) and III-E.
Chiodini et al., Sec. II-A ("only a combination of at least two of them is required to
feed as input to the pose solver") and Sec. III, eq. (1).
Persson and Nordberg, "Lambda Twist", ECCV 2018.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from poseinit.base import focal_px
from poseinit.edges import project_pinhole
from poseinit.svd.groups import NUM_POINTS, POINT_WEIGHTS, Group, relabelings
from poseinit.svd.model import SvdModel
from poseinit.svd.scoring import EdgeEvidence, ScoreOptions, score_poses
from rigcore.config import check_limits, limits
from rigcore.geometry import make_transform
from rigcore.optics import CameraModel
from rigcore.pnp import LMOptions, p3p_batch, refine_pose

Array = NDArray[np.float64]

#: which triples of a group's points feed P3P, tried in turn (corners where there are
#: some; a free end may be short of its vertex, so each free end gets its turn)
_P3P_POINTS = {
    "polygonal_tetrad": ((0, 1, 2), (1, 2, 3)),
    "polygonal_triad": ((1, 2, 0), (1, 2, 3)),
    "parallel_triad": ((0, 3, 4), (1, 2, 5)),
    "parallel_pair": ((0, 1, 2), (0, 1, 3)),
}


@dataclass(frozen=True)
class HypothesisOptions:
    """Bounds and gates of the hypothesis search (px at the reference extent, scaled).

    Attributes
    ----------
    seed_kinds : kinds tried as seeds, in this order (most complex first).
    seed_gate_px : largest reprojection error of a seed's corners not used by P3P.
    seed_line_gate_px : largest distance of a seed's projected free-end vertex from the
        image line of its segment.
    seed_support_px, seed_support_angle_deg : the edge-support tolerances that rank the
        unrefined seeds and hypotheses (a few pixels off their refined pose).
    max_seeds : seeds per kind that go on to the combination step.
    max_partners : partner groups per seed.
    partner_gate_px : largest mean distance between a partner group's points and the
        projected model group's points at the seed pose.
    partner_kinds : kinds a partner may be.
    max_hypotheses : cap on the hypotheses solved per frame.
    lm_iterations : LM iterations per hypothesis.
    huber_px : LM Huber loss scale (not scaled).
    """

    seed_kinds: tuple[str, ...] = ("polygonal_tetrad", "polygonal_triad", "parallel_pair")
    # ranges declared with the fields, checked by rigcore.config.check_limits
    seed_gate_px: float = field(default=20.0, metadata=limits(gt=0, unit="px"))
    seed_line_gate_px: float = 8.0
    seed_support_px: float = 7.0
    seed_support_angle_deg: float = 30.0
    max_seeds: int = field(default=8, metadata=limits(ge=1))
    max_partners: int = field(default=2, metadata=limits(ge=1))
    partner_gate_px: float = field(default=14.0, metadata=limits(gt=0, unit="px"))
    partner_kinds: tuple[str, ...] = ("antenna", "polygonal_tetrad", "polygonal_triad",
                                      "proximity_pair")
    max_hypotheses: int = field(default=400, metadata=limits(ge=1))
    lm_iterations: int = field(default=5, metadata=limits(ge=1))
    huber_px: float = field(default=3.0, metadata=limits(gt=0, unit="px"))

    def __post_init__(self) -> None:
        for k in self.seed_kinds:
            if k not in _P3P_POINTS:
                raise ValueError(f"seed kind {k!r} has fewer than 4 points; seed kinds are "
                                 f"{', '.join(_P3P_POINTS)}")
        check_limits(self)


@dataclass
class Match:
    """An image group matched to a model group (``perm`` relabels the image group)."""

    image: Group
    model: Group
    perm: NDArray[np.intp]

    @property
    def points_2d(self) -> Array:
        return self.image.points[self.perm]

    @property
    def points_3d(self) -> Array:
        return self.model.points


@dataclass
class Hypothesis:
    """A pose from matched groups.

    Attributes
    ----------
    T_cam_model : (4, 4) pose.
    matches : the matched groups (the seed first).
    support, chamfer : edge support and chamfer distance at the pose.
    rms_px : reprojection RMS of the matched points.
    """

    T_cam_model: Array
    matches: list[Match] = field(default_factory=list)
    support: float = 0.0
    chamfer: float = float("inf")
    rms_px: float = float("nan")


def _bearings(uv: Array, camera: CameraModel) -> Array:
    x = (uv[..., 0] - camera.cx) / camera.fx
    y = (uv[..., 1] - camera.cy) / camera.fy
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def seed_poses(kind: str, image_groups: list[Group], model_groups: list[Group],
               model: SvdModel, camera: CameraModel, ev: EdgeEvidence,
               window: tuple[float, float], options: HypothesisOptions,
               score: ScoreOptions) -> list[Hypothesis]:
    """Seed hypotheses of one kind (step 1 of the module docstring), best first.

    Each returned hypothesis holds one match (the seed); its support is the edge support.
    """
    if not image_groups or not model_groups:
        return []
    perms = relabelings(kind)
    G = np.stack([g.points for g in image_groups])  # (NG, P, 2)
    M = np.stack([m.points for m in model_groups])  # (NM, P, 3)
    Gp = G[:, perms]  # (NG, K, P, 2)
    # a projection is never larger than the model at the nearest plausible range: drop
    # the combinations whose image distances exceed that (cheap, before any P3P)
    f = focal_px(camera)
    smax = f / max(window[0], 1e-3) * 1.1
    tol = options.seed_gate_px * ev.scale
    Di = np.linalg.norm(G[:, :, None] - G[:, None, :], axis=-1)  # (NG, P, P)
    Dm = np.linalg.norm(M[:, :, None] - M[:, None, :], axis=-1)  # (NM, P, P)
    Dik = Di[:, perms[:, :, None], perms[:, None, :]]  # (NG, K, P, P)
    fits = (Dik[:, :, None] <= Dm[None, None] * smax + tol).all(axis=(-1, -2))  # (NG, K, NM)
    gi, ki, mi = np.nonzero(fits)
    if len(gi) == 0:
        return []
    uv = Gp[gi, ki]  # (N, P, 2)
    X = M[mi]  # (N, P, 3)
    lines = np.stack([g.lines if g.lines is not None else np.full((len(g.points), 2), np.nan)
                      for g in image_groups])[:, perms][gi, ki]  # (N, P, 2)
    free = np.isfinite(lines[..., 0])
    lo, hi = window
    point_gate = options.seed_gate_px * ev.scale
    line_gate = options.seed_line_gate_px * ev.scale
    Rs, ts, errs = [], [], []
    for i3 in _P3P_POINTS[kind]:
        R_, t_, valid = p3p_batch(_bearings(uv[:, list(i3)], camera), X[:, list(i3)])
        rest = [i for i in range(NUM_POINTS[kind]) if i not in i3]
        Pc = np.matmul(X[:, None], np.swapaxes(R_, -1, -2)) + t_[:, :, None, :]  # (N, 4, P, 3)
        proj = project_pinhole(Pc, camera)
        diff = proj - uv[:, None]
        # corners: the point must match; free ends: the point must lie on the image line
        d_pt = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])  # |diff|
        ln = lines[:, None]
        d_ln = np.abs(diff[..., 0] * ln[..., 1] - diff[..., 1] * ln[..., 0])
        # normalised by each gate: <= 1 passes
        err = np.where(free[:, None], d_ln / line_gate, d_pt / point_gate)  # (N, 4, P)
        front = (Pc[..., 2] > 0).all(axis=2)
        e_rest = err[:, :, rest].max(axis=2) if rest else np.zeros(err.shape[:2])
        z = t_[..., 2]
        ok = valid & front & np.isfinite(e_rest) & (z >= lo) & (z <= hi)
        Rs.append(R_)
        ts.append(t_)
        errs.append(np.where(ok, e_rest, np.inf))
    R = np.concatenate(Rs, axis=1)  # (N, 4 * triples, 3, 3)
    t = np.concatenate(ts, axis=1)
    e_rest = np.concatenate(errs, axis=1)
    best = np.argmin(e_rest, axis=1)
    n = np.arange(len(best))
    keep = e_rest[n, best] <= 1.0
    if not keep.any():
        return []
    idx = np.nonzero(keep)[0]
    Rk, tk = R[idx, best[idx]], t[idx, best[idx]]
    # the matched model edges must face the camera
    f = model.facing(Rk, tk)  # (n, S)
    gseg = np.array([list(m.segments) for m in model_groups])[mi[idx]]  # (n, s)
    face_ok = np.take_along_axis(f, gseg, axis=1).all(axis=1)
    idx, Rk, tk = idx[face_ok], Rk[face_ok], tk[face_ok]
    if len(idx) == 0:
        return []
    # an unrefined seed is a few pixels off: rank with a coarse tolerance
    tol = dataclasses.replace(score, support_px=options.seed_support_px,
                                 support_angle_deg=options.seed_support_angle_deg)
    sup, cham, _ = score_poses(Rk, tk, model, camera, ev, tol, coarse=True)
    order = np.argsort(-sup)[: int(options.max_seeds)]
    out = []
    for j in order:
        c = idx[j]
        m = Match(image_groups[gi[c]], model_groups[mi[c]], perms[ki[c]])
        out.append(Hypothesis(make_transform(Rk[j], tk[j]), [m], float(sup[j]), float(cham[j])))
    return out


@dataclass
class _KindIndex:
    """One kind's image groups stacked once per frame for the partner search (and the
    per-frame constants of :func:`_group_distance`)."""

    groups: list[Group]
    points: Array  # (NG, K, P, 2) in every relabeling
    lines: Array  # (NG, K, P, 2) free-end line directions (NaN at corners)
    segsets: list[frozenset]
    perms: NDArray[np.intp] | None = None  # (K, P) the kind's relabelings
    free: NDArray[np.bool_] | None = None  # (NG, K, P) free ends
    lnz: Array | None = None  # (NG, K, P, 2) line directions, 0 at corners
    model_points: Array | None = None  # (NM, P, 3) the model groups' points, stacked


def _index(image_groups: dict[str, list[Group]], kinds: tuple[str, ...],
           model_groups: dict[str, list[Group]] | None = None) -> dict[str, _KindIndex]:
    out = {}
    for kind in kinds:
        gs = image_groups.get(kind, [])
        if not gs:
            continue
        perms = relabelings(kind)
        pts = np.stack([g.points for g in gs])[:, perms]
        lns = np.stack([g.lines if g.lines is not None else np.full(g.points.shape, np.nan)
                        for g in gs])[:, perms]
        free = np.isfinite(lns[..., 0])
        lnz = np.where(free[..., None], lns, 0.0)
        mods = (model_groups or {}).get(kind, [])
        mp = np.stack([m.points for m in mods]) if mods else None
        out[kind] = _KindIndex(gs, pts, lns, [frozenset(g.segments) for g in gs], perms, free,
                               lnz, mp)
    return out


def _group_distance(img_pts: Array, img_lines: Array, proj: Array, wts: Array,
                    free: NDArray[np.bool_] | None = None, lnz: Array | None = None) -> Array:
    """Weighted mean distance of image group points to projected model points; a free end
    (finite line direction) counts its distance from the line, plus a quarter of its
    offset along it (a free end may be short of its vertex).

    ``img_pts, img_lines`` (NG, K, P, 2), ``proj`` (NM, P, 2) -> (NG, NM, K). ``free``
    (NG, K, P) and ``lnz`` (``img_lines`` with 0 at corners), if given, are what this
    function derives from ``img_lines`` (precomputed once per frame by :func:`_index`).
    """
    # component-wise: the same values as the (..., 2) expressions (a sum of two terms,
    # np.linalg.norm's sqrt of the sum of squares) at a fraction of their cost
    dx = proj[None, :, None, :, 0] - img_pts[:, None, ..., 0]  # (NG, NM, K, P)
    dy = proj[None, :, None, :, 1] - img_pts[:, None, ..., 1]
    if free is None or lnz is None:
        free = np.isfinite(img_lines[..., 0])
        lnz = np.where(free[..., None], img_lines, 0.0)
    free = free[:, None]
    lx, ly = lnz[:, None, ..., 0], lnz[:, None, ..., 1]
    across = np.abs(dx * ly - dy * lx)
    along = np.abs(dx * lx + dy * ly)
    d = np.where(free, across + 0.25 * along, np.sqrt(dx * dx + dy * dy))
    md = (d * wts).sum(axis=-1) / wts.sum()
    return np.where(np.isfinite(md), md, np.inf)


def find_partners(seed: Hypothesis, index: dict[str, _KindIndex],
                  model_groups: dict[str, list[Group]], camera: CameraModel,
                  options: HypothesisOptions, scale: float) -> list[Match]:
    """Partner matches of a seed (step 2 of the module docstring), closest first."""
    T = seed.T_cam_model
    R, t = T[:3, :3], T[:3, 3]
    used = frozenset(seed.matches[0].image.segments)
    gate = options.partner_gate_px * scale
    # candidates as (distance, kind, row, model group, relabeling) in the order they are
    # found; the Match objects are made only for the few taken
    cands: list[tuple[float, _KindIndex, list[Group], int, int, int]] = []
    for kind, ix in index.items():
        mods = model_groups.get(kind, [])
        if not mods:
            continue
        keep = np.array([not (ss <= used) for ss in ix.segsets])
        if not keep.any():
            continue
        perms = relabelings(kind) if ix.perms is None else ix.perms
        Mp = np.stack([m.points for m in mods]) if ix.model_points is None else ix.model_points
        proj = project_pinhole(Mp @ R.T + t, camera)  # (NM, P, 2)
        if keep.all():
            md = _group_distance(ix.points, ix.lines, proj, np.asarray(POINT_WEIGHTS[kind]),
                                 ix.free, ix.lnz)
        else:
            md = _group_distance(ix.points[keep], ix.lines[keep], proj,
                                 np.asarray(POINT_WEIGHTS[kind]),
                                 None if ix.free is None else ix.free[keep],
                                 None if ix.lnz is None else ix.lnz[keep])
        flat = md.reshape(len(md), -1)
        bj = np.argmin(flat, axis=1)
        gsel = np.nonzero(keep)[0]
        bd = flat[np.arange(len(bj)), bj]
        nk = len(perms)
        for row in np.nonzero(bd <= gate)[0].tolist():
            j = int(bj[row])
            cands.append((float(bd[row]), ix, mods, int(gsel[row]), j // nk, j % nk))
    cands.sort(key=lambda c: c[0])
    out: list[Match] = []
    taken: set[int] = set(used)
    for _, ix, mods, g, mi_, ki_ in cands:
        segs = ix.segsets[g]
        if not (segs - taken):
            continue
        perms = relabelings(ix.groups[g].kind) if ix.perms is None else ix.perms
        out.append(Match(ix.groups[g], mods[mi_], perms[ki_]))
        taken |= segs
        if len(out) >= options.max_partners:
            break
    return out


def _slid_points(match: Match, R: Array, t: Array, camera: CameraModel) -> Array:
    """The match's image points with each free end slid along its line to the foot of
    the predicted vertex (at pose R, t): a free end constrains only the line."""
    uv = match.points_2d.copy()
    img = match.image
    if img.lines is None:
        return uv
    ln = img.lines[match.perm]
    free = np.isfinite(ln[:, 0])
    if not free.any():
        return uv
    proj = project_pinhole(match.points_3d @ R.T + t, camera)
    d = ln[free]
    w = proj[free] - uv[free]
    # the dot product written out (np.sum's value over two terms, less overhead)
    uv[free] = uv[free] + (w[:, 0] * d[:, 0] + w[:, 1] * d[:, 1])[:, None] * d
    return uv


@lru_cache(maxsize=8)
def _lm_options(iterations: int, huber_px: float) -> LMOptions:
    """The resection's LM options (frozen, checked once rather than per hypothesis)."""
    return LMOptions(max_iterations=iterations, loss="huber", loss_scale_px=huber_px)


def solve(matches: list[Match], T_init: Array, camera: CameraModel,
          options: HypothesisOptions) -> tuple[Array, float] | None:
    """LM resection on all the matched points from ``T_init``: (T, rms px) or None.

    Free segment ends are first slid along their image lines to where ``T_init`` puts
    their vertices, so they constrain the pose across their line only.
    """
    R0, t0 = T_init[:3, :3], T_init[:3, 3]
    X = np.concatenate([m.points_3d for m in matches])
    uv = np.concatenate([_slid_points(m, R0, t0, camera) for m in matches])
    res = refine_pose(T_init, X, uv, camera,
                      _lm_options(int(options.lm_iterations), float(options.huber_px)))
    if not res.success:
        return None
    return res.T_cam_model, float(res.rms_px)


def combine(seeds: list[Hypothesis], image_groups: dict[str, list[Group]],
            model_groups: dict[str, list[Group]], model: SvdModel, camera: CameraModel,
            ev: EdgeEvidence, window: tuple[float, float], options: HypothesisOptions,
            score: ScoreOptions, budget: int) -> list[Hypothesis]:
    """Hypotheses of two or more groups from the seeds (step 2), scored, best first.

    At most ``budget`` resections are solved.
    """
    out: list[Hypothesis] = []
    solved = 0
    index = _index(image_groups, options.partner_kinds, model_groups)
    for seed in seeds:
        if solved >= budget:
            break
        partners = find_partners(seed, index, model_groups, camera, options, ev.scale)
        if not partners:
            continue
        sets = [[p] for p in partners]
        if len(partners) > 1:
            sets.append(list(partners))
        for ps in sets:
            if solved >= budget:
                break
            matches = [seed.matches[0], *ps]
            sol = solve(matches, seed.T_cam_model, camera, options)
            solved += 1
            if sol is None:
                continue
            T, rms = sol
            if not (window[0] <= T[2, 3] <= window[1]):
                continue
            out.append(Hypothesis(T, matches, rms_px=rms))
    if out:
        R = np.stack([h.T_cam_model[:3, :3] for h in out])
        t = np.stack([h.T_cam_model[:3, 3] for h in out])
        # unrefined hypotheses: ranked with the seeds' coarse tolerance
        tol = dataclasses.replace(score, support_px=options.seed_support_px,
                                  support_angle_deg=options.seed_support_angle_deg)
        sup, cham, _ = score_poses(R, t, model, camera, ev, tol, coarse=True)
        for h, s_, c_ in zip(out, sup, cham, strict=True):
            h.support, h.chamfer = float(s_), float(c_)
        out.sort(key=lambda h: -h.support)
    return out


__all__ = ["HypothesisOptions", "Hypothesis", "Match", "seed_poses", "find_partners",
           "combine", "solve"]
