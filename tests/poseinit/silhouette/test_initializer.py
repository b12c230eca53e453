"""End-to-end: the silhouette initializer on synthetic images at known poses."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from silkit import TEST_GRID

from poseinit.silhouette.hypotheses import exhaustive
from poseinit.silhouette.initializer import SilhouetteInitializer, SilhouetteOptions
from poseinit.silhouette.options import EdgeRankOptions, RangeOptions, RangeWindow, ResectionOptions
from poseinit.silhouette.regions import complete_matches, silhouette_and_matches
from rigcore import geometry as g


@pytest.fixture(scope="module")
def init(nominal, camera, database):
    return SilhouetteInitializer(nominal, camera, database)


# (elevation, azimuth, roll) of rig-like views: off the grid, any roll
POSES = [(1.0, 342.0, -128.0), (16.0, 147.0, 18.0), (-24.0, 271.0, 14.0),
         (-15.0, 94.0, 90.0), (23.0, 261.0, 15.0)]


def test_recovers_the_poses(init, scene):
    errors = []
    for el, az, roll in POSES:
        img, T = scene(el, az, roll, seed=int(az))
        res = init.estimate(img, range_prior_m=1.63)
        assert res.success, res.reason
        assert res.method == "silhouette" and res.reason == ""
        e_t = g.position_error(res.T_cam_model[:3, 3], T[:3, 3])
        e_r = math.degrees(g.rotation_error_rad(res.T_cam_model, T))
        # every frame a success by the paper's criterion (30 cm, 10 deg) with a wide margin:
        # the depth is a one-view silhouette fit's least certain coordinate, a pixel of size
        # error on the 0.1 m side is r^2 / (f L) = 1.9 cm at 1.63 m; within 2.5 such pixels
        # (5 cm) on every frame, the accuracy is the mean's below (the bound was 3 cm on the
        # old flat-shaded test images; on rigcore.synth's, whose rails and cell gaps give
        # edges beside the outline, one view of five is 4.2 cm off)
        assert e_t < 0.05 and e_r < 10.0, (el, az, roll, e_t, e_r)
        errors.append((e_t, e_r))
        q = res.quality
        for key in ("inliers", "inlier_ratio", "reprojection_rms_px", "shape_distance", "iou",
                    "chamfer_px", "edge_support"):
            assert key in q
        assert q["chamfer_px"] <= init.options.gates.max_chamfer_px and q["iou"] > 0.6
        assert set(res.timings_s) >= {"extract", "match", "pose", "refine", "total"}
    # the as-built target differs from the nominal model by tenths of a millimetre and a
    # bent antenna, the images are sharp: on average about a centimetre and a degree or two
    e = np.array(errors)
    assert e[:, 0].mean() < 0.015 and e[:, 1].mean() < 3.0, errors


def test_in_colour(init, scene):
    img, T = scene(5.0, 40.0, -30.0, seed=9)
    res = init.estimate(np.dstack([img, img, img]), range_prior_m=1.63)
    assert res.success, res.reason
    assert g.position_error(res.T_cam_model[:3, 3], T[:3, 3]) < 0.05
    assert math.degrees(g.rotation_error_rad(res.T_cam_model, T)) < 5.0


@pytest.mark.xfail(strict=True, reason="issue 17: without a range prior this view is taken for "
                   "its 180 deg symmetric twin (rotation error 179.6 deg, position 2.7 cm)")
def test_without_range_prior(init, scene):
    img, T = scene(5.0, 40.0, -30.0, seed=9)
    res = init.estimate(img)
    assert res.success, res.reason
    assert g.position_error(res.T_cam_model[:3, 3], T[:3, 3]) < 0.05
    assert math.degrees(g.rotation_error_rad(res.T_cam_model, T)) < 5.0


def test_debug_images(init, scene):
    img, _ = scene(10.0, 200.0, 60.0, seed=3)
    res = init.estimate(img, range_prior_m=1.63, debug=True)
    # drawn whether or not the pose passes the quality gates (they show why it did not)
    assert set(res.debug) >= {"roi", "silhouette", "matches", "model"}
    assert init.estimate(img, range_prior_m=1.63).debug == {}
    for im in res.debug.values():
        assert im.dtype == np.uint8 and im.ndim == 3 and im.shape[2] == 3


def test_bad_input_gives_a_reason(init, camera, scene):
    W, H = camera.size
    r = init.estimate(None)
    assert not r.success and r.T_cam_model is None and "empty" in r.reason
    r = init.estimate(np.zeros((0, 0), np.uint8))
    assert not r.success and "empty" in r.reason
    r = init.estimate(np.zeros((H, W), np.uint8))
    assert not r.success and "flat or black" in r.reason
    # no target: the tests' lab with noise and clutter only (the target far outside the view)
    img, _ = scene(0.0, 0.0, 0.0, seed=1, offset_px=(5000.0, 0.0))
    r = init.estimate(img, range_prior_m=1.63)
    assert not r.success and r.reason


@pytest.mark.xfail(strict=True, reason="issue 17: the silhouette extraction closes an outline "
                   "on the inner rail of a target the undistorted image cuts (see test_extract): "
                   "no pose, but the reason is a poor fit, not the border")
def test_a_target_cut_by_the_border_says_so(init, scene):
    # the body's left side 31 px beyond the undistorted image's border (its distorted image
    # starts 47 px inside the raw image; the initializer works on the undistorted one)
    img, _ = scene(0.0, 0.0, 0.0, seed=5, offset_px=(-920.0, 0.0))
    r = init.estimate(img, range_prior_m=1.63)
    assert not r.success and "cut" in r.reason


def test_bad_input_is_a_reason_per_frame(init, nominal, built, camera, database):
    W, H = camera.size
    bad = [(np.zeros((H // 2, W // 2), np.uint8), None, "camera model is"),
           (np.full((H, W), np.nan, np.float32), None, "non-finite"),
           (np.zeros((H, W), np.uint8), -1.0, "not a positive distance"),
           (np.zeros((H, W), np.uint8), "far", "not a number"),
           (np.zeros((H, W), object), None, "dtype")]
    for img, prior, why in bad:
        r = init.estimate(img, range_prior_m=prior)
        assert not r.success and why in r.reason, (why, r.reason)
    # a model without a wireframe: a reason per frame, not a crash at construction
    bare = replace(nominal, segments=np.zeros((0, 2, 3)), segment_kind=(), segment_name=(),
                   segment_normals=np.zeros((0, 2, 3)))
    r = SilhouetteInitializer(bare, camera, database).estimate(np.zeros((H, W), np.uint8))
    assert not r.success and "no wireframe" in r.reason
    with pytest.raises(ValueError, match="not built for this model"):
        SilhouetteInitializer(built, camera, database)
    with pytest.raises(ValueError, match="not built for this model"):
        SilhouetteInitializer(nominal, replace(camera, fx=camera.fx + 5), database)
    with pytest.raises(ValueError):
        ResectionOptions(n_hypotheses=0)
    assert database.grid == TEST_GRID


def _sym_error_deg(init, T, T_true):
    """Rotation error up to the body's symmetries (what the view and roll search can tell)."""
    return min(math.degrees(g.rotation_error_rad(T @ g.make_transform(S), T_true))
               for S in init.context.symmetries)


