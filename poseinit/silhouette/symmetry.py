"""The body's symmetries, and telling symmetric poses apart by the target's appendages.

The CubeSat's body is a box (100 x 100 x 227 mm for the 2U): its silhouette is the same
under the box's rotation symmetries about its centre (the model origin), eight of them for
a square cross-section (the dihedral group D4), four for three different sides (D2). A
silhouette matched on the body alone is therefore ambiguous up to these rotations; only
the appendages (antennas, marker spheres on their posts) break the tie. After the pose has
been aligned on the body, every symmetric variant ``T @ S`` is scored by how well its
appendages land on image edges: points sampled along the antenna centre lines (thin
strips: their two edges run parallel to the line, within half the strip's width) and
around the marker spheres' outlines, each counted when an image edge with the same
direction lies within a small gate.

References
----------
Chiodini et al., Sec. II-B (silhouette matching) and Fig. 2a (the antennas that make the
model asymmetric); the symmetry groups of a rectangular box (D2h, D4h; rotations only).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from poseinit.edges import segment_samples, shift_grid
from poseinit.silhouette.refine import MeasuredEdges, pair_edges
from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.target import TargetModel

__all__ = ["body_symmetries", "AppendageSamples", "appendage_samples", "appendage_tests",
           "appendage_support", "appendage_score"]


def body_symmetries(size_m: NDArray, rel_tol: float = 0.02) -> list[NDArray[np.float64]]:
    """Rotations (3x3, model frame) that map a centred box of ``size_m`` onto itself.

    The signed axis permutations with determinant +1 that only exchange axes of equal
    length (within ``rel_tol``); the identity first. Four for three different sides, eight
    for a square cross-section, 24 for a cube.
    """
    s = np.asarray(size_m, dtype=float).reshape(3)
    out = []
    for perm in itertools.permutations(range(3)):
        if not all(abs(s[perm[i]] - s[i]) <= rel_tol * max(s[i], 1e-12) for i in range(3)):
            continue
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            for i in range(3):
                R[i, perm[i]] = signs[i]
            if np.linalg.det(R) > 0:
                out.append(R)
    out.sort(key=lambda R: -np.trace(R))  # identity (trace 3) first
    return out


@dataclass(frozen=True)
class AppendageSamples:
    """Points of the appendages, model frame: antenna centre-line samples with their line
    directions, marker sphere centres with the radius."""

    line_points: NDArray[np.float64]  # (P, 3)
    line_dirs: NDArray[np.float64]  # (P, 3) unit
    sphere_centres: NDArray[np.float64]  # (M, 3)
    sphere_radius_m: float
    tape_width_m: float = 0.004  # the antenna strips' width (the model's spec when known)


def appendage_samples(model: TargetModel, spacing_m: float = 0.006) -> AppendageSamples:
    """Samples of the model's antennas (every ``spacing_m``) and its marker spheres."""
    segs = model.segments_of("antenna")
    pts, dirs = [], []
    for a, b in segs:
        s = segment_samples(a, b, spacing_m)
        if s is None:
            continue
        pts.append(s[0])
        dirs.append(np.repeat(s[1][None], len(s[0]), axis=0))
    P = np.vstack(pts) if pts else np.zeros((0, 3))
    D = np.vstack(dirs) if dirs else np.zeros((0, 3))
    spec = getattr(model, "spec", None)
    widths = [a.width_mm * 1e-3 for a in getattr(spec, "antennas", ())] if spec else []
    return AppendageSamples(line_points=P, line_dirs=D, sphere_centres=model.markers_model,
                            sphere_radius_m=float(model.marker_radius_m),
                            tape_width_m=float(np.median(widths)) if widths else 0.004)


def _project(camera: CameraModel, P: NDArray) -> NDArray:
    return camera.project(P, distort=False)


def appendage_tests(T: NDArray, samples: AppendageSamples, camera: CameraModel,
                    box: tuple[int, int, int, int]) -> tuple[NDArray, NDArray]:
    """Image points (K, 2) and normals (K, 2) where the appendages at pose T have edges.

    Antenna samples on both sides of the projected centre line (a strip's two edges, half
    the tape width apart), sphere samples at 12 points of the projected outline;
    ``camera`` is the pinhole camera of the undistorted image. Points outside ``box`` are
    left out.
    """
    u0, v0, w, h = box
    tests_xy, tests_n = [], []
    if len(samples.line_points):
        P = g.transform_points(T, samples.line_points)
        Q = P + 0.01 * (samples.line_dirs @ T[:3, :3].T)
        ok = (P[:, 2] > 0) & (Q[:, 2] > 0)
        a, b = _project(camera, P[ok]), _project(camera, Q[ok])
        d = b - a
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        n = np.column_stack([-d[:, 1], d[:, 0]])
        zc = P[ok, 2]
        half = np.maximum(0.5 * samples.tape_width_m * camera.fx / zc, 1.0)[:, None]  # px
        tests_xy += [a + half * n, a - half * n]
        tests_n += [n, n]
    if len(samples.sphere_centres):
        C = g.transform_points(T, samples.sphere_centres)
        C = C[C[:, 2] > 0]
        c2 = _project(camera, C)
        r = samples.sphere_radius_m * camera.fx / C[:, 2]
        ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (12, 2)
        tests_xy.append((c2[:, None, :] + r[:, None, None] * ring[None]).reshape(-1, 2))
        tests_n.append(np.tile(ring, (len(c2), 1)))
    if not tests_xy:
        return np.zeros((0, 2)), np.zeros((0, 2))
    xy = np.vstack(tests_xy)
    nn = np.vstack(tests_n)
    inside = ((xy[:, 0] >= u0) & (xy[:, 0] < u0 + w) & (xy[:, 1] >= v0) & (xy[:, 1] < v0 + h)
              & np.isfinite(xy).all(axis=1))
    return xy[inside], nn[inside]


def appendage_support(T: NDArray, samples: AppendageSamples, camera: CameraModel,
                      measured: MeasuredEdges, gate_px: float = 2.5,
                      agreement: float = 0.8) -> float:
    """Fraction of the appendage test points (:func:`appendage_tests`) at pose T that have a
    parallel image edge within ``gate_px``; 0 when nothing is tested."""
    xy, nn = appendage_tests(T, samples, camera, measured.box)
    if not len(xy):
        return 0.0
    ok, _, _, _ = pair_edges(xy, nn, measured, gate_px, agreement)
    return float(ok.mean())


def appendage_score(T: NDArray, samples: AppendageSamples, camera: CameraModel,
                    chamfer, shift_px: int = 3) -> float:
    """Mean capped directional-chamfer distance of the appendage test points at pose T
    (:class:`poseinit.silhouette.wireframe.DirectionalChamfer`; lower is better), at the
    best image shift within ``+-shift_px`` (a body aligned a pixel or two off would misplace
    the thin antennas), the cap when nothing is tested."""
    xy, nn = appendage_tests(T, samples, camera, chamfer.box)
    if not len(xy):
        return float(chamfer.cap)
    return float(chamfer.score_shifted(xy, nn, shift_grid(int(shift_px))).mean(axis=1).min())
