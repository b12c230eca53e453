"""Tests of rigcore.pnp: P3P, RANSAC, LM refinement, Jacobians, covariance, failure modes.

Scenes are seeded and synthetic, realistic for the rig: a 0.1-0.3 m object at 1.0-2.5 m seen
by the nominal ZED HD1080 camera, outliers at known indices displaced 20-150 px from their
true projection (so they are outliers whatever the pose error within the noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from rigcore import geometry as geo
from rigcore import pnp
from rigcore.optics import CameraModel, zed_hd1080_nominal

CAM = zed_hd1080_nominal()


@dataclass
class Scene:
    X: np.ndarray  # (N, 3) model points, m
    uv: np.ndarray  # (N, 2) measured distorted pixels
    uv_true: np.ndarray  # (N, 2) noise-free projections
    T: np.ndarray  # true T_cam_model
    outliers: np.ndarray  # (N,) bool, known outlier set
    noise_px: float


def make_scene(
    seed: int, n: int = 120, outlier_frac: float = 0.0, noise_px: float = 0.5,
    camera: CameraModel = CAM, planar: bool = False,
) -> Scene:
    rng = np.random.default_rng(seed)
    size = rng.uniform(0.1, 0.3)
    X = rng.uniform(-size / 2, size / 2, (n, 3))
    if planar:
        X[:, 2] = 0.0
    dist = rng.uniform(1.0, 2.5)
    R = Rotation.random(random_state=rng).as_matrix()
    t = [rng.uniform(-0.25, 0.25) * dist, rng.uniform(-0.12, 0.12) * dist, dist]
    T = geo.make_transform(R, t)
    uv_true = camera.project(geo.transform_points(T, X))
    assert camera.in_image(uv_true).all()
    uv = uv_true + rng.normal(0.0, noise_px, (n, 2))
    outliers = np.zeros(n, dtype=bool)
    k = int(round(outlier_frac * n))
    idx = rng.choice(n, k, replace=False)
    outliers[idx] = True
    ang = rng.uniform(0, 2 * np.pi, k)
    rad = rng.uniform(20.0, 150.0, k)
    uv[idx] += rad[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    return Scene(X, uv, uv_true, T, outliers, noise_px)


def predicted_covariance(scene: Scene, mask: np.ndarray, camera: CameraModel = CAM) -> np.ndarray:
    """sigma^2 (J^T J)^-1 at the true pose: the spread the noise alone allows."""
    _, J = pnp.reprojection_jacobian(scene.T, scene.X[mask], scene.uv_true[mask], camera)
    Jf = J.reshape(-1, 6)
    return scene.noise_px**2 * np.linalg.inv(Jf.T @ Jf)


def pose_delta(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """The module's perturbation (omega, v) taking T_true to T_est."""
    omega = Rotation.from_matrix(T_est[:3, :3] @ T_true[:3, :3].T).as_rotvec()
    return np.concatenate([omega, T_est[:3, 3] - T_true[:3, 3]])


def assert_pose_within_noise(res: pnp.PoseResult, scene: Scene, cov: np.ndarray, k: float = 5.0):
    """Position and rotation errors within k standard deviations of the noise-only spread."""
    pos_err = geo.position_error(res.T_cam_model[:3, 3], scene.T[:3, 3])
    rot_err = geo.rotation_error_rad(res.T_cam_model, scene.T)
    pos_tol = k * math.sqrt(np.trace(cov[3:, 3:]))
    rot_tol = k * math.sqrt(np.trace(cov[:3, :3]))
    assert pos_err < pos_tol, f"position error {pos_err:.2e} m > {pos_tol:.2e} m"
    assert rot_err < rot_tol, f"rotation error {rot_err:.2e} rad > {rot_tol:.2e} rad"


# --------------------------------------------------------------------------- P3P


