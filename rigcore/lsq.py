"""Robust non-linear least squares: one Levenberg-Marquardt core for every solver of the rig.

The resection (:func:`rigcore.pnp.refine_pose`), the joint camera-to-support adjustment
(:func:`calibration.solve.solve_joint`) and the pose initializers' refinements minimise

    F(x) = sum_i rho(||r_i(x)||^2)

over parameters ``x`` that may live on a manifold (rotations): the problem supplies the
cost, the Gauss-Newton normal equations ``H = J^T W J``, ``g = J^T W r`` (``W`` the robust
weights ``rho'``, IRLS) at a point, and the update ``x <- x [+] step``. Everything here is
independent of what the residuals are.

* :func:`levenberg_marquardt`: LM with Marquardt's diagonal scaling and the gain-ratio
  damping update of Madsen, Nielsen and Tingleff (2004, eq. 2.21); a step whose cost is
  not finite (e.g. a point behind the camera) is rejected like one that raises the cost.
* :func:`robust_loss`: ``rho`` and its weight ``rho'`` for ``"squared"``, ``"huber"``,
  ``"cauchy"`` of squared residual norms.
* :func:`covariance_from_normal`: ``sigma^2 H^-1`` at the solution, ``inf`` when ``H`` is
  rank-deficient (the parameters are not determined).
* :func:`rigcore.geometry.so3_exp` / :func:`rigcore.geometry.so3_log` (re-exported here):
  the rotation update ``R <- exp([omega]x) R`` and its inverse.

Convention: the cost is the plain sum (no 1/2), so ``H`` and ``g`` above are the halves of
its Hessian approximation and gradient, and the predicted decrease of a step ``h`` is
``h . (mu D h - g)``.

References
----------
Madsen, Nielsen and Tingleff, "Methods for Non-Linear Least Squares Problems", 2004,
Sec. 3.2 (LM, damping update). Triggs et al., "Bundle Adjustment - A Modern Synthesis",
2000, Sec. 3-4 (robust losses by IRLS, covariance from the normal matrix). Huber, "Robust
Statistics", 1981.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from rigcore.geometry import skew, so3_exp, so3_log

Array = NDArray[np.float64]

Loss = Literal["squared", "huber", "cauchy"]
LOSSES = ("squared", "huber", "cauchy")

__all__ = [
    "LOSSES",
    "LMResult",
    "LeastSquaresProblem",
    "covariance_from_normal",
    "levenberg_marquardt",
    "robust_loss",
    "skew",
    "so3_exp",
    "so3_log",
]


def robust_loss(sq: Array, loss: str, scale: float) -> tuple[Array, Array]:
    """Robust cost ``rho(s)`` and weight ``rho'(s)`` of squared residual norms ``s``.

    ``squared``: ``rho = s``; ``huber``: ``s`` inside ``scale``, ``2 scale sqrt(s) - scale^2``
    beyond; ``cauchy``: ``scale^2 log(1 + s / scale^2)``. ``scale`` is in the residuals'
    units (e.g. pixels); ``s`` in their square.
    """
    if loss == "squared":
        return sq, np.ones_like(sq)
    c2 = scale * scale
    if loss == "huber":
        r = np.sqrt(sq)
        inside = sq <= c2
        rho = np.where(inside, sq, 2.0 * scale * r - c2)
        w = np.where(inside, 1.0, scale / np.maximum(r, 1e-300))
        return rho, w
    if loss == "cauchy":
        return c2 * np.log1p(sq / c2), 1.0 / (1.0 + sq / c2)
    raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")


class LeastSquaresProblem(Protocol):
    """What :func:`levenberg_marquardt` needs of a problem (``x`` is any state object).

    ``cost(x)``: ``F(x)`` (``inf`` where ``x`` is not admissible). A problem may keep what
    it computed there (residuals, Jacobian) on ``x`` for ``normal_equations``, which is
    only called on states whose cost was evaluated. ``normal_equations(x)``: ``(H, g)``,
    (P, P) and (P,). ``retract(x, step)``: the state moved by ``step`` (P,), a new object.
    ``step_scale(x)``: the size a step is compared with (``step_tol``), e.g. ``|t|``.
    """

    def cost(self, x: Any) -> float: ...

    def normal_equations(self, x: Any) -> tuple[Array, Array]: ...

    def retract(self, x: Any, step: Array) -> Any: ...

    def step_scale(self, x: Any) -> float: ...


@dataclass
class LMResult:
    """Outcome of :func:`levenberg_marquardt`.

    Attributes
    ----------
    x : the final state (the initial one if no step was accepted).
    cost : ``F(x)``.
    iterations : LM iterations (accepted and rejected steps).
    converged : a tolerance was met (False: out of iterations, or the step failed).
    normal : ``(H, g)`` at ``x`` if they were formed there (None otherwise).
    """

    x: Any
    cost: float
    iterations: int
    converged: bool
    normal: tuple[Array, Array] | None = None


def levenberg_marquardt(
    problem: LeastSquaresProblem,
    x0: Any,
    *,
    max_iterations: int,
    gradient_tol: float = 1e-12,
    step_tol: float = 1e-12,
    cost_tol: float = 1e-7,
    initial_damping: float = 1e-4,
    cost0: float | None = None,
) -> LMResult:
    """Minimise ``problem.cost`` from ``x0`` by Levenberg-Marquardt.

    Each iteration solves ``(H + mu diag(D)) h = -g`` with ``D = diag(H)`` (Marquardt's
    scaling: the damping is dimensionless, so columns of different units, px/rad and px/m,
    are damped alike). A step that lowers the cost is accepted and ``mu`` shrinks by the
    gain ratio (Madsen et al. 2004, eq. 2.21); otherwise ``mu`` grows by ``nu``, doubling.

    Stops (``converged``) when ``max |g| <= gradient_tol``, ``|h| <= step_tol (step_scale(x)
    + 1)``, or an accepted step lowers the cost by at most ``cost_tol`` of it; else after
    ``max_iterations`` iterations. ``cost0``: ``problem.cost(x0)`` if already evaluated.
    Returns immediately (0 iterations) when the initial cost is not finite.
    """
    x = x0
    cost = problem.cost(x) if cost0 is None else float(cost0)
    out = LMResult(x, cost, 0, False)
    if not math.isfinite(cost):
        return out
    mu = float(initial_damping)
    nu = 2.0
    H = g = D = eye = None
    for it in range(1, int(max_iterations) + 1):
        out.iterations = it
        if H is None:  # normal equations at the current (accepted) state
            H, g = problem.normal_equations(x)
            out.normal = (H, g)
            if np.abs(g).max() <= gradient_tol:
                out.converged = True
                break
            D = np.diag(H).copy()
            np.maximum(D, 1e-12 * max(float(D.max()), 1e-300), out=D)
            eye = np.eye(len(D))
        try:
            step = -np.linalg.solve(H + mu * (eye * D), g)
        except np.linalg.LinAlgError:
            step = None
        if step is None or not np.all(np.isfinite(step)):
            mu *= nu
            nu *= 2.0
            continue
        if math.sqrt(float(step @ step)) <= step_tol * (problem.step_scale(x) + 1.0):
            out.converged = True
            break
        x_new = problem.retract(x, step)
        cost_new = problem.cost(x_new)
        # predicted decrease of the (IRLS-)quadratic model, in the units of the cost
        predicted = float(step @ (mu * D * step - g))
        gain = (cost - cost_new) / predicted if predicted > 0 else -1.0
        if math.isfinite(cost_new) and cost_new < cost:
            rel = (cost - cost_new) / max(cost, 1e-300)
            x, cost = x_new, cost_new
            out.x, out.cost, out.normal = x, cost, None
            H = None
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3) if gain > 0 else 1.0
            nu = 2.0
            if rel <= cost_tol:
                out.converged = True
                break
        else:
            mu *= nu
            nu *= 2.0
    return out


def covariance_from_normal(H: Array, sigma2: float = 1.0, rank_tol: float = 1e-12) -> Array:
    """``sigma2 H^-1``: the covariance of the parameters from the normal matrix at the solution.

    ``H = J^T W J`` (P, P); ``sigma2`` the variance of a unit-weight residual (1 when the
    residuals are already divided by their noise). A rank-deficient ``H`` (smallest
    eigenvalue at most ``rank_tol`` of the largest: some direction is not determined)
    gives a matrix of ``inf``, which callers report as a degenerate configuration.
    """
    H = np.asarray(H, dtype=float)
    ev = np.linalg.eigvalsh(H)
    if not np.all(np.isfinite(ev)) or ev[0] <= rank_tol * max(ev[-1], 1e-300):
        return np.full(H.shape, np.inf)
    C = sigma2 * np.linalg.inv(H)
    return 0.5 * (C + C.T)
