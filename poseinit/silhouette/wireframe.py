"""Pose alignment on image edges with the model's wireframe (no rendering).

The silhouette of a box constrains some rotations weakly (turning it about its long axis
barely changes its outline), and in a cluttered scene the nearest edge of an outline point
is often a background edge. The wireframe (the body's twelve edges and the antenna centre
lines, :attr:`rigcore.target.TargetModel.segments`) adds the edges between two visible faces,
which the image shows too (two faces lit differently), and which pin the rotation. At a
pose, a body edge is visible when one of its two faces faces the camera (exact for the
convex body); antennas always count. Visible segments are sampled every few millimetres;
each sample, projected, is paired with the nearest image edge whose direction agrees
(:func:`poseinit.silhouette.refine.pair_edges`) within a gate; the target is the sample
moved along the image edge's normal by the signed distance (point-to-line), and
Levenberg-Marquardt with a Huber loss moves the pose; the gate shrinks over the iterations.

The score of a pose (lower is better) is the mean, over the visible samples, of the
distance to the paired edge, capped: the oriented chamfer distance of the wireframe.

References
----------
Harris and Stennett, "RAPiD - A Video Rate Object Tracker", BMVC 1990, and Drummond and
Cipolla, "Real-Time Visual Tracking of Complex Structures", IEEE TPAMI 24(7), 2002 (model
edges sampled and matched along their normals); Chen and Medioni 1992 (point-to-plane).
Chiodini et al., Sec. III, eq. (1) (LM on the reprojection error).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from poseinit.edges import DirectionalChamfer, project_with_normals, segment_samples, shift_grid
from poseinit.silhouette.refine import MeasuredEdges, pair_edges
from rigcore import geometry as g
from rigcore.config import check_limits, limits
from rigcore.optics import CameraModel
from rigcore.pnp import LMOptions, refine_pose
from rigcore.target import TargetModel

__all__ = ["Wireframe", "WireframeOptions", "with_rail_edges", "WireframeFit", "wireframe_of", "fit_wireframe",
           "wireframe_score", "wireframe_scores", "DirectionalChamfer", "local_search",
           "explained_search"]


@dataclass(frozen=True)
class Wireframe:
    """Samples of the model's wireframe segments (model frame, metres).

    Attributes
    ----------
    points : (P, 3) sample points.
    dirs : (P, 3) unit direction of the segment each sample belongs to.
    normals : (P, 2, 3) the segment's two face normals (zeros: always visible).
    antenna : (P,) bool, the sample lies on an antenna.
    """

    points: NDArray[np.float64]
    dirs: NDArray[np.float64]
    normals: NDArray[np.float64]
    antenna: NDArray[np.bool_]

    def visible(self, T: NDArray) -> NDArray[np.bool_]:
        """(P,) which samples lie on a segment with a face towards the camera at T."""
        R, t = T[:3, :3], T[:3, 3]
        P = self.points @ R.T + t
        has, always = self._has_normals()
        # n . P with n = R n_model: (R^T P) . n_model, one product per sample
        Pm = P @ R  # camera position relative to the sample, in model axes (negated)
        facing = np.matmul(self.normals, Pm[:, :, None])[..., 0] < 0
        return ((facing & has).any(axis=1) | always) & (P[:, 2] > 0)

    def _has_normals(self) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        c = self.__dict__.get("_has")
        if c is None:
            has = np.linalg.norm(self.normals, axis=2) > 0.5
            c = (has, ~has.any(axis=1))
            object.__setattr__(self, "_has", c)
        return c


def with_rail_edges(model: TargetModel) -> TargetModel:
    """The model with its rails' inner edges in the wireframe (kind ``rail_edge``), when its
    YAML description has rails: the lines 8.5 mm from the corners where the bright rails
    meet the panels, a strong image edge that pins the rotation about the long axis."""
    spec = model.spec
    if spec is None or spec.wireframe.rail_edges:
        return model
    from rigcore.target import build_target  # base layer: the model's own builder

    wf = dataclasses.replace(spec.wireframe, rail_edges=True)
    return build_target(dataclasses.replace(spec, wireframe=wf), source=model.source)


def wireframe_of(model: TargetModel, spacing_m: float = 0.004,
                 kinds: tuple[str, ...] = ("edge", "antenna", "rail_edge")) -> Wireframe:
    """Sample the model's wireframe segments of the given kinds every ``spacing_m``.

    The samples stop half a spacing short of the segment ends (corners are where two
    edges meet and the image edge direction is ill-defined). A ``rail_edge`` keeps only the
    normal of the envelope face it lies on (the other face is the 1 mm step).
    """
    pts, dirs, nrm, ant = [], [], [], []
    for (a, b), n2, kind in zip(model.segments, model.segment_normals, model.segment_kind,
                                strict=True):
        if kind not in kinds:
            continue
        s = segment_samples(a, b, spacing_m)
        if s is None:
            continue
        k = len(s[0])
        pts.append(s[0])
        dirs.append(np.repeat(s[1][None], k, axis=0))
        n2 = np.array(n2, dtype=float)
        if kind == "rail_edge":
            mid = 0.5 * (a + b)
            n2[n2 @ mid <= 0] = 0.0
        nrm.append(np.repeat(n2[None], k, axis=0))
        ant.append(np.full(k, kind == "antenna"))
    if not pts:
        raise ValueError(f"the model has no wireframe segments of kinds {kinds}")
    return Wireframe(points=np.vstack(pts), dirs=np.vstack(dirs), normals=np.vstack(nrm),
                     antenna=np.concatenate(ant))


@dataclass(frozen=True)
class WireframeOptions:
    """Options of :func:`fit_wireframe`.

    Attributes
    ----------
    gates_px : pairing gate of each round, pixels (shrinking).
    iterations_per_gate : LM runs per gate.
    agreement : smallest |cos| between a sample's normal and its image edge's.
    min_pairs : fewest pairs for an LM run.
    cap_px : distance cap of the score.
    lm : LM options (Huber loss on the point-to-line targets).
    """

    gates_px: tuple[float, ...] = (12.0, 8.0, 5.0, 3.0, 2.0)
    iterations_per_gate: int = field(default=2, metadata=limits(ge=1))
    agreement: float = 0.85
    min_pairs: int = field(default=20, metadata=limits(ge=6))
    cap_px: float = 4.0
    # each LM run is followed by a new pairing: it need not converge further than 1e-4
    lm: LMOptions = field(default_factory=lambda: LMOptions(max_iterations=8, loss="huber",
                                                            loss_scale_px=1.0, cost_tol=1e-4))

    def __post_init__(self) -> None:
        if not self.gates_px or min(self.gates_px) <= 0:
            raise ValueError("gates_px must be positive")
        check_limits(self)


@dataclass
class WireframeFit:
    """Outcome of :func:`fit_wireframe`: the pose, LM runs, pairs of the last run, and the
    score at the final pose (oriented chamfer, px; fraction of samples within 1.5 px;
    explained edge, see :func:`wireframe_scores`)."""

    T_cam_model: NDArray[np.float64]
    iterations: int
    pairs: int
    chamfer_px: float
    support: float
    explained: float = 0.0


def _project_samples(wf: Wireframe, T: NDArray, camera: CameraModel,
                     sel: NDArray[np.bool_]) -> tuple[NDArray, NDArray, NDArray]:
    X = wf.points[sel]
    P = g.transform_points(T, X)
    Q = P + 0.005 * (wf.dirs[sel] @ T[:3, :3].T)
    # the points and their tangent ends in one projection (the same per-point arithmetic)
    xq = camera.project(np.concatenate([P, Q]), distort=False)
    x = xq[: len(P)]
    d = xq[len(P):] - x
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return X, x, np.column_stack([-d[:, 1], d[:, 0]])


def wireframe_score(T: NDArray, wf: Wireframe, camera: CameraModel, measured: MeasuredEdges,
                    cap_px: float = 4.0, agreement: float = 0.85,
                    use: NDArray[np.bool_] | None = None) -> tuple[float, float]:
    """(oriented chamfer px, support) of the visible wireframe samples at pose T.

    ``use`` restricts the samples (e.g. the body only). Returns ``(cap_px, 0)`` when no
    sample is visible. See :func:`wireframe_scores` for the explained-edge score as well.
    """
    ch, sup, _ = wireframe_scores(T, wf, camera, measured, cap_px, agreement, use)
    return ch, sup


def wireframe_scores(T: NDArray, wf: Wireframe, camera: CameraModel, measured: MeasuredEdges,
                     cap_px: float = 4.0, agreement: float = 0.85,
                     use: NDArray[np.bool_] | None = None,
                     neutral_px: float = 2.0) -> tuple[float, float, float]:
    """(oriented chamfer px, support, explained edge) of the visible samples at pose T.

    The chamfer and the support are means over the samples visible at T, so a pose that
    turns a face with faint edges out of view scores better for hiding it. The explained
    edge, ``sum over the visible samples of (neutral_px - min(d, cap_px))``, counts what a
    pose explains: a sample closer than ``neutral_px`` to its edge adds, a farther one
    takes away. Poses that show the same samples rank alike under both; between poses
    that show different ones it compares them fairly (the sample spacing is fixed on the
    model, so it is a length of explained wireframe, in samples).
    """
    sel = wf.visible(T) if use is None else (wf.visible(T) & use)
    if not sel.any():
        return float(cap_px), 0.0, 0.0
    _, x, n = _project_samples(wf, T, camera, sel)
    ok, _, _, dist = pair_edges(x, n, measured, cap_px, agreement)
    dist = np.where(ok, np.minimum(dist, cap_px), cap_px)
    return (float(dist.mean()), float(np.mean(dist <= 1.5)),
            float(np.sum(float(neutral_px) - dist)))


def fit_wireframe(T_init: NDArray, wf: Wireframe, camera: CameraModel,
                  measured: MeasuredEdges, options: WireframeOptions | None = None,
                  use: NDArray[np.bool_] | None = None) -> WireframeFit:
    """Align the wireframe with the image edges from ``T_init`` (see the module docstring).

    ``camera`` is the pinhole camera of the undistorted image; ``use`` restricts the samples
    (e.g. ``~wf.antenna`` to align the body alone).
    """
    o = options or WireframeOptions()
    T = np.array(T_init, dtype=float)
    runs, n_pairs = 0, 0
    for gate in o.gates_px:
        for _ in range(int(o.iterations_per_gate)):
            sel = wf.visible(T) if use is None else (wf.visible(T) & use)
            if sel.sum() < o.min_pairs:
                break
            X, x, n = _project_samples(wf, T, camera, sel)
            ok, j, d, _ = pair_edges(x, n, measured, gate, o.agreement)
            if ok.sum() < o.min_pairs:
                break
            target = x[ok] + d[ok, None] * measured.normals[j[ok]]
            r = refine_pose(T, X[ok], target, camera, o.lm)
            runs += 1
            if not r.success:
                break
            T = r.T_cam_model
            n_pairs = int(ok.sum())
    ch, sup, expl = wireframe_scores(T, wf, camera, measured, o.cap_px, o.agreement, use)
    return WireframeFit(T_cam_model=T, iterations=runs, pairs=n_pairs, chamfer_px=ch,
                        support=sup, explained=expl)


@functools.lru_cache(maxsize=8)
def _step_rotations(step_deg: float) -> NDArray[np.float64]:
    """The 27 rotations by ``{-1, 0, 1} * step_deg`` about the camera axes (27, 3, 3)."""
    a = np.radians(step_deg)
    steps = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)],
                     dtype=float) * a
    R = np.stack([g.from_rotvec(r)[:3, :3] for r in steps])
    R.setflags(write=False)
    return R


def local_search(T: NDArray, wf: Wireframe, camera: CameraModel, chamfer: DirectionalChamfer,
                 use: NDArray[np.bool_] | None = None, step_deg: float = 5.0,
                 shift_px: int = 12, shift_step_px: int = 3,
                 range_steps: tuple[float, ...] = ()) -> tuple[NDArray, float]:
    """Best pose near T by directional chamfer: image shifts, range, then small rotations.

    First the 2D shift (a translation across the line of sight) in ``+-shift_px`` with the
    given step; then the range: the model moved along the line of sight of its origin by
    each relative change in ``range_steps`` (the image of the model scales about its
    origin's image, to first order), each with a shift refinement of one step; then the
    26 rotations by ``{-1, 0, 1} * step_deg`` about the camera axes
    (about the model origin), each with a shift refinement of one step around the best.
    Returns the best pose and its mean capped distance.
    """
    sel = wf.visible(T) if use is None else (wf.visible(T) & use)
    if sel.sum() < 6:
        return T, chamfer.cap
    X = wf.points[sel]
    D = wf.dirs[sel]
    Rs = _step_rotations(float(step_deg)) @ T[:3, :3]  # (27, 3, 3), identity at 13
    _, x, n = project_with_normals(Rs, T[:3, 3], X, D, camera)  # (27, P, 2)
    b = chamfer.bins(n)  # the orientation bins once for the three scorings below
    grid = shift_grid(shift_px, shift_step_px)  # (G, 2)
    sc0 = chamfer.score_shifted(x[13], None, grid, bins=b[13]).mean(axis=1)
    g0 = grid[int(np.argmin(sc0))]
    fine = shift_grid(1)
    if range_steps:
        o = np.array([camera.fx * T[0, 3] / T[2, 3] + camera.cx,
                      camera.fy * T[1, 3] / T[2, 3] + camera.cy])
        ks = np.asarray(range_steps, dtype=float)
        xs = o + (x[13][None] - o) / (1.0 + ks)[:, None, None]  # (S, P, 2)
        offs = g0 + fine * shift_step_px
        scs = chamfer.score_shifted(xs, None, offs, bins=b[13]).mean(axis=2)  # (S, 9)
        si, ki = np.unravel_index(int(np.argmin(scs)), scs.shape)
        if float(scs[si, ki]) < float(sc0.min()):
            # the range that fits better: move along the line of sight, search from there
            T = np.array(T, dtype=float)
            T[:3, 3] *= 1.0 + float(ks[si])
            _, x, n = project_with_normals(Rs, T[:3, 3], X, D, camera)
            b = chamfer.bins(n)
            sc0 = np.append(sc0, float(scs[si, ki]))
            g0 = offs[ki]
            grid = np.vstack([grid, g0])
    offs = g0 + fine * shift_step_px  # (9, 2)
    sc = chamfer.score_shifted(x, None, offs, bins=b).mean(axis=2)  # (27, 9)
    r, k = np.unravel_index(int(np.argmin(sc)), sc.shape)
    best = float(sc[r, k])
    if best >= float(sc0.min()):
        r, off, best = 13, g0, float(sc0.min())
    else:
        off = offs[k]
    Tb = g.make_transform(Rs[r], T[:3, 3])
    z = float(T[2, 3])
    Tb[:3, 3] += np.array([off[0] * z / camera.fx, off[1] * z / camera.fy, 0.0])
    return Tb, best


def explained_search(T: NDArray, wf: Wireframe, camera: CameraModel,
                     chamfer: DirectionalChamfer, step_deg: float = 6.0, shift_px: int = 4,
                     shift_step_px: int = 2, neutral_px: float = 2.0
                     ) -> tuple[NDArray, float]:
    """Best pose near T by the explained edge (:func:`wireframe_scores`), visibility per pose.

    The 27 rotations by ``{-1, 0, 1} * step_deg`` about the camera axes (about the model
    origin), each at the image shifts in ``+-shift_px``; every candidate scores the
    samples visible at ITS pose (:func:`local_search` keeps those visible at T, so it
    cannot bring back a face that T turned out of view). Returns the best pose and its
    explained edge (higher is better).
    """
    R0, t0 = T[:3, :3], T[:3, 3]
    Rs = _step_rotations(float(step_deg)) @ R0  # (27, 3, 3)
    P, x, n = project_with_normals(Rs, t0, wf.points, wf.dirs, camera)  # (27, N, ...)
    has, always = wf._has_normals()
    Pm = np.matmul(P, Rs)  # the samples' camera-frame positions, model axes
    facing = np.matmul(Pm[:, :, None, :], np.swapaxes(wf.normals, -1, -2)[None])[:, :, 0] < 0
    vis = ((facing & has).any(axis=2) | always) & (P[..., 2] > 0)  # (27, N)
    x = np.where(vis[..., None], x, -1e6)  # hidden samples: off the image, masked below
    grid = shift_grid(shift_px, shift_step_px)  # (G, 2)
    dist = chamfer.score_shifted(x, n, grid)  # (27, G, N)
    expl = np.where(vis[:, None], float(neutral_px) - dist, 0.0).sum(axis=2)  # (27, G)
    r, k = np.unravel_index(int(np.argmax(expl)), expl.shape)
    Tb = g.make_transform(Rs[r], t0)
    z = float(t0[2])
    Tb[:3, 3] += np.array([grid[k, 0] * z / camera.fx, grid[k, 1] * z / camera.fy, 0.0])
    return Tb, float(expl[r, k])