def _p3p_problem(rng: np.random.Generator):
    R = Rotation.random(random_state=rng).as_matrix()
    dist = rng.uniform(1.0, 2.5)
    t = np.array([rng.uniform(-0.3, 0.3) * dist, rng.uniform(-0.15, 0.15) * dist, dist])
    size = rng.uniform(0.1, 0.3)
    X = rng.uniform(-0.5, 0.5, (3, 3)) * size
    P = X @ R.T + t
    return P / np.linalg.norm(P, axis=1, keepdims=True), X, R, t, size


def _triangle_ok(X: np.ndarray, size: float) -> bool:
    # sine of the smallest angle bounded away from 0: a sliver triangle is ill-posed for any
    # P3P solver and says nothing about this one
    n = np.linalg.norm(np.cross(X[1] - X[0], X[2] - X[0]))
    sides = [np.linalg.norm(X[i] - X[j]) for i, j in ((0, 1), (0, 2), (1, 2))]
    return n / (max(sides) ** 2) > 1e-3 and min(sides) > 1e-3 * size


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1))
@example(2993057)  # a rotation orthonormal only to 1.3e-8 before p3p's Newton-Schulz step
def test_p3p_true_pose_among_candidates(seed: int) -> None:
    y, X, R, t, size = _p3p_problem(np.random.default_rng(seed))
    if not _triangle_ok(X, size):
        return
    Ts = pnp.p3p(y, X)
    assert 1 <= len(Ts) <= 4
    err = [np.abs(T[:3, :3] - R).max() + np.abs(T[:3, 3] - t).max() for T in Ts]
    # double precision through a quartic: hypothesis finds poorly conditioned (but not
    # sliver) triangles that lose a few more digits than the typical 1e-9
    assert min(err) < 1e-5
    # every candidate reproduces the three bearings exactly, in front of the camera
    for T in Ts:
        P = geo.transform_points(T, X)
        assert np.all(P[:, 2] > 0)
        np.testing.assert_allclose(P / np.linalg.norm(P, axis=1, keepdims=True), y, atol=1e-8)
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-8)


def test_p3p_batch_seeded_many() -> None:
    """20 000 random problems at once: the true pose is always among the candidates."""
    rng = np.random.default_rng(7)
    M = 20000
    R = Rotation.random(M, random_state=rng).as_matrix()
    d = rng.uniform(1.0, 2.5, M)
    t = np.column_stack([rng.uniform(-0.3, 0.3, M) * d, rng.uniform(-0.15, 0.15, M) * d, d])
    X = rng.uniform(-0.5, 0.5, (M, 3, 3)) * rng.uniform(0.1, 0.3, M)[:, None, None]
    P = np.einsum("mij,mkj->mki", R, X) + t[:, None]
    Rs, ts, valid = pnp.p3p_batch(P, X)  # bearings need not be unit vectors
    err = np.abs(Rs - R[:, None]).max(axis=(-2, -1)) + np.abs(ts - t[:, None]).max(axis=-1)
    best = np.where(valid, err, np.inf).min(axis=1)
    assert np.all(best < 1e-6), f"{np.sum(best >= 1e-6)} problems missed, worst {best.max()}"
    # the batch agrees with the one-problem interface
    for m in range(5):
        Ts = pnp.p3p(P[m], X[m])
        assert len(Ts) == valid[m].sum()
        np.testing.assert_allclose(Ts[:, :3, :3], Rs[m][valid[m]])


def test_p3p_degenerate_gives_no_solution() -> None:
    y = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0]])
    colinear = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]])
    assert len(pnp.p3p(y, colinear)) == 0
    same = np.zeros((3, 3))
    assert len(pnp.p3p(y, same)) == 0


def test_p3p_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        pnp.p3p(np.ones((4, 3)), np.ones((4, 3)))
    with pytest.raises(ValueError):
        pnp.p3p(np.full((3, 3), np.nan), np.ones((3, 3)))
    with pytest.raises(ValueError):
        pnp.p3p_batch(np.ones((2, 3, 3)), np.ones((3, 3, 3)))


# --------------------------------------------------------------------------- projection, Jacobians


