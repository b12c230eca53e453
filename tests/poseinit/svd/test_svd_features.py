"""Pre-processing and the two feature streams on synthetic images of known geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from poseinit.base import RangeHint
from poseinit.svd.features import FeatureOptions, detect_segments, merge_segments, refit_segments
from poseinit.svd.preprocess import PreprocessOptions, preprocess, undistort_gray
from poseinit.svd.segments import STREAM_SOBEL, STREAM_WGE, Segments, point_line_distance
from rigcore.optics import CameraModel

PINHOLE = CameraModel(fx=1400.0, fy=1400.0, cx=959.5, cy=539.5, width=1920, height=1080)


def _quad_image(corners: np.ndarray, rng: np.random.Generator, level=170.0) -> np.ndarray:
    """A filled bright quadrilateral (anti-aliased) on a dark noisy background."""
    img = np.zeros((1080 * 4, 1920 * 4), np.uint8)
    cv2.fillPoly(img, [np.round(corners * 4 + 1.5).astype(np.int32)], 255)
    img = cv2.resize(img, (1920, 1080), interpolation=cv2.INTER_AREA).astype(np.float32)
    img = 25.0 + img / 255.0 * (level - 25.0)
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + rng.normal(0, 2.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_merge_joins_collinear_pieces_and_keeps_parallel_lines():
    segs = Segments(np.array([
        [[0, 0], [50, 0.5]],
        [[45, 0.4], [100, 1.0]],       # overlaps the first
        [[104, 1.05], [150, 1.5]],     # a 4 px gap
        [[0, 6], [150, 7.5]],          # parallel, 6 px away: another edge
        [[300, 3], [350, 3.5]],        # collinear but far
    ], float), np.array([STREAM_WGE, STREAM_SOBEL, STREAM_WGE, STREAM_WGE, STREAM_SOBEL]))
    out = merge_segments(segs, angle_deg=2.0, distance_px=2.0, gap_px=6.0)
    assert len(out) == 3
    i = int(np.argmin(np.abs(out.midpoints[:, 1] - 0.75) + np.abs(out.midpoints[:, 0] - 75)))
    long = out.ends[i][np.argsort(out.ends[i][:, 0])]
    assert np.linalg.norm(long[0] - [0, 0]) < 0.5 and np.linalg.norm(long[1] - [150, 1.5]) < 0.5
    assert out.stream[i] == STREAM_WGE | STREAM_SOBEL
    assert np.sum(np.abs(out.midpoints[:, 1] - 6.75) < 0.5) == 1  # the parallel line stays


def test_merge_does_not_depend_on_the_order_of_the_segments():
    # components of several members interleaved with singles: each component's merged line
    # comes from its own members (gathered by one stable sort of the component labels), the
    # singles come back unchanged, whatever the order the streams listed them in
    segs = Segments(np.array([
        [[0, 10], [20, 10.2]], [[22, 10.2], [40, 10.4]], [[42, 10.4], [60, 10.6]],
        [[500, 0], [500.5, 80]],                                      # a single, vertical
        [[100, 100], [140, 140]], [[143, 143], [180, 180.5]],        # a diagonal in two
        [[700, 300], [760, 302]],                                     # another single
        [[0, 200], [30, 200]], [[29, 200.1], [80, 200.4]],          # overlapping pieces
    ], float), np.array([1, 2, 1, 2, 1, 2, 1, 2, 2], np.uint8))

    def canon(out: Segments) -> np.ndarray:
        e = np.sort(out.ends, axis=1)  # each segment's end points in (u, v) order
        rows = np.column_stack([e.reshape(-1, 4), out.stream])
        return rows[np.lexsort(rows.T[::-1])]

    ref = canon(merge_segments(segs, angle_deg=2.0, distance_px=2.0, gap_px=6.0))
    assert len(ref) == 5  # three merged lines, two singles
    for seed in range(5):
        p = np.random.default_rng(seed).permutation(len(segs.ends))
        got = canon(merge_segments(Segments(segs.ends[p], segs.stream[p]), angle_deg=2.0,
                                   distance_px=2.0, gap_px=6.0))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    # the singles are returned as they came, to the bit; a merged line carries the streams
    # of its pieces
    assert any((row[:4] == [500, 0, 500.5, 80]).all() for row in ref)
    assert any((row[:4] == [700, 300, 760, 302]).all() for row in ref)
    assert sorted(ref[:, 4].tolist()) == [1, 2, 2, 3, 3]  # the pieces of stream 2 alone stay 2


def test_refit_moves_a_coarse_segment_onto_its_edge_pixels():
    edges = np.zeros((60, 200), np.uint8)
    u = np.arange(10, 190)
    v = np.rint(20.3 + 0.05 * u).astype(int)
    edges[v, u] = 255
    coarse = np.array([[[12, 22.0], [185, 29.0]]])  # a pixel or so off
    fit = refit_segments(coarse, edges, np.ones_like(edges, np.float32), 1.6, 10.0)
    d = np.array([1.0, 0.05]) / np.hypot(1.0, 0.05)
    for p in fit[0]:
        assert point_line_distance(p, np.array([0.0, 20.3]), d) < 0.5
    # trimmed to the supporting pixels, reaching at most a few pixels past the coarse ends
    assert abs(fit[0, 0, 0] - 10) < 1.5 and 185 <= fit[0, 1, 0] <= 189


def test_both_streams_find_the_sides_of_a_quadrilateral(rng):
    corners = np.array([[880.0, 430.0], [1080.0, 470.0], [1050.0, 640.0], [860.0, 600.0]])
    img = _quad_image(corners, rng)
    pre = preprocess(img, PINHOLE, target_size_m=0.3, hint=RangeHint(1.63))
    assert pre.ok, pre.reason
    u0, v0, w, h = pre.box
    assert u0 <= corners[:, 0].min() and u0 + w >= corners[:, 0].max()
    assert v0 <= corners[:, 1].min() and v0 + h >= corners[:, 1].max()
    feats = detect_segments(pre)
    assert len(feats.wge) >= 4 and len(feats.sobel) >= 4
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        # a merged segment on this side: both ends within 1 px of its line, covering it
        E = feats.merged.ends
        dist = np.maximum(point_line_distance(E[:, 0], a, d), point_line_distance(E[:, 1], a, d))
        cover = np.abs((E[:, 1] - E[:, 0]) @ d) / np.linalg.norm(b - a)
        assert np.any((dist < 1.0) & (cover > 0.8)), f"side {i} not found"


def test_preprocess_without_target_says_why():
    black = np.zeros((1080, 1920, 3), np.uint8)
    pre = preprocess(black, PINHOLE, target_size_m=0.3)
    assert not pre.ok and "flat" in pre.reason


def test_undistortion_straightens_lines(camera):
    # a straight 3D line projects curved with distortion; undistorted it is straight
    X = np.column_stack([np.linspace(-0.6, 0.6, 400), np.full(400, 0.35), np.full(400, 1.6)])
    uv = camera.project(X)
    img = np.zeros((1080, 1920), np.uint8)
    cv2.polylines(img, [np.round(uv * 8).astype(np.int32)], False, 255, 8, cv2.LINE_AA, shift=3)
    und = undistort_gray(img, camera)
    rows, cols = np.nonzero(und > 128)
    coef = np.polyfit(cols, rows, 2)
    assert abs(coef[0]) * 500**2 < 1.0  # less than a pixel of bow over 1000 px
    raw_coef = np.polyfit(*np.nonzero(img > 128)[::-1], 2)
    assert abs(raw_coef[0]) * 500**2 > 5.0


def test_bad_image_and_options_raise(camera):
    with pytest.raises(ValueError, match="camera model is"):
        undistort_gray(np.zeros((480, 640), np.uint8), camera)
    with pytest.raises(ValueError, match="non-finite"):
        undistort_gray(np.full((1080, 1920), np.nan, np.float32), camera)
    with pytest.raises(ValueError):
        FeatureOptions(merge_angle_deg=0.0)
    with pytest.raises(ValueError):
        PreprocessOptions(min_scale=2.0, max_scale=1.0)


def test_crop_candidate_centres_on_each_roi_candidate(rng):
    corners = np.array([[880.0, 430.0], [1080.0, 470.0], [1050.0, 640.0], [860.0, 600.0]])
    img = _quad_image(corners, rng)
    # a second bright block far away: a second candidate
    img[100:260, 200:380] = np.clip(img[100:260, 200:380].astype(int) + 120, 0, 255)
    pre = preprocess(img, PINHOLE, target_size_m=0.3, hint=RangeHint(1.63))
    assert pre.ok and len(pre.roi.candidates) >= 2 and pre.candidate == 0
    from poseinit.svd.preprocess import crop_candidate

    for i, c in enumerate(pre.roi.candidates):
        p = crop_candidate(pre.gray, pre.roi, i, PINHOLE, 0.3, RangeHint(1.63))
        u0, v0, w, h = p.box
        cu, cv = c[0] + c[2] / 2, c[1] + c[3] / 2
        assert p.candidate == i and u0 <= cu <= u0 + w and v0 <= cv <= v0 + h
        assert p.crop.shape == (h, w) and p.wge_mask.shape == (h, w)
    with pytest.raises(ValueError, match="candidate"):
        crop_candidate(pre.gray, pre.roi, len(pre.roi.candidates), PINHOLE, 0.3, RangeHint(1.63))


@pytest.mark.parametrize("prior_off", [-0.2, 0.2], ids=["-20%", "+20%"])
def test_a_cluster_merged_with_clutter_keeps_the_target_in_its_crop(prior_off):
    # the target at 2.5 m (its median image extent E), its cluster of strong gradients
    # merged with clutter to its right (2E wide, centred E/2 off the target): with a
    # prior 20 % off either way the crop, centred on the cluster and clipped to the
    # target's size in the hint's window, still holds the whole target
    from poseinit.roi import RoiResult
    from poseinit.svd.preprocess import crop_candidate

    r, size = 2.5, 0.3
    E = PINHOLE.fx * size / r
    cu, cv = 900.0, 540.0
    target = (cu - E / 2, cv - E / 2, cu + E / 2, cv + E / 2)
    cluster = (int(round(cu - E / 2)), int(round(cv - E / 2)), int(round(2 * E)), int(round(E)))
    roi = RoiResult(ok=True, box=cluster, tight_box=cluster, candidates=[cluster],
                    kinds=["cluster"], extent_px=2 * E, scale=1)
    gray = np.zeros((1080, 1920), np.float32)
    hint = RangeHint(r * (1.0 + prior_off))
    p = crop_candidate(gray, roi, 0, PINHOLE, size, hint)
    u0, v0, w, h = p.box
    assert u0 <= target[0] and u0 + w >= target[2], (p.box, target)
    assert v0 <= target[1] and v0 + h >= target[3], (p.box, target)
    # cut to the median extent at the window's near end, the crop loses the target's
    # far side when the prior is long
    tight = crop_candidate(gray, roi, 0, PINHOLE, size, hint,
                           PreprocessOptions(hint_extent_margin=1.0))
    if prior_off > 0:
        assert tight.box[0] > target[0] or tight.box[0] + tight.box[2] < target[2]
