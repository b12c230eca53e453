"""How well a pose explains the image edges: edge support scores and edge refinement.

:class:`EdgeEvidence` holds, for the crop of one frame, the thinned edge map of both
streams as a :class:`poseinit.edges.NearestEdgeMap` (the chamfer distance of any pixel to
the nearest edge and that edge's direction, shared with the silhouette method) and the
frame's pixel scale.

* :func:`score_poses` projects the visible model sample points (:class:`SvdModel`) at
  many poses at once and measures the *edge support*: the weighted fraction of visible
  points with an image edge within ``support_px`` whose gradient is perpendicular to the
  projected model edge within ``support_angle_deg`` (an oriented chamfer test), and the
  mean truncated chamfer distance.
* :func:`refine_edges` refines one pose against the image edges (the moving-edges scheme
  of model-based trackers): along the projected normals of every visible model segment
  it finds the image line of the right orientation near the prediction, then each
  sample's sub-pixel edge position on it, and Levenberg-Marquardt with a Huber loss (the
  shared core :func:`rigcore.lsq.levenberg_marquardt`) minimises the point-to-line
  distances along the normals over the 6-dof pose; the search is repeated with a
  shrinking range. It uses only the image, the intrinsics and the model.

All pixels are undistorted (pinhole ``camera``); arrays are indexed ``[row, col]`` of the
crop whose offset is ``box[:2]``.

References
----------
Barrow et al., "Parametric correspondence and chamfer matching", IJCAI 1977; Borgefors,
"Hierarchical chamfer matching", PAMI 10(6), 1988 (chamfer distance on a distance
transform).
Harris, "Tracking with rigid models" (RAPiD), in Active Vision, MIT Press 1992; Drummond
and Cipolla, "Real-time visual tracking of complex structures", PAMI 24(7), 2002
(search along the normals of the projected model edges and least squares on the pose).
Sharma, Ventura and D'Amico 2018, Sec. III-E (refinement of the pose on the fit error
between image and model features).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.edges import NearestEdgeMap, project_pinhole, segment_normals
from poseinit.svd.model import Samples, SvdModel
from rigcore.config import check_limits, limits
from rigcore.lsq import levenberg_marquardt, robust_loss, so3_exp
from rigcore.optics import CameraModel

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ScoreOptions:
    """Options of the edge-support score and the edge refinement (px at the reference
    extent, multiplied by the frame's scale, except where said).

    Attributes
    ----------
    support_px : a model point is supported by an image edge this near ...
    support_angle_deg : ... whose gradient is this close to the projected model normal.
    antenna_share : share of the antennas' support in the edge support (see
        :func:`score_poses`).
    antenna_min_points : fewest (weighted) visible antenna points for that share to count.
    chamfer_cap_px : distances are truncated here in the mean chamfer distance.
    refine_radii_px : search ranges (along the normals) of the final refinement's steps.
    quick_radii_px : search ranges of the quick refinement of the best few hypotheses
        (wider: an unrefined hypothesis is further off).
    refine_min_gradient : weakest gradient (grey levels per px, not scaled) taken as an
        edge by the refinement.
    refine_angle_deg : largest angle between an image gradient and the model normal.
    refine_huber_px : Huber loss scale of the refinement (not scaled).
    refine_prior_sigma : the line search prefers lines near the prediction with a Gaussian
        of this fraction of the search range.
    refine_steps : Gauss-Newton steps per search radius.
    refine_antenna_weight : factor on the antennas' weight in the refinement (a bent or
        misaligned antenna of the real target would pull the whole pose).
    refine_exclusive : two parallel model segments may not take the same image line (see
        ``_shared_lines``).
    refine_relative : along one search line, only gradients of at least this fraction of
        the line's strongest count as edges; the nearest of them is taken.
    refine_lm_iterations : Levenberg-Marquardt iterations (:func:`rigcore.lsq.
        levenberg_marquardt`, Huber loss) on one step's correspondences.
    """

    # ranges declared with the fields, checked by rigcore.config.check_limits
    support_px: float = field(default=3.0, metadata=limits(gt=0, unit="px"))
    antenna_share: float = 0.35
    antenna_min_points: float = 6.0
    support_angle_deg: float = field(default=25.0, metadata=limits(gt=0, unit="deg"))
    chamfer_cap_px: float = field(default=10.0, metadata=limits(gt=0, unit="px"))
    refine_radii_px: tuple[float, ...] = (8.0, 6.0, 4.0, 3.0, 2.5)
    quick_radii_px: tuple[float, ...] = (12.0, 8.0, 5.0)
    refine_min_gradient: float = 4.0
    refine_angle_deg: float = field(default=30.0, metadata=limits(gt=0, unit="deg"))
    refine_huber_px: float = field(default=1.5, metadata=limits(gt=0, unit="px"))
    refine_prior_sigma: float = field(default=0.35, metadata=limits(gt=0))
    refine_steps: int = 2
    refine_antenna_weight: float = 1.0
    refine_exclusive: bool = True
    refine_relative: float = 0.3
    refine_lm_iterations: int = 2

    def __post_init__(self) -> None:
        check_limits(self)
        if not self.refine_radii_px or any(r <= 0 for r in self.refine_radii_px):
            raise ValueError("refine_radii_px must be a non-empty tuple of radii > 0")


@dataclass
class EdgeEvidence(NearestEdgeMap):
    """The edge evidence of one crop: a :class:`poseinit.edges.NearestEdgeMap` (box, edge
    map, distance to and direction of the nearest edge, gradients) and the frame's
    pixel-threshold ``scale`` factor."""

    scale: float = 1.0

    @classmethod
    def build(cls, box: tuple[int, int, int, int], edges: NDArray[np.uint8],
              gx: NDArray[np.float32], gy: NDArray[np.float32],
              scale: float = 1.0) -> EdgeEvidence:
        """The nearest-edge map of ``edges`` (:meth:`NearestEdgeMap.build`) with ``scale``."""
        m = NearestEdgeMap.build(box, edges, gx, gy)
        return cls(m.box, m.edges, m.distance, m.nearest_dir, m.gx, m.gy, float(scale))


def score_poses(R: Array, t: Array, model: SvdModel, camera: CameraModel, ev: EdgeEvidence,
                options: ScoreOptions | None = None, coarse: bool = False,
                chunk: int = 256) -> tuple[Array, Array, Array]:
    """Edge support of K poses (see the module docstring).

    Parameters
    ----------
    R : (K, 3, 3), t : (K, 3) the poses ``T_cam_model``.
    model, camera (pinhole), ev, options : as named.
    coarse : use the model's coarse samples (for ranking many unrefined hypotheses).
    chunk : poses scored per vectorised block (bounds the memory).

    Returns
    -------
    support : (K,) edge support: ``(1 - share) * body + share * antennas``, each the
        weighted fraction of its visible points supported by image edges (points
        projecting outside the crop count as unsupported); ``share`` is
        ``antenna_share`` when at least ``antenna_min_points`` (weighted) antenna points
        are visible, else 0.
    chamfer : (K,) weighted mean truncated chamfer distance, px.
    n_visible : (K,) weighted number of visible model points.
    """
    o = options or ScoreOptions()
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=float).reshape(-1, 3)
    K = len(R)
    if K == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    if K > chunk:
        parts = [score_poses(R[i:i + chunk], t[i:i + chunk], model, camera, ev, o, coarse, chunk)
                 for i in range(0, K, chunk)]
        return tuple(np.concatenate([p[j] for p in parts]) for j in range(3))
    smp = model.coarse_samples if coarse else model.samples
    X = smp.points
    seg = smp.segment
    w = smp.weight
    vis = model.visible(R, t, smp)
    P = np.matmul(X[None], np.swapaxes(R, -1, -2)) + t[:, None, :]
    uv = project_pinhole(P, camera)
    dist, ndir, inside = ev.lookup(uv)  # ndir (K, M, 2)
    nrm = segment_normals(model.segments, R, t, camera)[:, seg]  # (K, M, 2)
    # the sum over the two components written out (the values np.sum gives, cheaper)
    align = np.abs(ndir[..., 0] * nrm[..., 0] + ndir[..., 1] * nrm[..., 1])
    s = ev.scale
    ok = inside & (dist <= o.support_px * s) & (align >= np.cos(np.radians(o.support_angle_deg)))
    wv = vis * w[None, :]
    nvis = wv.sum(axis=1)
    # body (edges, panels) and antennas apart: the antennas are the only part that tells
    # the body's symmetric poses apart, so they get a fixed share of the score
    ant = smp.antenna[None, :]
    wb, wa = wv * ~ant, wv * ant
    nb, na = wb.sum(axis=1), wa.sum(axis=1)
    body = (ok * wb).sum(axis=1) / np.maximum(nb, 1e-9)
    anten = (ok * wa).sum(axis=1) / np.maximum(na, 1e-9)
    share = np.where(na >= o.antenna_min_points, o.antenna_share, 0.0)
    support = (1.0 - share) * body + share * anten
    cap = o.chamfer_cap_px * s
    dd = np.where(inside, np.minimum(dist, cap), cap)
    chamfer = (dd * wv).sum(axis=1) / np.maximum(nvis, 1e-9)
    support[nb <= 0] = 0.0
    chamfer[nvis <= 0] = cap
    return support, chamfer, nvis


def _shared_lines(ends: Array, nrm: Array, a: Array, b: Array, ok: NDArray[np.bool_],
                  tol_px: float = 1.5) -> NDArray[np.bool_]:
    """Which segments lose an image line to another segment (S,) bool.

    Two parallel, overlapping model segments (a silhouette edge and the panel outline a
    rail's width inside it) that chose the same image line cannot both be on it: when one
    side's edge is invisible (a dark face against a dark background) the other line is
    the only one in reach. The segment whose prediction is further from the shared line
    gives it up (it contributes no residuals this step).
    """
    S = len(ends)
    if S < 2:
        return np.zeros(S, bool)
    p0 = ends[:, 0] + a[:, None] * nrm
    p1 = ends[:, 1] + b[:, None] * nrm
    d = p1 - p0
    L = np.sqrt(np.add.reduce(d * d, axis=1))  # np.linalg.norm's values, less overhead
    d = d / np.maximum(L, 1e-9)[:, None]
    parallel = np.abs(d @ d.T) > np.cos(np.radians(3.0))
    # distance of j's chosen line's end points from i's chosen line
    w0 = p0[None, :, :] - p0[:, None, :]
    w1 = p1[None, :, :] - p0[:, None, :]
    dist = np.maximum(np.abs(w0[..., 0] * d[:, None, 1] - w0[..., 1] * d[:, None, 0]),
                      np.abs(w1[..., 0] * d[:, None, 1] - w1[..., 1] * d[:, None, 0]))
    # the dot products with d written out (the values einsum gives, at less cost)
    dx, dy = d[:, None, 0], d[:, None, 1]
    s0 = w0[..., 0] * dx + w0[..., 1] * dy
    s1 = w1[..., 0] * dx + w1[..., 1] * dy
    overlap = (np.minimum(np.maximum(s0, s1), L[:, None]) - np.maximum(np.minimum(s0, s1), 0.0)
               > 0.3 * np.minimum(L[:, None], L[None, :]))
    same = parallel & overlap & (dist <= tol_px) & ok[:, None] & ok[None, :]
    np.fill_diagonal(same, False)
    shift = np.abs(a) + np.abs(b)
    loses = same & (shift[:, None] > shift[None, :])
    return loses.any(axis=1)


def _bilinear(img: NDArray[np.float32], u: Array, v: Array) -> Array:
    """Bilinear samples of ``img`` at crop coordinates (any shape), 0 outside."""
    mx = np.ascontiguousarray(u, dtype=np.float32)
    my = np.ascontiguousarray(v, dtype=np.float32)
    shape = mx.shape
    out = cv2.remap(img, mx.reshape(-1, 1), my.reshape(-1, 1), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(shape).astype(float)


def marker_support(R: Array, t: Array, markers_model: Array, radius_m: float,
                   model: SvdModel, camera: CameraModel, ev: EdgeEvidence,
                   min_gradient: float = 4.0, n_ring: int = 16,
                   angle_deg: float = 30.0) -> Array:
    """How well the target's marker spheres are seen at K poses: (K,) in [0, 1], NaN when
    none is visible.

    A marker (a sphere of ``radius_m`` on a post, off the body: the one thing besides the
    antennas that is not symmetric under the body's symmetries) images as a disc; at each
    pose, each visible marker (in front of the camera, not behind the body's hull) is
    sampled on ``n_ring`` points of its outline, and the fraction of them with a gradient
    of at least ``min_gradient`` within ``angle_deg`` of the radial direction is its
    support; the mean over visible markers is returned.
    """
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=float).reshape(-1, 3)
    K = len(R)
    out = np.full(K, np.nan)
    if len(markers_model) == 0 or K == 0:
        return out
    P = np.einsum("kij,mj->kmi", R, markers_model) + t[:, None, :]  # (K, M, 3)
    vis = (P[..., 2] > 1e-3) & ~model.occluded(markers_model, R, t)
    z = np.maximum(P[..., 2], 1e-3)
    uv = project_pinhole(P, camera)  # (K, M, 2)
    r_px = np.sqrt(camera.fx * camera.fy) * radius_m / z  # (K, M)
    a = np.linspace(0.0, 2 * np.pi, int(n_ring), endpoint=False)
    d = np.stack([np.cos(a), np.sin(a)], axis=1)  # (n, 2)
    q = uv[:, :, None, :] + r_px[..., None, None] * d[None, None]  # (K, M, n, 2)
    u0, v0 = ev.box[0], ev.box[1]
    gx = _bilinear(ev.gx, q[..., 0] - u0, q[..., 1] - v0)
    gy = _bilinear(ev.gy, q[..., 0] - u0, q[..., 1] - v0)
    mag = np.hypot(gx, gy)
    radial = np.abs(gx * d[None, None, :, 0] + gy * d[None, None, :, 1])
    ok = (mag >= min_gradient) & (radial >= np.cos(np.radians(angle_deg)) * mag)
    frac = ok.mean(axis=2)  # (K, M)
    # a marker too small to have an outline, or outside the crop, says nothing
    vis &= (r_px >= 1.5) & np.isfinite(uv).all(axis=-1)
    n = vis.sum(axis=1)
    has = n > 0
    out[has] = (frac * vis).sum(axis=1)[has] / n[has]
    return out


@dataclass
class EdgeFit:
    """Outcome of :func:`refine_edges`.

    Attributes
    ----------
    R, t : the refined pose.
    rms_px : RMS of the point-to-edge distances of the matched points at the last step.
    matched_fraction : weighted fraction of visible points that found an edge (last step).
    iterations : Gauss-Newton steps taken.
    """

    R: Array
    t: Array
    rms_px: float
    matched_fraction: float
    iterations: int


def refine_edges(R: Array, t: Array, model: SvdModel, camera: CameraModel, ev: EdgeEvidence,
                 options: ScoreOptions | None = None,
                 radii_px: tuple[float, ...] | None = None, coarse: bool = False,
                 steps: int | None = None) -> EdgeFit:
    """Refine a pose against the image edges (see the module docstring).

    Parameters
    ----------
    R : (3, 3), t : (3,) initial ``T_cam_model``.
    model, camera (pinhole), ev, options : as named.
    radii_px : the search ranges of the steps (default ``options.refine_radii_px``).
    coarse : use the model's coarse samples (a quick refinement of a rough pose).
    steps : Gauss-Newton steps per search range (default ``options.refine_steps``).

    Returns
    -------
    EdgeFit (the initial pose back when too few edges are found).

    References
    ----------
    Harris 1992; Drummond and Cipolla 2002; Sharma, Ventura and D'Amico 2018, Sec. III-E.
    """
    o = options or ScoreOptions()
    R = np.array(R, dtype=float)
    t = np.array(t, dtype=float)
    s = ev.scale
    cos_tol = np.cos(np.radians(o.refine_angle_deg))
    smp = model.coarse_samples if coarse else model.samples
    rms, frac, it = float("nan"), 0.0, 0
    for radius in (o.refine_radii_px if radii_px is None else radii_px):
        r = max(1.0, radius * s)
        for _ in range(int(o.refine_steps if steps is None else steps)):
            step_out = _edge_step(R, t, model, camera, ev, o, r, cos_tol, smp)
            if step_out is None:
                break
            R, t, rms, frac = step_out
            it += 1
    return EdgeFit(R, t, rms, frac, it)


@lru_cache(maxsize=64)
def _search_grid(r: float, prior_sigma: float) -> tuple[float, int, Array, Array, Array, Array]:
    """The line search's grid at radius ``r`` (px) with the prior's relative width
    ``prior_sigma`` (the only inputs it depends on): ``(step, m, tau, A, B, prior)`` (see
    :func:`_edge_step`), read-only."""
    step = max(1.0, r / 6.0)
    m = max(2, int(np.ceil(r / step)))
    tau = np.arange(-m, m + 1) * step
    A_, B_ = np.meshgrid(tau, tau, indexing="ij")
    A_, B_ = A_.ravel(), B_.ravel()
    prior = np.exp(-0.5 * (A_**2 + B_**2) / (prior_sigma * r) ** 2)
    for a in (tau, A_, B_, prior):
        a.flags.writeable = False
    return step, m, tau, A_, B_, prior


def _edge_step(R: Array, t: Array, model: SvdModel, camera: CameraModel, ev: EdgeEvidence,
               o: ScoreOptions, r: float, cos_tol: float, smp: Samples):
    """One search-and-solve step of :func:`refine_edges` at search radius ``r`` (px).

    Per visible segment, the image line near its projection is searched as a pair of
    normal offsets ``(a, b)`` at its two ends (a grid over ``[-r, r]^2``): the line whose
    samples collect the most gradient of the right orientation, weighted towards the
    prediction (one line per segment: scattered clutter cannot pull single samples
    away). Each sample's residual is then the sub-pixel position of its own gradient peak
    next to that line.
    """
    # this runs some thousand times per frame: small-array numpy idioms are chosen for
    # their overhead, computing the same values as the plain ones
    X = smp.points
    u0, v0, W, H = ev.box
    visw = model.visible(R[None], t[None], smp)[0]
    vis = visw > 0
    Xv = X[vis]
    q = Xv @ R.T  # rotated model points
    P = q + t
    if len(P) < 6 or (P[:, 2] <= 1e-6).any():
        return None
    uv = project_pinhole(P, camera)
    seg = smp.segment[vis]
    ends_uv = project_pinhole(np.einsum("ij,spj->spi", R, model.segments) + t, camera)  # (S, 2, 2)
    d = ends_uv[:, 1] - ends_uv[:, 0]
    Ls = np.sqrt(np.add.reduce(d * d, axis=1))
    d = d / np.maximum(Ls, 1e-9)[:, None]
    nrm_s = np.empty_like(d)
    nrm_s[:, 0] = -d[:, 1]
    nrm_s[:, 1] = d[:, 0]
    nrm = nrm_s[seg]
    e0, ds = uv - ends_uv[seg, 0], d[seg]
    frac = (e0[:, 0] * ds[:, 0] + e0[:, 1] * ds[:, 1]) / np.maximum(Ls[seg], 1e-9)
    frac = np.minimum(np.maximum(frac, 0.0), 1.0)
    ant_v = smp.antenna[vis]
    wv = visw[vis] * smp.weight[vis] * np.where(ant_v, o.refine_antenna_weight, 1.0)
    step, m, tau, A_, B_, prior = _search_grid(float(r), float(o.refine_prior_sigma))
    n0, n1 = nrm[:, 0, None], nrm[:, 1, None]
    qu = uv[:, None, 0] - u0 + tau[None, :] * n0
    qv = uv[:, None, 1] - v0 + tau[None, :] * n1
    gxs = _bilinear(ev.gx, qu, qv)
    gys = _bilinear(ev.gy, qu, qv)
    resp = np.abs(gxs * n0 + gys * n1)
    mag = np.hypot(gxs, gys)
    resp = np.where((resp >= o.refine_min_gradient) & (resp >= cos_tol * mag), resp, 0.0)
    inside = (qu[:, m] >= 1) & (qu[:, m] < W - 2) & (qv[:, m] >= 1) & (qv[:, m] < H - 2)
    resp[~inside] = 0.0
    # per segment: best (a, b) on the grid; tau_i = a (1 - f_i) + b f_i
    na = len(tau)
    n = len(P)
    # all samples at once: val[i, g] = resp_i(a_g (1 - f_i) + b_g f_i), linear interpolation
    # the (n, G) arrays are the bulk of a step: computed in place where the expression
    # allows (the same operations on the same operands, fewer temporaries)
    fc = frac[:, None]
    ti = A_[None, :] * (1 - fc)  # (n, G)
    ti += B_[None, :] * fc
    pos = ti - tau[0]
    pos /= step
    i0 = np.floor(pos).astype(np.intp)
    np.maximum(i0, 0, out=i0)
    np.minimum(i0, na - 2, out=i0)
    w1 = pos - i0
    np.maximum(w1, 0.0, out=w1)
    np.minimum(w1, 1.0, out=w1)
    # resp[i, i0[i, g]] and resp[i, i0[i, g] + 1] as flat gathers (2-D fancy indexing
    # costs several times more)
    flat = resp.ravel()
    i0 += (np.arange(n) * na)[:, None]
    val = flat.take(i0)
    val *= 1 - w1
    hi = flat[1:].take(i0)
    hi *= w1
    val += hi
    # summed per segment (the samples are ordered by segment, so the runs of equal
    # segment indices are what np.unique would find)
    start = np.flatnonzero(np.concatenate(([True], seg[1:] != seg[:-1])))
    count = np.empty_like(start)
    count[:-1] = start[1:] - start[:-1]
    count[-1] = n - start[-1]
    ns = len(start)
    inv = np.repeat(np.arange(ns), count)
    tot = np.add.reduceat(val, start, axis=0)  # (S', G)
    gbest = np.argmax(tot * prior[None, :], axis=1)
    good_seg = (tot[np.arange(ns), gbest] > 0) & (count >= 3)
    if o.refine_exclusive:
        useg = seg[start]
        good_seg &= ~_shared_lines(ends_uv[useg], nrm_s[useg], A_[gbest], B_[gbest], good_seg)
    g_i = gbest[inv]
    nn = np.arange(n)
    gsel = nn * val.shape[1] + g_i
    hit = good_seg[inv] & (val.take(gsel) >= o.refine_min_gradient)
    line_off = ti.take(gsel)
    # sub-pixel: each sample's own gradient peak next to the chosen line (parabola through
    # the strongest of the three grid samples nearest to it and its two neighbours)
    j0 = np.rint((line_off - tau[0]) / step).astype(np.intp)
    np.maximum(j0, 1, out=j0)
    np.minimum(j0, na - 2, out=j0)
    rowb = nn * na
    jb = rowb + j0
    c3 = np.stack([flat.take(jb - 1), flat.take(jb), flat.take(jb + 1)], axis=1)
    jm = j0 + (np.argmax(c3, axis=1) - 1)
    np.maximum(jm, 1, out=jm)
    np.minimum(jm, na - 2, out=jm)
    jb = rowb + jm
    y0, y1, y2 = flat.take(jb - 1), flat.take(jb), flat.take(jb + 1)
    den = y0 - 2.0 * y1 + y2
    curved = den < -1e-9
    sub = np.where(curved, 0.5 * (y0 - y2) / np.where(curved, den, -1.0), 0.0)
    peak = tau[jm] + np.minimum(np.maximum(sub, -0.5), 0.5) * step
    fine = np.abs(peak - line_off) <= 1.5 * step
    offset = np.where(hit, np.where(fine, peak, line_off), np.nan)
    found = np.isfinite(offset)
    if np.count_nonzero(found) < 6:
        return None
    n_f = nrm[found]
    edge_uv = uv[found] + offset[found, None] * n_f  # the image edge point of each sample
    wv_f = wv[found]
    wts = wv_f * hit[found]
    prob = _PointToLine(Xv[found], edge_uv, n_f, wts, camera, o.refine_huber_px)
    x0 = _Pose(R, t)
    cost0 = prob.cost(x0)
    res, rob = x0.r, x0.w
    # a few LM iterations on these correspondences; the next step searches them anew
    fit = levenberg_marquardt(prob, x0, max_iterations=int(o.refine_lm_iterations),
                              cost0=cost0)
    wt = wts * rob
    rms = float(np.sqrt(np.sum(wt * res**2) / max(wt.sum(), 1e-12)))
    matched = float(wv_f.sum() / max(wv.sum(), 1e-12))
    return fit.x.R, fit.x.t, rms, matched


@dataclass
class _Pose:
    """LM state: ``T_cam_model`` as (R, t), with what the cost computed there."""

    R: Array
    t: Array
    r: Array | None = None  # signed point-to-line residuals, px
    w: Array | None = None  # robust weights rho'(r^2)
    P: Array | None = None  # camera-frame points


class _PointToLine:
    """Weighted, robust point-to-line distances of projected model points to image edge
    lines (through ``edge_uv`` along normal ``n``): the problem of one refinement step for
    :func:`rigcore.lsq.levenberg_marquardt`. The pose update is ``R <- exp([w]x) R,
    t <- t + dt``."""

    def __init__(self, X: Array, edge_uv: Array, n: Array, weights: Array,
                 camera: CameraModel, huber_px: float) -> None:
        self.X, self.edge, self.n, self.wts = X, edge_uv, n, weights
        self.cam, self.huber = camera, float(huber_px)
        self._n0, self._n1 = n[:, 0], n[:, 1]
        self._e0, self._e1 = edge_uv[:, 0], edge_uv[:, 1]

    def cost(self, x: _Pose) -> float:
        P = self.X @ x.R.T + x.t
        z = P[:, 2]
        if (z <= 1e-6).any():
            return float("inf")
        # project_pinhole's pixels (every point is in front here), minus the edge point,
        # along the normal
        cam = self.cam
        u = cam.fx * P[:, 0] / z + cam.cx
        v = cam.fy * P[:, 1] / z + cam.cy
        x.r = self._n0 * (u - self._e0) + self._n1 * (v - self._e1)
        rho, x.w = robust_loss(x.r**2, "huber", self.huber)
        x.P = P
        return float(np.sum(self.wts * rho))

    def normal_equations(self, x: _Pose) -> tuple[Array, Array]:
        P, q, n = x.P, x.P - x.t, self.n
        z = P[:, 2]
        fx, fy = self.cam.fx, self.cam.fy
        n0, n1 = n[:, 0], n[:, 1]
        # J = [q x jp, jp] written into one array (the values np.cross and column_stack
        # would give, without their overhead); dP/domega = -[q]x  ->  q x jp
        J = np.empty((len(P), 6))
        j0, j1, j2 = J[:, 3], J[:, 4], J[:, 5]
        np.divide(n0 * fx, z, out=j0)
        np.divide(n1 * fy, z, out=j1)
        np.divide(-(n0 * fx * P[:, 0] + n1 * fy * P[:, 1]), z**2, out=j2)
        q0, q1, q2 = q[:, 0], q[:, 1], q[:, 2]
        np.subtract(q1 * j2, q2 * j1, out=J[:, 0])
        np.subtract(q2 * j0, q0 * j2, out=J[:, 1])
        np.subtract(q0 * j1, q1 * j0, out=J[:, 2])
        w = self.wts * x.w
        return J.T @ (J * w[:, None]), J.T @ (w * x.r)

    def retract(self, x: _Pose, step: Array) -> _Pose:
        return _Pose(so3_exp(step[:3]) @ x.R, x.t + step[3:])

    def step_scale(self, x: _Pose) -> float:
        return float(np.linalg.norm(x.t))


__all__ = ["ScoreOptions", "EdgeEvidence", "EdgeFit", "score_poses", "refine_edges",
           "marker_support"]