def test_projection_matches_camera_and_opencv() -> None:
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-0.6, 0.6, 500), rng.uniform(-0.35, 0.35, 500),
                         rng.uniform(0.8, 2.5, 500)])
    uv, _ = pnp.projection_jacobian(P, CAM)
    np.testing.assert_allclose(uv, CAM.project(P), atol=1e-9)
    cv_uv, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), CAM.K, CAM.dist)
    np.testing.assert_allclose(uv, cv_uv.reshape(-1, 2), atol=1e-7)
    behind = pnp.projection_jacobian(np.array([[0.0, 0.0, -1.0]]), CAM)[0]
    assert np.isnan(behind).all()


@pytest.mark.parametrize("camera", [CAM, CAM.without_distortion()], ids=["distorted", "pinhole"])
def test_projection_jacobian_vs_finite_differences(camera: CameraModel) -> None:
    rng = np.random.default_rng(4)
    P = np.column_stack([rng.uniform(-0.6, 0.6, 50), rng.uniform(-0.35, 0.35, 50),
                         rng.uniform(0.8, 2.5, 50)])
    _, J = pnp.projection_jacobian(P, camera)
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        num = (camera.project(P + d) - camera.project(P - d)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], num, rtol=1e-6, atol=1e-3)


def test_pose_jacobian_vs_finite_differences() -> None:
    scene = make_scene(11, n=40, noise_px=1.0)
    T = scene.T @ geo.from_rotvec([0.01, -0.02, 0.015], [0.003, -0.002, 0.01])
    r0, J = pnp.reprojection_jacobian(T, scene.X, scene.uv, CAM)
    np.testing.assert_allclose(r0, pnp.reprojection_residuals(T, scene.X, scene.uv, CAM))
    R, t = T[:3, :3], T[:3, 3]

    def perturbed(d: np.ndarray) -> np.ndarray:
        Tp = geo.make_transform(pnp.rotvec_exp(d[:3]) @ R, t + d[3:])
        return pnp.reprojection_residuals(Tp, scene.X, scene.uv, CAM)

    h = 1e-7
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        num = (perturbed(d) - perturbed(-d)) / (2 * h)
        # px/rad and px/m are ~1e3: central differences are good to ~1e-6 relative
        np.testing.assert_allclose(J[:, :, k], num, rtol=1e-5, atol=1e-5 * np.abs(num).max())


def test_rotvec_exp_matches_scipy() -> None:
    rng = np.random.default_rng(5)
    for w in [np.zeros(3), np.array([1e-9, 0, 0]), *rng.normal(0, 1, (20, 3)),
              *rng.normal(0, 1e-5, (5, 3))]:
        np.testing.assert_allclose(pnp.rotvec_exp(w), Rotation.from_rotvec(w).as_matrix(),
                                   atol=1e-14)


# --------------------------------------------------------------------------- RANSAC


@pytest.mark.parametrize("outlier_frac", [0.0, 0.1, 0.25, 0.5])
@pytest.mark.parametrize("seed", range(4))
def test_ransac_recovers_pose_and_outliers(seed: int, outlier_frac: float) -> None:
    scene = make_scene(100 + seed, n=120, outlier_frac=outlier_frac, noise_px=0.5)
    res = pnp.estimate_pose_ransac(scene.X, scene.uv, CAM, rng=seed)
    assert res.success, res.reason
    # the threshold (4 px) is 8 sigma of the noise: every inlier kept, every outlier found
    np.testing.assert_array_equal(res.inliers, ~scene.outliers)
    assert res.num_inliers == int((~scene.outliers).sum())
    assert_pose_within_noise(res, scene, predicted_covariance(scene, ~scene.outliers))
    # the residuals of the inliers are the noise: RMS of a 2D norm is sqrt(2) sigma
    assert 0.8 * math.sqrt(2) * 0.5 < res.rms_px < 1.2 * math.sqrt(2) * 0.5
    assert res.residuals_px.shape == (120,)
    assert np.all(res.residuals_px[scene.outliers] > 4.0)
    assert res.ransac_iterations >= pnp.RansacOptions().min_iterations
    assert res.covariance.shape == (6, 6) and np.all(np.isfinite(res.covariance))
    assert res.reason == ""


