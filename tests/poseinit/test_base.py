"""The shared initializer pieces: range hint, input checks, candidate loop, quality keys."""

from __future__ import annotations

import math

import numpy as np
import pytest

from poseinit.base import (
    QUALITY_KEYS,
    RangeHint,
    check_image,
    focal_px,
    model_problem,
    parse_range_prior,
    pose_quality,
    try_candidates,
)
from poseinit.edges import NearestEdgeMap, sobel_gradients
from rigcore import geometry as g
from rigcore.optics import CameraModel

CAM = CameraModel(fx=1000.0, fy=1000.0, cx=320.0, cy=240.0, width=640, height=480)


def test_range_hint_window_holds_a_prior_off_by_its_tolerance():
    h = RangeHint(2.0, 0.25)
    lo, hi = h.window()
    # a prior 25 % short or long of the truth still has the truth inside
    assert h.contains(2.0 / 0.75) and h.contains(2.0 / 1.25)
    assert lo == pytest.approx(1.6) and hi == pytest.approx(2.0 / 0.75)
    assert h.window(1.1)[0] < lo and h.window(1.1)[1] > hi
    with pytest.raises(ValueError):
        RangeHint(-1.0)
    with pytest.raises(ValueError):
        RangeHint(1.0, 1.0)


def test_parse_range_prior_and_checks_give_reasons():
    assert parse_range_prior(None) == (None, "")
    hint, why = parse_range_prior("1.5")
    assert hint == RangeHint(1.5) and not why
    for bad in (0.0, -2.0, float("nan"), float("inf"), "far", [1, 2]):
        hint, why = parse_range_prior(bad)
        assert hint is None and "range prior" in why
    assert check_image(np.zeros((480, 640), np.uint8), CAM) == ""
    assert check_image(np.zeros((480, 640, 3), np.float32), CAM) == ""
    assert "camera model is 640x480" in check_image(np.zeros((48, 64), np.uint8), CAM)
    assert "shape" in check_image(np.zeros((480, 640, 2), np.uint8), CAM)
    assert "empty" in check_image(None, CAM) and "empty" in check_image(np.zeros(0), CAM)
    assert "non-finite" in check_image(np.full((480, 640), np.nan), CAM)
    assert "dtype" in check_image(np.full((480, 640), "a"), CAM)
    assert "TargetModel" in model_problem("cubesat")
    assert focal_px(CameraModel(fx=900.0, fy=1600.0, cx=1, cy=1, width=4, height=4)) == 1200.0


def test_try_candidates_stops_at_a_good_attempt_and_skips_searched_regions():
    boxes = [(0, 0, 10, 10), (2, 2, 4, 4), (50, 50, 10, 10), (80, 80, 5, 5)]
    scores = {0: 0.3, 2: 0.9, 3: 1.0}
    calls = []

    def attempt(i):
        calls.append(i)
        return i

    best, tried = try_candidates(boxes, attempt, lambda a: scores[a], max_candidates=4,
                                 good_enough=0.8, searched_box=lambda a: boxes[a])
    # 1 lies inside 0's box: skipped; 2 is good enough: 3 is never tried
    assert calls == [0, 2] and best == 2 and tried == [0, 2]
    best, _ = try_candidates(boxes, attempt, lambda a: scores.get(a, -1.0), max_candidates=1,
                             good_enough=0.8)
    assert best == 0
    with pytest.raises(ValueError):
        try_candidates([], attempt, float, max_candidates=1, good_enough=0)


def _square_scene(T, size_m=0.2):
    """Model edge samples of a square in the model's z = 0 plane, its image and edge map."""
    s = size_m / 2
    corners = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]])
    pts, dirs = [], []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        t = (np.arange(40) + 0.5) / 40
        pts.append(a + t[:, None] * (b - a))
        dirs.append(np.tile((b - a) / np.linalg.norm(b - a), (40, 1)))
    X, D = np.vstack(pts), np.vstack(dirs)
    uv = CAM.project((T[:3, :3] @ corners.T).T + T[:3, 3], distort=False)
    import cv2

    img = np.full((480, 640), 40, np.uint8)
    cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], 200, cv2.LINE_AA, shift=4)
    gx, gy = sobel_gradients(img, 1.0)
    from poseinit.edges import canny_edges

    edges = canny_edges(gx, gy, 10.0, 20.0)
    return X, D, NearestEdgeMap.build((0, 0, 640, 480), edges, gx, gy)


def test_pose_quality_is_the_same_at_another_range():
    # the same view at 1.2 m and 2.4 m: the scale-free keys agree, a wrong pose is worse
    out = {}
    for r in (1.2, 2.4):
        T = g.make_transform(g.rot_z(0.3)[:3, :3], np.array([0.01, -0.02, r]))
        X, D, em = _square_scene(T)
        q = pose_quality(T, X, D, np.ones(len(X)), CAM, em, fit_rms_px=0.5, margin=0.2,
                         range_roi_m=r * 1.1)
        assert set(q) == set(QUALITY_KEYS)
        out[r] = q
        T_bad = g.make_transform(g.rot_z(0.45)[:3, :3], np.array([0.01, -0.02, r]))
        qb = pose_quality(T_bad, X, D, np.ones(len(X)), CAM, em, fit_rms_px=0.5, margin=0.2,
                          range_roi_m=None)
        assert qb["q_support"] < q["q_support"] - 0.3 and math.isnan(qb["q_range_ratio"])
        # a good fit's distances are pixel rounding: far below a wrong pose's
        assert q["q_chamfer_rel"] < 0.01 < qb["q_chamfer_rel"]
    a, b = out[1.2], out[2.4]
    assert a["q_support"] > 0.9 and b["q_support"] > 0.9
    assert a["q_range_ratio"] == pytest.approx(-math.log(1.1))
    for k in ("q_edge_density", "q_contrast"):
        assert a[k] == pytest.approx(b[k], rel=0.35), k
    assert a["q_fit_rms_rel"] == pytest.approx(b["q_fit_rms_rel"] / 2, rel=0.05)


