"""rigcore.optics.CameraModel against OpenCV, and its undistortion and scaling."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rigcore.optics import CameraModel, zed_hd1080_nominal

ZED = zed_hd1080_nominal()
STRONG = CameraModel(fx=900.0, fy=905.0, cx=640.2, cy=359.7, width=1280, height=720,
                     k1=-0.3, k2=0.12, p1=0.001, p2=-0.0008, k3=-0.02)


def points_in_view(cam: CameraModel, n: int, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
    """Camera-frame points (metres) whose pinhole image falls inside the image."""
    u = rng.uniform(margin, cam.width - 1 - margin, n)
    v = rng.uniform(margin, cam.height - 1 - margin, n)
    z = rng.uniform(0.5, 5.0, n)
    x = (u - cam.cx) / cam.fx * z
    y = (v - cam.cy) / cam.fy * z
    return np.column_stack([x, y, z])


@pytest.mark.parametrize("cam", [ZED, STRONG, ZED.without_distortion()], ids=["zed", "strong", "pinhole"])
def test_project_matches_cv2_project_points(cam, rng):
    P = points_in_view(cam, 500, rng)
    uv = cam.project(P)
    ref, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(cam.project_cv(P), uv, atol=1e-9)


def test_project_behind_the_camera_is_nan():
    uv = ZED.project([[0.0, 0.0, 1.0], [0.1, 0.0, 0.0], [0.0, 0.1, -1.0]])
    assert np.isfinite(uv[0]).all() and np.isnan(uv[1:]).all()
    np.testing.assert_allclose(uv[0], [ZED.cx, ZED.cy])


@pytest.mark.parametrize("cam", [ZED, STRONG], ids=["zed", "strong"])
def test_undistort_round_trip_across_the_whole_field(cam):
    # every pixel of a grid reaching the corners, where distortion is strongest
    us, vs = np.meshgrid(np.linspace(-0.5, cam.width - 0.5, 33), np.linspace(-0.5, cam.height - 0.5, 19))
    uv = np.column_stack([us.ravel(), vs.ravel()])
    xy = cam.normalize(uv)
    rays = np.column_stack([xy, np.ones(len(xy))])
    np.testing.assert_allclose(cam.project(rays), uv, atol=1e-6)
    # undistorted pixels are where the pinhole camera sees the same rays
    np.testing.assert_allclose(cam.undistort_points(uv), cam.without_distortion().project(rays), atol=1e-9)
    b = cam.bearing(uv)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(cam.project(b), uv, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(u=st.floats(0, 1919), v=st.floats(0, 1079), z=st.floats(0.3, 10.0))
def test_project_then_normalize_recovers_the_ray(u, v, z):
    P = np.array([[(u - ZED.cx) / ZED.fx * z, (v - ZED.cy) / ZED.fy * z, z]])
    xy = ZED.normalize(ZED.project(P))
    np.testing.assert_allclose(xy[0], P[0, :2] / z, atol=1e-9)


def test_normalize_without_distortion_and_empty_input():
    cam = ZED.without_distortion()
    assert not cam.has_distortion and ZED.has_distortion
    np.testing.assert_allclose(cam.normalize([[ZED.cx + ZED.fx, ZED.cy]]), [[1.0, 0.0]])
    assert ZED.normalize(np.zeros((0, 2))).shape == (0, 2)


@pytest.mark.parametrize("size", [(960, 540), (1280, 720), (3840, 2160)])
def test_scaled_model_sees_the_same_rays(size, rng):
    w, h = size
    small = ZED.scaled(w, h)
    assert small.size == (w, h)
    assert small.fx == pytest.approx(ZED.fx * w / 1920) and small.fy == pytest.approx(ZED.fy * h / 1080)
    assert small.dist.tolist() == ZED.dist.tolist()  # distortion is in normalized coordinates
    P = points_in_view(ZED, 100, rng)
    uv_full, uv_small = ZED.project(P), small.project(P)
    # pixel centres at integer coordinates: scale about the -0.5 px image edge
    np.testing.assert_allclose(uv_small, (uv_full + 0.5) * [w / 1920, h / 1080] - 0.5, atol=1e-9)
    # the image corners map to the image corners
    np.testing.assert_allclose(ZED.scaled(w, h).scaled(1920, 1080).K, ZED.K, atol=1e-9)
    assert small.horizontal_fov_deg() == pytest.approx(ZED.horizontal_fov_deg())


def test_undistort_image_moves_a_spot_to_its_pinhole_position():
    cam = STRONG
    P = np.array([[0.9, 0.55, 2.0]])  # far off-centre, where distortion moves the spot by pixels
    uv_d = cam.project(P)[0]
    uv_p = cam.without_distortion().project(P)[0]
    assert np.linalg.norm(uv_d - uv_p) > 20
    img = np.zeros((cam.height, cam.width), np.uint8)
    cv2.circle(img, tuple(int(round(c)) for c in uv_d), 4, 255, -1)
    out = cam.undistort_image(img)
    assert out.shape == img.shape and out.dtype == img.dtype
    rows, cols = np.nonzero(out > 127)
    centroid = np.array([cols.mean(), rows.mean()])
    # the spot was drawn at the rounded distorted pixel: its undistorted centre is within ~1 px
    assert np.linalg.norm(centroid - uv_p) < 1.0
    assert cam.undistort_image(img) is not None and "undistort" in cam._maps  # cached tables
    with pytest.raises(ValueError, match="scaled"):
        cam.undistort_image(np.zeros((10, 10), np.uint8))
    plain = np.ones((4, 6), np.uint8)
    assert CameraModel(5, 5, 2.5, 1.5, 6, 4).undistort_image(plain) is plain


def test_in_image_borders():
    cam = CameraModel(10, 10, 4.5, 2.5, 10, 6)
    uv = [[-0.5, -0.5], [9.5, 5.5], [9.6, 0], [0, -0.6], [np.nan, 1], [5, 3]]
    assert cam.in_image(uv).tolist() == [True, True, False, False, False, True]
    assert cam.in_image(uv, margin_px=1.0).tolist() == [False, False, False, False, False, True]


def test_dict_round_trip_and_bad_values():
    d = ZED.to_dict()
    assert set(d) == {"fx", "fy", "cx", "cy", "width", "height", "k1", "k2", "p1", "p2", "k3"}
    assert CameraModel.from_dict(d) == ZED
    assert isinstance(d["width"], int) and isinstance(d["k1"], float)
    with pytest.raises(ValueError, match="missing cy"):
        CameraModel.from_dict({k: v for k, v in d.items() if k != "cy"})
    with pytest.raises(ValueError, match="unknown keys"):
        CameraModel.from_dict({**d, "k4": 0.0})
    with pytest.raises(ValueError, match="'fx' must be a number"):
        CameraModel.from_dict({**d, "fx": "big"})
    for bad in ({"fx": -1.0}, {"width": 0}, {"k1": float("nan")}):
        with pytest.raises(ValueError):
            CameraModel(**{**d, **bad})
    K = ZED.K
    assert K[0, 0] == ZED.fx and K[1, 2] == ZED.cy and K[2, 2] == 1.0