def test_ransac_many_points_many_outliers() -> None:
    """What the pose initializers pass: thousands of correspondences, most of them wrong."""
    scene = make_scene(21, n=3000, outlier_frac=0.6, noise_px=1.0)
    # 6 sigma: a 2D Gaussian leaves it with probability exp(-18), so no inlier is lost
    opts = pnp.RansacOptions(max_reproj_error_px=6.0)
    res = pnp.estimate_pose_ransac(scene.X, scene.uv, CAM, opts, rng=0)
    assert res.success, res.reason
    np.testing.assert_array_equal(res.inliers, ~scene.outliers)
    assert_pose_within_noise(res, scene, predicted_covariance(scene, ~scene.outliers))


def test_ransac_planar_target() -> None:
    scene = make_scene(31, n=60, outlier_frac=0.2, noise_px=0.3, planar=True)
    res = pnp.estimate_pose_ransac(scene.X, scene.uv, CAM, rng=1)
    assert res.success, res.reason
    np.testing.assert_array_equal(res.inliers, ~scene.outliers)
    assert_pose_within_noise(res, scene, predicted_covariance(scene, ~scene.outliers))


def test_ransac_survives_batches_without_a_model() -> None:
    """An estimator whose models are a tuple of arrays (the pose estimator's (R, t)) can return
    a tuple of empty arrays for a batch (every P3P sample degenerate): no model, no crash."""
    from rigcore.pnp.ransac import ransac

    class NoModels:
        num_data, sample_size = 10, 3

        def generate(self, samples):
            return np.zeros((0, 3, 3)), np.zeros((0, 3))

        def score(self, models, best_num_inliers=0):
            return np.zeros(0), np.zeros(0, dtype=np.intp)

    out = ransac(NoModels(), pnp.RansacOptions(max_iterations=50, min_iterations=10), rng=0)
    assert out.model is None and out.num_inliers == 0 and out.iterations >= 10


def test_ransac_is_reproducible_with_seed() -> None:
    scene = make_scene(41, n=80, outlier_frac=0.4)
    a = pnp.estimate_pose_ransac(scene.X, scene.uv, CAM, rng=123)
    b = pnp.estimate_pose_ransac(scene.X, scene.uv, CAM, rng=np.random.default_rng(123))
    np.testing.assert_array_equal(a.T_cam_model, b.T_cam_model)
    assert a.ransac_iterations == b.ransac_iterations


def test_adaptive_iteration_count() -> None:
    assert pnp.num_ransac_iterations(0.5, 3, 0.99) == pytest.approx(
        math.log(0.01) / math.log(1 - 0.125)
    )
    assert pnp.num_ransac_iterations(0.0, 3, 0.99) == math.inf
    assert pnp.num_ransac_iterations(1.0, 3, 0.99) == 0.0
    # more outliers, more samples; the loop stops near the adaptive count
    few = make_scene(51, n=100, outlier_frac=0.1)
    many = make_scene(51, n=100, outlier_frac=0.6)
    opts = pnp.RansacOptions(min_iterations=1, batch_size=8)
    r_few = pnp.estimate_pose_ransac(few.X, few.uv, CAM, opts, rng=0)
    r_many = pnp.estimate_pose_ransac(many.X, many.uv, CAM, opts, rng=0)
    assert r_few.success and r_many.success
    k_many = pnp.num_ransac_iterations(0.4, 3, opts.confidence)
    assert r_few.ransac_iterations < r_many.ransac_iterations
    assert r_many.ransac_iterations <= math.ceil(k_many) + 4 * opts.batch_size


