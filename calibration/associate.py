"""2D-3D association of detected markers with the marker field.

Two ways in:

* **From a rough first pose** (:func:`associate_with_prior`): the nominal camera
  placement or a previous calibration, composed with the support pose the mocap
  measured, predicts where each marker appears. Detections within a generous
  prior gate of a prediction are putative matches (one marker may have several);
  P3P-RANSAC (``rigcore.pnp``) over them finds the pose that explains most of
  them, which a rough prior alone cannot (a 2 deg bracket error moves the image
  by ~50 px, comparable to the marker spacing).
* **Without a prior** (:func:`associate_without_prior`): a search over P3P
  hypotheses. Triplets of well-spread detections are paired with every ordered
  triplet of markers; each P3P solution (``rigcore.pnp.p3p_batch``, all at once)
  is scored by how many markers it projects within the gate of a detection.
  Two different assignments that explain the detections equally well make the
  image ambiguous.

Both end the same way (:func:`match_at_pose`): markers are projected at the
pose, detections assigned by the Hungarian method within a tight gate, and a
marker whose second-nearest detection is nearly as close as its nearest is
ambiguous and left out.

References
----------
Chiodini et al., Sec. III, calibration step (2): association of the 3D markers
with their images through a first rough pose.
Persson and Nordberg, "Lambda Twist", ECCV 2018 (P3P).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from rigcore import geometry as g
from rigcore import pnp
from rigcore.config import check_limits, limits
from rigcore.optics import CameraModel

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class AssociationOptions:
    """Settings of the association (pixels).

    Attributes
    ----------
    gate_px : a detection matches a marker's prediction at the final pose within this.
    prior_gate_px : putative matches around the rough prior's predictions.
    ambiguity_ratio : a match is ambiguous when another detection lies within
        ``ambiguity_ratio`` times the matched distance (and within the gate).
    min_matches : fewest matched markers for a usable image.
    ransac_threshold_px : inlier threshold of P3P-RANSAC on the putative matches.
    max_triplets : detection triplets tried by the prior-less search.
    search_detections : strongest detections the prior-less search draws triplets from.
    image_margin_px : markers predicted closer than this to the border are not expected.
    """

    # ranges declared with the fields, checked by rigcore.config.check_limits
    gate_px: float = field(default=6.0, metadata=limits(gt=0, unit="px"))
    prior_gate_px: float = 150.0
    ambiguity_ratio: float = field(default=3.0, metadata=limits(ge=1))
    min_matches: int = field(default=6, metadata=limits(ge=4, doc="P3P plus a check"))
    ransac_threshold_px: float = 4.0
    max_triplets: int = 80
    search_detections: int = 10
    image_margin_px: float = 8.0

    def __post_init__(self) -> None:
        check_limits(self)
        if not self.prior_gate_px >= self.gate_px:
            raise ValueError(f"need prior_gate_px >= gate_px, got {self.prior_gate_px} < {self.gate_px}")


@dataclass
class Association:
    """Matches of one image.

    Attributes
    ----------
    ok : whether the image has an unambiguous association with enough matches.
    status : "ok", "no_detections", "too_few", "ambiguous" or "no_pose".
    reason : a sentence for people ("" when ok).
    detection_index, marker_index : (K,) matched pairs.
    T_cam_world : (4, 4) the pose the final matching used (NaN if none).
    ambiguous_markers : markers left out because two detections competed for them.
    n_expected : markers predicted inside the image at that pose.
    """

    ok: bool
    status: str
    reason: str = ""
    detection_index: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    marker_index: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    T_cam_world: Array = field(default_factory=lambda: np.full((4, 4), np.nan))
    ambiguous_markers: list[int] = field(default_factory=list)
    n_expected: int = 0

    @property
    def n_matched(self) -> int:
        return int(len(self.marker_index))


def _check(uv: ArrayLike, markers: ArrayLike) -> tuple[Array, Array]:
    U = np.asarray(uv, dtype=float)
    X = np.asarray(markers, dtype=float)
    if U.ndim != 2 or U.shape[1] != 2:
        raise ValueError(f"detections must be (N, 2) pixels, got {U.shape}")
    if X.ndim != 2 or X.shape[1] != 3 or len(X) < 3:
        raise ValueError(f"markers must be (M, 3) with M >= 3, got {X.shape}")
    if not (np.all(np.isfinite(U)) and np.all(np.isfinite(X))):
        raise ValueError("detections and markers must be finite")
    return U, X


def _cross2(a: Array, b: Array) -> float:
    """z component of the cross product of two 2D vectors (twice the signed triangle area)."""
    return float(a[0] * b[1] - a[1] * b[0])


def _predict(camera: CameraModel, T_cam_world: Array, X: Array, margin: float) -> tuple[Array, NDArray[np.bool_]]:
    P = g.transform_points(T_cam_world, X)
    uv = camera.project(P)
    return uv, (P[:, 2] > 0) & camera.in_image(uv, margin)


def match_at_pose(
    detections_uv: ArrayLike,
    markers_world: ArrayLike,
    T_cam_world: ArrayLike,
    camera: CameraModel,
    options: AssociationOptions | None = None,
) -> Association:
    """Assign detections to the markers predicted at a pose (Hungarian, gated, ambiguity-checked).

    Parameters
    ----------
    detections_uv : (N, 2) marker centres, distorted pixels.
    markers_world : (M, 3) marker positions, metres (world).
    T_cam_world : (4, 4) the pose to predict with.
    """
    opts = options or AssociationOptions()
    U, X = _check(detections_uv, markers_world)
    T = np.asarray(T_cam_world, dtype=float)
    pred, expected = _predict(camera, T, X, opts.image_margin_px)
    n_exp = int(expected.sum())
    if len(U) == 0:
        return Association(False, "no_detections", "no markers were detected in the image",
                           T_cam_world=T, n_expected=n_exp)
    D = np.linalg.norm(pred[:, None, :] - U[None, :, :], axis=2)  # (M, N)
    D = np.where(np.isfinite(D), D, 1e9)
    big = 1e6
    C = np.where(D <= opts.gate_px, D, big)
    rows, cols = linear_sum_assignment(C)
    good = C[rows, cols] < big
    rows, cols = rows[good], cols[good]
    amb: list[int] = []
    keep = np.ones(len(rows), dtype=bool)
    for k, (j, i) in enumerate(zip(rows, cols, strict=True)):
        d = D[j, i]
        lim = min(opts.gate_px, max(opts.ambiguity_ratio * d, 0.5))
        others_det = np.sum(D[j, :] <= lim) - 1
        others_mark = np.sum(D[:, i] <= lim) - 1
        if others_det > 0 or others_mark > 0:
            amb.append(int(j))
            keep[k] = False
    rows, cols = rows[keep], cols[keep]
    order = np.argsort(rows)
    a = Association(True, "ok", "", cols[order].astype(np.intp), rows[order].astype(np.intp), T,
                    sorted(amb), n_exp)
    if a.n_matched < opts.min_matches:
        a.ok = False
        if amb and a.n_matched + len(amb) >= opts.min_matches:
            a.status = "ambiguous"
            a.reason = (f"ambiguous association: markers {sorted(amb)} each have two detections "
                        f"(or two markers share one) within {opts.gate_px:g} px, leaving "
                        f"{a.n_matched} unambiguous matches (need {opts.min_matches})")
        else:
            a.status = "too_few"
            a.reason = (f"only {a.n_matched} of {len(U)} detections match a marker within "
                        f"{opts.gate_px:g} px (need {opts.min_matches}; {n_exp} markers expected in view)")
    return a


def _distinct_pairs(di: IntArray, mj: IntArray) -> int:
    """How many one-to-one matches putative pairs can give at most (distinct detections/markers)."""
    return min(len(np.unique(di)), len(np.unique(mj)))


def _ransac_pose(U: Array, X: Array, di: IntArray, mj: IntArray, camera: CameraModel,
                 opts: AssociationOptions, rng: np.random.Generator) -> pnp.PoseResult:
    """P3P-RANSAC over putative pairs; the caller checks ``_distinct_pairs(di, mj) >= 4`` first."""
    n = _distinct_pairs(di, mj)
    if n < 4:
        raise ValueError(f"P3P-RANSAC needs 4 distinct pairs, got {n}")
    ro = pnp.RansacOptions(max_reproj_error_px=opts.ransac_threshold_px,
                           min_inliers=min(opts.min_matches, n))
    return pnp.estimate_pose_ransac(X[mj], U[di], camera, ro, rng)


def associate_with_prior(
    detections_uv: ArrayLike,
    markers_world: ArrayLike,
    T_cam_world_prior: ArrayLike,
    camera: CameraModel,
    options: AssociationOptions | None = None,
    rng: np.random.Generator | int | None = None,
) -> Association:
    """Match detections to markers starting from a rough pose (see the module docstring).

    Parameters
    ----------
    detections_uv : (N, 2) marker centres, distorted pixels.
    markers_world : (M, 3) marker positions in the world, metres.
    T_cam_world_prior : (4, 4) rough camera pose (e.g. ``inv(T_world_support @ T_support_cam_prior)``).
    camera : camera model of the image.
    rng : seed or generator of the RANSAC sampling.
    """
    opts = options or AssociationOptions()
    U, X = _check(detections_uv, markers_world)
    T0 = np.asarray(T_cam_world_prior, dtype=float)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise ValueError(f"T_cam_world_prior must be a finite (4, 4) transform, got shape {T0.shape}")
    r = np.random.default_rng(rng)
    if len(U) == 0:
        return Association(False, "no_detections", "no markers were detected in the image",
                           T_cam_world=T0)
    pred, _ = _predict(camera, T0, X, -opts.prior_gate_px)
    D = np.linalg.norm(pred[:, None, :] - U[None, :, :], axis=2)
    mj, di = np.nonzero(np.isfinite(D) & (D <= opts.prior_gate_px))
    n_pairs = _distinct_pairs(di, mj)
    if n_pairs < 4:
        return Association(False, "too_few",
                           f"only {n_pairs} detections lie within {opts.prior_gate_px:g} px of a "
                           f"marker predicted by the prior pose ({len(U)} detected; 4 are needed "
                           "for a pose): the prior pose is far off or the markers are out of view",
                           T_cam_world=T0)
    res = _ransac_pose(U, X, di, mj, camera, opts, r)
    if not res.success:
        return Association(False, "no_pose", f"no pose explains the putative matches ({res.reason})",
                           T_cam_world=T0)
    return match_at_pose(U, X, res.T_cam_model, camera, opts)


def associate_without_prior(
    detections_uv: ArrayLike,
    markers_world: ArrayLike,
    camera: CameraModel,
    options: AssociationOptions | None = None,
    rng: np.random.Generator | int | None = None,
) -> Association:
    """Match detections to markers with no pose prior: a search over P3P hypotheses.

    Detection triplets (from the ``search_detections`` first detections, the
    better-spread half in a seeded random order) are each paired with all ordered marker triplets; the
    P3P solutions are scored by the number of markers projecting within
    ``gate_px`` of some detection. A different assignment scoring as well as the
    best makes the image ambiguous. The winner is polished by P3P-RANSAC + LM on
    its matches and re-matched by :func:`match_at_pose`.
    """
    opts = options or AssociationOptions()
    U, X = _check(detections_uv, markers_world)
    r = np.random.default_rng(rng)
    if len(U) == 0:
        return Association(False, "no_detections", "no markers were detected in the image")
    if len(U) < 3:
        return Association(False, "too_few", f"only {len(U)} detections: a P3P search needs 3")
    M = len(X)
    perms = np.array([(a, b, c) for a in range(M) for b in range(M) for c in range(M)
                      if a != b and b != c and a != c], dtype=np.intp)
    top = U[: opts.search_detections]
    tri = list(combinations(range(len(top)), 3))
    area = [abs(_cross2(top[b] - top[a], top[c] - top[a])) for a, b, c in tri]
    # large triangles condition P3P well, but the very largest tend to pick up
    # stray detections at the image corners: take them in a seeded shuffle of
    # the better-spread half
    order = np.argsort(area)[::-1]
    order = order[: max(1, (len(order) + 1) // 2)]
    tri = [tri[k] for k in r.permutation(order)[: opts.max_triplets]]
    need = max(opts.min_matches, int(np.ceil(0.6 * min(len(U), M))))
    best = None
    for t3 in tri:
        y = camera.bearing(top[list(t3)])
        R, t, valid = pnp.p3p_batch(np.repeat(y[None], len(perms), axis=0), X[perms])
        Rv, tv = R[valid], t[valid]
        if len(Rv) == 0:
            continue
        P = np.einsum("kab,mb->kma", Rv, X) + tv[:, None, :]
        uv = camera.project(P.reshape(-1, 3)).reshape(len(Rv), M, 2)
        front = P[..., 2] > 0
        d = np.linalg.norm(uv[:, :, None, :] - U[None, None, :, :], axis=3)  # (K, M, N)
        d = np.where(np.isfinite(d), d, np.inf)
        nearest = d.min(axis=2)
        hit = (nearest <= opts.gate_px) & front
        score = hit.sum(axis=1)
        k = int(np.argmax(score))
        if score[k] < need:
            continue
        # distinct assignments among the top-scoring hypotheses
        which = d.argmin(axis=2)
        assignments = {}
        for kk in np.flatnonzero(score >= score[k]):
            key = frozenset((int(j), int(which[kk, j])) for j in np.flatnonzero(hit[kk]))
            assignments.setdefault(key, kk)
        if len(assignments) > 1:
            best = ("ambiguous", score[k], len(assignments))
            continue
        Tk = g.make_transform(Rv[k], tv[k])
        pairs = np.flatnonzero(hit[k])
        di = which[k, pairs].astype(np.intp)
        if _distinct_pairs(di, pairs) >= 4:
            res = _ransac_pose(U, X, di, pairs.astype(np.intp), camera, opts, r)
            if res.success:
                Tk = res.T_cam_model
        return match_at_pose(U, X, Tk, camera, opts)
    if best is not None:
        return Association(False, "ambiguous",
                           f"ambiguous association: {best[2]} different assignments of markers to "
                           f"detections explain {best[1]} detections equally well (symmetric marker "
                           "layout?); give a prior pose or break the symmetry")
    return Association(False, "too_few",
                       f"no P3P hypothesis explains {need} or more of the {len(U)} detections "
                       f"within {opts.gate_px:g} px: too few markers detected, or the detections "
                       "are not the marker field")