def test_second_round_finds_the_view_where_the_target_is(init, scene):
    # the second round needs only where the target is: from a pose at the right place but
    # turned far off, some of its hypotheses are near the true attitude
    from poseinit.roi import to_gray

    img, T = scene(-12.0, 57.0, 35.0, seed=21)
    st = silhouette_and_matches(init.context, img, 1.63, {})
    assert st.chamfer is not None
    T_off = g.make_transform(g.from_rotvec([0.9, -0.6, 0.4])[:3, :3] @ T[:3, :3], T[:3, 3])
    assert _sym_error_deg(init, T_off, T) > 30
    hyps = exhaustive(init.context, T_off, st.chamfer, RangeWindow.fixed(1.63))
    assert len(hyps) == init.options.edge_ranking.n_exhaustive
    assert min(_sym_error_deg(init, h.T, T) for h in hyps) < 12.0
    # every hypothesis is at the range and where T_off put the target
    o_ref = init.pinhole.project(T_off[:3, 3][None], distort=False)[0]
    for h in hyps:
        assert np.linalg.norm(h.T[:3, 3]) == pytest.approx(1.63, rel=0.02)
        o = init.pinhole.project(h.T[:3, 3][None], distort=False)[0]
        assert np.linalg.norm(o - o_ref) < 10.0
    assert to_gray(img).shape == img.shape[:2]


