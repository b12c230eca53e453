"""The least-squares core (rigcore.lsq) and the SO(3) and rigid-transform helpers it uses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from rigcore import geometry as g
from rigcore import lsq


def test_so3_exp_log_round_trip_and_paths_agree() -> None:
    rng = np.random.default_rng(0)
    # tiny (Taylor branch), ordinary and near-pi angles
    w = np.vstack([rng.normal(size=(20, 3)) * s for s in (1e-7, 1e-3, 0.5, 1.5)]
                  + [np.array([[math.pi - 1e-6, 0.0, 0.0]])])
    w = w[np.linalg.norm(w, axis=1) < math.pi]  # the log's range: angles in [0, pi)
    R = g.so3_exp(w)
    assert R.shape == (len(w), 3, 3)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    # the scalar path of a single vector is the same function
    for k in range(len(w)):
        np.testing.assert_allclose(g.so3_exp(w[k]), R[k], atol=1e-15)
    np.testing.assert_allclose(g.so3_log(R), w, atol=1e-9)
    np.testing.assert_allclose(g.so3_log(R[3]), w[3], atol=1e-15)
    with pytest.raises(ValueError, match="shape"):
        g.so3_exp(np.zeros(4))


def test_so3_exp_derivative_at_zero_is_skew() -> None:
    """d exp([w]x) / dw_k at 0 is the generator skew(e_k) (finite differences)."""
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (g.so3_exp(e) - g.so3_exp(-e)) / (2 * h)
        np.testing.assert_allclose(fd, g.skew(np.eye(3)[k]), atol=1e-9)
    a, b = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1, -4.0])
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b), atol=1e-15)


@pytest.mark.parametrize("loss", ["squared", "huber", "cauchy"])
def test_robust_weight_is_derivative_of_rho(loss: str) -> None:
    s = np.array([0.01, 0.5, 3.9, 4.1, 25.0, 400.0])  # across the Huber bend at scale 2
    rho, w = lsq.robust_loss(s, loss, 2.0)
    h = 1e-6
    fd = (lsq.robust_loss(s + h, loss, 2.0)[0] - lsq.robust_loss(s - h, loss, 2.0)[0]) / (2 * h)
    np.testing.assert_allclose(w, fd, rtol=1e-6)
    assert np.all(rho <= s + 1e-12)  # robust losses never exceed the squared one
    with pytest.raises(ValueError, match="loss"):
        lsq.robust_loss(s, "tukey", 2.0)


class _ExpFit:
    """Fit y = a exp(b x) + c: residuals, analytic Jacobian (checked), robust weights."""

    def __init__(self, x, y, loss="squared", scale=1.0):
        self.x, self.y, self.loss, self.scale = x, y, loss, scale

    def residuals(self, p):
        return p[0] * np.exp(p[1] * self.x) + p[2] - self.y

    def jacobian(self, p):
        e = np.exp(p[1] * self.x)
        return np.column_stack([e, p[0] * self.x * e, np.ones_like(self.x)])

    def cost(self, p):
        return float(lsq.robust_loss(self.residuals(p) ** 2, self.loss, self.scale)[0].sum())

    def normal_equations(self, p):
        r, J = self.residuals(p), self.jacobian(p)
        w = lsq.robust_loss(r**2, self.loss, self.scale)[1]
        return J.T @ (J * w[:, None]), J.T @ (w * r)

    def retract(self, p, step):
        return p + step

    def step_scale(self, p):
        return float(np.linalg.norm(p))


def _scene(outliers: int = 0):
    rng = np.random.default_rng(3)
    x = np.linspace(0, 2, 60)
    p_true = np.array([1.5, -1.2, 0.4])
    y = p_true[0] * np.exp(p_true[1] * x) + p_true[2] + rng.normal(0, 0.01, x.size)
    y[rng.choice(x.size, outliers, replace=False)] += 1.0
    return x, y, p_true


def test_problem_jacobian_vs_finite_differences() -> None:
    x, y, p = _scene()
    prob = _ExpFit(x, y)
    h = 1e-7
    fd = np.column_stack([(prob.residuals(p + h * e) - prob.residuals(p - h * e)) / (2 * h)
                          for e in np.eye(3)])
    np.testing.assert_allclose(prob.jacobian(p), fd, rtol=1e-6, atol=1e-9)


def test_lm_reaches_the_least_squares_optimum_and_its_covariance() -> None:
    x, y, _ = _scene()
    prob = _ExpFit(x, y)
    p0 = np.array([1.0, -0.5, 0.0])
    res = lsq.levenberg_marquardt(prob, p0, max_iterations=100, cost_tol=1e-14)
    ref = least_squares(prob.residuals, p0, jac=prob.jacobian, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert res.converged and 0 < res.iterations < 100
    np.testing.assert_allclose(res.x, ref.x, rtol=1e-7)
    assert res.cost == pytest.approx(2 * ref.cost, rel=1e-9)  # scipy's cost has the 1/2
    H, _ = prob.normal_equations(res.x)
    sigma2 = res.cost / (len(x) - 3)
    C = lsq.covariance_from_normal(H, sigma2)
    J = ref.jac
    np.testing.assert_allclose(C, sigma2 * np.linalg.inv(J.T @ J), rtol=1e-6)
    # the noise was 0.01: the standard deviations are of that order, not 0 or inf
    assert np.all(np.sqrt(np.diag(C)) < 0.05) and np.all(np.diag(C) > 0)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_resists_outliers(loss: str) -> None:
    x, y, p_true = _scene(outliers=6)
    p0 = np.array([1.0, -0.5, 0.0])
    plain = lsq.levenberg_marquardt(_ExpFit(x, y), p0, max_iterations=100)
    robust = lsq.levenberg_marquardt(_ExpFit(x, y, loss, 0.03), p0, max_iterations=200)
    err_plain = np.abs(plain.x - p_true).max()
    err_robust = np.abs(robust.x - p_true).max()
    assert err_robust < 0.2 * err_plain
    assert err_robust < 0.03


def test_non_finite_start_and_rejected_steps() -> None:
    class Wall(_ExpFit):
        def cost(self, p):  # inadmissible beyond b = -0.3 (a point "behind the camera")
            return math.inf if p[1] > -0.3 else super().cost(p)

    x, y, _ = _scene()
    res = lsq.levenberg_marquardt(Wall(x, y), np.array([1.0, 0.0, 0.0]), max_iterations=10)
    assert res.iterations == 0 and not res.converged and math.isinf(res.cost)
    res = lsq.levenberg_marquardt(Wall(x, y), np.array([1.0, -0.5, 0.0]), max_iterations=100)
    assert res.x[1] <= -0.3 and math.isfinite(res.cost)


def test_covariance_of_a_rank_deficient_problem_is_inf() -> None:
    J = np.array([[1.0, 2.0], [2.0, 4.0], [3.0, 6.0]])  # colinear columns
    assert np.isinf(lsq.covariance_from_normal(J.T @ J)).all()


def test_check_rigid_names_what_is_wrong() -> None:
    T = g.from_rotvec([0.1, -0.2, 0.3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(g.check_rigid(T.tolist()), T)
    with pytest.raises(ValueError, match="finite 4x4"):
        g.check_rigid(np.eye(3), "T_a")
    bad = T.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        g.check_rigid(bad)
    bad = T.copy()
    bad[:3, :3] *= 1.01
    with pytest.raises(ValueError, match="T_x is not a rigid transform: .*orthonormal"):
        g.check_rigid(bad, "T_x")
    bad = T.copy()
    bad[:3, 0] *= -1
    with pytest.raises(ValueError, match="determinant"):
        g.check_rigid(bad)
    bad = T.copy()
    bad[3, 0] = 0.5
    with pytest.raises(ValueError, match="last row"):
        g.check_rigid(bad)