def test_score_chunking_gives_same_scores() -> None:
    scene = make_scene(61, n=500, outlier_frac=0.3)
    est = pnp.AbsolutePoseEstimator(scene.X, CAM.normalize(scene.uv), CAM, 4.0)
    samples = pnp._draw_samples(np.random.default_rng(0), 500, 3, 64)
    models = est.generate(samples)
    cost, n = est.score(models)
    est.score_budget = 1000  # two hypotheses per chunk
    cost2, n2 = est.score(models)
    np.testing.assert_allclose(cost, cost2)
    np.testing.assert_array_equal(n, n2)
    # the bail-out test on a subset skips hopeless models only: the best is scored exactly
    assert est.subset is not None
    est.subset = None
    full, n_full = est.score(models)
    assert np.isinf(cost).sum() > 0
    np.testing.assert_allclose(cost[np.isfinite(cost)], full[np.isfinite(cost)])
    assert cost.min() == full.min() and n.max() == n_full.max()


def test_draw_samples_are_distinct_and_cover() -> None:
    rng = np.random.default_rng(0)
    for size in (3, 2, 5):
        s = pnp._draw_samples(rng, 7, size, 5000)
        assert s.shape == (5000, size)
        assert np.all(np.sort(s, axis=1)[:, 1:] != np.sort(s, axis=1)[:, :-1])
        counts = np.bincount(s.ravel(), minlength=7)
        expected = 5000 * size / 7
        assert np.all(np.abs(counts - expected) < 5 * math.sqrt(expected))


class LineEstimator:
    """A 2D line model y = a x + b: the RANSAC loop is generic, not tied to P3P."""

    sample_size = 2

    def __init__(self, pts: np.ndarray, th: float) -> None:
        self.pts, self.num_data, self.th2 = pts, len(pts), th * th

    def generate(self, samples):
        p, q = self.pts[samples[:, 0]], self.pts[samples[:, 1]]
        ok = np.abs(q[:, 0] - p[:, 0]) > 1e-9
        a = (q[ok, 1] - p[ok, 1]) / (q[ok, 0] - p[ok, 0])
        return np.column_stack([a, p[ok, 1] - a * p[ok, 0]])

    def _e2(self, models):
        return (models[:, :1] * self.pts[:, 0] + models[:, 1:] - self.pts[:, 1]) ** 2

    def score(self, models, best_num_inliers=0):
        e2 = self._e2(models)
        return np.minimum(e2, self.th2).sum(1), (e2 < self.th2).sum(1)

    def take(self, models, i):
        return models[i]

    def inliers(self, model):
        return self._e2(model[None])[0] < self.th2

    def refine(self, model, inl):
        A = np.column_stack([self.pts[inl, 0], np.ones(inl.sum())])
        return np.linalg.lstsq(A, self.pts[inl, 1], rcond=None)[0][None]


def test_generic_ransac_on_a_line_model() -> None:
    rng = np.random.default_rng(9)
    x = rng.uniform(0, 10, 200)
    pts = np.column_stack([x, 0.7 * x - 2 + rng.normal(0, 0.05, 200)])
    out = rng.random(200) < 0.4
    pts[out, 1] += rng.choice([-1, 1], out.sum()) * rng.uniform(1, 5, out.sum())
    # more samples than the inlier ratio needs, so that local optimisation runs too
    outcome = pnp.ransac(LineEstimator(pts, 0.3), pnp.RansacOptions(min_iterations=200), rng=0)
    np.testing.assert_allclose(outcome.model, [0.7, -2.0], atol=0.03)
    assert outcome.num_inliers == int((~out).sum())
    assert outcome.refinements >= 1


# --------------------------------------------------------------------------- refinement


def test_refine_pose_converges_from_perturbed_start() -> None:
    scene = make_scene(71, n=80, noise_px=0.5)
    T0 = scene.T @ geo.from_rotvec([0.05, -0.04, 0.03], [0.02, -0.01, 0.05])
    res = pnp.refine_pose(T0, scene.X, scene.uv, CAM)
    assert res.success, res.reason
    assert res.ransac_iterations == 0 and res.lm_iterations >= 2
    assert_pose_within_noise(res, scene, predicted_covariance(scene, np.ones(80, bool)))
    # at the optimum the gradient vanishes (first-order optimality of eq. 1)
    r, J = pnp.reprojection_jacobian(res.T_cam_model, scene.X, scene.uv, CAM)
    g = J.reshape(-1, 6).T @ r.reshape(-1)
    assert np.abs(g).max() < 1e-6 * np.abs(J).max() * np.abs(r).max()


