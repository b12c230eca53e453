"""Silhouette extraction (extract.py): edges, morphology, border structures, sub-pixel."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scenekit import rig_pose

from poseinit.roi import weak_gradient_roi
from poseinit.silhouette.extract import (
    ExtractionOptions,
    _sobel,
    extract_in_roi,
    extract_silhouette,
    refine_edges,
    thin_edges,
)
from rigcore import geometry as g
from rigcore.render import render


def _iou(a, b):
    return np.count_nonzero(a & b) / max(np.count_nonzero(a | b), 1)


def test_thin_edges_sub_pixel_on_a_blurred_step():
    # a vertical step at u = 40.3 (anti-aliased by area), blurred like an optics PSF
    W, H = 80, 40
    u = np.arange(W) - 40.3
    img = np.tile(np.clip(u + 0.5, 0, 1) * 100.0, (H, 1)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    gx, gy = _sobel(img, 0.8)
    e = thin_edges(gx, gy, threshold=5.0)
    mid = (e.points[:, 1] > 5) & (e.points[:, 1] < H - 5)
    assert mid.sum() >= H - 12
    # the step between pixels 40 and 41 is at 40.3 - 0.5 + 0.5 = 40.3 in pixel-centre units
    assert np.median(e.points[mid, 0]) == pytest.approx(40.3, abs=0.15)
    assert np.allclose(np.abs(e.normals[mid, 0]), 1.0, atol=1e-3)
    # moving a point on the boundary to the edge along the normal finds the same place
    pts = np.column_stack([np.full(10, 39.0), np.arange(10, 20, dtype=float)])
    nrm = np.tile([1.0, 0.0], (10, 1))
    ed, found = refine_edges(gx, gy, pts, nrm, 2.5, 5.0)
    assert found.all() and np.allclose(ed[:, 0], 40.3, atol=0.15)


def test_silhouette_of_a_rendered_target(scene, built, camera):
    img, T = scene(10.0, 40.0, 25.0, seed=2)
    und = camera.undistort_image(img).astype(np.float32)
    valid = camera.undistort_image(np.full(img.shape, 255, np.uint8)) > 128
    sil = extract_silhouette(und, valid=valid, expected_area_px=20000.0)
    assert sil.ok, sil.reason
    truth = render(built.vertices, built.faces, T, camera.without_distortion(),
                   outputs=("mask",)).mask
    u0, v0, w, h = sil.box

    def full(m):
        out = np.zeros_like(truth)
        out[v0:v0 + h, u0:u0 + w] = m
        return out

    # one of the candidates is the target (the initializer picks it by shape; see
    # test_initializer), the others are cleaner or dirtier versions
    ious = [_iou(full(m), truth) for m in sil.candidates]
    assert max(ious) > 0.88
    assert sil.candidates[0] is sil.mask
    sil = sil.select(int(np.argmax(ious)))
    assert _iou(full(sil.mask), truth) == max(ious)
    # the sub-pixel edges sit on the true outline (within a pixel for most points)
    d = cv2.distanceTransform((~cv2.Canny(truth.astype(np.uint8) * 255, 1, 1).astype(bool))
                              .astype(np.uint8), cv2.DIST_L2, 3)
    r = np.clip(np.rint(sil.edges[:, 1]).astype(int), 0, truth.shape[0] - 1)
    c = np.clip(np.rint(sil.edges[:, 0]).astype(int), 0, truth.shape[1] - 1)
    assert np.median(d[r, c]) <= 1.0
    assert len(sil.image_edges) > len(sil.contour)


def test_a_cable_across_the_roi_does_not_take_the_target(scene, camera):
    img, T = scene(0.0, 70.0, 10.0, seed=4)
    img = img.copy()
    uv = camera.project(T[:3, 3][None])[0].astype(int)
    # a bright cable from the image border through the target's side
    cv2.line(img, (0, uv[1] + 20), (img.shape[1] - 1, uv[1] + 60), 120, 3, cv2.LINE_AA)
    und = camera.undistort_image(img).astype(np.float32)
    sil = extract_silhouette(und, expected_area_px=20000.0)
    assert sil.ok, sil.reason
    assert 0.6 * 20000 < sil.area < 1.6 * 20000


def test_black_and_flat_images_fail_with_a_reason():
    sil = extract_silhouette(np.zeros((540, 960), np.float32))
    assert not sil.ok and "flat or black" in sil.reason


@pytest.mark.xfail(strict=True, reason="issue 17: on rigcore.synth's images (bright rails, "
                   "cell gaps) the extraction closes a whole-sized outline on the inner rail of "
                   "the cut body and reports it whole")
def test_a_target_cut_by_the_border_is_reported(scene, camera):
    # the model far to the left: its body's left side 31 px beyond the border of the
    # undistorted image (the extraction's input)
    img, _ = scene(0.0, 0.0, 0.0, seed=5, offset_px=(-920.0, 0.0))
    und = camera.undistort_image(img).astype(np.float32)
    valid = camera.undistort_image(np.full(img.shape, 255, np.uint8)) > 128
    sil = extract_silhouette(und, valid=valid, expected_area_px=20000.0)
    assert not sil.ok and sil.cut and "cut by the image border" in sil.reason


def test_extract_in_roi_checks_the_crop_and_options():
    with pytest.raises(ValueError, match="crop"):
        extract_in_roi(np.zeros((10, 10), np.float32), (0, 0, 20, 20), (100, 100))
    with pytest.raises(ValueError):
        ExtractionOptions(edge_levels=(1.5,))
    with pytest.raises(ValueError):
        ExtractionOptions(thin_px=(0,))
    roi = weak_gradient_roi(np.zeros((50, 50)))
    assert not extract_silhouette(np.zeros((50, 50)), roi=roi).ok


def test_rig_pose_helper_puts_the_target_in_view(nominal, camera):
    T = rig_pose(0.0, 0.0, 0.0)
    assert T[2, 3] == pytest.approx(1.63, abs=1e-9)
    uv = camera.project(g.transform_points(T, nominal.vertices))
    W, H = camera.size
    assert (uv[:, 0] > 0).all() and (uv[:, 0] < W).all()
    assert (uv[:, 1] > 0).all() and (uv[:, 1] < H).all()
    # the 15 px / -10 px offset from the image centre
    c = camera.project(T[:3, 3][None], distort=False)[0]
    assert c - [camera.cx, camera.cy] == pytest.approx([15.0 * camera.fx / 1400.0,
                                                        -10.0 * camera.fy / 1400.0], abs=0.5)
