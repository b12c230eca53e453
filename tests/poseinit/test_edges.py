"""The shared edge pieces: gradients, thin edges, nearest-edge map, directional chamfer,
projection with segment normals."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from poseinit.edges import (
    DirectionalChamfer,
    EdgeSet,
    NearestEdgeMap,
    canny_edges,
    gradient_magnitude,
    pair_edges,
    project_pinhole,
    project_with_normals,
    segment_normals,
    shift_grid,
    sobel_gradients,
    thin_edges,
)
from rigcore import geometry as g
from rigcore.optics import CameraModel

CAM = CameraModel(fx=1000.0, fy=1000.0, cx=320.0, cy=240.0, width=640, height=480)


def _step(h: int = 40, w: int = 60, col: int = 30, level: float = 100.0) -> np.ndarray:
    img = np.zeros((h, w), np.float32)
    img[:, col:] = level
    return img


def test_sobel_of_a_unit_step_is_one_per_grey_level():
    gx, gy = sobel_gradients(_step(level=1.0))
    # the 3x3 Sobel spreads a step over two columns: half a grey level each
    assert gx[20, 29] == pytest.approx(0.5) and gx[20, 30] == pytest.approx(0.5)
    assert np.abs(gy).max() == 0
    # colour: the channel with the strongest gradient wins
    col = np.zeros((40, 60, 3), np.float32)
    col[:, 30:, 1] = 50.0
    col[:, 30:, 2] = 10.0
    gxc, _ = sobel_gradients(col)
    assert gxc[20, 30] == pytest.approx(25.0)
    assert gradient_magnitude(_step(), 0.0)[20, 30] == pytest.approx(50.0)


def test_thin_and_canny_edges_lie_on_the_step():
    gx, gy = sobel_gradients(_step(), 1.0)
    e = thin_edges(gx, gy, threshold=5.0, offset=(100.0, 200.0))
    assert isinstance(e, EdgeSet) and len(e) >= 30
    # the step is between columns 29 and 30: sub-pixel position 29.5, normal +u
    assert np.allclose(e.points[:, 0], 129.5, atol=0.05)
    assert np.allclose(e.normals, [1.0, 0.0], atol=1e-6)
    c = canny_edges(gx, gy, 5.0, 10.0)
    cols = np.nonzero(c[5:-5].any(axis=0))[0]
    assert c.dtype == np.uint8 and set(cols) <= {29, 30} and len(cols) >= 1


def test_nearest_edge_map_distance_direction_and_lookup():
    edges = np.zeros((40, 60), np.uint8)
    edges[20, 10:50] = 255
    gy = np.zeros((40, 60), np.float32)
    gy[20] = 5.0
    m = NearestEdgeMap.build((100, 50, 60, 40), edges, np.zeros_like(gy), gy)
    d, n, inside = m.lookup(np.array([[130.0, 77.0], [130.0, 70.0], [10.0, 10.0]]))
    assert inside.tolist() == [True, True, False]
    assert d[0] == pytest.approx(7.0, abs=0.1) and d[1] == 0 and np.isinf(d[2])
    assert np.allclose(n[0], [0, 1])
    assert m.edge_density() == pytest.approx(40 / (40 * 60))
    empty = NearestEdgeMap.build((0, 0, 10, 10), np.zeros((10, 10), np.uint8),
                                 np.zeros((10, 10), np.float32), np.zeros((10, 10), np.float32))
    assert empty.distance.min() > 1e5


class _Points:
    def __init__(self, points, normals, box):
        self.points, self.normals, self.box = points, normals, box
        self.tree = cKDTree(points)


def test_directional_chamfer_and_pairing_take_the_parallel_edge():
    # a horizontal edge at v = 20 and a vertical one at u = 30, crossing
    h = np.column_stack([np.arange(0.0, 60.0), np.full(60, 20.0)])
    v = np.column_stack([np.full(40, 30.0), np.arange(0.0, 40.0)])
    pts = np.vstack([h, v])
    nrm = np.vstack([np.tile([0.0, 1.0], (60, 1)), np.tile([1.0, 0.0], (40, 1))])
    meas = _Points(pts, nrm, (0, 0, 60, 40))
    dc = DirectionalChamfer(meas, cap_px=10.0)
    # a sample near the vertical edge but with a horizontal edge's normal: the distance is to
    # the horizontal edge, 5 px away, not to the vertical one 1 px away
    y = np.array([[31.0, 25.0]])
    # (a 3x3 mask distance transform: within 5 % of the Euclidean distance)
    assert dc.score(y, np.array([[0.0, 1.0]]))[0] == pytest.approx(5.0, rel=0.05)
    assert dc.score(y, np.array([[1.0, 0.0]]))[0] == pytest.approx(1.0, abs=0.1)
    assert dc.score(np.array([[500.0, 500.0]]), np.array([[1.0, 0.0]]))[0] == 10.0
    # pairing: among the few nearest edge points, the nearest parallel one
    y = np.array([[45.0, 23.0], [45.0, 23.0]])
    ok, j, d, dist = pair_edges(y, np.array([[0.0, 1.0], [1.0, 0.0]]), meas, gate=8.0,
                                agreement=0.9)
    assert ok.tolist() == [True, False]
    assert np.allclose(meas.normals[j[0]], [0, 1]) and d[0] == pytest.approx(-3.0)
    assert dist[0] == pytest.approx(3.0) and np.isinf(dist[1])


def test_projection_with_normals_batched_and_single():
    T = g.make_transform(np.eye(3), np.array([0.0, 0.0, 2.0]))
    X = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    D = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    P, uv, n = project_with_normals(T[:3, :3], T[:3, 3], X, D, CAM)
    assert np.allclose(uv, [[320.0, 240.0], [370.0, 240.0]])
    # a segment along x has an image normal along v, one along y a normal along u
    assert np.allclose(np.abs(n), [[0.0, 1.0], [1.0, 0.0]])
    Rk = np.stack([np.eye(3), g.rot_z(np.pi / 2)[:3, :3]])
    Pk, uvk, nk = project_with_normals(Rk, T[:3, 3], X, D, CAM)
    assert uvk.shape == (2, 2, 2) and np.allclose(uvk[0], uv)
    assert np.allclose(np.abs(nk[1, 0]), [1.0, 0.0])  # x turned onto y
    seg = np.array([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]])
    assert np.allclose(np.abs(segment_normals(seg, Rk, np.tile(T[:3, 3], (2, 1)), CAM)),
                       [[[0.0, 1.0]], [[1.0, 0.0]]])
    assert np.isnan(project_pinhole(np.array([0.0, 0.0, -1.0]), CAM)).all()


def test_fast_paths_give_the_plain_expressions_bit_for_bit() -> None:
    """The rewritten hot paths (flat gathers in NearestEdgeMap.lookup, project_pinhole
    written into its output, _unit_normals without np.linalg.norm) give exactly the values
    of the plain numpy expressions they replace, NaN, points behind the camera, samples
    outside the box and batched shapes included."""
    from poseinit.edges import _unit_normals

    rng = np.random.default_rng(3)
    # lookup: a box inside maps of its own size, batched (K, M, 2) samples, some outside
    edges = (rng.random((40, 60)) > 0.97).astype(np.uint8) * 255
    gx = rng.normal(size=(40, 60)).astype(np.float32)
    gy = rng.normal(size=(40, 60)).astype(np.float32)
    m = NearestEdgeMap.build((100, 50, 60, 40), edges, gx, gy)
    uv = rng.uniform([90.0, 40.0], [170.0, 100.0], size=(5, 30, 2))
    uv[0, 0] = np.nan
    d, n, inside = m.lookup(uv)
    cu, cv = np.rint(uv[..., 0] - 100), np.rint(uv[..., 1] - 50)
    ok = np.isfinite(cu) & np.isfinite(cv) & (cu >= 0) & (cu < 60) & (cv >= 0) & (cv < 40)
    ci, ri = np.where(ok, cu, 0).astype(np.intp), np.where(ok, cv, 0).astype(np.intp)
    assert np.array_equal(inside, ok) and 0 < ok.sum() < ok.size
    assert np.array_equal(d, np.where(ok, m.distance[ri, ci], np.inf))
    assert np.array_equal(n, m.nearest_dir[ri, ci])
    # project_pinhole: fx x / z + cx per point, NaN at or behind the camera
    P = rng.normal(size=(4, 25, 3))
    P[..., 2] = np.abs(P[..., 2]) + 0.5
    P[0, :3, 2] = [0.0, -1.0, 1e-7]
    uvp = project_pinhole(P, CAM)
    with np.errstate(divide="ignore", invalid="ignore"):
        ref = np.stack([CAM.fx * P[..., 0] / P[..., 2] + CAM.cx,
                        CAM.fy * P[..., 1] / P[..., 2] + CAM.cy], axis=-1)
    ref[P[..., 2] <= 1e-6] = np.nan
    assert np.array_equal(uvp, ref, equal_nan=True) and np.isnan(uvp[0, :3]).all()
    assert project_pinhole(np.zeros((0, 3)), CAM).shape == (0, 2)
    # _unit_normals: the unit vector turned by +90 deg, zero vectors stay zero
    v = rng.normal(size=(3, 40, 2))
    v[0, 0] = 0.0
    u = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    assert np.array_equal(_unit_normals(v), np.stack([-u[..., 1], u[..., 0]], axis=-1))
    assert not np.any(_unit_normals(v)[0, 0])


def test_shifted_scores_equal_the_scores_of_shifted_samples() -> None:
    """score_shifted is an index-offset shortcut of score(uv + shift): the same values for
    samples inside the box, near its border and far outside, at every shift up to
    MAX_SHIFT_PX (and, through the fallback, for shifts that are not whole pixels)."""
    rng = np.random.default_rng(3)
    box = (100, 50, 120, 80)
    pts = np.column_stack([rng.uniform(100, 220, 300), rng.uniform(50, 130, 300)])
    nrm = rng.normal(size=(300, 2))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    dc = DirectionalChamfer(SimpleNamespace(points=pts, normals=nrm, box=box), cap_px=7.0)
    # samples from far outside (both sides) through the border band to the inside
    uv = np.column_stack([rng.uniform(-200, 500, (4, 250)).ravel(),
                          rng.uniform(-200, 400, (4, 250)).ravel()]).reshape(4, 250, 2)
    uv[0, :40] = [[99.6, 49.6]] + rng.uniform(-40, 40, (40, 2))  # around the box's corner
    nn = rng.normal(size=(4, 250, 2))
    S = DirectionalChamfer.MAX_SHIFT_PX
    s = np.arange(-S, S + 1, 8, dtype=float)
    grid = np.stack(np.meshgrid(s, s), -1).reshape(-1, 2)
    want = dc.score(uv[:, None] + grid[None, :, None], nn[:, None])
    got = dc.score_shifted(uv, nn, grid)
    assert got.shape == want.shape == (4, len(grid), 250)
    assert np.array_equal(got, want)
    assert (want < 7.0).any() and (want == 7.0).any()  # both edges and the cap were hit
    # per-row shifts (..., G, 2), and precomputed bins
    offs = grid[None, :5] + np.array([[[1.0, -2.0]], [[0, 0]], [[3, 3]], [[-S + 8, S - 8]]])
    assert np.array_equal(dc.score_shifted(uv, None, offs, bins=dc.bins(nn)),
                          dc.score(uv[:, None] + offs[:, :, None], nn[:, None]))
    # shifts the offset table cannot take fall back to the direct lookup
    frac = np.array([[0.5, 0.0], [2.0 * S, 0.0]])
    assert np.array_equal(dc.score_shifted(uv, nn, frac),
                          dc.score(uv[:, None] + frac[None, :, None], nn[:, None]))


def test_shift_grid_is_the_square_grid_du_fastest_and_read_only() -> None:
    g3 = shift_grid(3, 3)
    assert g3.tolist() == [[-3, -3], [0, -3], [3, -3], [-3, 0], [0, 0], [3, 0],
                           [-3, 3], [0, 3], [3, 3]]
    # whole steps from 0 either way: symmetric, and 0 in it, also when the step does not
    # divide the half-width (a grid from -half would miss the unshifted pose)
    assert shift_grid(12, 5).shape == (25, 2)
    assert sorted(set(shift_grid(12, 5)[:, 0])) == [-10, -5, 0, 5, 10]
    assert sorted(set(shift_grid(5, 2)[:, 1])) == [-4, -2, 0, 2, 4]
    assert shift_grid(4, 2).tolist() == [[u, v] for v in (-4, -2, 0, 2, 4)
                                         for u in (-4, -2, 0, 2, 4)]
    assert shift_grid(3, 3) is g3 and not g3.flags.writeable