def test_refine_pose_mask_and_threshold() -> None:
    scene = make_scene(72, n=80, outlier_frac=0.25)
    res = pnp.refine_pose(scene.T, scene.X, scene.uv, CAM, mask=~scene.outliers,
                          inlier_threshold_px=4.0)
    assert res.success
    np.testing.assert_array_equal(res.inliers, ~scene.outliers)
    res_all = pnp.refine_pose(scene.T, scene.X, scene.uv, CAM, mask=~scene.outliers)
    np.testing.assert_array_equal(res_all.inliers, ~scene.outliers)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_resists_outliers(loss: str) -> None:
    scene = make_scene(81, n=150, outlier_frac=0.1, noise_px=0.5)
    cov = predicted_covariance(scene, ~scene.outliers)
    squared = pnp.refine_pose(scene.T, scene.X, scene.uv, CAM)
    robust = pnp.refine_pose(scene.T, scene.X, scene.uv, CAM,
                             pnp.LMOptions(loss=loss, loss_scale_px=1.0))
    assert robust.success
    err_sq = geo.position_error(squared.T_cam_model[:3, 3], scene.T[:3, 3])
    err_rb = geo.position_error(robust.T_cam_model[:3, 3], scene.T[:3, 3])
    assert err_rb < err_sq
    k = 5.0 if loss == "cauchy" else 8.0  # Huber keeps a linear pull from the outliers
    assert_pose_within_noise(robust, scene, cov, k=k)


def test_covariance_matches_monte_carlo_spread() -> None:
    """Spread of 300 noisy refinements vs the covariance the results predict."""
    base = make_scene(91, n=40, noise_px=1.0)
    rng = np.random.default_rng(0)
    deltas, covs = [], []
    for _ in range(300):
        uv = base.uv_true + rng.normal(0.0, 1.0, base.uv_true.shape)
        res = pnp.refine_pose(base.T, base.X, uv, CAM)
        assert res.success
        deltas.append(pose_delta(res.T_cam_model, base.T))
        covs.append(res.covariance)
    D = np.array(deltas)
    C_pred = np.mean(covs, axis=0)
    C_mc = np.cov(D.T)
    # per-parameter variances agree within the sampling error of 300 draws (~8 %)
    ratio = np.diag(C_mc) / np.diag(C_pred)
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio
    # Mahalanobis distances follow chi2(6): mean 6, sampling std ~ 0.2
    m = np.einsum("ni,ij,nj->n", D, np.linalg.inv(C_pred), D)
    assert 5.0 < m.mean() < 7.0
    # the sigma the results estimate is the true noise
    assert res.sigma_px == pytest.approx(1.0, rel=0.25)


def test_covariance_with_known_sigma() -> None:
    scene = make_scene(92, n=60, noise_px=0.5)
    res = pnp.refine_pose(scene.T, scene.X, scene.uv, CAM, pnp.LMOptions(sigma_px=0.5))
    assert res.sigma_px == 0.5
    C = predicted_covariance(scene, np.ones(60, bool))
    # the estimate differs from the truth by the noise: compare in units of the std devs
    s = np.sqrt(np.diag(C))
    np.testing.assert_allclose(res.covariance / np.outer(s, s), C / np.outer(s, s), atol=0.02)


# --------------------------------------------------------------------------- failures


def test_too_few_points_fail() -> None:
    scene = make_scene(1, n=10)
    res = pnp.estimate_pose_ransac(scene.X[:3], scene.uv[:3], CAM)
    assert not res.success and "too few" in res.reason
    assert res.inliers.shape == (3,) and not res.inliers.any()
    assert np.isnan(res.T_cam_model).all()
    r = pnp.refine_pose(scene.T, scene.X[:2], scene.uv[:2], CAM)
    assert not r.success and "too few" in r.reason
    empty = pnp.estimate_pose_ransac(np.zeros((0, 3)), np.zeros((0, 2)), CAM)
    assert not empty.success


