"""The model side of the SVD method: the target's wireframe, its groups, its visibility.

:class:`SvdModel` precomputes, once per target, everything the per-frame search needs
from the NOMINAL :class:`rigcore.target.TargetModel`:

* the perceptual groups its wireframe can form (:func:`model_groups`), with the same
  kinds and point orders as the image groups (:mod:`poseinit.svd.groups`): the body's
  ``edge`` segments form polygonal tetrads (the closed 4-cycles: the faces of a box),
  polygonal triads (chains of three edges joined end to end), parallel triads and pairs
  (edges whose directions agree to 1 deg), proximity pairs (edges sharing an end point);
  each ``antenna`` segment is an antenna (root: the end nearer the body);
* the points sampled along every segment (for scoring and refinement);
* a visibility test that needs no rendering: an ``edge`` segment is seen when one of its
  two faces faces the camera (``segment_normals``), and any sample point is hidden when
  its viewing ray enters the body's convex hull (the hull of the ``edge`` end points)
  before reaching it. Exact for a convex body such as the CubeSat, an approximation for
  others;
* the target's typical image extent per unit range (the median, over viewing directions,
  of the larger side of its projected bounding box), for the ROI's range estimate, and
  how elongated its image box can be (``max_aspect``, scale-free: ranks ROI clusters
  when there is no range prior).

References
----------
Sharma, Ventura and D'Amico 2018, Sec. III-C (the model's perceptual groups, found
off-line); Chiodini et al., Fig. 2a (wireframe model of the CubeSat mock-up).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from poseinit.svd.groups import KINDS, Group
from rigcore.target import TargetModel

Array = NDArray[np.float64]

#: end points closer than this (m) are the same vertex of the wireframe
_VERTEX_TOL_M = 1e-4
#: wireframe edges whose directions differ by less than this are parallel
_PARALLEL_TOL_DEG = 1.0


def _vertices(seg: Array) -> tuple[Array, NDArray[np.intp]]:
    """Unique vertices (V, 3) of segment ends (S, 2, 3) and the (S, 2) vertex index of each."""
    P = seg.reshape(-1, 3)
    verts: list[Array] = []
    idx = np.empty(len(P), dtype=np.intp)
    for i, p in enumerate(P):
        for k, q in enumerate(verts):
            if np.linalg.norm(p - q) < _VERTEX_TOL_M:
                idx[i] = k
                break
        else:
            idx[i] = len(verts)
            verts.append(p)
    return np.array(verts).reshape(-1, 3), idx.reshape(-1, 2)


def model_groups(segments: Array, kinds: tuple[str, ...] | list[str]) -> dict[str, list[Group]]:
    """The perceptual groups of a wireframe (see the module docstring).

    Parameters
    ----------
    segments : (S, 2, 3) wireframe segments, metres (model frame).
    kinds : (S,) segment kinds (``edge``, ``antenna``, ...; others are ignored).

    Returns
    -------
    kind -> list of 3D :class:`~poseinit.svd.groups.Group`, every kind of
    :data:`~poseinit.svd.groups.KINDS` present; segment indices refer to ``segments``.
    """
    seg = np.asarray(segments, dtype=float).reshape(-1, 2, 3)
    kinds = list(kinds)
    if len(kinds) != len(seg):
        raise ValueError(f"{len(seg)} segments but {len(kinds)} kinds")
    out: dict[str, list[Group]] = {k: [] for k in KINDS}
    edges = [i for i, k in enumerate(kinds) if k == "edge"]
    E = seg[edges]
    V, vi = _vertices(E) if len(E) else (np.zeros((0, 3)), np.zeros((0, 2), np.intp))
    d = E[:, 1] - E[:, 0]
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    ne = len(edges)
    par = np.abs(d @ d.T) >= np.cos(np.radians(_PARALLEL_TOL_DEG)) if ne else np.zeros((0, 0), bool)
    np.fill_diagonal(par, False)

    def shared(a: int, b: int) -> tuple[int, int] | None:
        """(end of a, end of b) at a common vertex, if any."""
        for k in range(2):
            for m in range(2):
                if vi[a, k] == vi[b, m]:
                    return k, m
        return None

    # proximity pairs: two non-parallel edges sharing a vertex
    for a in range(ne):
        for b in range(a + 1, ne):
            if par[a, b]:
                continue
            sh = shared(a, b)
            if sh is None:
                continue
            k, m = sh
            out["proximity_pair"].append(Group(
                "proximity_pair", (edges[a], edges[b]), np.array([E[a, k], E[a, 1 - k], E[b, 1 - m]])))
    # polygonal triads: a - b - c joined at both ends of b
    for b in range(ne):
        for a in range(ne):
            for c in range(a + 1, ne):
                if len({a, b, c}) < 3:
                    continue
                sa, sc = shared(b, a), shared(b, c)
                if sa is None or sc is None or sa[0] == sc[0] or par[a, b] or par[b, c]:
                    continue
                # written from a's free end: a's free end, corner ab, corner bc, c's free end
                pts = np.array([E[a, 1 - sa[1]], E[b, sa[0]], E[b, sc[0]], E[c, 1 - sc[1]]])
                out["polygonal_triad"].append(Group(
                    "polygonal_triad", (edges[a], edges[b], edges[c]), pts))
    # polygonal tetrads: closed 4-cycles of edges (faces)
    seen: set[frozenset] = set()
    for s0 in range(ne):
        for s1 in range(ne):
            for s2 in range(ne):
                for s3 in range(ne):
                    cyc = (s0, s1, s2, s3)
                    if len(set(cyc)) < 4 or frozenset(cyc) in seen:
                        continue
                    joints = [shared(cyc[i], cyc[(i + 1) % 4]) for i in range(4)]
                    if any(j is None for j in joints):
                        continue
                    if any(joints[i][0] == joints[i - 1][1] for i in range(4)):
                        continue  # a segment must be joined at both its ends
                    if any(par[cyc[i], cyc[(i + 1) % 4]] for i in range(4)):
                        continue
                    C = np.array([E[cyc[i], joints[i][0]] for i in range(4)])
                    seen.add(frozenset(cyc))
                    out["polygonal_tetrad"].append(Group(
                        "polygonal_tetrad", tuple(edges[c] for c in cyc), C))
    # parallel pairs and triads, directions aligned with the first edge
    def aligned(j: int, ref: int) -> Array:
        return E[j] if d[j] @ d[ref] >= 0 else E[j, ::-1]

    for a in range(ne):
        for b in range(a + 1, ne):
            if par[a, b]:
                out["parallel_pair"].append(Group(
                    "parallel_pair", (edges[a], edges[b]), np.concatenate([E[a], aligned(b, a)])))
    for a in range(ne):
        for b in range(a + 1, ne):
            for c in range(b + 1, ne):
                if not (par[a, b] and par[a, c] and par[b, c]):
                    continue
                trio = [a, b, c]
                # the middle edge: the one whose distances to the other two are smallest
                mids = E[trio].mean(axis=1)
                D = np.linalg.norm(mids[:, None] - mids[None], axis=2)
                m = int(np.argmin(D.sum(axis=1)))
                outer = [trio[i] for i in range(3) if i != m]
                order = [outer[0], trio[m], outer[1]]
                pts = np.concatenate([aligned(x, a) for x in order])
                out["parallel_triad"].append(Group(
                    "parallel_triad", tuple(edges[x] for x in order), pts))
    # antennas: root = end nearer the body's centre
    centre = V.mean(axis=0) if len(V) else np.zeros(3)
    for i, k in enumerate(kinds):
        if k != "antenna":
            continue
        s = seg[i]
        r = int(np.argmin(np.linalg.norm(s - centre, axis=1)))
        out["antenna"].append(Group("antenna", (i,), np.array([s[r], s[1 - r]])))
    return out


def panel_outlines(model: TargetModel) -> tuple[Array, Array]:
    """The outer outlines of the target's solar panels: (4P, 2, 3) segments and their
    (4P, 2, 3) normals (the outer face's normal, twice), metres, model frame.

    A panel sits inset between the rails and the end plates; its outline on the outer
    face is where the dark cells meet the rails' and end plates' metal, a line of high
    contrast that the body's own edges (metal against the background) often lack. Built
    from the parts of the target description (material ``solar_panel``); none for a
    target without one.
    """
    spec = model.spec
    segs: list[Array] = []
    nrms: list[Array] = []
    if spec is None:
        return np.zeros((0, 2, 3)), np.zeros((0, 2, 3))
    for part in spec.parts:
        if part.material != "solar_panel":
            continue
        R = Rotation.from_euler("xyz", part.euler_xyz_deg, degrees=True).as_matrix()
        c = np.asarray(part.centre_mm, dtype=float) * 1e-3
        size = np.asarray(part.size_mm, dtype=float) * 1e-3
        k = int(np.argmin(size))  # the thin axis
        n = R[:, k] * (1.0 if R[:, k] @ c >= 0 else -1.0)  # outward
        a, b = [j for j in range(3) if j != k]
        face = c + n * size[k] / 2
        ea, eb = R[:, a] * size[a] / 2, R[:, b] * size[b] / 2
        corners = [face - ea - eb, face + ea - eb, face + ea + eb, face - ea + eb]
        for i in range(4):
            segs.append(np.array([corners[i], corners[(i + 1) % 4]]))
            nrms.append(np.array([n, n]))
    return np.array(segs).reshape(-1, 2, 3), np.array(nrms).reshape(-1, 2, 3)


def _all_groups(segments: Array, kinds: list[str]) -> dict[str, list[Group]]:
    """Groups of the body's edges plus, separately, of each panel's outline (a group never
    mixes two outlines), plus the antennas."""
    body = [k if k in ("edge", "antenna") else "-" for k in kinds]
    out = model_groups(segments, body)
    panel = [i for i, k in enumerate(kinds) if k == "panel_edge"]
    for p in range(0, len(panel), 4):
        idx = panel[p:p + 4]
        sub = model_groups(segments[idx], ["edge"] * len(idx))
        for kind, groups in sub.items():
            for g in groups:
                out[kind].append(Group(g.kind, tuple(idx[i] for i in g.segments), g.points,
                                       g.strength))
    return out


@dataclass(frozen=True)
class Samples:
    """Points sampled along the wireframe segments (model frame).

    Attributes
    ----------
    points : (M, 3) metres.
    segment : (M,) index of the segment each point lies on, non-decreasing (each segment's
        points in one run: the edge refinement sums the runs, see
        :func:`poseinit.svd.scoring._edge_step`).
    weight : (M,) weight of each point in the scores and the refinement.
    antenna : (M,) bool, the point lies on an antenna (the only points whose occlusion by
        the body needs testing: the body is convex).
    """

    points: Array
    segment: NDArray[np.intp]
    weight: Array
    antenna: NDArray[np.bool_]
    #: indices and model points of the antenna samples (derived, for the occlusion test)
    antenna_index: NDArray[np.intp] = field(init=False, repr=False, compare=False)
    antenna_points: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        seg = np.asarray(self.segment)
        if seg.ndim != 1 or len(seg) != len(self.points) or np.any(seg[1:] < seg[:-1]):
            raise ValueError("Samples.segment must give one segment index per point, in "
                             "non-decreasing order (each segment's points together)")
        ant = np.nonzero(self.antenna)[0]
        object.__setattr__(self, "antenna_index", ant)
        object.__setattr__(self, "antenna_points", self.points[ant])


class SvdModel:
    """Everything the SVD search needs from a target model (see the module docstring).

    Parameters
    ----------
    model : the NOMINAL target model (``rigcore.target.load_target``).
    sample_spacing_m : spacing of the points sampled along each wireframe segment.
    antenna_weight : weight of antenna points relative to body edge points in the scores
        and the edge refinement (antennas are thin and may be bent on the real target).
    graze_cos : see :meth:`facing_weight`.
    use_panels : also match, score and refine the outlines of the solar panels
        (:func:`panel_outlines`, kind ``panel_edge``). Seen from 1.6 m a rail is a 7 px
        strip of metal beside every long body edge: when the model knows both lines, the
        refinement cannot take one for the other, and the panels' outlines (dark cells
        against metal) are often the clearest quadrilaterals in the image.

    Raises
    ------
    ValueError
        The model has no ``edge`` segments (nothing for the SVD method to match).
    """

    def __init__(self, model: TargetModel, sample_spacing_m: float = 0.006,
                 antenna_weight: float = 0.7, use_panels: bool = True,
                 graze_cos: float = 0.2) -> None:
        if not isinstance(model, TargetModel):
            raise ValueError(f"model must be a rigcore.target.TargetModel, got {type(model).__name__}")
        kinds = list(model.segment_kind)
        if "edge" not in kinds:
            raise ValueError(f"target {model.name!r} has no 'edge' wireframe segments: the SVD "
                             "method matches straight body edges; describe them in the target")
        if not sample_spacing_m > 0:
            raise ValueError(f"sample_spacing_m must be > 0, got {sample_spacing_m}")
        self.target = model
        self.graze_cos = float(graze_cos)
        segments = np.asarray(model.segments, dtype=float)
        normals = np.asarray(model.segment_normals, dtype=float)
        if use_panels:
            ps, pn = panel_outlines(model)
            segments = np.concatenate([segments, ps])
            normals = np.concatenate([normals, pn])
            kinds = kinds + ["panel_edge"] * len(ps)
        self.segments = segments
        self.kinds = tuple(kinds)
        self.is_edge = np.array([k == "edge" for k in kinds])
        self.is_antenna = np.array([k == "antenna" for k in kinds])
        self.is_panel = np.array([k == "panel_edge" for k in kinds])
        # only these kinds take part (rail edges etc. of the description are ignored)
        self.used = self.is_edge | self.is_antenna | self.is_panel
        self.normals = normals
        self.has_normals = np.linalg.norm(self.normals, axis=2) > 0.5
        # per-model constants of the visibility tests (computed once, not per pose)
        self._mid = self.segments.mean(axis=1)  # (S, 3) segment mid-points
        self._any_normal = self.has_normals.any(axis=1)  # (S,)
        self.groups = _all_groups(self.segments, kinds)
        ends = self.segments[self.is_edge].reshape(-1, 3)
        self.body_centre = ends.mean(axis=0)
        hull = ConvexHull(ends)
        self.hull_eq = hull.equations  # (F, 4): n . x + c <= 0 inside
        self.antenna_weight = float(antenna_weight)
        #: fine samples (scores of refined poses, the edge refinement)
        self.samples = self._sample(sample_spacing_m)
        #: coarse samples (ranking many unrefined hypotheses)
        self.coarse_samples = self._sample(3.0 * sample_spacing_m)
        self.size_per_range, self.max_aspect = self._box_statistics()
        self.symmetries = self._symmetries()

    def _symmetries(self, tol_m: float = 1e-3) -> Array:
        """(Q, 4, 4) rigid motions of the model frame that map the body's edges and panel
        outlines onto themselves (identity first): the poses ``T @ S`` look the same but
        for the antennas. Searched among the 24 rotations of the cube group about the body
        centre (enough for a box-shaped body)."""
        body = self.is_edge | self.is_panel
        ends = self.segments[body]
        c = self.body_centre

        def canon(E: Array) -> NDArray:
            a = np.round((E - c) / tol_m).astype(np.int64)  # (n, 2, 3)
            swap = [tuple(x[0]) > tuple(x[1]) for x in a]
            a[swap] = a[swap][:, ::-1]
            return np.array(sorted(map(tuple, a.reshape(-1, 6))))

        ref = canon(ends)
        out = []
        for perm in itertools.permutations(range(3)):
            for signs in itertools.product((1, -1), repeat=3):
                S = np.zeros((3, 3))
                for i, j in enumerate(perm):
                    S[i, j] = signs[i]
                if np.linalg.det(S) < 0:
                    continue
                moved = (ends - c) @ S.T + c
                got = canon(moved)
                if got.shape == ref.shape and np.abs(got - ref).max() <= 1:
                    T = np.eye(4)
                    T[:3, :3] = S
                    T[:3, 3] = c - S @ c
                    out.append(T)
        out.sort(key=lambda T: -np.trace(T[:3, :3]))  # identity first
        return np.array(out)

    def _sample(self, spacing_m: float) -> Samples:
        pts, sid = [], []
        for i in np.nonzero(self.used)[0]:
            a, b = self.segments[i]
            L = float(np.linalg.norm(b - a))
            m = max(2, int(np.ceil(L / spacing_m)))
            t = (np.arange(m) + 0.5) / m
            pts.append(a + t[:, None] * (b - a))
            sid.append(np.full(m, i))
        seg = np.concatenate(sid)
        ant = self.is_antenna[seg]
        return Samples(np.concatenate(pts), seg, np.where(ant, self.antenna_weight, 1.0), ant)

    # ------------------------------------------------------------------ geometry
    def _box_statistics(self, n: int = 200) -> tuple[float, float]:
        """``(size_per_range, max_aspect)`` of the projected box of the used segments' end
        points over ``n`` seeded random orientations, orthographic: the median larger side
        (m at 1 m range, i.e. radians) and the 95th percentile of the ratio of its sides
        (how elongated the target's image can be, whatever the range)."""
        P = self.segments[self.used].reshape(-1, 3)
        R = Rotation.random(n, random_state=12345).as_matrix()
        Q = np.einsum("nij,pj->npi", R, P - P.mean(axis=0))
        a, b = np.ptp(Q[..., 0], axis=1), np.ptp(Q[..., 1], axis=1)
        ext = np.maximum(a, b)
        aspect = ext / np.maximum(np.minimum(a, b), 1e-9)
        return float(np.median(ext)), float(np.percentile(aspect, 95))

    def facing(self, R: Array, t: Array) -> NDArray[np.bool_]:
        """Which segments can be seen at pose(s) (R, t), before occlusion: an edge when
        one of its two faces faces the camera, a segment without normals always.

        ``R`` (3, 3) or (K, 3, 3), ``t`` (3,) or (K, 3); returns (S,) or (K, S).
        """
        Rk = np.asarray(R, dtype=float).reshape(-1, 3, 3)
        tk = np.asarray(t, dtype=float).reshape(-1, 3)
        mid = np.matmul(self._mid[None], np.swapaxes(Rk, 1, 2)) + tk[:, None]
        # n_cam . mid = n . (R^T mid): test in the model frame, no rotated normals needed
        mid_m = np.matmul(mid, Rk)  # (K, S, 3) = R^T mid per pose
        front = np.einsum("spj,ksj->ksp", self.normals, mid_m) < 0
        out = (front & self.has_normals[None]).any(axis=2) | ~self._any_normal[None]
        return out[0] if np.ndim(R) == 2 else out

    def occluded(self, points_model: Array, R: Array, t: Array,
                 margin_m: float = 1e-3) -> NDArray[np.bool_]:
        """Whether model points are hidden by the body's convex hull at pose(s) (R, t).

        ``points_model`` (M, 3); ``R`` (3, 3) or (K, 3, 3), ``t`` (3,) or (K, 3); returns
        (M,) or (K, M). The camera centre in the model frame is ``c = -R^T t``; a point is
        hidden when the segment from ``c`` to it enters the hull (slab clipping against
        every face plane) more than ``margin_m`` before reaching it.
        """
        Rk = np.asarray(R, dtype=float).reshape(-1, 3, 3)
        tk = np.asarray(t, dtype=float).reshape(-1, 3)
        c = -np.einsum("kji,kj->ki", Rk, tk)  # (K, 3)
        X = np.asarray(points_model, dtype=float).reshape(-1, 3)
        nrm, off = self.hull_eq[:, :3], self.hull_eq[:, 3]
        dirs = X[None] - c[:, None]  # (K, M, 3): segment c + s (X - c), s in [0, 1]
        num = -(c @ nrm.T + off)  # (K, F)
        den = dirs @ nrm.T  # (K, M, F)
        with np.errstate(divide="ignore", invalid="ignore"):
            sv = num[:, None, :] / den
        enter = np.where(den < 0, sv, -np.inf).max(axis=2)
        leave = np.where(den > 0, sv, np.inf).min(axis=2)
        # a face plane the segment runs parallel to: inside it or not at all (rare: the
        # full test only when some segment is parallel to some face)
        par = np.abs(den) < 1e-15
        if par.any():
            outside_par = (par & (num[:, None, :] < 0)).any(axis=2)
        else:
            outside_par = np.zeros(den.shape[:2], dtype=bool)
        L = np.sqrt(np.add.reduce(dirs * dirs, axis=2))
        s_end = 1.0 - margin_m / np.maximum(L, 1e-12)
        enter = np.maximum(enter, 0.0)
        out = (~outside_par) & (enter < leave) & (enter < s_end)
        return out[0] if np.ndim(R) == 2 else out

    def facing_weight(self, R: Array, t: Array, graze_cos: float | None = None) -> Array:
        """(K, S) how well each segment is seen at K poses, in [0, 1]: the cosine between
        the viewing ray and the normal of its best-facing face, over ``graze_cos`` and
        clipped to 1 (segments without normals: 1). An edge of a face seen at a grazing
        angle fades out instead of switching off, so that no score or fit gains by tilting
        a face just out of view."""
        graze_cos = self.graze_cos if graze_cos is None else graze_cos
        Rk = np.asarray(R, dtype=float).reshape(-1, 3, 3)
        tk = np.asarray(t, dtype=float).reshape(-1, 3)
        mid = np.matmul(self._mid[None], np.swapaxes(Rk, 1, 2)) + tk[:, None]
        # |mid| as np.linalg.norm computes it, without its overhead (this runs per pose)
        L = np.sqrt(np.add.reduce(mid * mid, axis=2, keepdims=True))
        mid_m = np.matmul(mid, Rk) / np.maximum(L, 1e-12)
        cos = -np.einsum("spj,ksj->ksp", self.normals, mid_m)  # (K, S, 2)
        cos = np.where(self.has_normals[None], cos, -1.0).max(axis=2)
        w = np.minimum(np.maximum(cos / max(graze_cos, 1e-9), 0.0), 1.0)
        return np.where(self._any_normal[None], w, 1.0)

    def visible(self, R: Array, t: Array, samples: Samples | None = None) -> Array:
        """Visibility weights (K, M) in [0, 1] of the sample points at K poses (R (K, 3, 3),
        t (K, 3)).

        Body edges and panel outlines: :meth:`facing_weight` (the facing test is exact for
        a convex body); antennas: also the convex-hull occlusion test.
        """
        smp = self.samples if samples is None else samples
        Rk = np.asarray(R, dtype=float).reshape(-1, 3, 3)
        tk = np.asarray(t, dtype=float).reshape(-1, 3)
        vis = self.facing_weight(Rk, tk)[:, smp.segment]  # (K, M)
        ant = smp.antenna_index
        if len(ant):
            occ = self.occluded(smp.antenna_points, Rk, tk)
            vis[:, ant] *= ~occ
        return vis


__all__ = ["SvdModel", "Samples", "model_groups", "panel_outlines"]