def _square_with_tab(T, size_m=0.2, clutter=0):
    """A square plate with a tab (an appendage: the only thing that tells its four
    90-deg rotations apart), its edge samples and the edge map of its image; ``clutter``
    random bright lines drawn around it."""
    import cv2

    from poseinit.edges import canny_edges

    s = size_m / 2
    corners = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]])
    tab = np.array([[s, -s / 3, 0], [1.6 * s, -s / 3, 0], [1.6 * s, s / 3, 0], [s, s / 3, 0]])
    pts, dirs = [], []
    for poly in (corners, tab):
        for k in range(4 if poly is corners else 3):
            a, b = poly[k], poly[(k + 1) % 4]
            t = (np.arange(30) + 0.5) / 30
            pts.append(a + t[:, None] * (b - a))
            dirs.append(np.tile((b - a) / np.linalg.norm(b - a), (30, 1)))
    X, D = np.vstack(pts), np.vstack(dirs)
    img = np.full((480, 640), 40, np.uint8)
    rng = np.random.default_rng(3)
    for _ in range(clutter):
        p, q = rng.uniform((0, 0), (640, 480), size=(2, 2))
        cv2.line(img, tuple(int(v) for v in p), tuple(int(v) for v in q), 140, 2)
    for poly in (corners, tab):
        uv = CAM.project((T[:3, :3] @ poly.T).T + T[:3, 3], distort=False)
        cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], 200, cv2.LINE_AA, shift=4)
    gx, gy = sobel_gradients(img, 1.0)
    edges = canny_edges(gx, gy, 10.0, 20.0)
    return X, D, NearestEdgeMap.build((0, 0, 640, 480), edges, gx, gy)


def test_symmetry_margin_tells_the_true_pose_from_its_symmetric_twin():
    T = g.make_transform(g.rot_z(0.3)[:3, :3], np.array([0.0, 0.01, 1.5]))
    X, D, em = _square_with_tab(T)
    quarter_turns = [g.make_transform(g.rot_z(k * math.pi / 2)[:3, :3], np.zeros(3))
                     for k in range(4)]

    def quality(Tp):
        return pose_quality(Tp, X, D, np.ones(len(X)), CAM, em, fit_rms_px=0.5, margin=0.1,
                            range_roi_m=None, symmetries=quarter_turns,
                            visible=lambda Ta: np.ones(len(X)))

    right = quality(T)
    flipped = quality(T @ quarter_turns[2])  # the plate where it is, the tab opposite
    # the plate's edges support both; only the tab tells them apart
    assert right["q_support"] > 0.9 and flipped["q_support"] > 0.45  # the plate: 120 of 210
    assert right["q_symmetry_margin"] > 0.1
    assert flipped["q_symmetry_margin"] < -0.1
    # without the symmetries there is nothing to compare with
    none = pose_quality(T, X, D, np.ones(len(X)), CAM, em, fit_rms_px=0.5, margin=0.1,
                        range_roi_m=None)
    assert math.isnan(none["q_symmetry_margin"]) and set(none) == set(QUALITY_KEYS)


def test_support_excess_discounts_what_clutter_gives_by_chance():
    T = g.make_transform(g.rot_z(0.3)[:3, :3], np.array([0.0, 0.01, 1.5]))
    clean = _square_with_tab(T)
    busy = _square_with_tab(T, clutter=150)
    off = T @ g.make_transform(np.eye(3), np.array([0.013, 0.0, 0.0]))  # ~9 px to the side

    def quality(scene, Tp):
        X, D, em = scene
        return pose_quality(Tp, X, D, np.ones(len(X)), CAM, em, fit_rms_px=0.5, margin=0.1,
                            range_roi_m=None)

    qc, qb = quality(clean, T), quality(busy, T)
    # chance support: near 0 on a clean backdrop, well above it in clutter
    assert qc["q_support_chance"] < 0.05 < qb["q_support_chance"]
    assert qc["q_support_excess"] > 0.9
    # a wrong pose in clutter can keep some raw support; the excess over chance drops more
    wb = quality(busy, off)
    assert wb["q_support_excess"] < qb["q_support_excess"] - 0.3
    assert wb["q_support_excess"] <= wb["q_support"]


def test_a_reason_kind_drops_the_frame_figures():
    from poseinit.result import reason_kind

    a = ("the best pose lies far from the image edges for its size (q_chamfer_rel 0.0175 > "
         "max_chamfer_rel 0.0130): it fits clutter or a wrong view")
    b = a.replace("0.0175", "0.0179")
    assert reason_kind(a) == reason_kind(b) == "the best pose lies far from the image edges for its size"
    c = "no pose hypothesis comes near the image edges: the best one is 2.07 px from them"
    assert reason_kind(c) == "no pose hypothesis comes near the image edges"
    assert reason_kind("target cut by the image border") == "target cut by the image border"
    assert reason_kind("") == "" and reason_kind(None) == ""
