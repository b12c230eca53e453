"""Edge scores, edge refinement and hypotheses on rendered targets of known pose."""

from __future__ import annotations

import numpy as np
import pytest
from scenekit import pose_errors

from poseinit.base import RangeHint
from poseinit.svd.features import detect_segments
from poseinit.svd.grouping import group_segments
from poseinit.svd.hypotheses import HypothesisOptions, combine, seed_poses
from poseinit.svd.preprocess import preprocess
from poseinit.svd.scoring import EdgeEvidence, ScoreOptions, refine_edges, score_poses
from rigcore import geometry as g
from rigcore.pnp import rotvec_exp


@pytest.fixture(scope="module")
def frame(scenes, camera, svd_model):
    """The first scene pre-processed: (T_true, evidence, groups)."""
    T, img = scenes[0]
    pre = preprocess(img, camera, svd_model.size_per_range, RangeHint(1.63))
    feats = detect_segments(pre)
    ev = EdgeEvidence.build(pre.box, feats.edges, pre.gx, pre.gy, pre.scale)
    return T, ev, group_segments(feats.merged, pre.scale)


def _moved(T, rot_deg=(0.0, 0.0, 0.0), shift_m=(0.0, 0.0, 0.0), centre=np.zeros(3)):
    """T rotated about the model point ``centre`` (camera-frame axes) and shifted."""
    R = rotvec_exp(np.radians(rot_deg)) @ T[:3, :3]
    c = T[:3, :3] @ centre + T[:3, 3]
    return g.make_transform(R, c - R @ centre + np.asarray(shift_m))


def test_distance_transform_and_nearest_direction():
    edges = np.zeros((40, 60), np.uint8)
    edges[20, 10:50] = 255
    gy = np.zeros((40, 60), np.float32)
    gy[20] = 5.0
    ev = EdgeEvidence.build((0, 0, 60, 40), edges, np.zeros_like(gy), gy, 1.0)
    assert ev.distance[20, 30] == 0 and abs(ev.distance[27, 30] - 7) < 0.1
    assert np.allclose(ev.nearest_dir[27, 30], [0, 1])


def test_support_is_highest_at_the_true_pose(frame, svd_model, camera):
    T, ev, _ = frame
    cam = camera.without_distortion()
    # support counts the model points with an edge within support_px (3 px): a shift of less
    # than a few radii keeps much of the outline supported by the parallel edges beside it
    # (the rails' inner edges 7 px in, the panels' cell gaps), so the shift is 3 radii,
    # 10.5 mm at 1.63 m (f = 1400 px); the chamfer must grow for any move
    shift_m = 3 * ScoreOptions().support_px * 1.63 / 1400.0
    poses = [T, _moved(T, shift_m=(shift_m, 0, 0)), _moved(T, rot_deg=(0, 0, 4.0)),
             _moved(T, shift_m=(0, 0, 0.08))]
    R = np.stack([p[:3, :3] for p in poses])
    t = np.stack([p[:3, 3] for p in poses])
    sup, cham, _ = score_poses(R, t, svd_model, cam, ev)
    assert sup[0] > 0.8
    assert np.all(sup[1:] < sup[0] - 0.1) and np.all(cham[1:] > cham[0])
    # the coarse samples rank the same way
    sup_c, _, _ = score_poses(R, t, svd_model, cam, ev, coarse=True)
    assert np.argmax(sup_c) == 0


def test_refinement_converges_from_a_nearby_pose(frame, svd_model, camera):
    T, ev, _ = frame
    cam = camera.without_distortion()
    c = svd_model.body_centre
    start = _moved(T, rot_deg=(1.0, -1.5, 2.0), shift_m=(0.004, -0.003, 0.02), centre=c)
    e0 = pose_errors(start, T)
    o = ScoreOptions()
    quick = refine_edges(start[:3, :3], start[:3, 3], svd_model, cam, ev, o, o.quick_radii_px)
    fit = refine_edges(quick.R, quick.t, svd_model, cam, ev, o)
    e1 = pose_errors(g.make_transform(fit.R, fit.t), T)
    # tolerances from the set-up: a 1 px edge error over the ~110 px half-size of the body
    # is 0.9 % of the range (1.5 cm at 1.63 m); tilts of a few degrees move edges < 1 px
    assert e1[0] < min(e0[0], 0.015) and e1[1] < min(e0[1], 1.5)
    # edges matched within the last radius r = 2.5 px: residuals of a fit that found nothing
    # would be spread over it (rms r / sqrt(3) = 1.44 px), a fit on the edges well below
    # (half of r); most of the model matched
    r = o.refine_radii_px[-1]
    assert fit.rms_px < 0.5 * r and fit.matched_fraction > 0.7


