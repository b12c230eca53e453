"""Synthetic calibration data: marker images and noisy mocap poses with a known truth.

Used by the tests and ``bench/calibration.py`` to exercise the calibration
pipeline where the answer is known. Pure numpy/OpenCV (no files, no devices):
the caller supplies the geometry (for the simulated rig, from
``drivers.world``).

Image model
-----------
Each marker is a sphere of radius ``radius_m`` (a retro-reflective mocap
marker). A pixel's brightness is the fraction of its area (supersampled
``s x s``) whose viewing ray, after undoing the lens distortion, enters the
sphere's silhouette cone, times the marker brightness; the disc is then blurred
by a Gaussian point-spread function, laid over a cluttered background, noised
and quantised to 8 bits. The true image centre of a marker is the (distorted)
projection of its sphere centre, :meth:`rigcore.optics.CameraModel.project`.

Pixels are ``(u, v)`` = (column, row), pixel centres at integer coordinates;
images are indexed ``[row, col]``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore import geometry as g
from rigcore.optics import CameraModel

Array = NDArray[np.float64]


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


# =========================================================================== backgrounds


def cluttered_background(
    height: int,
    width: int,
    rng: np.random.Generator | int | None = None,
    level: float = 40.0,
    clutter: bool = True,
) -> Array:
    """A float image (DN) of a dim lab scene: gradient, shapes, lines, dim rings, specular streaks.

    The clutter is meant to fool a naive detector: dim circles (rings and filled)
    that Hough will propose, bright straight streaks and rectangles that are not
    discs, and a smooth illumination gradient under every marker.
    """
    r = _rng(rng)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    gx, gy = r.uniform(-25, 25, 2)
    img = level + gx * (xx / width - 0.5) + gy * (yy / height - 0.5)
    img = img.astype(np.float32)
    if clutter:
        scale = max(height, width) / 1920.0
        for _ in range(25):  # furniture: filled polygons of moderate brightness
            c = r.uniform([0, 0], [width, height])
            pts = (c + r.normal(0, 120 * scale, (4, 2))).astype(np.int32)
            cv2.fillConvexPoly(img, pts, float(r.uniform(10, 110)), lineType=cv2.LINE_AA)
        for _ in range(15):  # cables and edges
            p1 = r.uniform([0, 0], [width, height]).astype(int)
            p2 = (p1 + r.normal(0, 300 * scale, 2)).astype(int)
            cv2.line(img, tuple(map(int, p1)), tuple(map(int, p2)), float(r.uniform(60, 160)),
                     int(r.integers(1, 4)), cv2.LINE_AA)
        for _ in range(8):  # dim rings and dim filled circles (screws, holes)
            c = tuple(map(int, r.uniform([0, 0], [width, height])))
            rad = int(r.integers(4, 30))
            thick = -1 if r.random() < 0.5 else int(r.integers(1, 3))
            cv2.circle(img, c, rad, float(r.uniform(60, 120)), thick, cv2.LINE_AA)
        for _ in range(4):  # specular streaks: bright, elongated, not discs
            c = r.uniform([0, 0], [width, height])
            axes = (int(r.integers(15, 40)), int(r.integers(2, 4)))
            cv2.ellipse(img, (int(c[0]), int(c[1])), axes, float(r.uniform(0, 180)), 0, 360,
                        float(r.uniform(180, 250)), -1, cv2.LINE_AA)
        img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return img.astype(np.float64)


def finish_image(img: Array, noise_dn: float, rng: np.random.Generator | int | None = None) -> NDArray[np.uint8]:
    """Add Gaussian read noise (DN, 1 sigma) and quantise to uint8 with saturation."""
    r = _rng(rng)
    out = img + r.normal(0.0, noise_dn, img.shape) if noise_dn > 0 else img
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


# =========================================================================== marker rendering


def _add_blob(img: Array, u0: int, v0: int, coverage: Array, brightness: float, blur_px: float) -> None:
    """Blend a coverage patch (rows, cols) into ``img`` at top-left (u0, v0), blurred."""
    if blur_px > 0:
        coverage = cv2.GaussianBlur(coverage, (0, 0), blur_px, borderType=cv2.BORDER_CONSTANT)
    h, w = coverage.shape
    H, W = img.shape
    r0, c0 = max(v0, 0), max(u0, 0)
    r1, c1 = min(v0 + h, H), min(u0 + w, W)
    if r1 <= r0 or c1 <= c0:
        return
    cov = coverage[r0 - v0:r1 - v0, c0 - u0:c1 - u0]
    patch = img[r0:r1, c0:c1]
    img[r0:r1, c0:c1] = patch * (1.0 - cov) + brightness * cov


def draw_disc(
    img: Array, centre_uv: ArrayLike, radius_px: float, brightness: float = 230.0,
    blur_px: float = 0.6, supersample: int = 8,
) -> None:
    """Draw an anti-aliased bright disc at a sub-pixel centre (u, v) in place (float image, DN)."""
    u, v = (float(x) for x in np.asarray(centre_uv, dtype=float).reshape(2))
    m = int(np.ceil(radius_px + 3 * blur_px + 2))
    u0, v0 = int(np.floor(u)) - m, int(np.floor(v)) - m
    n = 2 * m + 1
    s = supersample
    off = (np.arange(s) + 0.5) / s - 0.5
    cu = u0 + np.arange(n)[:, None] + off[None, :]  # (n, s) sub-sample u of each column
    cv = v0 + np.arange(n)[:, None] + off[None, :]
    du2 = (cu - u) ** 2
    dv2 = (cv - v) ** 2
    inside = (dv2[:, None, :, None] + du2[None, :, None, :]) <= radius_px**2  # rows, cols, s, s
    coverage = inside.mean(axis=(2, 3)).astype(np.float32)
    _add_blob(img, u0, v0, coverage, brightness, blur_px)


def sphere_silhouette_mask(
    camera: CameraModel, centre_cam: ArrayLike, radius_m: float, uv: ArrayLike
) -> NDArray[np.bool_]:
    """Whether distorted pixels ``uv`` (N, 2) see the sphere (centre in the camera frame, metres)."""
    C = np.asarray(centre_cam, dtype=float).reshape(3)
    D = np.linalg.norm(C)
    rays = camera.bearing(uv)
    cos_alpha = np.sqrt(max(0.0, 1.0 - (radius_m / D) ** 2))
    return rays @ (C / D) >= cos_alpha


def sphere_outline(camera: CameraModel, centre_cam: ArrayLike, radius_m: float, n: int = 64) -> Array:
    """Distorted pixel outline (n, 2) of a sphere's silhouette (camera-frame centre, metres).

    The silhouette is the cone of half-angle ``asin(R / |C|)`` around the ray to
    the centre; each boundary ray is projected through the lens model.
    """
    C = np.asarray(centre_cam, dtype=float).reshape(3)
    D = np.linalg.norm(C)
    c = C / D
    alpha = np.arcsin(min(1.0, radius_m / D))
    a = np.cross(c, [0.0, 1.0, 0.0] if abs(c[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(c, a)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rays = np.cos(alpha) * c + np.sin(alpha) * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b)
    return camera.project(rays)


def draw_sphere(
    img: Array, camera: CameraModel, centre_cam: ArrayLike, radius_m: float,
    brightness: float = 230.0, blur_px: float = 0.6, supersample: int = 4,
) -> bool:
    """Draw the silhouette of a bright sphere (camera-frame centre, metres) in place.

    Returns whether any of it falls in the image.
    """
    C = np.asarray(centre_cam, dtype=float).reshape(3)
    if C[2] <= radius_m:
        return False
    outline = sphere_outline(camera, C, radius_m)
    if not np.all(np.isfinite(outline)):
        return False
    m = int(np.ceil(3 * blur_px + 2))
    u0, v0 = (np.floor(outline.min(axis=0)).astype(int) - m)
    u1, v1 = (np.ceil(outline.max(axis=0)).astype(int) + m)
    H, W = img.shape
    if u1 < 0 or v1 < 0 or u0 >= W or v0 >= H:
        return False
    s = supersample
    off = (np.arange(s) + 0.5) / s - 0.5
    rows = v0 + np.arange(v1 - v0 + 1)
    cols = u0 + np.arange(u1 - u0 + 1)
    sv = (rows[:, None] + off[None, :]).reshape(-1)
    su = (cols[:, None] + off[None, :]).reshape(-1)
    UU, VV = np.meshgrid(su, sv)
    inside = sphere_silhouette_mask(camera, C, radius_m, np.column_stack([UU.ravel(), VV.ravel()]))
    inside = inside.reshape(len(rows), s, len(cols), s)
    coverage = inside.mean(axis=(1, 3)).astype(np.float32)
    _add_blob(img, int(u0), int(v0), coverage, brightness, blur_px)
    return True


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
    brightness: float | tuple[float, float] = (200.0, 250.0),
    noise_dn: float = 2.0,
    clutter: bool = True,
    blur_px: float = 0.6,
    supersample: int = 4,
    rng: np.random.Generator | int | None = None,
) -> MarkerImage:
    """Render the marker field as the camera at ``T_cam_world`` sees it (see the module docstring).

    Parameters
    ----------
    camera : the camera's true model (image size, intrinsics, distortion).
    T_cam_world : (4, 4) true camera pose.
    markers_world : (M, 3) true marker sphere centres, metres.
    brightness : marker brightness in DN, or a (low, high) range drawn per marker.
    noise_dn : read noise, DN (1 sigma).
    """
    r = _rng(rng)
    X = np.asarray(markers_world, dtype=float).reshape(-1, 3)
    Pc = g.transform_points(T_cam_world, X)
    img = cluttered_background(camera.height, camera.width, r, clutter=clutter)
    centres = camera.project(Pc)
    radii = np.full(len(X), np.nan)
    visible = np.zeros(len(X), dtype=bool)
    # draw far markers first so near ones occlude them
    for j in np.argsort(-Pc[:, 2]):
        if Pc[j, 2] <= radius_m:
            continue
        b = float(r.uniform(*brightness)) if isinstance(brightness, tuple) else float(brightness)
        outline = sphere_outline(camera, Pc[j], radius_m)
        if not np.all(np.isfinite(outline)):
            continue
        radii[j] = float(np.sqrt(_polygon_area(outline) / np.pi))
        visible[j] = bool(np.all(camera.in_image(outline, margin_px=2.0)))
        draw_sphere(img, camera, Pc[j], radius_m, b, blur_px, supersample)
    return MarkerImage(finish_image(img, noise_dn, r), centres, visible, radii)


def _polygon_area(p: Array) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


# =========================================================================== calibration sets


@dataclass(frozen=True)
class NoiseModel:
    """Measurement noise of a simulated calibration session (1 sigma, per axis).

    pixel_noise_dn : image read noise, DN.
    mocap_position_m, mocap_rotation_rad : noise of each measured support pose.
    marker_position_m : noise of each measured marker position (mocap labeled markers).
    """

    pixel_noise_dn: float = 2.0
    mocap_position_m: float = 1e-4
    mocap_rotation_rad: float = float(np.radians(0.03))
    marker_position_m: float = 1e-4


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
    r = _rng(rng)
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
    Tws_meas = np.stack([perturb_pose(T, noise.mocap_position_m, noise.mocap_rotation_rad, r) for T in Tws])
    X_meas = X + r.normal(0, noise.marker_position_m, X.shape)
    return SyntheticCalibration(camera, Tws_meas, X_meas, images, Tsc.copy(), Tws.copy(), X.copy(),
                                centres, visible)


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


@functools.lru_cache(maxsize=4)
def _subpixel_rays(camera: CameraModel, s: int) -> Array:
    """Unit rays (H s * W s, 3), float32, of the s x s sub-pixel centres, row by row."""
    W, H = camera.size
    off = (np.arange(s) + 0.5) / s - 0.5
    uu = (np.arange(W)[:, None] + off[None, :]).reshape(-1)
    vv = (np.arange(H)[:, None] + off[None, :]).reshape(-1)
    U, V = np.meshgrid(uu, vv)
    rays = camera.bearing(np.column_stack([U.ravel(), V.ravel()])).astype(np.float32)
    rays.flags.writeable = False
    return rays


def render_board_image(
    camera: CameraModel, T_cam_board: ArrayLike, texture: NDArray[np.uint8], origin_m: ArrayLike,
    px_per_m: float, *, background: float = 90.0, noise_dn: float = 1.5, blur_px: float = 0.6,
    supersample: int = 2, rng: np.random.Generator | int | None = None,
) -> NDArray[np.uint8]:
    """A planar board (``texture``, see :func:`board_texture`) seen by a distorted camera.

    Every (sub-)pixel's ray (``camera.bearing``, distortion undone) is intersected
    with the board plane z = 0 of the board frame, and the texture is sampled there
    (bilinear); rays that miss the board see a flat ``background``. Then optics
    blur, read noise and 8-bit quantisation.
    """
    r = _rng(rng)
    T = np.asarray(T_cam_board, dtype=float)
    T_board_cam = g.invert(T)
    W, H = camera.size
    s = supersample
    rays = _subpixel_rays(camera, s)
    # ray-plane intersection in the board frame, float32 (sub-micrometre at these ranges)
    R = T_board_cam[:3, :3].astype(np.float32)
    o = T_board_cam[:3, 3]
    dx, dy, dz = ((rays @ R[k]).reshape(H * s, W * s) for k in range(3))
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.float32(-o[2]) / dz
    org = np.asarray(origin_m, dtype=float)
    miss = ~(lam > 0)
    map_x = (np.float32(o[0] - org[0]) + lam * dx) * np.float32(px_per_m)
    map_y = (np.float32(o[1] - org[1]) + lam * dy) * np.float32(px_per_m)
    map_x[miss] = -1e6
    map_y[miss] = -1e6
    samp = cv2.remap(texture.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    img = cv2.resize(samp, (W, H), interpolation=cv2.INTER_AREA).astype(np.float64)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    return finish_image(img, noise_dn, r)
