"""Joint adjustment of T_support_cam: Jacobian, recovery, outliers, noise estimate, bounds, baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import noisy_centres
from scipy import stats
from scipy.spatial.transform import Rotation

from calibration.solve import (
    P_K1,
    P_K2,
    ZED_FACTORY_SIGMA,
    Observations,
    SolveOptions,
    _normal,
    _Problem,
    _State,
    bounds,
    error_vector,
    hand_eye_li,
    hand_eye_park,
    monte_carlo,
    solve_image_pose,
    solve_joint,
    support_cam_per_image,
)
from rigcore import geometry as g


def _observations(rig, sigma_px, rng):
    per = noisy_centres(rig, sigma_px, rng)
    return Observations.from_lists([uv for uv, _ in per], [m for _, m in per])


def _solved_at_truth(rig, sigma_px, rng, options):
    """The joint solution of noisy centres, started at the true transform."""
    return solve_joint(_observations(rig, sigma_px, rng), rig.T_world_support, rig.markers_world,
                       rig.camera, rig.truth_T_support_cam, options)


def _perturbed(T, dt_m, dr_deg, rng):
    r = np.random.default_rng(rng)
    return g.compose(g.translation(r.normal(0, dt_m, 3)), g.from_rotvec(np.radians(r.normal(0, dr_deg, 3))), T)


@pytest.mark.parametrize("intrinsics", [None, ZED_FACTORY_SIGMA])
def test_jacobian_matches_finite_differences(point_rig, intrinsics):
    rig = point_rig
    obs = _observations(rig, 0.1, 0)
    o = SolveOptions()
    prob = _Problem(obs, rig.T_world_support, rig.markers_world, rig.camera,
                    o.mocap_position_sigma_m, o.mocap_rotation_sigma_rad, o.marker_position_sigma_m,
                    intrinsics)
    # a state away from the measurements, so that every block of the Jacobian is exercised
    r = np.random.default_rng(1)
    T0 = _perturbed(rig.truth_T_support_cam, 0.01, 1.0, 2)
    dR = Rotation.from_rotvec(r.normal(0, 1e-3, (prob.n, 3))).as_matrix()
    s = _State(T0[:3, :3].copy(), T0[:3, 3].copy(), dR @ rig.T_world_support[:, :3, :3],
               rig.T_world_support[:, :3, 3] + r.normal(0, 1e-3, (prob.n, 3)),
               rig.markers_world + r.normal(0, 1e-3, rig.markers_world.shape),
               np.array([2.0, -1.5, 1.0, -0.8, 0.003, -0.001]) if intrinsics else np.zeros(6))
    active = np.ones(len(obs.uv), dtype=bool)
    active[::7] = False  # the Jacobian rows follow the active observations only
    J = prob.jacobian_dense(s, active)
    h = 1e-7
    J_fd = np.zeros_like(J)
    Jpr_fd = np.zeros((prob.P - 6, prob.P))
    for k in range(prob.P):
        dx = np.zeros(prob.P)
        dx[k] = h
        sp, sm = prob.apply(s, dx), prob.apply(s, -dx)
        J_fd[:, k] = ((prob.pixel_residuals(sp, active, False)[0]
                       - prob.pixel_residuals(sm, active, False)[0]) / (2 * h)).ravel()
        Jpr_fd[:, k] = (prob.prior_residuals(sp) - prob.prior_residuals(sm)) / (2 * h)
    scale = np.abs(J_fd).max()
    assert np.abs(J - J_fd).max() < 1e-5 * scale
    # every parameter block is touched by the pixel residuals
    assert np.all(np.abs(J).sum(axis=0) > 0)
    # the priors: diag(prior_weights) on the nuisance columns, nothing on T_support_cam; the
    # rotation rows are exact only at the measurement (first order in the 1e-3 rad offset here)
    Jpr = np.zeros_like(Jpr_fd)
    Jpr[:, 6:] = np.diag(prob.prior_weights)
    assert np.abs(Jpr - Jpr_fd).max() < 2e-3 * np.abs(Jpr_fd).max()
    # the normal equations accumulated from the blocks equal the dense ones
    ne = _normal(prob, s, active, 0.1, None)
    Jd = np.vstack([J / 0.1, Jpr])
    rd = np.r_[prob.pixel_residuals(s, active, False)[0].ravel() / 0.1, prob.prior_residuals(s)]
    assert np.allclose(ne.H, Jd.T @ Jd, rtol=1e-10, atol=1e-6)
    assert np.allclose(ne.g, Jd.T @ rd, rtol=1e-10, atol=1e-6)


def test_noise_free_observations_recover_the_truth_exactly(point_rig):
    rig = point_rig
    obs = _observations(rig, 0.0, 0)
    T0 = _perturbed(rig.truth_T_support_cam, 0.01, 1.0, 3)
    # exact mocap poses and markers: the measured ones are the truth
    sol = solve_joint(obs, rig.truth_T_world_support, rig.truth_markers_world, rig.camera, T0,
                      SolveOptions(pixel_sigma_px=0.05))
    e = error_vector(sol.T_support_cam, rig.truth_T_support_cam)
    assert np.linalg.norm(e[:3]) < 1e-7 and np.linalg.norm(e[3:]) < 1e-8
    assert sol.active.all()
    assert np.abs(sol.residuals_px).max() < 1e-5


def test_noisy_observations_outliers_and_noise_estimate(point_rig):
    rig = point_rig
    sigma = 0.08
    obs = _observations(rig, sigma, 4)
    bad = np.array([3, 40, 77, 150])
    obs.uv[bad] += [[3.0, 0.0], [0.0, -2.0], [1.5, 1.5], [-4.0, 2.0]]
    T0 = _perturbed(rig.truth_T_support_cam, 0.01, 1.0, 5)
    sol = solve_joint(obs, rig.T_world_support, rig.markers_world, rig.camera, T0)
    assert set(np.flatnonzero(~sol.active)) == set(bad)
    # variance component estimation gets the pixel noise back
    assert sol.sigma_px == pytest.approx(sigma, rel=0.15)
    e = error_vector(sol.T_support_cam, rig.truth_T_support_cam)
    sd = np.sqrt(np.diag(sol.covariance))
    assert np.all(np.abs(e) < 4 * sd), (e, sd)
    assert sol.condition < 1e8 and sol.redundancy > 0
    assert sol.T_world_support.shape == rig.T_world_support.shape
    assert sol.markers_world.shape == rig.markers_world.shape


def test_monte_carlo_agrees_with_the_covariance(point_rig):
    o = SolveOptions()
    sol = _solved_at_truth(point_rig, 0.1, 6, o)
    S = monte_carlo(sol, 150, o, rng=0)
    assert S.shape == (150, 6)
    sd_mc = S.std(axis=0, ddof=1)
    sd_cov = np.sqrt(np.diag(sol.covariance))
    # 150 samples: the standard deviation is known to about +-12 % (1 sigma)
    assert np.all(np.abs(sd_mc / sd_cov - 1) < 0.35), sd_mc / sd_cov
    assert np.allclose(S.mean(axis=0), 0, atol=4 * sd_cov / np.sqrt(150))
    assert len(monte_carlo(sol, 0, o)) == 0


def test_covariance_is_honest_over_repeated_noise(point_rig):
    """The Mahalanobis distance of the error follows chi-square(6) over noise realisations."""
    rig = point_rig
    from calibration.synthetic import NoiseModel, perturb_pose

    noise = NoiseModel()
    o = SolveOptions(pixel_sigma_px=0.05)
    r = np.random.default_rng(7)
    d2 = []
    for _ in range(25):
        per = noisy_centres(rig, 0.05, r)
        obs = Observations.from_lists([uv for uv, _ in per], [m for _, m in per])
        Tws = np.stack([perturb_pose(T, noise.mocap_position_m, noise.mocap_rotation_rad, r)
                        for T in rig.truth_T_world_support])
        X = rig.truth_markers_world + r.normal(0, noise.marker_position_m, rig.truth_markers_world.shape)
        sol = solve_joint(obs, Tws, X, rig.camera, rig.truth_T_support_cam, o)
        e = error_vector(sol.T_support_cam, rig.truth_T_support_cam)
        d2.append(float(e @ np.linalg.solve(sol.covariance, e)))
    # mean of chi-square(6) is 6; the mean of 25 draws has a standard deviation of 0.7
    assert 6 - 2.5 < np.mean(d2) < 6 + 2.5, np.mean(d2)


def test_bounds_per_axis_and_norm_percentiles():
    sig = np.array([1e-4, 2e-4, 3e-4, 1e-3, 1e-3, 1e-3])
    b = bounds(np.diag(sig**2), None, rng=0, n_draws=40000)
    rep = b["reported"]
    assert np.allclose(rep["sigma"], sig) and np.allclose(rep["k2"], 2 * sig)
    # isotropic rotation part: the angle norm is sigma times a chi(3) quantile
    for got, p in zip(rep["angle_norm"], (P_K1, P_K2), strict=True):
        assert got == pytest.approx(1e-3 * math.sqrt(stats.chi2.ppf(p, 3)), rel=0.03)
    assert "monte_carlo" not in b
    # Monte Carlo samples wider than the covariance widen the reported bounds
    S = np.random.default_rng(1).normal(0, 2 * sig, (2000, 6))
    b2 = bounds(np.diag(sig**2), S, rng=0)
    assert np.allclose(b2["reported"]["sigma"], 2 * sig, rtol=0.1)
    assert b2["reported"]["position_norm"][1] > 1.8 * b["reported"]["position_norm"][1]


def test_error_vector_convention():
    T = g.compose(g.translation([0.1, -0.2, 0.3]), g.from_rotvec([0.2, 0.1, -0.3]))
    v, w = np.array([1e-3, -2e-3, 5e-4]), np.array([1e-3, 2e-3, -3e-3])
    T_ref = g.make_transform(g.from_rotvec(w)[:3, :3] @ T[:3, :3], T[:3, 3] + v)
    assert np.allclose(error_vector(T, T_ref), np.r_[v, w], atol=1e-12)


def test_per_image_transforms_and_robust_mean(point_rig):
    rig = point_rig
    Tcw = np.stack([g.invert(T @ rig.truth_T_support_cam) for T in rig.truth_T_world_support])
    Tsc = support_cam_per_image(rig.truth_T_world_support, Tcw)
    assert np.allclose(Tsc, rig.truth_T_support_cam, atol=1e-12)
    noisy = np.stack([_perturbed(T, 5e-4, 0.02, k) for k, T in enumerate(Tsc)])
    noisy[4] = _perturbed(noisy[4], 0.05, 0.0, 99)  # the support moved: 5 cm off
    noisy[9] = g.compose(noisy[9], g.rot_x(math.radians(3.0)))  # a wrong association: 3 deg off
    mean = g.robust_mean_pose(noisy, max_position_m=0.02, max_rotation_rad=math.radians(1.0))
    T_mean, keep = mean.T, mean.kept
    assert set(np.flatnonzero(~keep)) == {4, 9} and mean.n_used == len(noisy) - 2
    # limits nothing meets: none kept, said so
    none = g.robust_mean_pose(noisy, max_position_m=1e-9, max_rotation_rad=1e-9)
    assert none.n_used == 0 and not none.kept.any()
    with pytest.raises(ValueError, match="both"):
        g.robust_mean_pose(noisy, max_position_m=0.02)
    e = error_vector(T_mean, rig.truth_T_support_cam)
    assert np.linalg.norm(e[:3]) < 5e-4 and np.degrees(np.linalg.norm(e[3:])) < 0.02


def test_image_pose_and_hand_eye_baselines(point_rig):
    rig = point_rig
    per = noisy_centres(rig, 0.05, 8)
    Tcw = []
    for (uv, idx), T in zip(per, rig.truth_T_world_support, strict=True):
        res = solve_image_pose(uv, rig.truth_markers_world[idx], rig.camera, rng=0)
        assert res.success and res.inliers.all()
        T_true = g.invert(T @ rig.truth_T_support_cam)
        assert g.position_error(res.T_cam_model[:3, 3], T_true[:3, 3]) < 2e-3
        Tcw.append(res.T_cam_model)
    Tcw = np.stack(Tcw)
    for fn in (hand_eye_li, hand_eye_park):
        e = error_vector(fn(rig.truth_T_world_support, Tcw), rig.truth_T_support_cam)
        assert np.linalg.norm(e[:3]) < 3e-3 and np.degrees(np.linalg.norm(e[3:])) < 0.1, fn.__name__


def test_bad_input(point_rig):
    rig = point_rig
    obs = _observations(rig, 0.0, 0)
    T0 = rig.truth_T_support_cam
    with pytest.raises(ValueError, match="T_support_cam_init"):
        solve_joint(obs, rig.T_world_support, rig.markers_world, rig.camera, np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        solve_joint(obs, rig.T_world_support * np.nan, rig.markers_world, rig.camera, T0)
    bad = Observations(obs.image.copy(), obs.marker.copy(), obs.uv.copy())
    bad.marker[0] = len(rig.markers_world)
    with pytest.raises(ValueError, match="out of range"):
        solve_joint(bad, rig.T_world_support, rig.markers_world, rig.camera, T0)
    few = Observations(obs.image[:2], obs.marker[:2], obs.uv[:2])
    with pytest.raises(ValueError, match="at least 3"):
        solve_joint(few, rig.T_world_support, rig.markers_world, rig.camera, T0)
    with pytest.raises(ValueError, match="centres"):
        Observations.from_lists([np.zeros((3, 2))], [np.zeros(2)])
    with pytest.raises(ValueError, match="huber_k"):
        SolveOptions(huber_k=0)
    with pytest.raises(ValueError, match="pixel_sigma_px"):
        SolveOptions(pixel_sigma_px=-1.0)
    with pytest.raises(ValueError, match="min_images"):
        SolveOptions(min_images=0)


def test_intrinsics_uncertainty_is_in_the_covariance_and_the_monte_carlo(point_rig):
    """A principal point known to 1 px (cx a parameter with that prior): the marginal
    covariance of T_support_cam grows over the exact camera's, the Monte Carlo (which draws
    the prior's centre too) agrees with it, and the views tell cx better than the prior."""
    rig = point_rig
    # the same noise in both (given, not estimated from each one's residuals), so that the
    # covariances differ by the camera model alone
    same = {"pixel_sigma_px": 0.05, "variance_components": ()}
    exact = _solved_at_truth(rig, 0.05, 9, SolveOptions(intrinsics_sigma=None, **same))
    o = SolveOptions(intrinsics_sigma=(0, 0, 1.0, 0, 0, 0), **same)
    sol = _solved_at_truth(rig, 0.05, 9, o)
    assert exact.intrinsics is None and exact.covariance_exact_camera is None
    est = sol.intrinsics
    assert list(est.estimated) == [False, False, True, False, False, False]
    assert est.prior_sigma[2] == 1.0 and 0 < est.sigma[2] < 0.7 and est.observable[2]
    assert est.sigma[[0, 1, 3, 4, 5]].tolist() == [0.0] * 5 and est.camera.fy == rig.camera.fy
    sd, sd_exact = np.sqrt(np.diag(sol.covariance)), np.sqrt(np.diag(exact.covariance))
    assert sd[4] > 1.1 * sd_exact[4]  # the rotation about y (about the image's vertical)
    assert np.all(sd >= sd_exact * 0.999)
    # the conditional covariance (cx held at its estimate) is the exact camera's
    assert np.allclose(np.sqrt(np.diag(sol.covariance_exact_camera)), sd_exact, rtol=0.02)
    S = monte_carlo(sol, 300, o, rng=1)
    # 300 samples: a standard deviation is known to about +-4 % (1 sigma)
    assert np.all(np.abs(S.std(axis=0, ddof=1) / sd - 1) < 0.2), S.std(axis=0, ddof=1) / sd
    with pytest.raises(ValueError, match="intrinsics_sigma"):
        SolveOptions(intrinsics_sigma=(1.0, 1.0))
