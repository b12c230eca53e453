"""Tests of the z-buffer rasterizer against analytic projections.

Set-up: the rig's ZED camera model (1920 x 1080, fx = 1400 px, k1 = -0.17) and boxes
or the 2U CubeSat at about 1.6 m, as on the rig. The coverage rule is exact (a pixel
is covered when its centre's ray hits a triangle), so mask comparisons against
analytic polygons are pixel-exact except for pixels within 1e-6 px of an edge.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from rigcore import geometry as g
from rigcore.optics import CameraModel, zed_hd1080_nominal
from rigcore.render import (
    mask_from_render,
    point_from_depth,
    project_mesh_silhouette,
    ray_map,
    render,
)
from rigcore.target import _box_mesh, load_target

CAM = zed_hd1080_nominal()
PIN = CAM.without_distortion()


def box(size=(0.10, 0.08, 0.227)):
    return _box_mesh(np.zeros(3), size)


def pose(rx=0.5, ry=0.8, rz=0.2, t=(0.04, -0.03, 1.63)):
    return g.compose(g.translation(t), g.rot_z(rz), g.rot_y(ry), g.rot_x(rx))


def hull(uv):
    """Convex hull (K, 2) of points, counter-clockwise in (u, v), float64."""
    return uv[ConvexHull(uv).vertices]


def hull_polygon(V, T, camera, distort=False):
    return hull(camera.project(g.transform_points(T, V), distort=distort))


def polygon_area_centroid(P):
    x, y = P[:, 0], P[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    A = cross.sum() / 2
    return abs(A), np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * A)


def signed_distance(P, pts):
    """Signed distance (px) of points (N, 2) to the convex polygon P (K, 2): exact inside
    (> 0), negative outside (a lower bound of the distance there)."""
    P = hull(P)
    a, b = P, np.roll(P, -1, axis=0)
    d = b - a
    n = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1, keepdims=True)
    # scipy's 2-D hulls are counter-clockwise in a right-handed (x, y) frame
    return ((np.asarray(pts, float)[:, None, :] - a[None]) * n[None]).sum(axis=2).min(axis=1)


def bbox_pixels(P, pad=3):
    u0, v0 = np.floor(P.min(axis=0)).astype(int) - pad
    u1, v1 = np.ceil(P.max(axis=0)).astype(int) + pad
    uu, vv = np.meshgrid(np.arange(u0, u1 + 1), np.arange(v0, v1 + 1))
    return uu.ravel(), vv.ravel()


@pytest.fixture(scope="module")
def cubesat():
    return load_target("cubesat_2u")


# ------------------------------------------------------------------ coverage


@pytest.mark.parametrize("T", [pose(), pose(1.2, -0.4, 2.0, (-0.3, 0.1, 1.4))])
def test_mask_matches_projected_box_pinhole(T):
    V, F = box()
    res = render(V, F, T, PIN, distort=False)
    P = hull_polygon(V, T, PIN)
    area, centroid = polygon_area_centroid(P)
    vv, uu = np.nonzero(res.mask)
    # lattice-point count and centroid of a ~200 px polygon: within ~1 px of the analytic
    assert abs(len(uu) - area) < 0.01 * area
    np.testing.assert_allclose([uu.mean(), vv.mean()], centroid, atol=0.2)
    # pixel-exact: every pixel in the box is covered iff its centre is inside the polygon
    u, v = bbox_pixels(P)
    d = signed_distance(P, np.column_stack([u, v]))
    clear = np.abs(d) > 1e-3
    assert np.array_equal(res.mask[v, u][clear], (d > 0)[clear])


def test_mask_matches_distorted_projection():
    """With distortion, a pixel is covered iff its undistorted position is in the pinhole
    polygon: the render is consistent with CameraModel.project / normalize."""
    V, F = box()
    T = pose(t=(0.45, 0.25, 1.5))  # off-centre, where the distortion is several pixels
    res = render(V, F, T, CAM, distort=True)
    P_pin = hull_polygon(V, T, PIN)
    P_dist = hull_polygon(V, T, CAM, distort=True)
    u, v = bbox_pixels(P_dist, pad=4)
    und = CAM.undistort_points(np.column_stack([u, v]).astype(float))
    d = signed_distance(P_pin, und)
    clear = np.abs(d) > 1e-3
    assert np.array_equal(res.mask[v, u][clear], (d > 0)[clear])
    # and the distortion does move the silhouette by pixels here (the test is not vacuous)
    pin = render(V, F, T, CAM, distort=False)
    assert (pin.mask ^ res.mask).sum() > 200
    # distort=False is the pinhole camera's render
    assert np.array_equal(pin.mask, render(V, F, T, PIN).mask)


def test_vertices_project_onto_distorted_mask_boundary():
    V, F = box()
    T = pose(t=(0.45, 0.25, 1.5))
    res = render(V, F, T, CAM, outputs=("face_id",))
    # points well inside each visible face project (with distortion) onto that face's pixels
    Vc = g.transform_points(T, V)
    rng = np.random.default_rng(3)
    checked = 0
    for f in np.unique(res.face_id[res.face_id >= 0]):
        a, b, c = Vc[F[f]]
        w = rng.dirichlet([4, 4, 4], 200)
        pts = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c
        uv = CAM.project(pts)
        corners = CAM.project(np.array([a, b, c]))
        # keep points at least 1.5 px from the triangle's edges (distorted, measured on chords)
        d = signed_distance(corners, uv)
        sel = d > 1.5
        ui, vi = np.rint(uv[sel]).astype(int).T
        assert np.all(res.face_id[vi, ui] == f)
        checked += sel.sum()
    assert checked > 500


# ------------------------------------------------------------------ depth, ids, normals


def test_depth_is_ray_plane_intersection_and_ids_are_front_faces():
    V, F = box()
    T = pose()
    for camera in (PIN, CAM):
        res = render(V, F, T, camera)
        Vc = g.transform_points(T, V)
        vv, uu = np.nonzero(res.mask)
        fid = res.face_id[vv, uu]
        assert np.all(fid >= 0) and np.all(res.face_id[~res.mask] == -1)
        assert np.all(np.isinf(res.depth[~res.mask]))
        xy = camera.normalize(np.column_stack([uu, vv]).astype(float))
        rays = np.column_stack([xy, np.ones(len(xy))])
        A, B, C = Vc[F[fid, 0]], Vc[F[fid, 1]], Vc[F[fid, 2]]
        n = np.cross(B - A, C - A)
        z = np.einsum("ij,ij->i", n, A) / np.einsum("ij,ij->i", n, rays)
        np.testing.assert_allclose(res.depth[vv, uu], z, rtol=2e-7)
        # every id is a front face (outward normal towards the camera) and the ray hits it
        assert np.all(np.einsum("ij,ij->i", n, rays) < 0)
        P = rays * z[:, None]
        for X0, X1 in ((A, B), (B, C), (C, A)):
            assert np.all(np.einsum("ij,ij->i", np.cross(X1 - X0, P - X0), n) >= -1e-12)
        # normals: the unit outward normal of the face, in the camera frame
        nn = n / np.linalg.norm(n, axis=1, keepdims=True)
        np.testing.assert_allclose(res.normal[vv, uu], nn, atol=1e-6)
        assert np.all(res.normal[~res.mask] == 0)


def test_nearer_box_occludes_farther_one():
    V1, F1 = box((0.1, 0.1, 0.1))
    V2, F2 = _box_mesh([0.03, 0.02, 0.2], (0.1, 0.1, 0.1))  # behind (larger z in the camera)
    V = np.vstack([V1, V2])
    F = np.vstack([F1, F2 + len(V1)])
    T = g.translation([0, 0, 1.5])
    res = render(V, F, T, PIN)
    near = render(V1, F1, T, PIN)
    far = render(V2, F2, T, PIN)
    both = near.mask & far.mask
    assert both.sum() > 1000
    assert np.all(res.face_id[both] < len(F1))  # the near box wins where they overlap
    assert np.array_equal(res.depth, np.minimum(near.depth, far.depth))
    assert np.array_equal(res.mask, near.mask | far.mask)
    # the far box's own ids show where only it is
    only_far = far.mask & ~near.mask
    assert np.all(res.face_id[only_far] == far.face_id[only_far] + len(F1))


def test_backface_culling_is_exact_for_closed_meshes(cubesat):
    T = pose()
    a = render(cubesat.vertices, cubesat.faces, T, CAM)
    b = render(cubesat.vertices, cubesat.faces, T, CAM, cull_backfaces=True)
    assert np.array_equal(a.face_id, b.face_id) and np.array_equal(a.depth, b.depth)
    m = render(cubesat.vertices, cubesat.faces, T, CAM, outputs=("mask",), cull_backfaces=True)
    assert np.array_equal(m.mask, a.mask) and m.depth is None and m.face_id is None


def test_back_projected_points_lie_on_the_mesh(cubesat):
    T = pose(t=(0.2, -0.1, 1.63))
    res = render(cubesat.vertices, cubesat.faces, T, CAM)
    uv = res.pixels()
    pts = res.points_model(uv)
    vv, uu = uv[:, 1].astype(int), uv[:, 0].astype(int)
    fid = res.face_id[vv, uu]
    V = cubesat.vertices[cubesat.faces[fid]]
    n = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dist = np.einsum("ij,ij->i", pts - V[:, 0], n)
    assert np.abs(dist).max() < 2e-6  # float32 depth at 1.6 m: ~0.1 um
    # and inside the triangle (barycentric test with a sub-micrometre tolerance)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        side = np.einsum("ij,ij->i", np.cross(V[:, b] - V[:, a], pts - V[:, a]), n)
        assert side.min() > -1e-6 * np.linalg.norm(V[:, b] - V[:, a], axis=1).max()
    # the background gives NaN
    assert np.isnan(res.points_model([[0, 0]])).all()


def test_point_from_depth_inverts_projection():
    rng = np.random.default_rng(7)
    P = np.column_stack([rng.uniform(-0.8, 0.8, 100), rng.uniform(-0.4, 0.4, 100),
                         rng.uniform(1.0, 3.0, 100)])
    for distort, camera in ((True, CAM), (False, CAM)):
        uv = camera.project(P, distort=distort)
        Q = point_from_depth(uv[:, 0], uv[:, 1], P[:, 2], camera, distort=distort)
        np.testing.assert_allclose(Q, P, atol=1e-9)
    assert np.isnan(point_from_depth([1.0], [2.0], [np.inf], CAM)).all()
    with pytest.raises(ValueError, match="same length"):
        point_from_depth([1.0, 2.0], [2.0], [1.0], CAM)


# ------------------------------------------------------------------ ROI, target, errors


@pytest.mark.parametrize("distort", [False, True])
def test_roi_render_equals_crop_of_full_render(cubesat, distort):
    T = pose(t=(0.1, 0.05, 1.63))
    full = render(cubesat.vertices, cubesat.faces, T, CAM, distort=distort)
    vv, uu = np.nonzero(full.mask)
    # a 450 x 450 ROI around the target, and one that cuts through it
    for roi in ((int(uu.mean()) - 225, int(vv.mean()) - 225, 450, 450),
                (int(uu.mean()), int(vv.min()) + 10, 300, 120)):
        u0, v0, w, h = roi
        crop = render(cubesat.vertices, cubesat.faces, T, CAM, roi=roi, distort=distort)
        sl = (slice(v0, v0 + h), slice(u0, u0 + w))
        assert crop.mask.shape == (h, w)
        assert np.array_equal(crop.mask, full.mask[sl])
        assert np.array_equal(crop.face_id, full.face_id[sl])
        assert np.array_equal(crop.depth, full.depth[sl])
        assert np.array_equal(crop.normal, full.normal[sl])
        # pixel coordinates of the crop are full-image coordinates
        np.testing.assert_allclose(crop.points_model(crop.pixels()),
                                   full.points_model(crop.pixels()), atol=1e-12)
    sil = project_mesh_silhouette(cubesat.vertices, cubesat.faces, T, CAM, distort=distort)
    assert np.array_equal(sil, full.mask)
    assert np.array_equal(mask_from_render(full), full.mask)


def test_cubesat_render_size_and_materials(cubesat):
    """Body centre at 1630 mm: the near face (at 1580 mm) spans 1400 * 0.227 / 1.58 px."""
    T = g.compose(g.translation([0, 0, 1.63]), g.rot_x(np.pi / 2))  # long axis along image v
    res = render(cubesat.vertices, cubesat.faces, T, CAM, distort=False)
    body = np.isin(res.face_id, np.nonzero(cubesat.face_material != cubesat.material_id("antenna"))[0])
    vv, uu = np.nonzero(body)
    assert abs((vv.max() - vv.min() + 1) - 1400 * 0.227 / (1.63 - 0.05)) <= 1.5
    assert abs((uu.max() - uu.min() + 1) - 1400 * 0.100 / (1.63 - 0.05)) <= 1.5
    seen = set(cubesat.face_material[np.unique(res.face_id[res.face_id >= 0])])
    names = {cubesat.materials[i] for i in seen}
    assert {"solar_panel", "rail", "antenna"} <= names
    assert "structure" not in names  # the core stays hidden behind the panels


def test_target_outside_view_gives_empty_render(cubesat):
    res = render(cubesat.vertices, cubesat.faces, g.translation([0, 0, -2.0]), CAM)
    assert not res.mask.any() and np.isinf(res.depth).all()
    res = render(cubesat.vertices, cubesat.faces, g.translation([5.0, 0, 1.0]), CAM)
    assert not res.mask.any()


def test_input_errors():
    V, F = box()
    T = pose()
    with pytest.raises(ValueError, match="vertices_model"):
        render(V[:, :2], F, T, CAM)
    with pytest.raises(ValueError, match="faces"):
        render(V, F + 100, T, CAM)
    with pytest.raises(ValueError, match="faces"):
        render(V, F.astype(float), T, CAM)
    with pytest.raises(ValueError, match="roi"):
        render(V, F, T, CAM, roi=(1800, 0, 450, 450))
    with pytest.raises(ValueError, match="outputs"):
        render(V, F, T, CAM, outputs=("colour",))
    with pytest.raises(ValueError, match="T_cam_model"):
        render(V, F, np.full((4, 4), np.nan), CAM)
    with pytest.raises(ValueError, match="non-finite"):
        render(np.full((3, 3), np.nan), [[0, 1, 2]], T, CAM)


def test_ray_map_matches_normalize_and_is_cached():
    cam = CameraModel(fx=500, fy=510, cx=160.2, cy=118.7, width=320, height=240, k1=-0.2,
                      k2=0.05, p1=0.001, p2=-0.0005)
    X, Y = ray_map(cam)
    assert X.shape == (240, 320)
    uv = np.array([[0.0, 0.0], [319.0, 239.0], [100.0, 50.0]])
    xy = cam.normalize(uv)
    np.testing.assert_allclose(np.column_stack([X[uv[:, 1].astype(int), uv[:, 0].astype(int)],
                                                Y[uv[:, 1].astype(int), uv[:, 0].astype(int)]]),
                               xy, atol=1e-12)
    assert ray_map(cam)[0] is X
    # the map inverts the camera's distortion
    P = np.column_stack([X.ravel(), Y.ravel(), np.ones(X.size)])
    u, v = np.meshgrid(np.arange(320.0), np.arange(240.0))
    np.testing.assert_allclose(cam.project(P), np.column_stack([u.ravel(), v.ravel()]), atol=1e-6)


def test_triangles_reaching_far_outside_the_view_are_exact_with_distortion():
    """A wall wider than the field of view, seen by a camera whose distortion polynomial
    folds back beyond the view (k1 < 0, k2 = 0: r_d decreases past r = 1.4), so the
    wall's corners project inside the image although they lie outside the view: every
    pixel still sees the wall, at the plane's depth."""
    cam = replace(CAM, k2=0.0)
    V = np.array([[-3.0, -3.0, 0.0], [3.0, -3.0, 0.0], [3.0, 3.0, 0.0], [-3.0, 3.0, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    T = g.compose(g.translation([0.0, 0.0, 2.0]), g.rot_y(0.04))
    corners = cam.project(g.transform_points(T, V))
    assert not np.all(np.abs(corners - [960, 540]) > 960)  # folded back into the image
    res = render(V, F, T, cam)
    assert res.mask.all()
    xy = cam.normalize(np.array([[0.0, 0.0], [1919.0, 1079.0], [960.0, 540.0]]))
    n = T[:3, 2]  # the wall's normal in the camera frame; the plane n . p = n . t
    z = (n @ T[:3, 3]) / (xy @ n[:2] + n[2])
    np.testing.assert_allclose(res.depth[[0, 1079, 540], [0, 1919, 960]], z, rtol=1e-6)


@pytest.mark.parametrize("distort", [False, True])
def test_small_triangle_batch_equals_per_triangle_loop(monkeypatch, cubesat, distort):
    """The vectorised pass for small triangles gives the same images as the loop."""
    import rigcore.render as R

    model = cubesat.with_markers()
    T = pose(t=(0.02, 0.01, 1.63))
    kw = dict(distort=distort)
    mixed = render(model.vertices, model.faces, T, CAM, **kw)
    monkeypatch.setattr(R, "_SMALL_BOX_PX", 0)
    loop = render(model.vertices, model.faces, T, CAM, **kw)
    loop_mask = render(model.vertices, model.faces, T, CAM, outputs=("mask",), **kw)
    monkeypatch.setattr(R, "_SMALL_BOX_PX", 10**9)
    batch = render(model.vertices, model.faces, T, CAM, **kw)
    batch_mask = render(model.vertices, model.faces, T, CAM, outputs=("mask",), **kw)
    markers = np.isin(mixed.face_id, np.nonzero(model.faces_of("marker"))[0])
    assert markers.sum() > 100  # the markers' small triangles are in view
    for other in (loop, batch):
        assert np.array_equal(mixed.face_id, other.face_id)
        assert np.array_equal(mixed.depth, other.depth)
    assert np.array_equal(loop_mask.mask, mixed.mask) and np.array_equal(batch_mask.mask, mixed.mask)
