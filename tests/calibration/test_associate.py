"""2D-3D association: from a rough prior, by P3P search, gating, ambiguity, too few matches."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.associate import (
    AssociationOptions,
    associate_with_prior,
    associate_without_prior,
    match_at_pose,
)
from rigcore import geometry as g


def _scene(rig, image: int, sigma_px: float, n_clutter: int, rng):
    """Visible markers of one image (noisy, shuffled) plus clutter detections at known rows.

    Returns (uv (N, 2), true marker of each row or -1 for clutter, T_cam_world true).
    """
    r = np.random.default_rng(rng)
    T_cw = g.invert(rig.truth_T_world_support[image] @ rig.truth_T_support_cam)
    uv_true = rig.truth_centres_uv[image]
    vis = np.flatnonzero(rig.truth_visible[image])
    uv = uv_true[vis] + r.normal(0, sigma_px, (len(vis), 2))
    # clutter: far (> 40 px) from every true marker image
    clutter = []
    while len(clutter) < n_clutter:
        c = r.uniform([50, 50], [rig.camera.width - 50, rig.camera.height - 50])
        if np.min(np.linalg.norm(uv_true[vis] - c, axis=1)) > 40:
            clutter.append(c)
    U = np.vstack([uv, np.reshape(clutter, (-1, 2))])
    truth = np.r_[vis, np.full(n_clutter, -1)]
    perm = r.permutation(len(U))
    return U[perm], truth[perm], T_cw


def _pairs(a):
    return {(int(d), int(m)) for d, m in zip(a.detection_index, a.marker_index, strict=True)}


def _true_pairs(truth):
    return {(i, int(m)) for i, m in enumerate(truth) if m >= 0}


def test_with_a_rough_prior_matches_every_marker_and_no_clutter(point_rig):
    rig = point_rig
    # the nominal bracket is a few cm and ~2 deg off the hidden truth
    prior = g.compose(g.translation([0.0, 0.05, -0.03]), g.from_rotvec(np.radians([1.5, -1.0, 2.0])))
    for i in range(4):
        U, truth, T_cw = _scene(rig, i, 0.05, n_clutter=5, rng=i)
        T0 = g.invert(rig.T_world_support[i] @ prior)
        a = associate_with_prior(U, rig.markers_world, T0, rig.camera, rng=i)
        assert a.ok, a.reason
        assert a.status == "ok" and a.reason == ""
        assert _pairs(a) == _true_pairs(truth)
        assert a.n_expected >= a.n_matched
        # the pose it matched at is the true one to well within the gate
        assert g.position_error(a.T_cam_world[:3, 3], T_cw[:3, 3]) < 5e-3


def test_without_a_prior_the_p3p_search_finds_the_assignment(point_rig):
    rig = point_rig
    for i in range(3):
        U, truth, T_cw = _scene(rig, i, 0.05, n_clutter=3, rng=10 + i)
        a = associate_without_prior(U, rig.markers_world, rig.camera, rng=i)
        assert a.ok, a.reason
        assert _pairs(a) == _true_pairs(truth)
        assert g.position_error(a.T_cam_world[:3, 3], T_cw[:3, 3]) < 5e-3
        assert np.degrees(g.rotation_error_rad(a.T_cam_world[:3, :3], T_cw[:3, :3])) < 0.2


def test_match_at_pose_gates_and_assigns_one_to_one(point_rig):
    rig = point_rig
    U, truth, T_cw = _scene(rig, 0, 0.0, n_clutter=0, rng=0)
    # one detection moved outside the 6 px gate: that marker is not matched
    U = U.copy()
    U[0] += [9.0, 0.0]
    a = match_at_pose(U, rig.markers_world, T_cw, rig.camera)
    assert a.ok
    expected = _true_pairs(truth) - {(0, int(truth[0]))}
    assert _pairs(a) == expected


def test_two_detections_for_one_marker_are_ambiguous(point_rig):
    rig = point_rig
    U, truth, T_cw = _scene(rig, 1, 0.0, n_clutter=0, rng=1)
    # a detection 1 px from marker truth[0]'s prediction and a second one 1.5 px on the other
    # side: within the ambiguity ratio (3x) of each other, so neither can be trusted
    U2 = np.vstack([U, U[0] - [1.5, 0.0]])
    U2[0] += [1.0, 0.0]
    a = match_at_pose(U2, rig.markers_world, T_cw, rig.camera)
    assert int(truth[0]) in a.ambiguous_markers
    assert int(truth[0]) not in set(a.marker_index.tolist())
    assert a.ok  # the other markers still suffice
    assert _pairs(a) == _true_pairs(truth) - {(0, int(truth[0]))}
    # a second detection far beyond the ratio (nearest at 0.2 px, other at 3 px) is not
    U4 = np.vstack([U, U[0] + [3.0, 0.0]])
    U4[0] += [0.2, 0.0]
    c = match_at_pose(U4, rig.markers_world, T_cw, rig.camera)
    assert c.ambiguous_markers == [] and _pairs(c) == _true_pairs(truth)
    # with every marker doubled the image is reported as ambiguous, not silently matched
    U3 = np.vstack([U + [1.0, 0.0], U - [1.5, 0.0]])
    b = match_at_pose(U3, rig.markers_world, T_cw, rig.camera)
    assert not b.ok and b.status == "ambiguous"
    assert "ambiguous" in b.reason and b.n_matched == 0


def test_too_few_and_no_detections_are_reported_not_raised(point_rig):
    rig = point_rig
    U, truth, T_cw = _scene(rig, 2, 0.0, n_clutter=0, rng=2)
    X = rig.markers_world
    T0 = g.invert(rig.T_world_support[2] @ rig.truth_T_support_cam)
    for few in (0, 1, 2, 3):
        a = associate_with_prior(U[:few], X, T0, rig.camera, rng=0)
        assert not a.ok
        assert a.status == ("no_detections" if few == 0 else "too_few"), a.status
        assert a.reason
        b = associate_without_prior(U[:few], X, rig.camera, rng=0)
        assert not b.ok and b.status in ("no_detections", "too_few") and b.reason
    # four or five detections: fewer than min_matches (6) unambiguous matches
    a = associate_with_prior(U[:5], X, T0, rig.camera, rng=0)
    assert not a.ok and a.status == "too_few" and "need 6" in a.reason
    # many putative pairs but only 3 distinct detections (three detections in a cluster
    # near the predictions, within the wide prior gate of several markers)
    cluster = U[:3]
    a = associate_with_prior(cluster, X, T0, rig.camera, AssociationOptions(prior_gate_px=2000), rng=0)
    assert not a.ok and a.status == "too_few" and "4 are needed" in a.reason
    # a prior so far off that nothing is predicted near any detection
    far = g.invert(rig.T_world_support[2] @ g.compose(rig.truth_T_support_cam, g.rot_y(np.radians(90))))
    a = associate_with_prior(U, X, far, rig.camera, rng=0)
    assert not a.ok and a.status == "too_few"


def test_detections_that_are_not_the_field_find_no_assignment(point_rig):
    rig = point_rig
    rng = np.random.default_rng(4)
    U = rng.uniform([0, 0], [rig.camera.width, rig.camera.height], (12, 2))
    a = associate_without_prior(U, rig.markers_world, rig.camera, rng=0)
    assert not a.ok and a.status == "too_few"
    assert "no P3P hypothesis" in a.reason


def test_bad_input_raises_value_error(point_rig):
    rig = point_rig
    X, cam = rig.markers_world, rig.camera
    T = np.eye(4)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        match_at_pose(np.zeros((5, 3)), X, T, cam)
    with pytest.raises(ValueError, match="M >= 3"):
        match_at_pose(np.zeros((5, 2)), X[:2], T, cam)
    with pytest.raises(ValueError, match="finite"):
        associate_without_prior(np.full((5, 2), np.nan), X, cam)
    with pytest.raises(ValueError, match="T_cam_world_prior"):
        associate_with_prior(np.zeros((5, 2)), X, np.full((4, 4), np.nan), cam)
    with pytest.raises(ValueError, match="min_matches"):
        AssociationOptions(min_matches=3)
    with pytest.raises(ValueError, match="gate"):
        AssociationOptions(gate_px=10, prior_gate_px=5)
    with pytest.raises(ValueError, match="ambiguity_ratio"):
        AssociationOptions(ambiguity_ratio=0.5)