def test_deferred_matches_are_the_matches(init, scene):
    """A further region's stages without the shape-context matching, completed later
    (complete_matches), give exactly what the stages with it give."""
    img, _ = scene(16.0, 147.0, 18.0, seed=147)
    ctx = init.context
    ctx.frame_memo = {}
    try:
        full = silhouette_and_matches(ctx, img, 1.63, {})
        ctx.frame_memo = {}  # nothing shared with the full run
        times: dict[str, float] = {}
        lazy = silhouette_and_matches(ctx, img, 1.63, times, with_matches=False)
        assert lazy.deferred and lazy.matches == [] and lazy.reason == ""
        done = complete_matches(ctx, lazy, times)
    finally:
        ctx.frame_memo = None
    assert not done.deferred and done.reason == full.reason == ""
    assert complete_matches(ctx, done, times) is done
    assert len(done.matches) == len(full.matches) > 0
    for a, b in zip(done.matches, full.matches, strict=True):
        assert (a.view, a.roll_rad, a.distance, a.scale) == (b.view, b.roll_rad, b.distance,
                                                              b.scale)
        assert np.array_equal(a.rows, b.rows) and np.array_equal(a.cols, b.cols)
    assert done.quality == full.quality
    assert times["match"] > 0


def test_roll_templates_and_their_bins_belong_to_their_key(init, scene):
    """The exhaustive round's templates and orientation bins are kept per (range shell,
    roll step): asked for two keys in turn, each answer is that key's own (its rolls,
    the bins of its own normals), and what is kept is read-only."""
    img, _ = scene(16.0, 147.0, 18.0, seed=147)
    ctx = init.context
    dc = silhouette_and_matches(ctx, img, 1.63, {}).chamfer
    o = init.options
    try:
        for step in (10.0, 15.0, 10.0, 15.0):
            ctx.options = replace(o, edge_ranking=replace(o.edge_ranking,
                                                          exhaustive_roll_deg=step))
            V, rolls, pts, nn, bins = ctx.roll_templates(1.63, dc)
            assert len(rolls) == round(360.0 / step) and pts.shape[1] == len(rolls)
            assert np.array_equal(bins, dc.bins(nn)) and bins.shape == nn.shape[:-1]
            assert ctx.roll_templates(1.63)[3] is nn
            for a in (V, rolls, pts, nn, bins):
                assert not a.flags.writeable
    finally:
        ctx.options = o


def test_the_next_cluster_is_tried_when_the_first_gives_nothing(init, scene, camera):
    # the ROI step ranks an empty patch of the lab first: no silhouette there, and the
    # next cluster (the target) is tried
    from poseinit.roi import RoiResult, to_gray

    img, T = scene(8.0, 300.0, -20.0, seed=4)
    true_roi = init._roi(to_gray(img), 1.63)
    assert true_roi.ok

    class FirstWrong(SilhouetteInitializer):
        def _roi(self, gray, range_prior_m):
            return RoiResult(ok=True, box=(60, 60, 300, 300), tight_box=(100, 100, 220, 220),
                             candidates=[(100, 100, 220, 220), true_roi.tight_box],
                             extent_px=220.0, scale=true_roi.scale)

    res = FirstWrong(init.model, camera, init.database).estimate(img, range_prior_m=1.63)
    assert res.success, res.reason
    assert res.quality["roi_rank"] == 1.0
    assert g.position_error(res.T_cam_model[:3, 3], T[:3, 3]) < 0.03
    # with the best cluster only, the image fails with the first cluster's reason
    one = FirstWrong(init.model, camera, init.database,
                     replace(init.options, regions=replace(init.options.regions, max_candidates=1)))
    r1 = one.estimate(img, range_prior_m=1.63)
    assert not r1.success and r1.reason and r1.quality["regions_tried"] == 1.0