def test_seeds_and_hypotheses_contain_the_true_pose(frame, svd_model, camera):
    T, ev, grouping = frame
    cam = camera.without_distortion()
    ho = HypothesisOptions()
    window = RangeHint(1.63).window()
    seeds = []
    for kind in ho.seed_kinds:
        seeds += seed_poses(kind, grouping.groups[kind], svd_model.groups[kind], svd_model, cam,
                            ev, window, ho, ScoreOptions())
    assert seeds and all(len(s.matches) == 1 for s in seeds)
    near = [s for s in seeds if pose_errors(s.T_cam_model, T)[0] < 0.05
            and min(pose_errors(s.T_cam_model @ S, T)[1] for S in svd_model.symmetries) < 8]
    assert near, "no seed near the true pose (up to the body's symmetry)"
    hyps = combine(seeds, grouping.groups, svd_model.groups, svd_model, cam, ev, window, ho,
                   ScoreOptions(), budget=100)
    assert hyps and all(len(h.matches) >= 2 for h in hyps)
    assert len(hyps) <= 100
    assert all(window[0] <= h.T_cam_model[2, 3] <= window[1] for h in hyps)
    supports = [h.support for h in hyps]
    assert supports == sorted(supports, reverse=True)


def test_range_window_prunes_absurd_ranges(frame, svd_model, camera):
    _, ev, grouping = frame
    cam = camera.without_distortion()
    ho = HypothesisOptions()
    far = RangeHint(4.0).window()  # the target is at 1.63 m
    seeds = seed_poses("polygonal_tetrad", grouping.groups["polygonal_tetrad"],
                       svd_model.groups["polygonal_tetrad"], svd_model, cam, ev, far, ho,
                       ScoreOptions())
    assert all(far[0] <= s.T_cam_model[2, 3] <= far[1] for s in seeds)
    # the window is what prunes: around the true range the same groups give seeds
    near = seed_poses("polygonal_tetrad", grouping.groups["polygonal_tetrad"],
                      svd_model.groups["polygonal_tetrad"], svd_model, cam, ev,
                      RangeHint(1.63).window(), ho, ScoreOptions())
    assert len(near) > len(seeds)
    with pytest.raises(ValueError):
        HypothesisOptions(seed_kinds=("proximity_pair",))


def test_point_to_line_jacobian_matches_finite_differences(camera):
    from poseinit.svd.scoring import _PointToLine, _Pose
    from rigcore.lsq import so3_exp

    rng = np.random.default_rng(3)
    cam = camera.without_distortion()
    X = rng.uniform(-0.1, 0.1, (30, 3))
    n = rng.normal(size=(30, 2))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    R, t = so3_exp(np.array([0.3, -0.2, 0.1])), np.array([0.02, -0.01, 1.7])
    edge = cam.project(X @ R.T + t, distort=False) + rng.normal(0, 2.0, (30, 2))
    # squared loss (a large Huber scale): the normal equations are those of the residuals
    prob = _PointToLine(X, edge, n, rng.uniform(0.5, 1.0, 30), cam, huber_px=1e6)
    x = _Pose(R, t)
    prob.cost(x)
    H, g = prob.normal_equations(x)
    r0, w = x.r.copy(), prob.wts
    J = np.zeros((30, 6))
    for k in range(6):
        step = np.zeros(6)
        step[k] = 1e-6
        xp = prob.retract(x, step)
        prob.cost(xp)
        J[:, k] = (xp.r - r0) / 1e-6
    assert np.allclose(g, J.T @ (w * r0), rtol=1e-4, atol=1e-6)
    assert np.allclose(H, J.T @ (J * w[:, None]), rtol=1e-4, atol=1e-3)


def test_markers_tell_the_symmetric_poses_apart(frame, svd_model, camera, nominal):
    from poseinit.svd.scoring import marker_support

    T, ev, _ = frame
    cam = camera.without_distortion()
    T_mt = np.linalg.inv(nominal.T_target_model)
    markers = nominal.markers_target @ T_mt[:3, :3].T + T_mt[:3, 3]
    Ts = T[None] @ svd_model.symmetries  # identity first: the true pose
    ms = marker_support(Ts[:, :3, :3], Ts[:, :3, 3], markers, nominal.marker_radius_m,
                        svd_model, cam, ev)
    assert np.isfinite(ms[0]) and ms[0] > 0.5
    assert ms[0] > np.nanmax(ms[1:]) + 0.1