def test_degenerate_points_fail() -> None:
    s = np.linspace(-0.1, 0.1, 30)
    line = np.column_stack([s, 0.5 * s, np.zeros(30)])
    T = geo.make_transform(np.eye(3), [0, 0, 1.5])
    uv = CAM.project(geo.transform_points(T, line))
    res = pnp.estimate_pose_ransac(line, uv, CAM)
    assert not res.success and "degenerate" in res.reason
    same = np.tile([[0.01, 0.02, 0.03]], (10, 1))
    res = pnp.estimate_pose_ransac(same, np.tile([[900.0, 500.0]], (10, 1)), CAM)
    assert not res.success and "degenerate" in res.reason
    scene = make_scene(2, n=20)
    res = pnp.estimate_pose_ransac(scene.X, np.tile([[900.0, 500.0]], (20, 1)), CAM)
    assert not res.success and "degenerate" in res.reason
    # refinement on colinear points: the rotation about the line is free
    res = pnp.refine_pose(T, line, uv, CAM)
    assert not res.success and "degenerate" in res.reason


def test_all_outliers_fail() -> None:
    rng = np.random.default_rng(3)
    X = rng.uniform(-0.1, 0.1, (60, 3))
    uv = rng.uniform([0, 0], [1919, 1079], (60, 2))
    res = pnp.estimate_pose_ransac(X, uv, CAM, rng=0)
    assert not res.success
    assert "inliers" in res.reason
    assert res.ransac_iterations == pnp.RansacOptions().max_iterations or res.num_inliers < 6


def test_behind_camera_refinement_fails() -> None:
    scene = make_scene(4, n=20)
    T_back = geo.make_transform(scene.T[:3, :3], -scene.T[:3, 3])
    res = pnp.refine_pose(T_back, scene.X, scene.uv, CAM)
    assert not res.success and "behind" in res.reason


@pytest.mark.parametrize(
    "X, uv",
    [
        (np.zeros((10, 2)), np.zeros((10, 2))),
        (np.zeros((10, 3)), np.zeros((10, 3))),
        (np.zeros((10, 3)), np.zeros((9, 2))),
        (np.full((10, 3), np.nan), np.zeros((10, 2))),
        (np.zeros((10, 3)), np.full((10, 2), np.inf)),
        (np.zeros(30), np.zeros(20)),
    ],
)
def test_bad_input_raises(X: np.ndarray, uv: np.ndarray) -> None:
    with pytest.raises(ValueError):
        pnp.estimate_pose_ransac(X, uv, CAM)
    with pytest.raises(ValueError):
        pnp.refine_pose(np.eye(4), X, uv, CAM)
    with pytest.raises(ValueError):
        pnp.reprojection_residuals(np.eye(4), X, uv, CAM)


def test_bad_arguments_raise() -> None:
    scene = make_scene(5, n=20)
    with pytest.raises(ValueError):
        pnp.estimate_pose_ransac(scene.X, scene.uv, camera=CAM.K)
    with pytest.raises(ValueError):
        pnp.estimate_pose_ransac(scene.X, scene.uv, CAM, options=pnp.LMOptions())
    with pytest.raises(ValueError):
        pnp.refine_pose(np.diag([1.0, 1.0, 2.0, 1.0]), scene.X, scene.uv, CAM)
    with pytest.raises(ValueError):
        pnp.refine_pose(np.full((4, 4), np.nan), scene.X, scene.uv, CAM)
    with pytest.raises(ValueError):
        pnp.refine_pose(scene.T, scene.X, scene.uv, CAM, mask=np.ones(5, bool))
    for bad in (dict(confidence=1.0), dict(max_reproj_error_px=0.0), dict(min_inliers=3),
                dict(batch_size=0), dict(lm="x"), dict(final_rounds=0)):
        with pytest.raises(ValueError):
            pnp.RansacOptions(**bad)
    for bad in (dict(loss="l1"), dict(loss_scale_px=-1.0), dict(sigma_px=0.0),
                dict(max_iterations=-1)):
        with pytest.raises(ValueError):
            pnp.LMOptions(**bad)
