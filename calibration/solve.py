"""Camera-to-support calibration: per-image resection, then one joint adjustment.

Per image, P3P-RANSAC + Levenberg-Marquardt (:mod:`rigcore.pnp`) gives
``T_cam_world`` from the associated markers; with the support pose the mocap
measured, each image alone gives ``T_support_cam_i = inv(T_world_support_i) @
inv(T_cam_world_i)``. Their robust mean (:func:`rigcore.geometry.robust_mean_pose` with
``SolveOptions.image_consistency_*`` as absolute limits) starts the joint problem, and images far
from it are rejected (the support moved during the exposure, a wrong association).

The joint problem (:func:`solve_joint`) is an errors-in-variables adjustment of
every residual of every image at once:

* unknowns: ``T_support_cam`` (6), corrections of the camera model (``fx, fy, cx,
  cy, k1, k2``: those with a prior sigma > 0 in ``SolveOptions.intrinsics_sigma``),
  a correction of every mocap support pose (6 per image) and of every marker
  position (3 per marker);
* residuals: reprojection errors in raw pixels divided by the pixel noise, the
  intrinsics corrections divided by the camera model's uncertainty (by default a
  ZED factory calibration's, :data:`ZED_FACTORY_SIGMA`), the pose corrections divided
  by the mocap's noise, the marker corrections divided by the marker-position noise.

So the camera-model, mocap and marker errors are modelled rather than ignored, and
the covariance of ``T_support_cam`` (the 6x6 block of the inverse normal matrix, the
marginal over everything else) includes them. The camera model matters most: a
principal point off by 1 px turns the optical frame by 1/f rad (0.04 deg on the ZED at
1080p); views that spread the marker field across the image, the depth and the
viewing direction (:mod:`rigcore.viewplan`) tell it from a turn of the camera, and the
adjustment reports each intrinsic's correction, its posterior sigma and whether the
views constrained it (:class:`IntrinsicsEstimate`; where they did not, the prior alone
stands, in the bounds all the same). The pixel noise is estimated from the residuals by variance
component estimation (redundancy numbers); the mocap and marker noise are given.
A Huber loss (IRLS) limits the pull of outliers and residuals beyond
``outlier_sigma`` are rejected, then the problem is solved again.

Parameterisation (also of the covariance)::

    T_support_cam = [exp([w]x) R0, t0 + v]      x = (v [m], w [rad]), support frame

``v`` is the camera origin's displacement in the support frame, ``w`` a rotation
vector about the support frame's axes (applied on the left).

:func:`monte_carlo` propagates the noise by simulation: measurements are drawn
around the adjusted values with the pixel, marker and mocap noise (and the camera
model's prior centre off by its sigma), the joint problem is solved again (chord
Gauss-Newton from the solution), and the spread of the solutions is the
uncertainty. :func:`bounds` reports the larger of the two.

The normal equations are accumulated from per-observation 2 x 15 Jacobian blocks
(``_normal``) rather than a dense Jacobian and handed to the least-squares core
(:func:`rigcore.lsq.levenberg_marquardt`, :func:`rigcore.lsq.covariance_from_normal`),
with one BLAS thread: a 30-image adjustment with its covariance and 100 Monte Carlo
samples takes a few tenths of a second.

References
----------
Chiodini et al., Sec. III, calibration steps (3)-(4); Valmorbida et al.,
"Calibration procedures of a vision-based system for relative motion
estimation", 2020 (95.45 % bounds); Triggs et al., "Bundle Adjustment - A Modern
Synthesis", 2000 (priors, robust loss, covariance); Koch, "Parameter Estimation
and Hypothesis Testing in Linear Models", 1999 (variance components, redundancy).
Li, Wang and Wu, "Simultaneous robot-world and hand-eye calibration", 2010 and
Park and Martin, "Robot sensor calibration", 1994 (the OpenCV baselines).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve
from threadpoolctl import threadpool_limits

from rigcore import geometry as g
from rigcore import pnp
from rigcore.config import ZED_FACTORY_SIGMA, check_limits, limits
from rigcore.geometry import skew, so3_exp, so3_log
from rigcore.lsq import covariance_from_normal, levenberg_marquardt
from rigcore.optics import CameraModel

Array = NDArray[np.float64]

#: probability of a two-sided k = 2 interval of a Gaussian (the "95.45 %" of the paper)
P_K2 = 0.9544997361036416
#: probability of a two-sided 1 sigma interval
P_K1 = 0.6826894921370859
#: the camera-model parameters the joint adjustment can correct, in the order of
#: ``SolveOptions.intrinsics_sigma`` (pixels, pixels, pixels, pixels, -, -)
INTRINSICS = ("fx", "fy", "cx", "cy", "k1", "k2")


def corrected_camera(camera: CameraModel, correction: ArrayLike) -> CameraModel:
    """``camera`` with ``correction`` (6,) added to ``(fx, fy, cx, cy, k1, k2)``."""
    d = np.asarray(correction, dtype=float).reshape(6)
    return dataclasses.replace(camera, fx=camera.fx + d[0], fy=camera.fy + d[1], cx=camera.cx + d[2],
                               cy=camera.cy + d[3], k1=camera.k1 + d[4], k2=camera.k2 + d[5])


def intrinsics_jacobian(points_cam: Array, uv: Array, camera: CameraModel) -> Array:
    """``d(u, v) / d(fx, fy, cx, cy, k1, k2)`` (N, 2, 6) of camera-frame points (N, 3).

    ``u = fx xd + cx``, ``v = fy yd + cy`` with the distorted normalised coordinates
    ``(xd, yd) = ((u - cx) / fx, (v - cy) / fy)``; ``k1`` and ``k2`` enter ``xd`` as
    ``x r^2 k1 + x r^4 k2`` (``r^2 = x^2 + y^2`` of the undistorted ``x = X / Z``).
    ``uv`` are the points' pixels under ``camera`` (already computed by the caller).
    """
    P = np.asarray(points_cam, dtype=float)
    x, y = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2]
    r2 = x * x + y * y
    J = np.zeros((len(P), 2, 6))
    J[:, 0, 0] = (uv[:, 0] - camera.cx) / camera.fx
    J[:, 1, 1] = (uv[:, 1] - camera.cy) / camera.fy
    J[:, 0, 2] = 1.0
    J[:, 1, 3] = 1.0
    J[:, 0, 4] = camera.fx * x * r2
    J[:, 1, 4] = camera.fy * y * r2
    J[:, 0, 5] = J[:, 0, 4] * r2
    J[:, 1, 5] = J[:, 1, 4] * r2
    return J


@dataclass(frozen=True)
class SolveOptions:
    """Settings of the per-image and joint solutions (metres, radians, pixels).

    Attributes
    ----------
    ransac_threshold_px : inlier threshold of the per-image P3P-RANSAC.
    min_image_inliers : fewest inlier markers of a usable image.
    mocap_position_sigma_m, mocap_rotation_sigma_rad : error of a support pose from one
        mocap sample (1 sigma per axis): jitter and systematic error together.
    mocap_position_systematic_m, mocap_rotation_systematic_rad : error of a support pose
        that is the mean of a static view's samples (``solve_joint(support_sigma=...)``)
        beyond the mean's measured standard error: what the samples of one placement share
        (the mocap's volume-calibration residual and marker-visibility pattern there), which
        no averaging removes. The defaults: 0.1 mm, and 0.01 deg (a 0.1 mm volume error
        varying over ~0.5 m differs by ~0.03 mm across a 0.15 m support body).
    marker_position_sigma_m : noise of each measured marker position (1 sigma per axis).
    pixel_sigma_px : image noise per coordinate; None estimates it from the residuals.
    huber_k : the Huber loss bends at this many pixel sigmas.
    outlier_sigma : residual norms beyond this many sigmas are rejected.
    min_outlier_px : ... but never below this many pixels (a floor for a noise estimate
        near zero; the simulated ZED's centres are good to ~0.012 px, and a floor of
        0.25 px let centres 20 sigma off, a marker's rim touched by clutter or partly
        hidden, keep their full weight: 5 sigma without it was 4-9 % more accurate on the
        tuning seeds 0-49, bench/calibrate.py).
    max_iterations : LM iterations per round.
    image_consistency_m, image_consistency_rad : an image whose own ``T_support_cam``
        is further than this from the robust mean of all images is rejected.
    min_images : fewest usable images.
    monte_carlo_samples : samples of :func:`monte_carlo` (0 to skip).
    max_position_bound_m, max_angle_bound_rad : a 95.45 % bound above these means the
        geometry does not determine the transform (degenerate).
    intrinsics_sigma : 1-sigma errors of the camera model given, as
        ``(fx px, fy px, cx px, cy px, k1, k2)`` for an image ``intrinsics_sigma_width_px``
        wide (the pixel values scale with the camera's width). Each entry > 0 makes that
        intrinsic a parameter of the joint adjustment with the given model as its prior
        (errors in variables); an entry 0 holds it fixed; None holds them all fixed
        (the camera is exact). The default, :data:`ZED_FACTORY_SIGMA`, is the size of a
        ZED factory calibration's errors: a principal point off by 1 px turns the optical
        frame by 1/f rad (0.04 deg for the ZED at 1080p), so the reported covariance of
        ``T_support_cam`` is the marginal over the intrinsics' remaining uncertainty. A
        better-known camera (``labrig calibrate --intrinsics``) states smaller values.
    intrinsics_sigma_width_px : the image width the pixel entries of ``intrinsics_sigma``
        are given for.
    observable_ratio : an intrinsic whose posterior sigma is below this fraction of its
        prior sigma is reported as observable (the views constrain it); otherwise the
        prior alone stands.
    centre_noise_power : a marker centre's noise grows with its ellipse fit's edge RMS over
        the session's median to this power (:func:`calibration.pipeline.centre_noise_scale`;
        0: every centre alike).
    variance_components : groups of priors whose noise is estimated from the data as well
        (``support_position``, ``support_rotation``, ``markers``): the stated sigmas of a
        group are multiplied by its variance factor (:func:`_prior_variance_factors`), so
        a mocap whose per-view error is larger than stated (a systematic part that the
        dwell's samples cannot show) widens the bounds by what the views reveal.
    min_component_redundancy : a group whose redundancy is below this keeps its stated sigmas.
    min_variance_factor : the estimated factors never go below this (1: the stated noise
        is a lower bound, the data may only widen it).
    """

    ransac_threshold_px: float = field(default=2.0, metadata=limits(gt=0, unit='px'))
    min_image_inliers: int = field(default=6, metadata=limits(ge=4))
    mocap_position_sigma_m: float = field(default=1e-4, metadata=limits(gt=0, unit='m'))
    mocap_rotation_sigma_rad: float = field(default=math.radians(0.03), metadata=limits(gt=0, unit='rad'))
    mocap_position_systematic_m: float = field(default=1e-4, metadata=limits(gt=0, unit='m'))
    mocap_rotation_systematic_rad: float = field(default=math.radians(0.01), metadata=limits(gt=0, unit='rad'))
    marker_position_sigma_m: float = field(default=1e-4, metadata=limits(gt=0, unit='m'))
    pixel_sigma_px: float | None = field(default=None, metadata=limits(gt=0, unit='px'))
    huber_k: float = field(default=3.0, metadata=limits(gt=0))
    outlier_sigma: float = field(default=5.0, metadata=limits(gt=0))
    min_outlier_px: float = field(default=0.05, metadata=limits(ge=0, unit="px"))
    max_iterations: int = 30
    image_consistency_m: float = field(default=0.02, metadata=limits(gt=0, unit='m'))
    image_consistency_rad: float = field(default=math.radians(1.0), metadata=limits(gt=0, unit='rad'))
    min_images: int = field(default=3, metadata=limits(ge=1))
    monte_carlo_samples: int = field(default=100, metadata=limits(ge=0))
    max_position_bound_m: float = field(default=0.005, metadata=limits(gt=0, unit='m'))
    max_angle_bound_rad: float = field(default=math.radians(0.5), metadata=limits(gt=0, unit='rad'))
    intrinsics_sigma: tuple[float, float, float, float, float, float] | None = ZED_FACTORY_SIGMA
    intrinsics_sigma_width_px: int = field(default=1920, metadata=limits(gt=0, unit='px'))
    observable_ratio: float = field(default=0.7, metadata=limits(gt=0, le=1))
    centre_noise_power: float = field(default=2.0, metadata=limits(ge=0))
    variance_components: tuple[str, ...] = ("support_position", "support_rotation")
    min_component_redundancy: float = field(default=10.0, metadata=limits(gt=0))
    min_variance_factor: float = field(default=1.0, metadata=limits(gt=0))

    def __post_init__(self) -> None:
        # ranges declared with the fields (rigcore.config.check_limits); the six sigmas here
        check_limits(self)
        if self.intrinsics_sigma is not None:
            v = np.asarray(self.intrinsics_sigma, dtype=float)
            if v.shape != (6,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError("intrinsics_sigma must be 6 finite values >= 0 "
                                 f"(fx, fy, cx, cy px, k1, k2), got {self.intrinsics_sigma}")

    def intrinsics_sigma_for(self, camera: CameraModel) -> Array | None:
        """``intrinsics_sigma`` (6,) for ``camera``'s image width (None: the camera is exact)."""
        if self.intrinsics_sigma is None:
            return None
        v = np.asarray(self.intrinsics_sigma, dtype=float).copy()
        v[:4] *= camera.width / self.intrinsics_sigma_width_px
        return v


def single_threaded_blas(fn):
    """Run ``fn`` with one BLAS thread.

    The joint problem factorises a few hundred small (~200 x 200) matrices;
    OpenBLAS's threads cost far more than they save on them (60x slower on a
    loaded two-core machine, measured), so they are switched off meanwhile.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with threadpool_limits(1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper


# =========================================================================== per image


def solve_image_pose(
    uv: ArrayLike, points_world: ArrayLike, camera: CameraModel, options: SolveOptions | None = None,
    rng: np.random.Generator | int | None = None,
) -> pnp.PoseResult:
    """``T_cam_world`` of one image from associated markers: P3P-RANSAC + LM (``rigcore.pnp``).

    Parameters
    ----------
    uv : (K, 2) matched marker centres, distorted pixels.
    points_world : (K, 3) the matching marker positions, metres.
    """
    o = options or SolveOptions()
    ro = pnp.RansacOptions(max_reproj_error_px=o.ransac_threshold_px,
                           min_inliers=o.min_image_inliers)
    return pnp.estimate_pose_ransac(points_world, uv, camera, ro, rng)


def support_cam_per_image(T_world_support: ArrayLike, T_cam_world: ArrayLike) -> Array:
    """``T_support_cam_i = inv(T_world_support_i) @ inv(T_cam_world_i)`` for stacks (N, 4, 4)."""
    Tws = np.asarray(T_world_support, dtype=float).reshape(-1, 4, 4)
    Tcw = np.asarray(T_cam_world, dtype=float).reshape(-1, 4, 4)
    return g.invert(Tws) @ g.invert(Tcw)


# =========================================================================== joint problem


@dataclass
class Observations:
    """Every associated marker of every image, flattened.

    Attributes
    ----------
    image : (L,) image index of each observation.
    marker : (L,) marker index.
    uv : (L, 2) measured centres, distorted pixels.
    scale : (L,) each centre's noise relative to the others' (None: all alike): the pixel
        sigma of an observation is ``sigma_px * scale`` (see
        :func:`calibration.pipeline.centre_noise_scale`).
    """

    image: NDArray[np.intp]
    marker: NDArray[np.intp]
    uv: Array
    scale: Array | None = None

    @classmethod
    def from_lists(cls, uv_per_image: list[ArrayLike], marker_per_image: list[ArrayLike],
                   scale_per_image: list[ArrayLike] | None = None) -> Observations:
        im, mk, uv, sc = [], [], [], []
        scales = scale_per_image if scale_per_image is not None else [None] * len(uv_per_image)
        for i, (u, m, c) in enumerate(zip(uv_per_image, marker_per_image, scales, strict=True)):
            u = np.asarray(u, dtype=float).reshape(-1, 2)
            m = np.asarray(m, dtype=np.intp).reshape(-1)
            if len(u) != len(m):
                raise ValueError(f"image {i}: {len(u)} centres for {len(m)} marker indices")
            c = np.ones(len(m)) if c is None else np.asarray(c, dtype=float).reshape(-1)
            if len(c) != len(m) or not np.all(np.isfinite(c)) or np.any(c <= 0):
                raise ValueError(f"image {i}: the noise scales must be {len(m)} finite values > 0")
            im.append(np.full(len(m), i, dtype=np.intp))
            mk.append(m)
            uv.append(u)
            sc.append(c)
        if not im:
            return cls(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros((0, 2)))
        return cls(np.concatenate(im), np.concatenate(mk), np.concatenate(uv),
                   None if scale_per_image is None else np.concatenate(sc))


@dataclass
class _State:
    Rs: Array
    ts: Array
    Ri: Array  # (n, 3, 3) support rotations in world
    ti: Array  # (n, 3)
    X: Array  # (m, 3)
    dk: Array = field(default_factory=lambda: np.zeros(6))  # intrinsics corrections (INTRINSICS)

    def copy(self) -> _State:
        return _State(self.Rs.copy(), self.ts.copy(), self.Ri.copy(), self.ti.copy(), self.X.copy(),
                      self.dk.copy())


class _Problem:
    """Residuals and Jacobian of the joint problem (see the module docstring).

    Parameters, in this order: ``T_support_cam`` (6), the free intrinsics corrections
    (``q``: those of :data:`INTRINSICS` with a prior sigma > 0), the support-pose
    corrections (6 per image), the marker corrections (3 per marker).

    The Jacobian is kept in blocks: each observation's two pixel rows depend on
    ``15 + q`` parameters only (``T_support_cam`` 6, the intrinsics q, its image's
    support pose 6, its marker 3; their columns are ``cols``), and the priors' Jacobian
    is diagonal. The normal equations are accumulated from these blocks
    (:func:`_normal`), so a 30-image problem costs milliseconds rather than a dense product.
    """

    def __init__(self, obs: Observations, Tws_meas: Array, X_meas: Array, camera: CameraModel,
                 sig_t: ArrayLike, sig_r: ArrayLike, sig_m: float,
                 intrinsics_sigma: ArrayLike | None = None) -> None:
        self.obs = obs
        self.n = len(Tws_meas)
        self.m = len(X_meas)
        self.R_meas = Tws_meas[:, :3, :3].copy()
        self.t_meas = Tws_meas[:, :3, 3].copy()
        self.X_meas = X_meas.copy()
        self.camera = camera
        # per-image 1-sigma of the support poses (n,) and of the marker positions
        self.sig_t = np.broadcast_to(np.asarray(sig_t, dtype=float), (self.n,)).copy()
        self.sig_r = np.broadcast_to(np.asarray(sig_r, dtype=float), (self.n,)).copy()
        self.sig_m = float(sig_m)
        sig_k = np.zeros(6) if intrinsics_sigma is None else np.asarray(intrinsics_sigma, dtype=float)
        self.free = np.flatnonzero(sig_k > 0)  # the intrinsics that are parameters
        self.q = len(self.free)
        self.sig_k = sig_k[self.free]
        self.k_meas = np.zeros(self.q)  # the prior's centre: no correction of the given model
        self.P = 6 + self.q + 6 * self.n + 3 * self.m
        L = len(obs.uv)
        o_img = 6 + self.q
        self.cols = np.concatenate([
            np.broadcast_to(np.arange(6 + self.q), (L, 6 + self.q)),
            o_img + 6 * obs.image[:, None] + np.arange(6),
            o_img + 6 * self.n + 3 * obs.marker[:, None] + np.arange(3),
        ], axis=1).astype(np.intp)  # (L, 15 + q)
        self._set_prior_weights()

    def _set_prior_weights(self) -> None:
        """``prior_weights`` (P - 6,): one over the prior sigmas, in the parameters' order."""
        pose = np.column_stack([np.repeat(1 / self.sig_t[:, None], 3, axis=1),
                                np.repeat(1 / self.sig_r[:, None], 3, axis=1)]).ravel()
        self.prior_weights = np.r_[1.0 / self.sig_k, pose, np.full(3 * self.m, 1 / self.sig_m)]

    def prior_groups(self) -> dict[str, NDArray[np.intp]]:
        """Indices into ``prior_residuals`` / ``prior_weights`` of each group of prior rows:
        the support positions, the support rotations, the markers (the intrinsics' prior is
        the camera model's stated uncertainty and is not re-estimated)."""
        o = self.q + 6 * np.arange(self.n)[:, None]
        return {"support_position": (o + np.arange(3)).ravel(),
                "support_rotation": (o + 3 + np.arange(3)).ravel(),
                "markers": self.q + 6 * self.n + np.arange(3 * self.m)}

    def scale_priors(self, factors: dict[str, float]) -> _Problem:
        """The same problem with the prior sigmas of groups (:meth:`prior_groups`) times ``factors``."""
        p = copy.copy(self)
        p.sig_t = self.sig_t * factors.get("support_position", 1.0)
        p.sig_r = self.sig_r * factors.get("support_rotation", 1.0)
        p.sig_m = self.sig_m * factors.get("markers", 1.0)
        p._set_prior_weights()
        return p

    def camera_at(self, s: _State) -> CameraModel:
        """The camera model with the state's intrinsics corrections applied."""
        if not self.q or not np.any(s.dk):
            return self.camera
        return corrected_camera(self.camera, s.dk)

    def with_measurements(self, uv: Array, R_meas: Array, t_meas: Array, X_meas: Array,
                          k_meas: Array | None = None) -> _Problem:
        """The same problem with other measured values (and intrinsics prior), for the Monte Carlo."""
        p = copy.copy(self)
        p.obs = Observations(self.obs.image, self.obs.marker, uv, self.obs.scale)
        p.R_meas, p.t_meas, p.X_meas = R_meas, t_meas, X_meas
        if k_meas is not None:
            p.k_meas = np.asarray(k_meas, dtype=float)
        return p

    def pixel_residuals(self, s: _State, active: NDArray[np.bool_], jac: bool):
        """Residuals (La, 2) px of the active observations and, with ``jac``, blocks (La, 2, 15 + q).

        With ``obs.scale`` the residuals and blocks are divided by each observation's noise
        scale (whitened: a pixel sigma then means that of a scale-1 centre)."""
        o = self.obs
        i, j = o.image[active], o.marker[active]
        Ri, ti = s.Ri[i], s.ti[i]
        dX = s.X[j] - ti
        q = np.einsum("lba,lb->la", Ri, dX)  # R_i^T (X - t_i)
        dq = q - s.ts
        p = dq @ s.Rs  # R_s^T (q - t_s), row form
        cam = self.camera_at(s)
        sc = None if o.scale is None else o.scale[active]
        if not jac:
            r = cam.project(p) - o.uv[active]
            return (r if sc is None else r / sc[:, None]), None
        uv, Jp = pnp.projection_jacobian(p, cam)
        r = uv - o.uv[active]
        RsT = s.Rs.T
        # d p / d v = -Rs^T ; d p / d w = Rs^T [q - ts]x
        # d p / d q = Rs^T ; d q / d tau = -Ri^T ; d q / d phi = Ri^T [X - ti]x ; d q / d X = Ri^T
        JpRs = Jp @ RsT
        RiT = np.swapaxes(Ri, 1, 2)
        A_X = JpRs @ RiT
        blocks = [-JpRs, JpRs @ skew(dq)]
        if self.q:
            blocks.append(intrinsics_jacobian(p, uv, cam)[:, :, self.free])
        J = np.concatenate(blocks + [-A_X, A_X @ skew(dX), A_X], axis=2)
        if sc is not None:  # whitened: each observation in units of its own noise scale
            return r / sc[:, None], J / sc[:, None, None]
        return r, J

    def jacobian_dense(self, s: _State, active: NDArray[np.bool_]) -> Array:
        """The pixel rows of the Jacobian as a dense (2 La, P) matrix (for checks)."""
        _, Jb = self.pixel_residuals(s, active, jac=True)
        La = len(Jb)
        J = np.zeros((La, 2, self.P))
        rows = np.arange(La)[:, None]
        cols = self.cols[active]
        for a in range(2):
            J[rows, a, cols] = Jb[:, a, :]
        return J.reshape(2 * La, self.P)

    def prior_residuals(self, s: _State) -> Array:
        """Prior residuals (P - 6,): intrinsics, support-pose and marker corrections over their noise.

        Their Jacobian is ``diag(prior_weights)`` on columns ``6:`` (exact for the
        translations and markers; for the rotations the first-order term at the small
        corrections the priors allow).
        """
        tau = (s.ti - self.t_meas) / self.sig_t[:, None]
        phi = so3_log(s.Ri @ np.swapaxes(self.R_meas, 1, 2)) / self.sig_r[:, None]
        eps = (s.X - self.X_meas) / self.sig_m
        kap = (s.dk[self.free] - self.k_meas) / self.sig_k
        return np.concatenate([kap, np.column_stack([tau, phi]).ravel(), eps.ravel()])

    def apply(self, s: _State, dx: Array) -> _State:
        o = s.copy()
        o.ts = s.ts + dx[0:3]
        o.Rs = so3_exp(dx[3:6]) @ s.Rs
        q = self.q
        if q:
            o.dk[self.free] += dx[6:6 + q]
        d = dx[6 + q:6 + q + 6 * self.n].reshape(self.n, 6)
        o.ti = s.ti + d[:, :3]
        o.Ri = so3_exp(d[:, 3:]) @ s.Ri
        o.X = s.X + dx[6 + q + 6 * self.n:].reshape(self.m, 3)
        return o


def _huber_weights(e: Array, huber_k: float | None) -> Array:
    w = np.ones(len(e))
    if huber_k is not None:
        big = e > huber_k
        w[big] = huber_k / e[big]
    return w


def _robust_cost(e: Array, huber_k: float | None) -> float:
    if huber_k is None:
        return 0.5 * float(e @ e)
    return float(np.where(e <= huber_k, 0.5 * e**2, huber_k * e - 0.5 * huber_k**2).sum())


def _scatter(prob: _Problem, active, Jw: Array, J: Array, r: Array) -> tuple[Array, Array]:
    """Pixel part of the normal matrix (P, P) and gradient (P,) from weighted blocks."""
    P = prob.P
    cols = prob.cols[active]
    Hb = np.einsum("lai,laj->lij", Jw, J)
    gb = np.einsum("lai,la->li", Jw, r)
    H = np.bincount((cols[:, :, None] * P + cols[:, None, :]).ravel(), Hb.ravel(),
                    minlength=P * P).reshape(P, P)
    g_ = np.bincount(cols.ravel(), gb.ravel(), minlength=P)
    return H, g_


@dataclass
class _Normal:
    H: Array  # (P, P) normal matrix (pixel part + priors), sigma-scaled
    g: Array  # (P,) gradient
    H_pix: Array  # (P, P) pixel part only
    cost: float
    r_pix: Array  # (La, 2) px


def _normal(prob: _Problem, s: _State, active, sigma_px: float, huber_k: float | None) -> _Normal:
    """Gauss-Newton normal equations (IRLS weights for the Huber loss) and the cost."""
    r_pix, J = prob.pixel_residuals(s, active, jac=True)
    e = np.linalg.norm(r_pix, axis=1) / sigma_px
    w = _huber_weights(e, huber_k) / sigma_px**2
    H_pix, g_ = _scatter(prob, active, J * w[:, None, None], J, r_pix)
    r_pr = prob.prior_residuals(s)
    d = prob.prior_weights
    H = H_pix.copy()
    H[np.arange(6, prob.P), np.arange(6, prob.P)] += d**2
    g_[6:] += d * r_pr
    return _Normal(H, g_, H_pix, _robust_cost(e, huber_k) + 0.5 * float(r_pr @ r_pr), r_pix)


def _cost(prob: _Problem, s: _State, active, sigma_px: float, huber_k: float | None) -> float:
    r_pix, _ = prob.pixel_residuals(s, active, jac=False)
    e = np.linalg.norm(r_pix, axis=1) / sigma_px
    r_pr = prob.prior_residuals(s)
    c = _robust_cost(e, huber_k) + 0.5 * float(r_pr @ r_pr)
    return c if np.isfinite(c) else np.inf


class _JointLSQ:
    """The joint problem at one pixel noise and loss, for :func:`rigcore.lsq.levenberg_marquardt`.

    The core's cost is the plain sum of squares (and of the robust ``rho``): twice
    :func:`_cost`, whose normal equations (:func:`_normal`) are then exactly ``J^T W J`` and
    ``J^T W r``. Steps are compared with 1e-10 in absolute terms (sub-nanometre, sub-nrad).
    """

    def __init__(self, prob: _Problem, active, sigma_px: float, huber_k: float | None) -> None:
        self.prob, self.active, self.sigma_px, self.huber_k = prob, active, sigma_px, huber_k

    def cost(self, s: _State) -> float:
        return 2.0 * _cost(self.prob, s, self.active, self.sigma_px, self.huber_k)

    def normal_equations(self, s: _State) -> tuple[Array, Array]:
        ne = _normal(self.prob, s, self.active, self.sigma_px, self.huber_k)
        return ne.H, ne.g

    def retract(self, s: _State, dx: Array) -> _State:
        return self.prob.apply(s, dx)

    @staticmethod
    def step_scale(s: _State) -> float:
        return 0.0


def _lm(prob: _Problem, s: _State, active, sigma_px: float, huber_k: float | None,
        max_iter: int) -> tuple[_State, int]:
    """Levenberg-Marquardt on the joint problem (:func:`rigcore.lsq.levenberg_marquardt`).

    Converged when the cost no longer moves (relative 1e-9) or the step is below 1e-10
    (sub-nanometre).
    """
    res = levenberg_marquardt(_JointLSQ(prob, active, sigma_px, huber_k), s,
                              max_iterations=max_iter, gradient_tol=0.0, step_tol=1e-10,
                              cost_tol=1e-9, initial_damping=1e-3)
    return res.x, res.iterations


@dataclass
class IntrinsicsEstimate:
    """The camera-model corrections of the joint adjustment (:data:`INTRINSICS` order).

    Attributes
    ----------
    given : (6,) the given model's ``(fx, fy, cx, cy, k1, k2)`` (the factory file's).
    correction : (6,) the estimated corrections (0 for those held fixed).
    prior_sigma : (6,) their prior 1-sigma (0: held fixed).
    sigma : (6,) their posterior 1-sigma (the adjustment's covariance; 0 when fixed).
    observable : (6,) the views constrain it: ``sigma < observable_ratio * prior_sigma``.
        Where False the prior alone stands (the correction is near 0, its uncertainty is
        the prior's, and it is in the bounds of ``T_support_cam`` all the same).
    covariance : (q, q) posterior covariance of the free corrections.
    camera : the corrected camera model.
    """

    given: Array
    correction: Array
    prior_sigma: Array
    sigma: Array
    observable: NDArray[np.bool_]
    covariance: Array
    camera: CameraModel

    @property
    def estimated(self) -> NDArray[np.bool_]:
        """(6,) which intrinsics were parameters (prior sigma > 0)."""
        return self.prior_sigma > 0


@dataclass
class JointSolution:
    """Result of :func:`solve_joint`.

    Attributes
    ----------
    T_support_cam : (4, 4) the estimate.
    covariance : (6, 6) covariance of ``(v [m], w [rad])`` (module docstring).
    sigma_px : pixel noise per coordinate, estimated (or given).
    active : (L,) observations used (not rejected as outliers).
    residuals_px : (L, 2) reprojection residuals at the solution (all observations).
    T_world_support : (N, 4, 4) adjusted support poses.
    markers_world : (M, 3) adjusted marker positions.
    iterations : LM iterations, summed over rounds.
    redundancy : degrees of freedom of the pixel residuals.
    condition : condition number of the 6x6 information block of ``T_support_cam``.
    intrinsics : the camera-model corrections (None when the camera was held exact).
    covariance_exact_camera : (6, 6) the covariance of ``T_support_cam`` if the intrinsics
        were exactly the estimated ones (for comparison: ``covariance`` includes their
        uncertainty).
    support_position_sigma_m, support_rotation_sigma_rad : (N,) the support poses' prior
        1-sigma per axis used in the covariance (stated, measured, and the variance factor).
    marker_sigma_m : the marker positions' prior 1-sigma used.
    variance_factors : group -> factor applied to its stated sigmas, estimated from the
        data (``SolveOptions.variance_components``).
    """

    T_support_cam: Array
    covariance: Array
    sigma_px: float
    active: NDArray[np.bool_]
    residuals_px: Array
    T_world_support: Array
    markers_world: Array
    iterations: int
    redundancy: float
    condition: float
    intrinsics: IntrinsicsEstimate | None = None
    covariance_exact_camera: Array | None = None
    support_position_sigma_m: Array | None = None
    support_rotation_sigma_rad: Array | None = None
    marker_sigma_m: float = float("nan")
    variance_factors: dict = field(default_factory=dict)
    _problem: _Problem | None = field(default=None, repr=False)
    _state: _State | None = field(default=None, repr=False)


@single_threaded_blas
def solve_joint(
    observations: Observations,
    T_world_support: ArrayLike,
    markers_world: ArrayLike,
    camera: CameraModel,
    T_support_cam_init: ArrayLike,
    options: SolveOptions | None = None,
    support_sigma: ArrayLike | None = None,
) -> JointSolution:
    """Joint robust adjustment of ``T_support_cam`` over all images (see the module docstring).

    Parameters
    ----------
    observations : every associated marker centre of every image.
    T_world_support : (N, 4, 4) support poses measured by the mocap (one per image).
    markers_world : (M, 3) marker positions measured by the mocap, metres.
    camera : the camera model (distorted pixels); with ``options.intrinsics_sigma`` its
        ``fx, fy, cx, cy, k1, k2`` are the prior of their corrections (errors in variables).
    T_support_cam_init : (4, 4) starting value (e.g. the robust mean of the per-image ones).
    support_sigma : (N, 2) the measured 1-sigma (per axis) of each support pose, ``(position
        m, rotation rad)``: the standard error of the mean of the mocap samples over the
        view's dwell (:func:`rigcore.geometry.robust_mean_pose`), combined with the options'
        ``mocap_*_systematic_*`` (:func:`support_sigmas`). None (or NaN rows): poses of one
        sample, whose error is the options' ``mocap_*_sigma_*``.

    Raises
    ------
    ValueError : inconsistent shapes, indices out of range, non-finite input.
    """
    o = options or SolveOptions()
    Tws = np.asarray(T_world_support, dtype=float).reshape(-1, 4, 4)
    X = np.asarray(markers_world, dtype=float).reshape(-1, 3)
    T0 = np.asarray(T_support_cam_init, dtype=float)
    obs = observations
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise ValueError("T_support_cam_init must be a finite (4, 4) transform")
    if not (np.all(np.isfinite(Tws)) and np.all(np.isfinite(X)) and np.all(np.isfinite(obs.uv))):
        raise ValueError("support poses, markers and observations must be finite")
    if len(obs.uv) and (obs.image.max() >= len(Tws) or obs.marker.max() >= len(X)
                        or obs.image.min() < 0 or obs.marker.min() < 0):
        raise ValueError("observation image or marker index out of range")
    if len(obs.uv) < 3:
        raise ValueError(f"the joint problem needs at least 3 observations, got {len(obs.uv)}")
    sig_t, sig_r = support_sigmas(o, len(Tws), support_sigma)
    prob = _Problem(obs, Tws, X, camera, sig_t, sig_r, o.marker_position_sigma_m,
                    o.intrinsics_sigma_for(camera))
    s = _State(T0[:3, :3].copy(), T0[:3, 3].copy(), Tws[:, :3, :3].copy(), Tws[:, :3, 3].copy(), X.copy())
    active = np.ones(len(obs.uv), dtype=bool)
    r0, _ = prob.pixel_residuals(s, active, jac=False)
    sigma = o.pixel_sigma_px or max(1.4826 * float(np.median(np.abs(r0))), 0.02)
    iters = 0
    # robust rounds: Huber IRLS at the current noise scale, then the scale from the median
    # of the inliers' residuals (a variance component estimate would be inflated by the very
    # outliers it is meant to expose), then rejection; until the inliers and the scale settle
    for _round in range(6):
        s, it = _lm(prob, s, active, sigma, o.huber_k, o.max_iterations)
        iters += it
        r_all, _ = prob.pixel_residuals(s, np.ones(len(active), dtype=bool), jac=False)
        new_sigma = o.pixel_sigma_px or max(1.4826 * float(np.median(np.abs(r_all[active]))), 1e-3)
        e = np.linalg.norm(r_all, axis=1)
        new_active = e <= max(o.outlier_sigma * new_sigma, o.min_outlier_px)
        settled = np.array_equal(new_active, active) and abs(new_sigma - sigma) <= 0.05 * sigma
        sigma = new_sigma
        if new_active.sum() < 3:
            break
        active = new_active
        if settled:
            break
    # final least-squares polish on the inliers (no robust weights) and covariance
    s, it = _lm(prob, s, active, sigma, None, o.max_iterations)
    iters += it
    stated = prob
    factors: dict[str, float] = {}
    groups = [k for k in o.variance_components if k in prob.prior_groups()]
    for _vc in range(4 if groups else 1):
        if o.pixel_sigma_px is None:
            sigma = _estimate_sigma(prob, s, active, sigma)
        if not groups:
            break
        new = _prior_variance_factors(prob, s, active, sigma, groups, o.min_component_redundancy)
        new = {k: max(o.min_variance_factor, factors.get(k, 1.0) * v) for k, v in new.items()}
        moved = max((abs(new[k] / factors.get(k, 1.0) - 1.0) for k in new), default=0.0)
        factors = new
        prob = stated.scale_priors(factors)
        s, it = _lm(prob, s, active, sigma, None, o.max_iterations)
        iters += it
        if moved < 0.01:
            break
    if groups and o.pixel_sigma_px is None:
        sigma = _estimate_sigma(prob, s, active, sigma)
    cov, cond, red, Hi, H = _covariance(prob, s, active, sigma)
    r_all, _ = prob.pixel_residuals(s, np.ones(len(active), dtype=bool), jac=False)
    if obs.scale is not None:
        r_all = r_all * obs.scale[:, None]  # in pixels again
    Tws_adj = np.tile(np.eye(4), (prob.n, 1, 1))
    Tws_adj[:, :3, :3], Tws_adj[:, :3, 3] = s.Ri, s.ti
    intr, cov_exact = None, None
    if prob.q:
        intr = _intrinsics_estimate(prob, s, Hi, o.observable_ratio)
        cov_exact = _covariance_without(H, slice(6, 6 + prob.q))
    return JointSolution(g.make_transform(s.Rs, s.ts), cov, sigma, active, r_all, Tws_adj, s.X.copy(),
                         iters, red, cond, intr, cov_exact, prob.sig_t.copy(), prob.sig_r.copy(),
                         prob.sig_m, dict(factors), prob, s)


def support_sigmas(options: SolveOptions, n: int, support_sigma: ArrayLike | None = None
                   ) -> tuple[Array, Array]:
    """Per-image prior 1-sigma (n,) of the support positions (m) and rotations (rad).

    A support pose from one mocap sample: the options' ``mocap_position_sigma_m`` /
    ``mocap_rotation_sigma_rad``. A dwell mean (a finite row of ``support_sigma`` (n, 2),
    the measured standard error of the mean): that, and in quadrature the per-view error
    that no averaging removes, ``mocap_position_systematic_m`` /
    ``mocap_rotation_systematic_rad``. A NaN row: that image's pose is one sample.
    """
    sig_t = np.full(n, float(options.mocap_position_sigma_m))
    sig_r = np.full(n, float(options.mocap_rotation_sigma_rad))
    if support_sigma is not None:
        m = np.asarray(support_sigma, dtype=float)
        if m.shape != (n, 2) or np.any(m < 0) or np.any(np.isinf(m)):
            raise ValueError(f"support_sigma must be ({n}, 2) values >= 0 (NaN: one sample), "
                             f"got shape {m.shape}")
        dwell = np.all(np.isfinite(m), axis=1)
        sig_t[dwell] = np.hypot(options.mocap_position_systematic_m, m[dwell, 0])
        sig_r[dwell] = np.hypot(options.mocap_rotation_systematic_rad, m[dwell, 1])
    return sig_t, sig_r


def _prior_variance_factors(prob: _Problem, s: _State, active, sigma: float, groups: list[str],
                            min_redundancy: float) -> dict[str, float]:
    """Variance component estimates of the prior groups (:meth:`_Problem.prior_groups`).

    For a group G of prior rows (each a correction over its stated sigma, Jacobian
    ``diag(d_G)``), ``s_G^2 = sum r_G^2 / (|G| - sum_k Hi_kk d_k^2)``: the weighted sum of
    its squared residuals over its redundancy (Koch 1999, Sec. 3.6). ``s_G`` is the
    factor by which the stated sigmas of that group are too small (> 1) or too large;
    1.0 where the redundancy is below ``min_redundancy`` (the views cannot tell).
    """
    ne = _normal(prob, s, active, sigma, None)
    Hi = _inverse_normal(ne.H)
    out = {k: 1.0 for k in groups}
    if not np.all(np.isfinite(Hi)):
        return out
    r = prob.prior_residuals(s)
    d = prob.prior_weights
    diag = np.diag(Hi)[6:]
    for k in groups:
        idx = prob.prior_groups()[k]
        red = float(len(idx) - np.sum(diag[idx] * d[idx] ** 2))
        if red >= min_redundancy:
            out[k] = math.sqrt(float(np.sum(r[idx] ** 2)) / red)
    return out


def _intrinsics_estimate(prob: _Problem, s: _State, Hi: Array, ratio: float) -> IntrinsicsEstimate:
    """The corrections, their prior and posterior sigmas and observability (see the class)."""
    c = prob.camera
    fr, q = prob.free, prob.q
    prior = np.zeros(6)
    prior[fr] = prob.sig_k
    C = Hi[6:6 + q, 6:6 + q]
    post = np.zeros(6)
    post[fr] = np.sqrt(np.clip(np.diag(C), 0, None))
    observable = np.zeros(6, dtype=bool)
    observable[fr] = post[fr] < ratio * prior[fr]
    return IntrinsicsEstimate(np.array([c.fx, c.fy, c.cx, c.cy, c.k1, c.k2]), s.dk.copy(), prior,
                              post, observable, 0.5 * (C + C.T), prob.camera_at(s))


def _covariance_without(H: Array, fixed: slice) -> Array | None:
    """The (6, 6) covariance of ``T_support_cam`` with the parameters ``fixed`` held exact."""
    keep = np.ones(len(H), dtype=bool)
    keep[fixed] = False
    Hi = _inverse_normal(H[np.ix_(keep, keep)])
    return None if not np.all(np.isfinite(Hi)) else 0.5 * (Hi[:6, :6] + Hi[:6, :6].T)


def _inverse_normal(H: Array) -> Array:
    """``H^-1`` (P, P) of the normal matrix, ``inf`` when it is rank-deficient.

    The rank test of :func:`rigcore.lsq.covariance_from_normal` compares eigenvalues, which
    depend on the parameters' units (metres, radians, pixels, the dimensionless ``k2``
    spanning twelve orders of magnitude in ``H``); it is applied to ``H`` scaled to a unit
    diagonal (Jacobi), which tests the rank and not the units.
    """
    d = np.sqrt(np.clip(np.diag(H), 1e-300, None))
    Hi = covariance_from_normal(H / np.outer(d, d))
    return Hi / np.outer(d, d)


def _estimate_sigma(prob: _Problem, s: _State, active, sigma: float) -> float:
    """Pixel sigma by variance component estimation: sum r^2 over the pixel redundancy.

    The redundancy of the pixel rows is ``2 La - trace(H^-1 H_pix)`` (the sum of
    their redundancy numbers, Koch 1999); it depends on the pixel weight relative
    to the priors, hence the fixed-point iteration.
    """
    for _ in range(5):
        ne = _normal(prob, s, active, sigma, None)
        Hi = _inverse_normal(ne.H)
        if not np.all(np.isfinite(Hi)):
            return sigma
        red = float(2 * len(ne.r_pix) - np.sum(Hi * ne.H_pix))
        if red <= 0.5:
            return sigma
        new = math.sqrt(float((ne.r_pix**2).sum()) / red)
        if abs(new - sigma) < 1e-3 * sigma:
            return new
        sigma = new
    return sigma


def _covariance(prob: _Problem, s: _State, active, sigma: float
                ) -> tuple[Array, float, float, Array, Array]:
    """Covariance (6, 6) of ``T_support_cam``, condition of its information, pixel redundancy,
    and the whole inverse normal matrix and normal matrix (P, P).

    The 6 x 6 block of the inverse is the marginal covariance: the uncertainty of every
    other parameter (intrinsics, mocap poses, markers) is in it."""
    ne = _normal(prob, s, active, sigma, None)
    # the inverse normal matrix (sigma already in it): inf when H is rank-deficient
    Hi = _inverse_normal(ne.H)
    if not np.all(np.isfinite(Hi)):
        return np.full((6, 6), np.inf), np.inf, 0.0, Hi, ne.H
    red = float(2 * len(ne.r_pix) - np.sum(Hi * ne.H_pix))
    cov = 0.5 * (Hi[:6, :6] + Hi[:6, :6].T)
    # information of T_support_cam with the nuisance parameters eliminated (Schur)
    ev = np.linalg.eigvalsh(np.linalg.inv(cov) if np.all(np.isfinite(cov)) else np.eye(6))
    cond = float(ev[-1] / max(ev[0], 1e-300))
    return cov, cond, red, Hi, ne.H


# =========================================================================== uncertainty


@single_threaded_blas
def monte_carlo(
    sol: JointSolution, n_samples: int, options: SolveOptions | None = None,
    rng: np.random.Generator | int | None = None, iterations: int = 3,
) -> Array:
    """Monte Carlo propagation of pixel, marker, mocap and camera-model noise to ``T_support_cam``.

    Draws ``n_samples`` sets of measurements around the adjusted values (pixel
    noise ``sol.sigma_px``, the support poses' and markers' noise the solution used
    (``sol.support_*_sigma_*``, ``sol.marker_sigma_m``: stated, measured and scaled by the
    variance factors; ``options`` is not needed), and, when the intrinsics were parameters,
    their prior's centre off by its sigma) and solves
    the joint problem again for each, on the same inliers, starting from the
    solution. The solver is the simplified (chord) Gauss-Newton method: the
    residuals are re-evaluated at every iteration but the normal matrix is the
    one factorised at the solution, which converges to the sample's optimum up
    to second-order terms in the (sub-millimetre) deviation. Returns the
    deviations (n_samples, 6) in the ``(v [m], w [rad])`` parameterisation of the
    module docstring.
    """
    del options  # the noise is the solution's own (stated, measured, variance factors)
    r = np.random.default_rng(rng)
    prob, s0 = sol._problem, sol._state
    if prob is None or s0 is None or n_samples <= 0:
        return np.zeros((0, 6))
    active = sol.active
    sigma = sol.sigma_px
    ne = _normal(prob, s0, active, sigma, None)
    cf = cho_factor(ne.H)
    _, J = prob.pixel_residuals(s0, active, jac=True)
    Jw = J / sigma**2
    cols = prob.cols[active]
    uv_all = prob.obs.uv.copy()
    sc = np.ones(int(active.sum())) if prob.obs.scale is None else prob.obs.scale[active]
    uv_pred = uv_all[active] + ne.r_pix * sc[:, None]  # ne.r_pix is whitened
    d = prob.prior_weights
    out = np.zeros((n_samples, 6))
    for k in range(n_samples):
        uv_all[active] = uv_pred + r.normal(0, sigma, uv_pred.shape) * sc[:, None]
        R_k = so3_exp(r.normal(0.0, 1.0, (prob.n, 3)) * prob.sig_r[:, None]) @ s0.Ri
        t_k = s0.ti + r.normal(0.0, 1.0, (prob.n, 3)) * prob.sig_t[:, None]
        X_k = s0.X + r.normal(0, prob.sig_m, s0.X.shape)
        # the camera model "measured" (the factory file) is off by its own errors
        k_k = s0.dk[prob.free] + r.normal(0.0, prob.sig_k) if prob.q else None
        pk = prob.with_measurements(uv_all, R_k, t_k, X_k, k_k)
        s = s0
        for _ in range(iterations):
            r_pix, _ = pk.pixel_residuals(s, active, jac=False)
            grad = np.bincount(cols.ravel(), np.einsum("lai,la->li", Jw, r_pix).ravel(),
                               minlength=prob.P)
            grad[6:] += d * pk.prior_residuals(s)
            dx = -cho_solve(cf, grad)
            s = pk.apply(s, dx)
            if np.max(np.abs(dx)) < 1e-11:
                break
        out[k, :3] = s.ts - s0.ts
        out[k, 3:] = so3_log(s.Rs @ s0.Rs.T)
    return out


def error_vector(T_est: ArrayLike, T_ref: ArrayLike) -> Array:
    """``(v, w)`` with ``T_ref = [exp(w) R_est, t_est + v]``: the 6-vector of the covariance."""
    A, B = np.asarray(T_est, dtype=float), np.asarray(T_ref, dtype=float)
    return np.r_[B[:3, 3] - A[:3, 3], so3_log(B[:3, :3] @ A[:3, :3].T)]


def norm_quantiles(samples: Array, probs: tuple[float, ...] = (P_K1, P_K2)) -> list[float]:
    """Quantiles of the norms of sample vectors (S, k)."""
    n = np.linalg.norm(np.asarray(samples, dtype=float), axis=1)
    return [float(np.quantile(n, p)) for p in probs]


def bounds(
    covariance: ArrayLike, mc_samples: ArrayLike | None = None,
    rng: np.random.Generator | int | None = 0, n_draws: int = 20000,
) -> dict:
    """1 sigma and 95.45 % (k = 2) bounds per axis and for the position and angle norms.

    Per axis, the bounds are ``sigma`` and ``2 sigma`` (the two-sided 68.27 % and
    95.45 % intervals of a Gaussian). For the norms (position error in metres,
    angle error in radians) they are the 68.27th and 95.45th percentiles of the
    norm, which is not Gaussian (about 1.9 sigma and 2.9 sigma for an isotropic
    3D error); computed from draws of the Gaussian of ``covariance``. With Monte
    Carlo samples, each bound is the larger of the covariance's and the samples'.

    Returns
    -------
    dict with, for ``source`` in ("covariance", "monte_carlo", "reported"):
    ``sigma`` (6,), ``k2`` (6,) and ``position_norm`` / ``angle_norm``: [p68.27, p95.45].
    """
    C = np.asarray(covariance, dtype=float)
    r = np.random.default_rng(rng)
    sig = np.sqrt(np.clip(np.diag(C), 0, None))
    try:
        L = np.linalg.cholesky(C + 1e-30 * np.eye(6))
        draws = r.standard_normal((n_draws, 6)) @ L.T
    except np.linalg.LinAlgError:
        draws = r.standard_normal((n_draws, 6)) * sig
    out = {"covariance": {"sigma": sig, "k2": 2 * sig,
                          "position_norm": norm_quantiles(draws[:, :3]),
                          "angle_norm": norm_quantiles(draws[:, 3:])}}
    rep = {k: (np.array(v, dtype=float) if not isinstance(v, list) else list(v))
           for k, v in out["covariance"].items()}
    if mc_samples is not None and len(mc_samples) >= 10:
        S = np.asarray(mc_samples, dtype=float)
        ms = S.std(axis=0, ddof=1)
        out["monte_carlo"] = {"sigma": ms, "k2": 2 * ms, "position_norm": norm_quantiles(S[:, :3]),
                              "angle_norm": norm_quantiles(S[:, 3:])}
        rep["sigma"] = np.maximum(rep["sigma"], ms)
        rep["k2"] = 2 * rep["sigma"]
        for key in ("position_norm", "angle_norm"):
            rep[key] = [max(a, b) for a, b in zip(rep[key], out["monte_carlo"][key], strict=True)]
    out["reported"] = rep
    return out


# =========================================================================== baselines


def hand_eye_li(T_world_support: ArrayLike, T_cam_world: ArrayLike) -> Array:
    """``T_support_cam`` by ``cv2.calibrateRobotWorldHandEye`` (Li et al. 2010), for comparison.

    OpenCV's "world" is the marker field (here the mocap world), "base" the robot
    base (also the mocap world), "gripper" the support.
    """
    Tws = np.asarray(T_world_support, dtype=float).reshape(-1, 4, 4)
    Tcw = np.asarray(T_cam_world, dtype=float).reshape(-1, 4, 4)
    Tsw = g.invert(Tws)
    _, _, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
        list(Tcw[:, :3, :3]), list(Tcw[:, :3, 3:]), list(Tsw[:, :3, :3]), list(Tsw[:, :3, 3:]),
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI)
    return g.invert(g.make_transform(R_g2c, np.asarray(t_g2c).reshape(3)))


def hand_eye_park(T_world_support: ArrayLike, T_cam_world: ArrayLike) -> Array:
    """``T_support_cam`` by ``cv2.calibrateHandEye`` (Park and Martin 1994), for comparison."""
    Tws = np.asarray(T_world_support, dtype=float).reshape(-1, 4, 4)
    Tcw = np.asarray(T_cam_world, dtype=float).reshape(-1, 4, 4)
    R_c2g, t_c2g = cv2.calibrateHandEye(
        list(Tws[:, :3, :3]), list(Tws[:, :3, 3:]), list(Tcw[:, :3, :3]), list(Tcw[:, :3, 3:]),
        method=cv2.CALIB_HAND_EYE_PARK)
    return g.make_transform(R_c2g, np.asarray(t_c2g).reshape(3))