def test_group_distance_is_the_vector_expression_bit_for_bit():
    """_group_distance, written component-wise and with the frame's precomputed free-end
    masks, gives exactly the values of the (..., 2) vector expression it replaced: a free
    end's distance across its line plus a quarter along it, a corner's Euclidean distance,
    the weighted mean over the points, inf where it is not finite."""
    from poseinit.svd.hypotheses import _group_distance

    rng = np.random.default_rng(11)
    NG, NM, K, P = 3, 4, 2, 4
    img_pts = rng.normal(size=(NG, K, P, 2)) * 50
    ang = rng.uniform(0, np.pi, size=(NG, K, P))
    img_lines = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    img_lines[rng.random((NG, K, P)) < 0.5] = np.nan  # corners: no line direction
    proj = rng.normal(size=(NM, P, 2)) * 50
    proj[0, 0] = np.inf  # a point that does not project
    wts = rng.uniform(0.5, 2.0, size=P)
    free = np.isfinite(img_lines[..., 0])
    lnz = np.where(free[..., None], img_lines, 0.0)
    with np.errstate(invalid="ignore"):  # the point that does not project: inf - inf
        diff = proj[None, :, None] - img_pts[:, None]  # (NG, NM, K, P, 2)
        ln = lnz[:, None]
        across = np.abs(diff[..., 0] * ln[..., 1] - diff[..., 1] * ln[..., 0])
        along = np.abs(np.sum(diff * ln, axis=-1))
        d = np.where(free[:, None], across + 0.25 * along, np.linalg.norm(diff, axis=-1))
        md = (d * wts).sum(axis=-1) / wts.sum()
        ref = np.where(np.isfinite(md), md, np.inf)
        got = _group_distance(img_pts, img_lines, proj, wts)
        got_pre = _group_distance(img_pts, img_lines, proj, wts, free=free, lnz=lnz)
    assert got.shape == (NG, NM, K)
    assert np.array_equal(got, ref) and np.array_equal(got_pre, ref)
    assert np.isinf(ref[:, 0]).all() and np.isfinite(ref[:, 1:]).all()


def test_model_samples_keep_each_segment_together(svd_model):
    # the edge refinement sums each segment's samples as one run
    for smp in (svd_model.samples, svd_model.coarse_samples):
        assert np.all(np.diff(smp.segment) >= 0)
    from poseinit.svd.model import Samples

    smp = svd_model.samples
    order = np.r_[np.arange(1, len(smp.segment)), 0]  # the first point moved to the end
    with pytest.raises(ValueError, match="non-decreasing"):
        Samples(smp.points[order], smp.segment[order], smp.weight[order], smp.antenna[order])


def test_the_marker_spheres_rank_the_refined_candidates(frame, svd_model, camera, nominal):
    """A pose that explains the image edges about as well as the right one but not the
    marker spheres around the body (here the body's symmetric pose, whose edges are the
    same and whose markers lie elsewhere, given a little more edge support, as a rectangle
    of clutter or the body's end face at a wrong range can have) loses to the right pose
    when the candidates are ranked by edge support plus the markers' support
    (``SvdOptions.rank_by_markers``), and wins by edge support alone."""
    from poseinit.svd.initializer import SvdInitializer, SvdOptions, _Refined

    T, ev, _ = frame
    cam = camera.without_distortion()
    on = SvdInitializer(nominal, camera)
    off = SvdInitializer(nominal, camera, SvdOptions(rank_by_markers=False))
    # the disambiguation's own rank at the true pose: the support plus the markers' share
    R, t, sup, _, rank = on._disambiguate(T[:3, :3], T[:3, 3], cam, ev)
    assert pose_errors(g.make_transform(R, t), T)[1] < 1.0
    assert rank > sup + 0.3 * on.options.marker_weight  # the markers are seen, and support it
    # a symmetric pose: the same body edges, the markers elsewhere
    S = next(S for S in svd_model.symmetries if not np.allclose(S, np.eye(4)))
    Td = T @ S
    sup_d, _, _ = score_poses(Td[None, :3, :3], Td[None, :3, 3], svd_model, cam, ev)
    from poseinit.svd.scoring import marker_support
    ms_d = marker_support(Td[None, :3, :3], Td[None, :3, 3], on._markers[0], on._markers[1],
                          svd_model, cam, ev)[0]
    decoy_sup = max(float(sup_d[0]), sup) + 0.03
    decoy = _Refined(Td, decoy_sup, 1.0, 1.0, 1.0, None,
                     rank=decoy_sup + on.options.marker_weight * float(np.nan_to_num(ms_d)))
    right = _Refined(g.make_transform(R, t), sup, 1.0, 1.0, 1.0, None, rank=rank)
    assert max([decoy, right], key=on._rank) is right
    assert max([decoy, right], key=off._rank) is decoy