@pytest.mark.parametrize("confirm", [True, False])
def test_the_window_search_confirms_a_success_in_its_region(init, scene, camera, confirm):
    """With a prior, the first search (the prior as the range) succeeds on the second ROI
    cluster; the second search (the prior's window) then looks at that cluster alone
    (``RangeOptions.confirm_in_region``), not at the empty first one again; without the
    option it starts from the first cluster, and the pose is as right either way."""
    from poseinit.roi import RoiResult, to_gray

    img, T = scene(8.0, 300.0, -20.0, seed=4)
    true_roi = init._roi(to_gray(img), 1.63)
    assert true_roi.ok
    seen: list[tuple[float | None, tuple]] = []

    class FirstWrong(SilhouetteInitializer):
        def _roi(self, gray, range_prior_m):
            return RoiResult(ok=True, box=(60, 60, 300, 300), tight_box=(100, 100, 220, 220),
                             candidates=[(100, 100, 220, 220), true_roi.tight_box],
                             extent_px=220.0, scale=true_roi.scale)

        def _attempt(self, image, gray, roi, range_prior_m, *a, fixed_range_m=None, **kw):
            seen.append((fixed_range_m, tuple(roi.box)))
            return super()._attempt(image, gray, roi, range_prior_m, *a,
                                    fixed_range_m=fixed_range_m, **kw)

    # the first fit is never taken as settled here: the window search always runs
    opts = replace(init.options, ranges=replace(init.options.ranges, confirm_in_region=confirm,
                                                settled_chamfer_rel=0.0))
    res = FirstWrong(init.model, camera, init.database, opts).estimate(img, range_prior_m=1.63)
    assert res.success, res.reason
    assert res.quality["roi_rank"] == 1.0
    assert g.position_error(res.T_cam_model[:3, 3], T[:3, 3]) < 0.03 + 0.05 * 1.63
    fixed = [box for rng, box in seen if rng is not None]
    window = [box for rng, box in seen if rng is None]
    # the first search: the empty cluster, then the target's
    assert len(fixed) == 2 and fixed[0] == (60, 60, 300, 300) and fixed[1] != fixed[0]
    if confirm:
        assert window == [fixed[1]]
    else:
        assert window[0] == fixed[0] and len(window) == 2


@pytest.mark.parametrize("settled", [0.0, RangeOptions().settled_chamfer_rel, 0.5])
def test_a_settled_fit_at_the_prior_is_not_searched_again(init, scene, settled):
    """With a prior, a first search's success whose wireframe lies on the edges within
    ``RangeOptions.settled_chamfer_rel`` of its image size is the answer: the window search
    (the attempts without a fixed range) does not run; above it, or with the option off
    (0), it runs. The answer carries its shared quality keys either way."""
    img, T = scene(16.0, 147.0, 18.0, seed=147)
    ranges: list[float | None] = []

    class Recording(SilhouetteInitializer):
        def _attempt(self, *a, fixed_range_m=None, **kw):
            ranges.append(fixed_range_m)
            return super()._attempt(*a, fixed_range_m=fixed_range_m, **kw)

    opts = replace(init.options, ranges=replace(init.options.ranges,
                                                settled_chamfer_rel=settled))
    res = Recording(init.model, init.camera, init.database, opts).estimate(
        img, range_prior_m=1.63)
    assert res.success, res.reason
    assert ranges[0] == pytest.approx(1.63)
    first_settled = ranges.count(None) == 0
    rel = res.quality["q_chamfer_rel"]
    assert 0.0 < rel < 0.05
    if settled == 0.0:
        assert not first_settled
    elif settled == 0.5:  # above any q_chamfer_rel (capped at 0.05)
        assert first_settled and res.quality["range_mode"] == 0.0
    else:  # the default: settled exactly when the first search's pose is that close
        assert first_settled == (res.quality["range_mode"] == 0.0 and rel < settled)
    assert g.position_error(res.T_cam_model[:3, 3], T[:3, 3]) < 0.05
    assert not any(str(k).startswith("_") for k in res.quality)
    with pytest.raises(ValueError, match="settled_chamfer_rel"):
        RangeOptions(settled_chamfer_rel=-0.1)


@pytest.mark.parametrize("modes", ["fixed_first", "window_first"])
def test_a_prior_mode_stops_at_its_first_success(nominal, camera, database, scene, modes):
    """With a shortcut mode the first search that succeeds is the answer (the other one does
    not run: ``range_mode`` 0), and it is as right as the default's on an easy view; an
    unknown mode is refused by name."""
    img, T = scene(16.0, 147.0, 18.0, seed=147)
    fast = SilhouetteInitializer(nominal, camera, database,
                                 SilhouetteOptions(ranges=RangeOptions(prior_modes=modes)))
    res = fast.estimate(img, range_prior_m=1.63)
    assert res.success, res.reason
    assert res.quality["range_mode"] == 0.0
    # the first search is the prior as the range, or the prior's window
    lo, hi = res.quality["range_window_lo_m"], res.quality["range_window_hi_m"]
    assert (lo == hi == pytest.approx(1.63)) == (modes == "fixed_first")
    # at the prior, the depth as in test_recovers_the_poses; searched over the window, within
    # one step of the range grid (range_step, 5 % of 1.63 m) and the 5 cm of a known range
    bound = 0.05 if modes == "fixed_first" else 0.05 + fast.options.ranges.step * 1.63
    assert g.position_error(res.T_cam_model[:3, 3], T[:3, 3]) < bound
    assert math.degrees(g.rotation_error_rad(res.T_cam_model, T)) < 10.0
    with pytest.raises(ValueError, match="prior_modes"):
        RangeOptions(prior_modes="fastest")


