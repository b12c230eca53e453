"""The whole SVD chain on rendered targets of known pose, and on bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scenekit import EMPTY_LOOK, TEST_LOOK, pose_errors, rig_pose, target_image

from poseinit.result import PoseInitResult
from poseinit.svd import SvdInitializer, SvdOptions
from rigcore.optics import CameraModel
from rigcore.synth import backdrop_image


@pytest.mark.parametrize("i", [0, 1, 2])
def test_pose_of_rendered_targets(initializer, scenes, i):
    T, img = scenes[i]
    res = initializer.estimate(img, range_prior_m=1.63)
    assert isinstance(res, PoseInitResult) and res.method == "svd"
    assert res.success, res.reason
    e_t, e_r = pose_errors(res.T_cam_model, T)
    # the reference experiment's success bounds are 30 cm / 10 deg; on a clean synthetic
    # image the chain is far better: the edges fix the pose to about a pixel
    assert e_t < 0.03 and e_r < 3.0, (e_t, e_r)
    q = res.quality
    for key in ("edge_support", "chamfer_px", "edge_rms_px", "reprojection_rms_px",
                "matched_groups", "hypotheses", "segments", "support_margin", "range_m"):
        assert key in q and np.isfinite(q[key]), key
    # the winner explains the model's edges as well as only the target does (the ROI loop's
    # "good enough" support); the markers' support may have chosen it over a pose with a
    # little more edge support (SvdOptions.rank_by_markers)
    assert q["matched_groups"] >= 2
    assert q["edge_support"] >= initializer.options.candidate_support
    assert 1.3 < q["range_m"] < 2.0
    assert res.timings_s["total"] > 0 and not res.debug


def test_without_range_prior(initializer, scenes):
    T, img = scenes[0]
    res = initializer.estimate(img)  # the ROI's own range estimate bounds the search
    assert res.success, res.reason
    e_t, e_r = pose_errors(res.T_cam_model, T)
    assert e_t < 0.03 and e_r < 3.0
    assert np.isfinite(res.quality["range_roi_m"])


def test_grey_image_and_debug_images(initializer, scenes):
    T, img = scenes[1]
    grey = img.mean(axis=2).astype(np.uint8)
    res = initializer.estimate(grey, 1.63, debug=True)
    assert res.success, res.reason
    assert set(res.debug) == {"lines", "groups", "model"}
    shapes = {im.shape for im in res.debug.values()}
    assert len(shapes) == 1 and next(iter(shapes))[2] == 3
    assert all(im.dtype == np.uint8 for im in res.debug.values())


def test_no_target_says_why(initializer, camera):
    black = np.zeros((camera.height, camera.width, 3), np.uint8)
    res = initializer.estimate(black, 1.63)
    assert not res.success and res.T_cam_model is None
    assert "region of interest" in res.reason and "flat" in res.reason
    lab = backdrop_image(camera, TEST_LOOK, seed=7)  # the tests' lab with no target in it
    res = initializer.estimate(np.clip(np.rint(lab), 0, 255).astype(np.uint8), 1.63)
    assert not res.success and res.reason
    res = initializer.estimate(np.zeros((0, 0), np.uint8))
    assert not res.success and "empty" in res.reason


def test_target_at_another_range_than_the_prior_is_not_forced(initializer, built, camera):
    # the target at 1.63 m but a prior of 4 m: no pose within the prior's window
    T = rig_pose(20.0, 35.0, 10.0)
    img = target_image(built, T, camera, seed=4, look=EMPTY_LOOK)
    res = initializer.estimate(img, range_prior_m=4.0)
    assert not res.success
    assert "range" in res.reason or "support" in res.reason


def test_bad_input_is_a_reason_per_frame_not_an_exception(initializer, camera, nominal):
    # a session run must lose nothing: every bad frame or prior gives a reason
    img = np.zeros((camera.height, camera.width), np.uint8)
    cases = [
        (np.zeros((480, 640), np.uint8), None, "camera model is"),
        (np.full((camera.height, camera.width), np.nan, np.float32), None, "non-finite"),
        (np.zeros((camera.height, camera.width, 2), np.uint8), None, "shape"),
        (np.array([["a"]]), None, "dtype"),
        (img, -1.0, "not a positive distance"),
        (img, float("nan"), "not a positive distance"),
        (img, "far", "not a number"),
    ]
    for image, prior, why in cases:
        res = initializer.estimate(image, range_prior_m=prior)
        assert not res.success and res.T_cam_model is None
        assert why in res.reason, (why, res.reason)
    with pytest.raises(ValueError, match="CameraModel"):
        SvdInitializer(nominal, "zed")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="SvdOptions"):
        SvdInitializer(nominal, camera, options={"refine_top": 2})  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SvdOptions(min_support=0.9, strong_support=0.5)
    with pytest.raises(ValueError, match="max_roi_candidates"):
        SvdOptions(max_roi_candidates=0)
    with pytest.raises(ValueError, match="prior_tolerance"):
        SvdOptions(prior_tolerance=1.5)


def test_a_model_without_wireframe_says_so_per_frame(nominal, camera):
    import dataclasses

    bare = dataclasses.replace(nominal, segments=np.zeros((0, 2, 3)),
                               segment_kind=(), segment_name=(),
                               segment_normals=np.zeros((0, 2, 3)))
    init = SvdInitializer(bare, camera)
    res = init.estimate(np.zeros((camera.height, camera.width), np.uint8), 1.63)
    assert not res.success and "wireframe" in res.reason


def test_an_absurd_range_prior_says_so(initializer, built, camera):
    # a prior of 10 km makes the target a fraction of a pixel: a reason, not a crash
    img = target_image(built, rig_pose(20.0, 35.0, 10.0), camera, seed=4,
                   look=EMPTY_LOOK)
    res = initializer.estimate(img, range_prior_m=1e4)
    assert not res.success and "range prior" in res.reason


def test_other_camera_mode(nominal, built):
    # the same chain on a 1280 x 720 camera (the thresholds scale with the ROI)
    cam = CameraModel(fx=933.0, fy=933.0, cx=641.0, cy=371.0, width=1280, height=720,
                      k1=-0.17, k2=0.027)
    T = rig_pose(-15.0, 130.0, -25.0, f_px=933.0)
    img = target_image(built, T, cam, seed=5)
    res = SvdInitializer(nominal, cam).estimate(img, 1.63)
    assert res.success, res.reason
    e_t, e_r = pose_errors(res.T_cam_model, T)
    # the 1080p tolerances (3 cm, 3 deg) scaled by the pixel size: 1400 / 933 = 1.5
    assert e_t < 0.045 and e_r < 4.5


def test_a_clutter_candidate_ranked_first_is_passed_over(initializer, scenes, monkeypatch):
    # the ROI step ranks clusters by density and size, and clutter of the target's size may
    # come first: make it so (a box on the empty background first), the chain must go on
    # to the next candidate and find the target there
    import poseinit.svd.initializer as ini_mod

    real = ini_mod.preprocess

    def clutter_first(image, camera, size, hint, opts):
        pre = real(image, camera, size, hint, opts)
        pre.roi.candidates.insert(0, (60, 60, 250, 250))
        return ini_mod.crop_candidate(pre.gray, pre.roi, 0, camera, size, hint, opts)

    monkeypatch.setattr(ini_mod, "preprocess", clutter_first)
    T, img = scenes[2]
    res = initializer.estimate(img, 1.63)
    assert res.success, res.reason
    e_t, e_r = pose_errors(res.T_cam_model, T)
    assert e_t < 0.03 and e_r < 3.0
    assert res.quality["roi_candidate"] == 1 and res.quality["roi_candidates_tried"] >= 2


def test_a_band_of_clutter_gets_a_window_of_its_width_at_its_densest_place(initializer, camera):
    from poseinit.roi import RoiResult

    k = 2  # the ROI step's working resolution: full-resolution pixels per mask pixel
    mask = np.zeros((camera.height // k, camera.width // k), bool)
    mask[200, 100:600] = mask[300, 100:600] = True  # a shelf: two long lines
    mask[205:296:3, 400:480] = True  # the target on it: the densest place of the band
    band = (200, 400, 1000, 202)  # full-resolution tight boxes (u0, v0, w, h)
    band_core = (800, 410, 160, 100)  # the band's dense core, inside it
    compact = (1400, 100, 150, 140)
    roi = RoiResult(ok=True, candidates=[band, band_core, compact],
                    kinds=["cluster", "core", "cluster"], mask=mask, scale=k)
    out, parents = initializer._with_windows(roi)
    assert parents == {3: 0} and out.kinds[3] == "window"
    u, v, w, h = out.candidates[3]
    # as wide as the band is high, around the dense block (full-res 800-960 x 410-592)
    assert w == h == 202 and u <= 800 and u + w >= 960 and v == 400
    # compact clusters first, then the band's window (in place of its core), the band last
    assert initializer._candidate_order(out, parents) == [2, 3, 0]
    # a compact cluster gets no window
    roi2 = RoiResult(ok=True, candidates=[compact], kinds=["cluster"], mask=mask, scale=k)
    same, none = initializer._with_windows(roi2)
    assert same is roi2 and none == {}


def test_a_pose_far_from_the_edges_for_its_size_is_not_returned(initializer, scenes, nominal,
                                                                 camera):
    # the right pose of a clean scene lies close to the image edges; a gate below its own
    # mean relative chamfer must refuse it, and say why
    T, img = scenes[0]
    ok = initializer.estimate(img, range_prior_m=1.63)
    assert ok.success, ok.reason
    c = ok.quality["q_chamfer_rel"]
    assert 0 < c <= SvdOptions().max_chamfer_rel
    strict = SvdInitializer(nominal, camera, SvdOptions(max_chamfer_rel=0.5 * c))
    res = strict.estimate(img, range_prior_m=1.63)
    assert not res.success and res.T_cam_model is None
    assert "far from the image edges" in res.reason and "max_chamfer_rel" in res.reason
    assert res.quality["q_chamfer_rel"] > 0.5 * c
    with pytest.raises(ValueError, match="max_chamfer_rel"):
        SvdOptions(max_chamfer_rel=0.0)


def test_without_a_prior_the_window_of_a_merged_cluster_reaches_the_target(initializer):
    # a cluster four times the target's size (merged with clutter) estimates 0.6 m for a
    # target at 2.5 m: brought into the rig's ranges first, its window reaches 2.5 m
    from types import SimpleNamespace

    o = initializer.options
    merged = SimpleNamespace(range_roi_m=0.6, kind="cluster")
    lo, hi = initializer._window(merged, None)
    assert lo <= 2.5 <= hi
    assert hi == pytest.approx(o.range_limits_m[0] * o.roi_range_above)
    # an estimate inside the limits is used as it is
    lo, hi = initializer._window(SimpleNamespace(range_roi_m=1.63, kind="cluster"), None)
    assert (lo, hi) == pytest.approx((1.63 / o.roi_range_below, 1.63 * o.roi_range_above))
    # and a far one is brought down to the far limit
    lo, _ = initializer._window(SimpleNamespace(range_roi_m=40.0, kind="cluster"), None)
    assert lo == pytest.approx(o.range_limits_m[1] / o.roi_range_below)


@pytest.mark.parametrize("bad", [(1.0,), (2.0, 1.0), (0.0, 3.0)])
def test_range_limits_are_checked(bad):
    with pytest.raises(ValueError, match="range_limits_m"):
        SvdOptions(range_limits_m=bad)
    assert SvdOptions(range_limits_m=[0.5, 6]).range_limits_m == (0.5, 6.0)
