"""Tests of the weak-gradient-elimination ROI (poseinit/roi.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from poseinit.roi import RoiOptions, gradient_magnitude, to_gray, weak_gradient_roi


def _scene(rng, boxes, size=(540, 960), noise=2.0, level=20.0):
    """A dim noisy image with bright textured rectangles (u0, v0, w, h)."""
    H, W = size
    img = np.full((H, W), level, np.float32) + rng.normal(0, noise, (H, W)).astype(np.float32)
    for u0, v0, w, h in boxes:
        img[v0:v0 + h, u0:u0 + w] = 150.0
        # internal structure, as a target has (panels, rails): strong edges inside too
        img[v0 + h // 3, u0:u0 + w] = 60.0
        img[v0:v0 + h, u0 + w // 2] = 60.0
    return img


def test_flat_and_black_images_have_no_roi():
    for img in (np.zeros((120, 160), np.uint8), np.full((120, 160), 77, np.uint8)):
        r = weak_gradient_roi(img)
        assert not r.ok and r.box is None
        assert "flat or black" in r.reason


def test_empty_image_says_so():
    r = weak_gradient_roi(np.zeros((0, 0), np.uint8))
    assert not r.ok and "empty" in r.reason


def test_noise_only_has_no_compact_cluster():
    rng = np.random.default_rng(0)
    img = 40 + rng.normal(0, 6, (540, 960))
    r = weak_gradient_roi(img)
    assert not r.ok
    assert "scattered" in r.reason


def test_box_contains_the_target_and_range_from_its_size(rng):
    target = (400, 200, 120, 90)
    img = _scene(rng, [target])
    f, size = 1400.0, 0.25
    r = weak_gradient_roi(img, focal_px=f, target_size_m=size)
    assert r.ok
    u0, v0, w, h = r.tight_box
    # the tight box hugs the rectangle's edges: the default works at half resolution
    # (2 px per working pixel) and the smoothed Sobel edge spreads a working pixel more
    assert abs(u0 - target[0]) <= 5 and abs(v0 - target[1]) <= 5
    assert abs(w - target[2]) <= 10 and abs(h - target[3]) <= 10
    U0, V0, Wp, Hp = r.box
    assert U0 <= u0 and V0 <= v0 and U0 + Wp >= u0 + w and V0 + Hp >= v0 + h
    assert r.range_m == pytest.approx(f * size / r.extent_px)
    assert r.extent_px == max(w, h)
    # the filtered gradient image keeps only the strong gradients
    assert r.mask.shape == r.gradient.shape
    assert np.all(r.gradient[~r.mask] == 0) and np.all(r.gradient[r.mask] >= r.threshold)


def test_downsampled_and_full_resolution_boxes_agree(rng):
    img = _scene(rng, [(300, 150, 140, 100)])
    full = weak_gradient_roi(img, RoiOptions(downsample=1))
    half = weak_gradient_roi(img, RoiOptions(downsample=2))
    assert full.scale == 1 and half.scale == 2
    assert half.gradient.shape == (img.shape[0] // 2, img.shape[1] // 2)
    assert np.allclose(full.tight_box, half.tight_box, atol=4)


def test_expected_extent_ranks_the_cluster_of_the_right_size(rng):
    small, large = (100, 100, 50, 40), (500, 220, 200, 160)
    img = _scene(rng, [small, large])
    r = weak_gradient_roi(img, expected_extent_px=50)
    assert r.ok and len(r.candidates) >= 2
    u0, v0, w, h = r.tight_box
    assert abs(u0 - small[0]) <= 4 and abs(v0 - small[1]) <= 4


def test_box_touching_the_border_is_flagged(rng):
    img = _scene(rng, [(0, 200, 100, 90)])
    r = weak_gradient_roi(img)
    assert r.ok and r.touches_border


def test_invalid_region_edge_is_not_a_target(rng):
    img = _scene(rng, [(400, 200, 120, 90)])
    valid = np.ones(img.shape, bool)
    valid[:, :60] = False  # undistortion left no data on the left
    img[:, :60] = 0.0
    r = weak_gradient_roi(img, valid=valid)
    assert r.ok
    assert r.tight_box[0] >= 390


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="non-finite"):
        weak_gradient_roi(np.full((50, 60), np.nan, np.float32))
    with pytest.raises(ValueError, match="valid mask"):
        weak_gradient_roi(np.zeros((50, 60)), valid=np.ones((10, 10), bool))
    with pytest.raises(ValueError, match="grey"):
        weak_gradient_roi(np.zeros((5, 6, 7)))
    with pytest.raises(ValueError, match="keep_percent"):
        RoiOptions(keep_percent=0.0)


def test_to_gray_and_gradient_scale():
    bgr = np.zeros((40, 50, 3), np.uint8)
    bgr[:, 25:] = (200, 200, 200)
    gray = to_gray(bgr)
    assert gray.dtype == np.float32 and gray.shape == (40, 50)
    assert gray[0, 40] == pytest.approx(200, abs=1)
    # a unit step of 200 grey levels: Sobel/8 on the unsmoothed step peaks at half of it
    # on each of the two columns beside the edge
    m = gradient_magnitude(gray, 0.0)
    assert m[20, 24] == pytest.approx(100.0, rel=1e-3) and m[20, 25] == pytest.approx(100.0)
    assert cv2.countNonZero((m > 1).astype(np.uint8)) == 2 * 40


def test_any_cluster_is_padded_as_the_best_one(rng):
    from poseinit.roi import roi_of_candidate

    img = _scene(rng, [(100, 100, 120, 90), (600, 300, 110, 100)])
    r = weak_gradient_roi(img, focal_px=1400.0, target_size_m=0.25)
    assert r.ok and len(r.candidates) == 2
    same = roi_of_candidate(r, 0, None, (960, 540), focal_px=1400.0, target_size_m=0.25)
    assert same.box == r.box and same.tight_box == r.tight_box
    assert same.range_m == pytest.approx(r.range_m)
    other = roi_of_candidate(r, 1, None, (960, 540))
    u0, v0, w, h = r.candidates[1]
    U0, V0, Wp, Hp = other.box
    assert U0 < u0 and V0 < v0 and U0 + Wp > u0 + w and V0 + Hp > v0 + h
    assert other.tight_box == r.candidates[1] and other.range_m is None
    with pytest.raises(ValueError, match="no ROI candidate 2"):
        roi_of_candidate(r, 2, None, (960, 540))
    with pytest.raises(ValueError, match="working resolution"):
        roi_of_candidate(r, 1, None, (960, 540), valid=np.ones((540, 960), bool))


def test_a_target_merged_with_clutter_also_gets_a_window_of_its_size(rng):
    # the target (textured box) touches a long dense strip (a shelf of small objects):
    # one cluster, far larger than the target; a window of the target's size around the
    # density peak follows it in the candidates
    img = _scene(rng, [(420, 200, 110, 110)])
    for k in range(8, 110, 12):  # the target's panels: a grid of cell edges
        img[200 + k, 420:530] = 60.0
        img[200:310, 420 + k] = 60.0
    for u in range(40, 900, 24):  # the strip: small bright objects in a row
        img[300:316, u:u + 8] = 140.0
    expected = 110.0
    r = weak_gradient_roi(img, expected_extent_px=expected)
    assert r.ok
    big = max(r.candidates, key=lambda b: max(b[2:]))
    assert max(big[2:]) > 3 * expected
    i = r.candidates.index(big)
    window = r.candidates[i + 1]
    assert max(window[2:]) < 2.2 * expected
    # it holds the target's centre
    assert window[0] < 475 < window[0] + window[2] and window[1] < 255 < window[1] + window[3]
    whole = weak_gradient_roi(img, RoiOptions(max_extent_factor=0.0), expected_extent_px=expected)
    assert len(whole.candidates) < len(r.candidates)