def test_the_two_searches_of_a_prior_extract_the_silhouette_once(init, scene, monkeypatch):
    """With a prior both searches run (at the prior's range, over its window) on the same
    region with the same expected area: the silhouette is extracted once per region, the
    result is the one of two extractions, and nothing of the frame is kept afterwards."""
    import poseinit.silhouette.regions as mod

    img, _ = scene(16.0, 147.0, 18.0, seed=147)
    before = init.estimate(img, range_prior_m=1.63)
    calls = []
    real = mod.extract_in_roi

    def counting(crop, box, *a, **kw):
        calls.append(tuple(box))
        return real(crop, box, *a, **kw)

    monkeypatch.setattr(mod, "extract_in_roi", counting)
    res = init.estimate(img, range_prior_m=1.63)
    assert res.success and res.quality["regions_tried"] == 1.0
    assert len(calls) == len(set(calls)) == 1
    np.testing.assert_array_equal(res.T_cam_model, before.T_cam_model)
    assert init.context.frame_memo is None


def test_the_shared_quality_is_computed_for_the_answer_only(init, scene, monkeypatch):
    """With a prior both searches give a result and one is thrown away: the shared quality
    keys (the costly edge map and pose_quality) are computed once, for the result returned,
    and their values are those of computing them for each search."""
    import poseinit.silhouette.initializer as mod

    img, _ = scene(16.0, 147.0, 18.0, seed=147)
    calls = []
    real = mod.shared_quality

    def counting(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(mod, "shared_quality", counting)
    res = init.estimate(img, range_prior_m=1.63)
    assert res.success, res.reason
    assert len(calls) == 1
    assert mod._DEFERRED not in res.quality
    assert {"q_support", "q_chamfer_rel", "q_margin"} <= set(res.quality)
    # a frame that fails before any pose (no ROI in a black frame) has nothing deferred
    dark = init.estimate(np.zeros_like(img), range_prior_m=1.63)
    assert not dark.success and mod._DEFERRED not in dark.quality


def test_threads_sharing_an_initializer_keep_their_frames_apart(init, scene):
    """One initializer estimating two frames at once in two threads (a threaded Dask worker
    holds one per method): each thread's frame memo is its own, so each frame gets the pose
    it gets alone."""
    import threading

    frames = [scene(16.0, 147.0, 18.0, seed=147)[0], scene(-15.0, 94.0, 90.0, seed=94)[0]]
    alone = [init.estimate(f, range_prior_m=1.63) for f in frames]
    out: dict[int, object] = {}
    go = threading.Barrier(2)

    def run(k: int) -> None:
        go.wait()
        out[k] = init.estimate(frames[k], range_prior_m=1.63)

    th = [threading.Thread(target=run, args=(k,)) for k in range(2)]
    for t in th:
        t.start()
    for t in th:
        t.join(timeout=300)
    for k in range(2):
        assert out[k].success == alone[k].success
        np.testing.assert_allclose(out[k].T_cam_model, alone[k].T_cam_model, atol=1e-9)
    assert not init.context._frame_memos


def test_a_search_far_from_the_edges_stops_before_the_alignments(init, nominal, camera,
                                                                 database, scene):
    """The search-score gate (VerifyOptions.max_search_px): a gate below what the right
    pose's search reaches stops every verification after the local search, with its own
    reason and the search score reported; the default gate lets the same frame through."""
    img, T = scene(1.0, 342.0, -128.0, seed=342)
    ok = init.estimate(img, range_prior_m=1.63)
    assert ok.success, ok.reason
    # the right pose's best search score sits above a gate of half of it
    gate = 0.5 * ok.quality["search_score"]
    o = init.options
    tight = SilhouetteInitializer(nominal, camera, database, replace(
        o, verify=replace(o.verify, max_search_px=gate)))
    res = tight.estimate(img, range_prior_m=1.63)
    assert not res.success and res.T_cam_model is None
    assert "no pose hypothesis comes near the image edges" in res.reason
    assert res.quality["search_score"] > gate
    with pytest.raises(ValueError, match="max_search_px"):
        replace(o.verify, max_search_px=0.0)


def test_the_exhaustive_round_tries_other_placements_in_turn(init):
    # the best pose first; then the other hypotheses nearest the image edges whose model
    # origin is more than 3 % of the range from those taken; then the best at its range
    # times 1 +- the steps
    from poseinit.silhouette.hypotheses import Hypothesis, _unmatched, exhaustive_references

    def hyp(x_m, z_m, score):
        h = Hypothesis.placed(_unmatched(0, 0.0, 1.0, z_m), g.make_transform(None, [x_m, 0, z_m]))
        h.search_score = score
        return h

    best = hyp(0.0, 1.63, 2.5)
    near = hyp(0.02, 1.63, 1.0)  # 2 cm from the best: the same placement
    other = hyp(0.2, 1.63, 3.0)
    far = hyp(0.0, 2.0, 2.8)
    unverified = hyp(-0.3, 1.63, float("inf"))
    refs = exhaustive_references(init.context, best, [best, near, other, far, unverified])
    o = init.options.edge_ranking
    assert o.exhaustive_refs == 4 and o.exhaustive_range_steps == (-0.07, 0.07)
    t = [r[:3, 3] for r in refs]
    assert len(refs) == 3 + 2
    np.testing.assert_allclose(t[0], [0, 0, 1.63])
    np.testing.assert_allclose(t[1], [0, 0, 2.0])  # nearer the edges than `other`
    np.testing.assert_allclose(t[2], [0.2, 0, 1.63])
    np.testing.assert_allclose(t[3], [0, 0, 1.63 * 0.93])
    np.testing.assert_allclose(t[4], [0, 0, 1.63 * 1.07])
    # the rotation of each reference is its hypothesis's
    assert all(np.allclose(r[:3, :3], np.eye(3)) for r in refs)
    with pytest.raises(ValueError, match="exhaustive_range_steps"):
        EdgeRankOptions(exhaustive_range_steps=(0.0,))
    with pytest.raises(ValueError, match="exhaustive_range_steps"):
        EdgeRankOptions(exhaustive_range_steps=(-1.0,))


def test_the_fallback_extraction_is_tried_when_no_region_gives_a_pose(nominal, camera,
                                                                     database, scene,
                                                                     monkeypatch):
    # every extraction at the regular edge levels finds no outline (as where the target's
    # outline merges with clutter): the fallback levels are tried on the best region
    import poseinit.silhouette.regions as regions
    from poseinit.silhouette.extract import Silhouette

    img, T = scene(16.0, 147.0, 18.0, seed=147)
    o = SilhouetteOptions()
    real = regions.extract_in_roi
    levels_seen = []

    def regular_fails(crop, box, size, options, **kw):
        levels_seen.append(options.edge_levels)
        if options.edge_levels == o.extraction.edge_levels:
            return Silhouette(ok=False, reason="no closed silhouette (test)")
        return real(crop, box, size, options, **kw)

    monkeypatch.setattr(regions, "extract_in_roi", regular_fails)
    none = replace(o, regions=replace(o.regions, fallback_edge_levels=()))
    r0 = SilhouetteInitializer(nominal, camera, database, none).estimate(img, range_prior_m=1.63)
    assert not r0.success and "fallback_extraction" not in r0.quality
    assert set(levels_seen) == {o.extraction.edge_levels}
    fb = SilhouetteInitializer(nominal, camera, database, replace(
        o, regions=replace(o.regions, fallback_edge_levels=(0.2,))))
    levels_seen.clear()
    r1 = fb.estimate(img, range_prior_m=1.63)
    assert r1.success, r1.reason
    assert r1.quality["fallback_extraction"] == 1.0 and (0.2,) in levels_seen
    assert g.position_error(r1.T_cam_model[:3, 3], T[:3, 3]) < 0.05
    assert math.degrees(g.rotation_error_rad(r1.T_cam_model, T)) < 10.0
    # a first extraction that gives a pose is kept: the fallback is not run
    monkeypatch.setattr(regions, "extract_in_roi", real)
    r2 = fb.estimate(img, range_prior_m=1.63)
    assert r2.success and "fallback_extraction" not in r2.quality


def test_fallback_edge_levels_are_checked():
    from poseinit.silhouette.options import RegionOptions

    assert RegionOptions(fallback_edge_levels=[0.5]).fallback_edge_levels == (0.5,)
    with pytest.raises(ValueError, match="fallback_edge_levels"):
        RegionOptions(fallback_edge_levels=(1.5,))
