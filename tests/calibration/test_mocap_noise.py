"""The support poses' noise in the joint adjustment: dwell means, their measured standard
errors, and the mocap noise estimated from the views (variance components).

Tolerances come from the set-up: 20 views of the simulated world's marker field, the
mocap's jitter of 0.1 mm and 0.03 deg per sample, a per-view systematic part of 0.1 mm
and 0.01 deg; a variance factor estimated from r redundant rows is known to about
1 / sqrt(2 r) (relative, 1 sigma).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import noisy_centres

from calibration.solve import Observations, SolveOptions, error_vector, solve_joint, support_sigmas
from calibration.synthetic import NoiseModel, measure_support_poses, perturb_pose
from rigcore.geometry import so3_log

JITTER_RAD = math.radians(0.03)
SYS_RAD = math.radians(0.01)


def _obs(rig, r, sigma_px=0.05):
    per = noisy_centres(rig, sigma_px, r)
    return Observations.from_lists([uv for uv, _ in per], [m for _, m in per])


def test_support_sigmas_combine_the_systematic_part_and_the_measured_error():
    o = SolveOptions()
    sem = np.array([[1e-5, math.radians(0.003)], [np.nan, np.nan], [0.0, 0.0]])
    sig_t, sig_r = support_sigmas(o, 3, sem)
    assert sig_t[0] == pytest.approx(math.hypot(o.mocap_position_systematic_m, 1e-5))
    assert sig_r[0] == pytest.approx(math.hypot(o.mocap_rotation_systematic_rad, math.radians(0.003)))
    # a NaN row: a pose of one sample, the whole single-sample noise
    assert (sig_t[1], sig_r[1]) == (o.mocap_position_sigma_m, o.mocap_rotation_sigma_rad)
    assert (sig_t[2], sig_r[2]) == (o.mocap_position_systematic_m, o.mocap_rotation_systematic_rad)
    t1, r1 = support_sigmas(o, 2)
    assert np.all(t1 == o.mocap_position_sigma_m) and np.all(r1 == o.mocap_rotation_sigma_rad)
    with pytest.raises(ValueError, match="support_sigma"):
        support_sigmas(o, 3, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="support_sigma"):
        support_sigmas(o, 1, [[-1.0, 0.0]])


def test_dwell_means_and_their_standard_errors_reach_the_covariance(point_rig):
    rig = point_rig
    noise = NoiseModel(mocap_samples=60, mocap_rotation_systematic_rad=SYS_RAD,
                       mocap_position_systematic_m=1e-4)
    r = np.random.default_rng(3)
    Tws, sem = measure_support_poses(rig.truth_T_world_support, noise, r)
    assert sem.shape == (len(Tws), 2)
    # the mean of 60 samples: the jitter over sqrt(60), measured to about +-10 %
    assert np.all(np.abs(sem[:, 1] / (JITTER_RAD / math.sqrt(60)) - 1) < 0.45)
    o = SolveOptions(pixel_sigma_px=0.05, variance_components=(), intrinsics_sigma=None,
                     mocap_rotation_systematic_rad=SYS_RAD)
    sol = solve_joint(_obs(rig, r), Tws, rig.markers_world, rig.camera, rig.truth_T_support_cam, o,
                      support_sigma=sem)
    np.testing.assert_allclose(sol.support_rotation_sigma_rad, np.hypot(SYS_RAD, sem[:, 1]))
    single = solve_joint(_obs(rig, r), Tws, rig.markers_world, rig.camera, rig.truth_T_support_cam, o)
    # the dwell means' prior (0.0104 deg) against one sample's (0.03 deg), which dominates the
    # rotation with the camera exact: about a third of its sigma
    ratio = np.sqrt(np.diag(sol.covariance)[3:] / np.diag(single.covariance)[3:])
    assert np.all(ratio < 0.6), ratio


def _repeat(rig, stated_rad, true_rad, n, variance_components, sigma_px=0.02):
    """Mahalanobis distances of the rotation error and the rotation variance factors.

    The centres' noise is 0.02 px (the simulated ZED's are good to ~0.015 px), so that the
    rotation is the mocap's and a misstated mocap shows in it."""
    o = SolveOptions(pixel_sigma_px=sigma_px, mocap_rotation_sigma_rad=stated_rad,
                     variance_components=variance_components)
    r = np.random.default_rng(11)
    d2, f = [], []
    for _ in range(n):
        Tws = np.stack([perturb_pose(T, 1e-4, true_rad, r) for T in rig.truth_T_world_support])
        X = rig.truth_markers_world + r.normal(0, 1e-4, rig.truth_markers_world.shape)
        sol = solve_joint(_obs(rig, r, sigma_px), Tws, X, rig.camera, rig.truth_T_support_cam, o)
        e = error_vector(sol.T_support_cam, rig.truth_T_support_cam)[3:]
        d2.append(float(e @ np.linalg.solve(sol.covariance[3:, 3:], e)))
        f.append(sol.variance_factors.get("support_rotation", 1.0))
    return np.array(d2), np.array(f)


def test_understated_mocap_noise_is_found_from_the_views(point_rig):
    """Stated 0.015 deg, true 0.03 deg: the views tell (factor 2), and the bounds hold."""
    d2, f = _repeat(point_rig, JITTER_RAD / 2, JITTER_RAD, 12, ("support_position", "support_rotation"))
    # 20 views: 57 redundant rotation rows, the factor known to ~10 %; 12 repetitions
    assert np.all(np.abs(f - 2.0) < 0.6), f
    assert abs(f.mean() - 2.0) < 0.25, f.mean()
    # chi-square(3): mean 3, the mean of 12 draws has a standard deviation of 0.7
    assert d2.mean() < 3 + 2.1, d2.mean()
    # held at the stated noise, the covariance is too small: outside that band
    d2_fixed, _ = _repeat(point_rig, JITTER_RAD / 2, JITTER_RAD, 12, ())
    assert d2_fixed.mean() > 3 + 2.1, d2_fixed.mean()


def test_stated_noise_is_a_floor(point_rig):
    _, f = _repeat(point_rig, JITTER_RAD, JITTER_RAD, 6, ("support_position", "support_rotation"))
    assert np.all(f >= 1.0) and np.median(f) < 1.25, f


def test_a_systematic_field_is_what_every_sample_of_a_placement_keeps(point_rig):
    """``systematic`` (the NatNet simulator's field): the dwell mean lands on the pose plus
    the field's error there (within the jitter's standard error), the rotation in the body
    frame; no per-view draws are made of ``noise.mocap_*_systematic_*``."""
    Tws_true = point_rig.truth_T_world_support[:4]
    dp, dw = np.array([2e-4, -1e-4, 3e-4]), np.radians([0.02, -0.01, 0.015])
    noise = NoiseModel(mocap_samples=400, mocap_position_systematic_m=1.0,
                       mocap_rotation_systematic_rad=1.0)  # ignored: the field is given
    Tws, sem = measure_support_poses(Tws_true, noise, np.random.default_rng(5), lambda T: (dp, dw))
    for T, Tt, s in zip(Tws, Tws_true, sem, strict=True):
        assert np.all(np.abs(T[:3, 3] - Tt[:3, 3] - dp) < 5 * s[0])
        w = so3_log(Tt[:3, :3].T @ T[:3, :3])  # body frame
        assert np.all(np.abs(w - dw) < 5 * s[1] + 1e-9), (w, dw)
