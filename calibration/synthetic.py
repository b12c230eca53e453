"""Synthetic calibration data: marker images and noisy mocap poses with a known truth.

Used by the tests and ``bench/calibrate.py`` to exercise the calibration
pipeline where the answer is known. Pure numpy/OpenCV (no files, no devices):
the caller supplies the geometry (for the simulated rig, from
``drivers.world``).

The images come from the one image synthesizer, :mod:`rigcore.synth` (the
simulated camera's): its calibration scene draws each marker as a
retro-reflective sphere of radius ``radius_m`` (exact ray-sphere coverage,
supersampled, with occlusion, through the camera's lens distortion) over the
lab's background at a short exposure, blurred, noised and quantised. The true
image centre of a marker is the (distorted) projection of its sphere centre,
:meth:`rigcore.optics.CameraModel.project`. Boards are drawn by
:func:`rigcore.synth.render_plane_image` from :func:`board_texture`.

Pixels are ``(u, v)`` = (column, row), pixel centres at integer coordinates;
images are indexed ``[row, col]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.synth import LabProps, SceneLook, SceneRenderer, SceneView

Array = NDArray[np.float64]


# =========================================================================== marker images


def sphere_outline(camera: CameraModel, centre_cam: ArrayLike, radius_m: float, n: int = 64) -> Array:
    """Distorted pixel outline (n, 2) of a sphere's silhouette (camera-frame centre, metres).

    The silhouette is the cone of half-angle ``asin(R / |C|)`` around the ray to
    the centre (:func:`rigcore.geometry.sphere_rim`); each boundary ray is projected
    through the lens model. NaN when the camera is inside the sphere.
    """
    rim = g.sphere_rim(centre_cam, radius_m, n)
    return np.full((n, 2), np.nan) if rim is None else camera.project(rim)


@dataclass
class MarkerImage:
    """One rendered calibration image and its truth.

    Attributes
    ----------
    image : (H, W) uint8.
    centres_uv : (M, 2) true distorted image centres of every marker (NaN if behind the camera).
    visible : (M,) whether the marker's disc lies fully inside the image.
    radii_px : (M,) approximate image radius of each marker, pixels.
    """

    image: NDArray[np.uint8]
    centres_uv: Array
    visible: NDArray[np.bool_]
    radii_px: Array


def render_marker_image(
    camera: CameraModel,
    T_cam_world: ArrayLike,
    markers_world: ArrayLike,
    radius_m: float = 0.007,
    *,
    noise_dn: float = 2.0,
    clutter: bool = True,
    blur_px: float = 0.6,
    look: SceneLook | None = None,
    rng: np.random.Generator | int | None = None,
) -> MarkerImage:
    """Render the marker field as the camera at ``T_cam_world`` sees it (see the module docstring).

    Parameters
    ----------
    camera : the camera's true model (image size, intrinsics, distortion).
    T_cam_world : (4, 4) true camera pose.
    markers_world : (M, 3) true marker sphere centres, metres.
    noise_dn : read noise, DN (1 sigma; shot noise on top).
    clutter : draw the lab's clutter behind the markers (else a plain dark wall).
    blur_px : the optics' blur, pixels.
    look : the scene's look instead (lighting, background, exposure, noise); overrides
        ``noise_dn``, ``clutter`` and ``blur_px``.
    rng : seeds the background's layout and the noise.
    """
    r = np.random.default_rng(rng)
    X = np.asarray(markers_world, dtype=float).reshape(-1, 3)
    T = np.asarray(T_cam_world, dtype=float)
    Pc = g.transform_points(T, X).reshape(-1, 3)
    look = look or SceneLook(clutter=1.0 if clutter else 0.0, pixel_noise_dn=noise_dn,
                             psf_sigma_px=blur_px, motion_blur=False)
    synth = SceneRenderer(camera, None, look, int(r.integers(0, 2**31 - 1)),
                          LabProps(marker_field_world=X, marker_radius_m=radius_m))
    shot = synth.render(SceneView(g.invert(T), (np.eye(4),), scene="calibration",
                                  counter=int(r.integers(0, 2**31 - 1))))
    centres = camera.project(Pc)
    radii = np.full(len(X), np.nan)
    visible = np.zeros(len(X), dtype=bool)
    for j in range(len(X)):
        if Pc[j, 2] <= radius_m:
            continue
        outline = sphere_outline(camera, Pc[j], radius_m)
        if not np.all(np.isfinite(outline)):
            continue
        radii[j] = float(np.sqrt(_polygon_area(outline) / np.pi))
        visible[j] = bool(np.all(camera.in_image(outline, margin_px=2.0)))
    return MarkerImage(cv2.cvtColor(shot.image, cv2.COLOR_BGR2GRAY), centres, visible, radii)


def _polygon_area(p: Array) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


# =========================================================================== calibration sets


@dataclass(frozen=True)
class NoiseModel:
    """Measurement noise of a simulated calibration session (1 sigma, per axis).

    The mocap's error of a support pose has two parts, as the NatNet simulator's
    (:mod:`drivers.mocap.sim`): white jitter, drawn anew for every sample, and a systematic
    part that every sample of one placement shares: drawn once per view, or taken from the
    simulator's field (:func:`measure_support_poses`' ``systematic``, correlation lengths
    0.2 m and 10 deg; between the calibration plan's views its correlations are below 0.06,
    and the variance of a 30-view mean is within 1 % of independent draws'). A view's
    measured pose is the robust mean of ``mocap_samples`` samples
    (:func:`rigcore.geometry.robust_mean_pose`, as the acquisition takes it over the view's
    dwell), with its measured standard error; one sample is the pose alone.

    pixel_noise_dn : image read noise, DN.
    mocap_position_m, mocap_rotation_rad : white jitter of each mocap sample of a support pose.
    mocap_position_systematic_m, mocap_rotation_systematic_rad : the per-view systematic part
        (0 by default: the tests' rigs, one sample of 0.1 mm and 0.03 deg).
    mocap_samples : samples averaged per view (1: the pose is one sample).
    marker_position_m : noise of each measured marker position (mocap labeled markers).
    """

    pixel_noise_dn: float = 2.0
    mocap_position_m: float = 1e-4
    mocap_rotation_rad: float = float(np.radians(0.03))
    marker_position_m: float = 1e-4
    mocap_position_systematic_m: float = 0.0
    mocap_rotation_systematic_rad: float = 0.0
    mocap_samples: int = 1


def measure_support_poses(T_world_support_true: ArrayLike, noise: NoiseModel, rng: np.random.Generator,
                          systematic: Callable[[Array], tuple[Array, Array]] | None = None,
                          ) -> tuple[Array, Array | None]:
    """The mocap's measurement of static support poses (N, 4, 4) under ``noise``.

    Returns ``(T_world_support (N, 4, 4), support_sigma (N, 2) or None)``: each view's
    robust mean of ``noise.mocap_samples`` samples and its measured standard error
    (position m, rotation rad, per axis), or the one sample and None. With one sample and
    no systematic part the draws are :func:`perturb_pose`'s, one per view.

    ``systematic``: the error a static pose keeps, ``T -> (dp (3,) m, dw (3,) rad)`` (the
    NatNet simulator's field, :meth:`drivers.mocap.sim.SystematicField.error`: correlated
    between nearby poses, the rotation applied in the body frame, as the simulator does);
    None draws it independently per view from ``noise.mocap_*_systematic_*``.
    """
    Tws = np.asarray(T_world_support_true, dtype=float).reshape(-1, 4, 4)
    n_s = int(noise.mocap_samples)
    if n_s < 1:
        raise ValueError(f"mocap_samples must be >= 1, got {n_s}")
    sys_t, sys_r = noise.mocap_position_systematic_m, noise.mocap_rotation_systematic_rad
    if n_s == 1 and not sys_t and not sys_r and systematic is None:
        return np.stack([perturb_pose(T, noise.mocap_position_m, noise.mocap_rotation_rad, rng)
                         for T in Tws]), None
    out, sem = [], []
    for T in Tws:
        if systematic is None:
            held = perturb_pose(T, sys_t, sys_r, rng)  # what this placement keeps
        else:
            dp, dw = systematic(T)
            held = T.copy()
            held[:3, :3] = T[:3, :3] @ g.from_rotvec(np.asarray(dw, dtype=float))[:3, :3]
            held[:3, 3] = T[:3, 3] + np.asarray(dp, dtype=float)
        samples = np.stack([perturb_pose(held, noise.mocap_position_m, noise.mocap_rotation_rad, rng)
                            for _ in range(n_s)])
        if n_s == 1:
            out.append(samples[0])
            continue
        pm = g.robust_mean_pose(samples)
        out.append(pm.T)
        sem.append((pm.position_sem_m, pm.rotation_sem_rad))
    return np.stack(out), (np.array(sem) if sem else None)


@dataclass
class SyntheticCalibration:
    """A simulated calibration session as arrays, with its hidden truth.

    ``T_world_support`` and ``markers_world`` are what the mocap measured (noisy);
    ``truth_*`` are the values the session was rendered from.
    """

    camera: CameraModel
    T_world_support: Array  # (N, 4, 4) measured
    markers_world: Array  # (M, 3) measured
    images: list[NDArray[np.uint8]]
    truth_T_support_cam: Array
    truth_T_world_support: Array
    truth_markers_world: Array
    truth_centres_uv: list[Array] = field(default_factory=list)
    truth_visible: list[NDArray[np.bool_]] = field(default_factory=list)
    #: (N, 2) measured standard error (position m, rotation rad) of each support pose when
    #: it is a mean of samples (:func:`measure_support_poses`); None for single samples
    support_sigma: Array | None = None


def perturb_pose(T: ArrayLike, sigma_t_m: float, sigma_r_rad: float, rng: np.random.Generator) -> Array:
    """``T`` with a random world-frame rotation (rad, per axis) and translation (m, per axis) error."""
    T = np.asarray(T, dtype=float)
    out = T.copy()
    out[:3, :3] = g.from_rotvec(rng.normal(0, sigma_r_rad, 3))[:3, :3] @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + rng.normal(0, sigma_t_m, 3)
    return out


def simulate_calibration(
    camera: CameraModel,
    T_world_support_true: ArrayLike,
    T_support_cam: ArrayLike,
    markers_world_true: ArrayLike,
    noise: NoiseModel | None = None,
    *,
    radius_m: float = 0.007,
    render: bool = True,
    clutter: bool = True,
    rng: np.random.Generator | int | None = None,
) -> SyntheticCalibration:
    """Render a calibration session (images + noisy mocap) from true poses (see module docstring).

    Parameters
    ----------
    T_world_support_true : (N, 4, 4) true support poses.
    T_support_cam : (4, 4) the hidden camera-to-support transform.
    markers_world_true : (M, 3) true marker centres, metres.
    render : when False, no images are drawn (the centres are still returned).
    """
    r = np.random.default_rng(rng)
    noise = noise or NoiseModel()
    Tws = np.asarray(T_world_support_true, dtype=float).reshape(-1, 4, 4)
    X = np.asarray(markers_world_true, dtype=float).reshape(-1, 3)
    Tsc = np.asarray(T_support_cam, dtype=float)
    images, centres, visible = [], [], []
    for T in Tws:
        T_cam_world = g.invert(T @ Tsc)
        if render:
            mi = render_marker_image(camera, T_cam_world, X, radius_m, noise_dn=noise.pixel_noise_dn,
                                     clutter=clutter, rng=r)
            images.append(mi.image)
            centres.append(mi.centres_uv)
            visible.append(mi.visible)
        else:
            uv = camera.project(g.transform_points(T_cam_world, X))
            centres.append(uv)
            visible.append(camera.in_image(uv, margin_px=10.0))
    Tws_meas, sup = measure_support_poses(Tws, noise, r)
    X_meas = X + r.normal(0, noise.marker_position_m, X.shape)
    return SyntheticCalibration(camera, Tws_meas, X_meas, images, Tsc.copy(), Tws.copy(), X.copy(),
                                centres, visible, sup)


# =========================================================================== calibration boards


def board_texture(board, px_per_m: float = 4000.0) -> tuple[NDArray[np.uint8], Array]:
    """The printed pattern of a :class:`calibration.intrinsics.BoardSpec` as an image.

    Returns ``(texture, origin_m)``: a uint8 picture of the board (white margin
    included) at ``px_per_m`` and the board-frame (x, y) in metres of the
    texture's pixel (0, 0) centre. Board axes follow the board's object points:
    the chessboard's inner corner 0 at the origin, x along the columns; the
    ChArUco board's outer corner at the origin (OpenCV's ``generateImage``).
    """
    sq = board.square_m
    if board.kind == "chessboard":
        margin = sq
        x0, y0 = -sq - margin, -sq - margin
        w_m, h_m = (board.columns + 1) * sq + 2 * margin, (board.rows + 1) * sq + 2 * margin
        n_u, n_v = int(round(w_m * px_per_m)), int(round(h_m * px_per_m))
        x = x0 + (np.arange(n_u) + 0.5) / px_per_m
        y = y0 + (np.arange(n_v) + 0.5) / px_per_m
        ix = np.floor(x / sq).astype(int)
        iy = np.floor(y / sq).astype(int)
        inside_x = (x >= -sq) & (x < board.columns * sq)
        inside_y = (y >= -sq) & (y < board.rows * sq)
        black = ((ix[None, :] + iy[:, None]) % 2 == 0) & inside_x[None, :] & inside_y[:, None]
        tex = np.where(black, 20, 235).astype(np.uint8)
        return tex, np.array([x0 + 0.5 / px_per_m, y0 + 0.5 / px_per_m])
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    cb = cv2.aruco.CharucoBoard((board.columns, board.rows), sq, board.marker_m, d)
    margin_px = int(round(sq * px_per_m))
    size = (int(round(board.columns * sq * px_per_m)) + 2 * margin_px,
            int(round(board.rows * sq * px_per_m)) + 2 * margin_px)
    tex = cb.generateImage(size, marginSize=margin_px, borderBits=1)
    tex = np.where(tex > 127, 235, 20).astype(np.uint8)
    off = -margin_px / px_per_m + 0.5 / px_per_m
    return tex, np.array([off, off])
