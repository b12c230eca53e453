"""The simulated ZED: renders the simulated lab (:mod:`drivers.world`) at any instant.

Two pieces:

* :class:`SimRenderer` makes images of the world: the as-built target
  (``world.target_as_built``) with its materials (solar-cell panels with their cell
  grid, anodised rails, aluminium end plates, tape antennas, retro-reflective marker
  spheres on posts) under a lamp (diffuse and specular light, with shadows from a
  shadow map) plus a weak fill light, in front of a cluttered dark lab (seeded and
  static for a session: cabinets, shelves, cables, lights, mocap cameras with their
  LED rings, the rotary stage, its table and the rod that holds the target), with
  motion blur from the rotation during the exposure, the optics' blur, vignetting,
  the camera's TRUE lens distortion (``world.camera``) and sensor noise. It also
  renders the calibration scene: retro-reflective markers lit from the camera's side
  (bright discs on a darker background), the world's marker field and the target's
  markers.
* :class:`SimulatedZedSource` is a capture source for :class:`~drivers.camera.zed.ZedCamera`
  (the ``cv2.VideoCapture`` subset): a free-running 30 fps camera on the world's
  clock, with frame counter (``CAP_PROP_POS_FRAMES``), buffer timestamps at the end of
  each exposure (``CAP_PROP_POS_MSEC``, host clock) and drops on demand. Its frames
  are side by side like a real ZED's (the right eye is the left image shifted by the
  target's disparity), and lazy: ``read()`` returns an array-like that records the
  exact poses during the exposure and renders only when its pixels are asked for
  (:func:`numpy.asarray`), which the ZED driver does only for the frames that
  :meth:`~drivers.camera.zed.ZedCamera.frame_after` hands out. An accelerated clock
  therefore costs nothing for the frames nobody takes. The world records the exact
  pose behind every rendered frame (:class:`~drivers.world.RenderRecord`).

The rendering is geometric where it matters to the tests (the target mask is the
exact z-buffer of the as-built mesh under the true distortion, from
:func:`rigcore.render.render`; marker discs are exact ray-sphere coverage with
supersampling) and an approximation where it does not (the background is a 2D
procedural picture, drawn undistorted and then distorted; the motion blur warps the
rendered target by the rigid motion's optical flow instead of re-rendering; the right
eye is a shifted copy).

References
----------
Phong, "Illumination for computer generated pictures", CACM 1975; Blinn, "Models of
light reflection for computer synthesized pictures", SIGGRAPH 1977 (specular term).
Williams, "Casting curved shadows on curved surfaces", SIGGRAPH 1978 (shadow maps).
Healey and Kondepudy, "Radiometric CCD camera calibration and noise estimation",
PAMI 1994 (shot + read noise model).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.camera.zed import ZED_MODES, zed_mode
from drivers.camera.zed_calibration import ZedCalibration, format_zed_conf, parse_zed_conf
from drivers.world import RenderRecord, SimWorld
from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.render import ray_map, render

Array = NDArray[np.float64]

#: Scenes the simulated camera can show.
SCENES = ("target", "calibration")


# =========================================================================== settings


@dataclass(frozen=True)
class SimCameraSettings:
    """How the simulated camera looks and times (defaults: a ZED at 1080p, 30 fps).

    Attributes
    ----------
    mode, fps : ZED video mode and rate.
    exposure_s : exposure time (None: half a frame period).
    transfer_s : end of exposure to arrival at the host (USB transfer).
    pixel_noise_dn : read noise, DN (standard deviation).
    shot_noise_gain : shot noise variance per DN of signal (DN).
    clutter : draw the cluttered lab (else a plain dark gradient).
    motion_blur : blur the target by its motion during the exposure.
    vignetting : relative brightness loss at the image corners (0: none).
    psf_sigma_px : Gaussian blur of the optics, pixels.
    gain : overall brightness of the lit scene.
    seed : seeds the background and the noise (with the world's seed).
    baseline_m : stereo baseline (for the right eye's disparity and the factory file).
    """

    mode: str = "HD1080"
    fps: int = 30
    exposure_s: float | None = None
    transfer_s: float = 0.012
    pixel_noise_dn: float = 2.0
    shot_noise_gain: float = 0.04
    clutter: bool = True
    motion_blur: bool = True
    vignetting: float = 0.35
    psf_sigma_px: float = 0.6
    gain: float = 1.0
    seed: int = 0
    baseline_m: float = 0.12

    @property
    def exposure(self) -> float:
        return 0.5 / self.fps if self.exposure_s is None else float(self.exposure_s)


# =========================================================================== materials

# linear reflectances (B, G, R), specular weight and exponent
_MATERIALS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "solar_panel": ((0.34, 0.13, 0.09), 0.55, 60.0),  # dark blue cells under glass
    "rail": ((0.30, 0.30, 0.32), 0.25, 18.0),  # hard-anodised aluminium
    "end_plate": ((0.52, 0.53, 0.55), 0.30, 25.0),  # bare aluminium
    "antenna": ((0.70, 0.70, 0.68), 0.80, 40.0),  # tape-spring steel
    "structure": ((0.08, 0.08, 0.09), 0.05, 8.0),
    "marker": ((0.22, 0.22, 0.22), 0.10, 10.0),  # the posts (spheres are drawn apart)
}
_DEFAULT_MATERIAL = ((0.4, 0.4, 0.4), 0.2, 20.0)
_CELL_GAP = (0.62, 0.62, 0.64)  # the silver interconnects between cells
_PCB = (0.16, 0.22, 0.16)  # the panel's border
_MARKER_ALBEDO = 0.8
_AMBIENT = 0.16
_FILL = 0.30


@dataclass(frozen=True)
class ExposureSnapshot:
    """The world's state during one exposure, taken when the frame is read out."""

    counter: int
    t_mid: float
    exposure_s: float
    times: tuple[float, ...]  # sample instants across the exposure (the middle one is t_mid)
    T_world_target: tuple[Array, ...]  # the target's pose at each instant
    T_world_support: Array
    stage_angle_rad: float
    scene: str = "target"


@dataclass
class MarkerView:
    """One marker sphere as rendered: projected centre, coverage, visibility."""

    name: str
    centre_cam: Array
    uv_projected: Array  # projection of the centre (distorted), pixels
    box: tuple[int, int, int, int]  # (u0, v0, u1, v1) exclusive
    coverage: NDArray[np.float32]  # (v1 - v0, u1 - u0) fraction of each pixel the disc covers
    unoccluded_area_px: float  # area the disc would have without occlusion
    area_px: float  # its visible area

    @property
    def fully_visible(self) -> bool:
        return self.unoccluded_area_px > 0 and self.area_px >= self.unoccluded_area_px - 1e-9


@dataclass
class RenderedEye:
    """One eye's image and what is behind it (for tests and the pictures)."""

    image: NDArray[np.uint8]
    # the frame without its foreground (the target in the target scene, the marker discs
    # in the calibration scene), noise-free, DN
    background: NDArray[np.float32]
    target_mask: NDArray[np.bool_]  # full-size crisp mask of the target mesh at mid-exposure
    roi: tuple[int, int, int, int] | None  # (u0, v0, w, h) of the target layer
    markers: list[MarkerView] = field(default_factory=list)
    full_scale: NDArray[np.float32] | None = None  # a marker pixel's value (calibration scene)
    disparity_px: int = 0
    record: RenderRecord | None = None


# =========================================================================== helpers


def _normalize(v: NDArray) -> NDArray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-300)


def _rays_at(X: Array, Y: Array, u: NDArray, v: NDArray) -> tuple[NDArray, NDArray]:
    """Normalized ray coordinates at sub-pixel positions: bilinear in the per-pixel ray map.

    The ray map is smooth at the scale of a pixel, so the interpolation error is of
    the order of its second derivative (below 1e-6 px for the ZED's distortion).
    """
    H, W = X.shape
    u = np.clip(u, 0, W - 1.000001)
    v = np.clip(v, 0, H - 1.000001)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    out = []
    for M in (X, Y):
        a = M[v0, u0] * (1 - fu) + M[v0, u0 + 1] * fu
        b = M[v0 + 1, u0] * (1 - fu) + M[v0 + 1, u0 + 1] * fu
        out.append(a * (1 - fv) + b * fv)
    return out[0], out[1]


def _to_uint8(img: NDArray[np.float32]) -> NDArray[np.uint8]:
    """Round and saturate DN values to 8 bits (in place on ``img``, which is consumed)."""
    np.clip(img, 0, 255, out=img)
    img += 0.5
    return img.astype(np.uint8)


def _transform_columns(T: Array, P: tuple[NDArray, NDArray, NDArray]) -> Array:
    """``T`` applied to points given as three coordinate arrays; returns (N, 3).

    Element-wise, because a (N, 3) @ (3, 3) product is slow for large N.
    """
    x, y, z = (np.ravel(c) for c in P)
    return np.column_stack([T[i, 0] * x + T[i, 1] * y + T[i, 2] * z + T[i, 3] for i in range(3)])


def _sphere_hit(x: NDArray, y: NDArray, C: Array, R: float) -> tuple[NDArray, NDArray]:
    """Which rays (x, y, 1) hit the sphere (centre C, radius R), and the hit depth z."""
    rr = x * x + y * y + 1.0
    b = x * C[0] + y * C[1] + C[2]
    c = float(C @ C) - R * R
    disc = b * b - rr * c
    hit = (disc >= 0) & (b > 0)
    s = (b - np.sqrt(np.maximum(disc, 0.0))) / rr
    return hit, s


def _mm(x: float) -> float:
    return x * 1e-3


# =========================================================================== renderer


class SimRenderer:
    """Images of a :class:`~drivers.world.SimWorld` (see the module docstring).

    Thread-safe: one lock serializes renders.
    """

    def __init__(self, world: SimWorld, settings: SimCameraSettings | None = None) -> None:
        self.world = world
        self.settings = settings or SimCameraSettings()
        s = self.settings
        mode = zed_mode(s.mode, s.fps)
        cam = world.camera
        self.camera: CameraModel = cam if cam.size == (mode.width, mode.height) else cam.scaled(mode.width, mode.height)
        self._lock = threading.RLock()
        self._seed = int(world.seed) * 7919 + int(s.seed)
        built = world.target_as_built
        if built is None:
            raise ValueError("the world has no target_as_built to render")
        self.target = built
        marker_parts = set(built.marker_names)
        keep = np.array([built.part_names[p] not in marker_parts for p in built.face_part], bool)
        self._face_index = np.nonzero(keep)[0]
        self._faces = built.faces[keep]
        self._face_mat = built.face_material[keep]
        self._face_part = built.face_part[keep]
        self._mat_table = self._material_table()
        self._panel_frames = self._panel_parts()
        self._markers_target = built.markers_target.copy()
        self._marker_radius = float(built.marker_radius_m)
        self._clutter: NDArray[np.float32] | None = None
        self._bg_cache: OrderedDict = OrderedDict()
        self._noise_bank: NDArray[np.float32] | None = None
        X, Y = ray_map(self.camera)
        self._X, self._Y = X, Y
        W, H = self.camera.size
        r2 = (X * self.camera.fx) ** 2 + (Y * self.camera.fy) ** 2
        rmax2 = float(r2.max())
        self._vignette = (1.0 - s.vignetting * (r2 / rmax2)).astype(np.float32)[:, :, None]

    # ---------------------------------------------------------------- set-up
    def _material_table(self) -> NDArray:
        mats = self.target.materials
        tab = np.zeros((len(mats), 5))
        for i, m in enumerate(mats):
            alb, ks, sh = _MATERIALS.get(m, _DEFAULT_MATERIAL)
            tab[i] = [*alb, ks, sh]
        return tab

    def _panel_parts(self) -> dict[int, tuple[Array, Array]]:
        """Solar-panel parts: part index -> (centre, size) in the model frame, metres."""
        spec = self.target.spec
        out: dict[int, tuple[Array, Array]] = {}
        if spec is None:
            return out
        by_name = {p.name: p for p in spec.parts}
        for i, name in enumerate(self.target.part_names):
            p = by_name.get(name)
            if p is not None and p.material == "solar_panel":
                out[i] = (np.asarray(p.centre_mm, float) * 1e-3, np.asarray(p.size_mm, float) * 1e-3)
        return out

    # ---------------------------------------------------------------- poses
    def snapshot(self, t_mid: float, counter: int = 0, scene: str = "target",
                 samples: int = 3) -> ExposureSnapshot:
        """The world's state over the exposure centred on ``t_mid`` (call soon after it)."""
        if scene not in SCENES:
            raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
        e = self.settings.exposure
        n = max(1, int(samples)) | 1  # odd, so the middle sample is t_mid
        times = tuple(float(t) for t in t_mid + e * (np.linspace(-0.5, 0.5, n) if n > 1 else [0.0]))
        w = self.world
        return ExposureSnapshot(
            counter=int(counter), t_mid=float(t_mid), exposure_s=e, times=times,
            T_world_target=tuple(w.T_world_target(t) for t in times),
            T_world_support=w.T_world_support(t_mid), stage_angle_rad=w.stage_angle_rad(t_mid),
            scene=scene,
        )

    def _T_world_cam(self, snap: ExposureSnapshot) -> Array:
        return snap.T_world_support @ self.world.geometry.T_support_cam

    def _record(self, snap: ExposureSnapshot) -> RenderRecord:
        w = self.world
        T_world_cam = self._T_world_cam(snap)
        T_world_target = snap.T_world_target[len(snap.times) // 2]
        T_target_model = np.asarray(getattr(w.target_nominal, "T_target_model", np.eye(4)))
        return RenderRecord(
            frame_counter=snap.counter, exposure_mid_s=snap.t_mid,
            stage_angle_rad=snap.stage_angle_rad,
            T_cam_model=g.invert(T_world_cam) @ T_world_target @ T_target_model,
            T_world_support=snap.T_world_support.copy(), T_world_target=T_world_target.copy(),
        )

    def T_cam_built(self, snap: ExposureSnapshot, i: int | None = None) -> Array:
        """Pose of the as-built model in the camera frame at sample ``i`` (default: mid)."""
        i = len(snap.times) // 2 if i is None else i
        T_cw = g.invert(self._T_world_cam(snap))
        return T_cw @ snap.T_world_target[i] @ self.target.T_target_model

    # ---------------------------------------------------------------- background
    def _lab_clutter(self) -> NDArray[np.float32]:
        """The static clutter of the lab, drawn in the undistorted image, (H, W, 3) DN."""
        if self._clutter is not None:
            return self._clutter
        W, H = self.camera.size
        r = np.random.default_rng(self._seed + 17)
        s = H / 1080.0  # sizes below are for 1080p
        # dark wall: vertical gradient and low-frequency blotches
        yy = np.linspace(0, 1, H, dtype=np.float32)[:, None, None]
        img = (np.array([24, 26, 30], np.float32) * (1.15 - 0.5 * yy)) * np.ones((1, W, 1), np.float32)
        low = cv2.resize(r.normal(0, 1, (9, 16, 1)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
        img += 7.0 * low[:, :, None] if low.ndim == 2 else 7.0 * low
        if not self.settings.clutter:
            self._clutter = np.ascontiguousarray(img)
            return self._clutter

        def col(lo, hi, tint=0.05):
            base = r.uniform(lo, hi)
            return tuple(float(base * (1 + r.uniform(-tint, tint))) for _ in range(3))

        # cabinets and racks, some with rack units and status LEDs
        for _ in range(int(r.integers(9, 14))):
            w_, h_ = int(r.uniform(80, 420) * s), int(r.uniform(120, 700) * s)
            x0, y0 = int(r.uniform(-50, W - 50)), int(r.uniform(-0.1, 0.75) * H)
            c = col(8, 55)
            cv2.rectangle(img, (x0, y0), (x0 + w_, y0 + h_), c, -1)
            cv2.rectangle(img, (x0, y0), (x0 + w_, y0 + h_), tuple(v * 1.8 for v in c), max(1, int(2 * s)))
            if r.random() < 0.6:
                step = int(r.uniform(18, 45) * s)
                for yk in range(y0 + step, y0 + h_, step):
                    cv2.line(img, (x0 + 3, yk), (x0 + w_ - 3, yk), tuple(v * 0.55 for v in c), 1)
                    if r.random() < 0.5:
                        led = (40, 230, 60) if r.random() < 0.7 else (40, 60, 240)
                        cv2.circle(img, (x0 + int(r.uniform(8, max(9, w_ - 8))), yk + step // 2), max(1, int(2 * s)), led, -1)
        # structures right behind the target's place (the image centre), so that its
        # outline crosses background edges of similar brightness
        x0 = int((0.5 - r.uniform(0.02, 0.12)) * W)
        y0 = int(r.uniform(0.2, 0.3) * H)
        c = col(35, 60)
        cv2.rectangle(img, (x0, y0), (x0 + int(r.uniform(150, 260) * s), y0 + int(r.uniform(200, 320) * s)), c, -1)
        cv2.rectangle(img, (x0, y0), (x0 + int(r.uniform(150, 260) * s), y0 + int(r.uniform(200, 320) * s)),
                      tuple(v * 2.2 for v in c), max(1, int(3 * s)))
        px = int((0.5 + r.choice([-1, 1]) * r.uniform(0.03, 0.09)) * W)
        pw = int(r.uniform(18, 30) * s)
        for i in range(pw):  # a vertical pipe, shaded like a cylinder
            shade = 0.55 + 0.45 * math.sin(math.pi * (i + 0.5) / pw)
            cv2.line(img, (px + i, int(0.08 * H)), (px + i, int(0.78 * H)), (95 * shade, 97 * shade, 100 * shade), 1)
        ty = int(r.uniform(0.36, 0.48) * H)
        cv2.rectangle(img, (int(0.28 * W), ty), (int(0.76 * W), ty + int(r.uniform(6, 11) * s)), col(75, 115), -1)
        # shelves with boxes
        for _ in range(int(r.integers(2, 4))):
            y = int(r.uniform(0.08, 0.6) * H)
            x0, x1 = int(r.uniform(0, 0.5) * W), int(r.uniform(0.5, 1.0) * W)
            cv2.rectangle(img, (x0, y), (x1, y + int(8 * s)), col(70, 120), -1)
            x = x0
            while x < x1 - 40 * s:
                bw, bh = int(r.uniform(30, 140) * s), int(r.uniform(25, 120) * s)
                cv2.rectangle(img, (x, y - bh), (x + bw, y), col(20, 110, 0.15), -1)
                x += bw + int(r.uniform(5, 60) * s)
        # papers and labels: small bright rectangles with sharp edges
        for _ in range(int(r.integers(6, 12))):
            x0, y0 = int(r.uniform(0, W)), int(r.uniform(0, H * 0.8))
            cv2.rectangle(img, (x0, y0), (x0 + int(r.uniform(15, 90) * s), y0 + int(r.uniform(10, 70) * s)), col(120, 210), -1)
        # light fixtures and their reflections: long bright bars
        for _ in range(int(r.integers(1, 3))):
            y = int(r.uniform(0.02, 0.25) * H)
            x0 = int(r.uniform(0, 0.6) * W)
            cv2.rectangle(img, (x0, y), (x0 + int(r.uniform(250, 700) * s), y + int(r.uniform(6, 16) * s)), col(200, 250, 0.02), -1)
        # motion-capture cameras on the walls: dark bodies with a ring of red LEDs
        for _ in range(int(r.integers(3, 6))):
            cx, cy = int(r.uniform(0.05, 0.95) * W), int(r.uniform(0.05, 0.45) * H)
            rad = int(r.uniform(10, 20) * s)
            cv2.rectangle(img, (cx - 2 * rad, cy - 2 * rad), (cx + 2 * rad, cy + 2 * rad), col(12, 22), -1)
            for k in range(10):
                a = 2 * math.pi * k / 10
                cv2.circle(img, (int(cx + rad * math.cos(a)), int(cy + rad * math.sin(a))), max(1, int(2 * s)), (60, 60, 250), -1)
        # cables hanging between things: sagging curves, mostly dark, a few coloured
        for _ in range(int(r.integers(5, 9))):
            a = np.array([r.uniform(0, W), r.uniform(0.0, 0.7) * H])
            b = np.array([r.uniform(0, W), r.uniform(0.0, 0.7) * H])
            sag = r.uniform(0.05, 0.35) * H
            tt = np.linspace(0, 1, 80)[:, None]
            curve = a + (b - a) * tt + np.array([0.0, 1.0]) * sag * 4 * tt * (1 - tt)
            c = col(4, 14) if r.random() < 0.6 else (
                (30, 80, 170) if r.random() < 0.5 else (150, 90, 40))  # orange or blue (BGR)
            cv2.polylines(img, [curve.astype(np.int32)], False, c, max(1, int(r.uniform(2, 6) * s)), cv2.LINE_AA)
        # surfaces are not flat: a fine static texture (dust, paint, fabric)
        tex = cv2.GaussianBlur(r.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 1.5 * s)
        img *= (1.0 + 0.25 * tex)[:, :, None]
        img = cv2.GaussianBlur(img, (0, 0), 1.0 * s)  # the wall is out of focus
        self._clutter = np.ascontiguousarray(img)
        return self._clutter

    def _project_world(self, T_cam_world: Array, pts_w: NDArray) -> NDArray:
        cam = self.camera.without_distortion()
        return cam.project(g.transform_points(T_cam_world, pts_w).reshape(-1, 3), distort=False)

    def _draw_rig(self, img: NDArray[np.float32], T_world_cam: Array) -> None:
        """The table, the rotary stage and the rod that holds the target (undistorted image)."""
        G = self.world.geometry
        T_cw = g.invert(T_world_cam)
        stage = G.T_world_stage
        origin = stage[:3, 3]
        up = stage[:3, 2]
        cam_pos = T_world_cam[:3, 3]
        # a horizontal direction across the view, to give cylinders their width
        side = np.cross(up, cam_pos - origin)
        side = side / max(np.linalg.norm(side), 1e-9)
        toward = np.cross(side, up)

        def poly(pts_w, colour):
            uv = self._project_world(T_cw, np.asarray(pts_w))
            if np.all(np.isfinite(uv)):
                cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), colour, cv2.LINE_AA, 4)

        # table top 6 cm below the platter, 1.2 x 0.8 m, and its front face
        top = origin - 0.06 * up
        tw, td = 0.6, 0.4
        corners = [top + a * tw * side + b * td * toward for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        poly(corners, (34, 38, 44))
        # an optical breadboard: M6 holes on a 25 mm grid, seen at a grazing angle
        gs, gt = np.meshgrid(np.arange(-tw + 0.0125, tw, 0.025), np.arange(-td + 0.0125, td, 0.025))
        holes = top + gs.reshape(-1, 1) * side + gt.reshape(-1, 1) * toward
        P = g.transform_points(T_cw, holes).reshape(-1, 3)
        uv = self._project_world(T_cw, holes)
        cam_up = T_cw[:3, :3] @ up
        for (hu, hv), Pc in zip(uv, P, strict=True):
            if not (np.isfinite(hu) and Pc[2] > 0.1):
                continue
            rad = self.camera.fx * 0.003 / Pc[2]
            flat = abs(float(cam_up @ (Pc / np.linalg.norm(Pc))))
            cv2.ellipse(img, (int(hu * 16), int(hv * 16)), (int(rad * 16), max(1, int(rad * flat * 16))),
                        0, 0, 360, (14, 15, 17), -1, cv2.LINE_AA, 4)
        front = [top + a * tw * side + td * toward for a in (-1, 1)]
        poly([front[0], front[1], front[1] - 0.04 * up, front[0] - 0.04 * up], (55, 60, 66))
        poly([front[0] - 0.04 * up, front[1] - 0.04 * up, front[1] - 0.9 * up, front[0] - 0.9 * up], (20, 22, 25))
        # the stage body: a 15 cm cylinder 6 cm tall, its platter and a highlight
        rad = 0.075
        ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        ring = lambda z, rr: [origin + z * up + rr * (math.cos(a) * side + math.sin(a) * toward) for a in ang]  # noqa: E731
        body = ring(-0.06, rad) + ring(0.0, rad)
        uv = self._project_world(T_cw, np.asarray(body))
        if np.all(np.isfinite(uv)):
            hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
            cv2.fillConvexPoly(img, hull, (38, 38, 42), cv2.LINE_AA, 4)
        poly(ring(0.0, rad * 0.85), (62, 64, 68))
        poly([origin - 0.02 * up + 0.9 * rad * side + rad * toward, origin - 0.02 * up + rad * side + rad * toward,
              origin - 0.05 * up + rad * side + rad * toward, origin - 0.05 * up + 0.9 * rad * side + rad * toward],
             (95, 95, 100))
        # the rod from the platter to the target's centre (shaded like a cylinder)
        target_c = (G.T_world_stage @ G.T_platter_target)[:3, 3]
        rr = 0.009
        for k, shade in enumerate((0.6, 0.9, 1.2, 0.9, 0.6)):
            a0, a1 = -rr + 2 * rr * k / 5, -rr + 2 * rr * (k + 1) / 5
            poly([origin + a0 * side, origin + a1 * side, target_c + a1 * side, target_c + a0 * side],
                 tuple(v * shade for v in (46, 48, 52)))

    def background(self, T_world_cam: Array, scene: str = "target") -> NDArray[np.float32]:
        """The frame's background without the target, distorted and vignetted, (H, W, 3) DN."""
        key = (np.round(T_world_cam, 9).tobytes(), scene)
        with self._lock:
            hit = self._bg_cache.get(key)
            if hit is not None:
                self._bg_cache.move_to_end(key)
                return hit
            img = self._lab_clutter().copy()
            self._draw_rig(img, T_world_cam)
            cam = self.camera
            if cam.has_distortion:
                mx = (self._X * cam.fx + cam.cx).astype(np.float32)
                my = (self._Y * cam.fy + cam.cy).astype(np.float32)
                img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            if scene == "calibration":
                img *= 0.3  # short exposure: only the retro-reflectors are bright
            img *= self._vignette * self.settings.gain
            img = np.ascontiguousarray(img, dtype=np.float32)
            self._bg_cache[key] = img
            while len(self._bg_cache) > 3:
                self._bg_cache.popitem(last=False)
            return img

    # ---------------------------------------------------------------- lights
    def _lamps_cam(self, T_world_cam: Array) -> tuple[Array, Array]:
        """Key lamp and fill light positions in the camera frame (metres)."""
        # the lamp stands beside and above the camera, slightly behind it; the fill light
        # is a dim bounce from the other side
        key = np.array([0.45, -0.35, -0.10])
        fill = np.array([-0.9, 0.1, 0.2])
        return key, fill

    def _shadow_map(self, T_cam_built: Array, lamp_cam: Array, size: int = 256):
        """Depth of the target seen from the lamp: (camera model, T_lamp_cam, depth map)."""
        centre = T_cam_built[:3, 3]
        T_lamp_cam = g.look_at(lamp_cam, centre, up_w=(0.0, -1.0, 0.0))
        dist = float(np.linalg.norm(centre - lamp_cam))
        rad = self.target.bounding_radius * 1.1
        f = 0.5 * size * dist / rad
        cam = CameraModel(f, f, (size - 1) / 2, (size - 1) / 2, size, size)
        res = render(self.target.vertices, self._faces, T_lamp_cam @ T_cam_built, cam,
                     outputs=("depth",), distort=False, cull_backfaces=True)
        return cam, T_lamp_cam, res.depth

    # ---------------------------------------------------------------- target layer
    def _roi(self, snap: ExposureSnapshot, pad: int) -> tuple[int, int, int, int] | None:
        cam = self.camera
        pts = []
        for i in range(len(snap.times)):
            T = self.T_cam_built(snap, i)
            pts.append(g.transform_points(T, self.target.vertices).reshape(-1, 3))
        P = np.concatenate(pts)
        P = P[P[:, 2] > 1e-3]
        if len(P) == 0:
            return None
        uv = cam.project(P)
        uv = uv[np.isfinite(uv).all(axis=1)]
        if len(uv) == 0:
            return None
        W, H = cam.size
        u0 = int(max(0, math.floor(uv[:, 0].min()) - pad))
        v0 = int(max(0, math.floor(uv[:, 1].min()) - pad))
        u1 = int(min(W, math.ceil(uv[:, 0].max()) + pad + 1))
        v1 = int(min(H, math.ceil(uv[:, 1].max()) + pad + 1))
        if u1 <= u0 or v1 <= v0:
            return None
        return u0, v0, u1 - u0, v1 - v0

    def _shade(self, res, T_cam_built: Array, roi, lamp: Array, fill: Array,
               dim: float) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Premultiplied colour (h, w, 3) DN and alpha (h, w) of the mesh over ``roi``."""
        u0, v0, w, h = roi
        mask = res.mask
        colour = np.zeros((h, w, 3), np.float32)
        alpha = mask.astype(np.float32)
        if not mask.any():
            return colour, alpha
        rr, cc = np.nonzero(mask)
        X = self._X[v0:v0 + h, u0:u0 + w][rr, cc]
        Y = self._Y[v0:v0 + h, u0:u0 + w][rr, cc]
        z = res.depth[rr, cc].astype(float)
        P = np.column_stack([X * z, Y * z, z])
        n = res.normal[rr, cc].astype(float)
        fid = res.face_id[rr, cc]
        mat = self._mat_table[self._face_mat[fid]]
        albedo = mat[:, :3].copy()
        ks, shin = mat[:, 3], mat[:, 4]
        # solar cells: a grid of cells with silver gaps inside a PCB border
        part = self._face_part[fid]
        if self._panel_frames:
            T_mc = g.invert(T_cam_built)
            Pm = P @ T_mc[:3, :3].T + T_mc[:3, 3]
            nm = n @ T_mc[:3, :3].T
            for pid, (c, size) in self._panel_frames.items():
                sel = part == pid
                if not sel.any():
                    continue
                axis = int(np.argmin(size))
                ab = [a for a in range(3) if a != axis]
                loc = Pm[sel][:, ab] - c[ab]
                sz = size[ab]
                facing = np.abs(nm[sel][:, axis]) > 0.7
                alb = albedo[sel]
                border = _mm(1.5)
                inner = sz - 2 * border
                ncell = np.maximum(1, np.round(inner / np.array([_mm(41.0), _mm(72.0)]) if sz[0] < sz[1] else inner / np.array([_mm(72.0), _mm(41.0)]))).astype(int)
                q = (loc + sz / 2 - border) / inner * ncell  # cell coordinates
                frac = q - np.floor(q)
                gap = _mm(2.0) / (inner / ncell)
                in_gap = ((frac < gap / 2) | (frac > 1 - gap / 2)).any(axis=1)
                in_border = ((loc < -sz / 2 + border) | (loc > sz / 2 - border)).any(axis=1)
                cell_id = (np.floor(q[:, 0]) * 7 + np.floor(q[:, 1]) * 3 + pid).astype(int)
                tint = 1.0 + 0.06 * np.sin(cell_id * 2.3)[:, None]
                new = alb * tint
                new[in_gap] = _CELL_GAP
                new[in_border] = _PCB
                alb = np.where(facing[:, None], new, alb)
                albedo[sel] = alb
                ks_sel = ks[sel].copy()
                ks_sel[in_gap | in_border] = 0.15
                ks[sel] = ks_sel
        view = _normalize(-P)
        n = np.where((np.einsum("ij,ij->i", n, view) < 0)[:, None], -n, n)  # thin parts: both sides
        to_l = lamp - P
        dist2 = np.einsum("ij,ij->i", to_l, to_l)
        lvec = to_l / np.sqrt(dist2)[:, None]
        ndl = np.clip(np.einsum("ij,ij->i", n, lvec), 0, None)
        hvec = _normalize(lvec + view)
        spec = np.clip(np.einsum("ij,ij->i", n, hvec), 0, None) ** shin * ks
        # shadows: points the lamp cannot see
        lit = np.ones(len(P))
        if dim >= 1.0:
            scam, T_lc, sdepth = self._shadow_map(T_cam_built, lamp)
            Pl = P @ T_lc[:3, :3].T + T_lc[:3, 3]
            uvl = scam.project(Pl, distort=False)
            ui = np.clip(np.rint(uvl[:, 0]), 0, scam.width - 1).astype(int)
            vi = np.clip(np.rint(uvl[:, 1]), 0, scam.height - 1).astype(int)
            occl = Pl[:, 2] > sdepth[vi, ui] + 0.004 + 0.004 * (1 - ndl)
            lit = np.where(occl, 0.0, 1.0)
        fl = _normalize(fill - P)
        ndf = np.clip(np.einsum("ij,ij->i", n, fl), 0, None)
        ref_d2 = float(np.sum((T_cam_built[:3, 3] - lamp) ** 2))
        falloff = ref_d2 / dist2  # inverse square, 1 at the target's centre
        light = _AMBIENT + falloff * ndl * lit + _FILL * ndf
        rgb = albedo * light[:, None] + (spec * lit * falloff * 0.9)[:, None]
        colour[rr, cc] = (255.0 * self.settings.gain * dim * rgb).astype(np.float32)
        return colour, alpha

    def _markers(self, centres_cam: NDArray, names: list[str], radius: float, limit_box,
                 depth_mesh: NDArray | None, depth_roi, ss: int) -> list[MarkerView]:
        """Exact disc coverage of marker spheres (supersampled ray-sphere tests, with occlusion).

        A sub-sample is covered by a sphere when its ray hits it, nothing of the mesh is
        in front (``depth_mesh`` over ``depth_roi``, per pixel) and no nearer sphere covers
        it. Returns the spheres in front of the camera whose disc meets ``limit_box``.
        """
        cam = self.camera
        W, H = cam.size
        lu0, lv0, lu1, lv1 = limit_box
        offs = (np.arange(ss) + 0.5) / ss - 0.5
        views: list[MarkerView] = []
        samples: list[tuple[NDArray, NDArray, NDArray, NDArray]] = []
        order = np.argsort(-centres_cam[:, 2])  # far to near
        for i in order:
            C = centres_cam[i]
            if C[2] <= radius:
                continue
            uvc = cam.project(C[None])[0]
            if not np.all(np.isfinite(uvc)):
                continue
            rho = cam.fx * radius / math.sqrt(max(C @ C - radius * radius, 1e-12)) * 1.05 + 3
            u0 = max(lu0, int(math.floor(uvc[0] - rho)))
            v0 = max(lv0, int(math.floor(uvc[1] - rho)))
            u1 = min(lu1, int(math.ceil(uvc[0] + rho)) + 1)
            v1 = min(lv1, int(math.ceil(uvc[1] + rho)) + 1)
            if u1 <= u0 or v1 <= v0:
                continue
            vv, uu = np.mgrid[v0:v1, u0:u1]
            su = (uu[:, :, None, None] + offs[None, None, None, :]).astype(float)
            sv = (vv[:, :, None, None] + offs[None, None, :, None]).astype(float)
            su, sv = np.broadcast_arrays(su, sv)
            x, y = _rays_at(self._X, self._Y, su, sv)
            hit, z = _sphere_hit(x, y, C, radius)
            total = hit.sum() / ss ** 2
            vis = hit.copy()
            if depth_mesh is not None:
                du0, dv0, dw, dh = depth_roi
                r_ = np.clip(vv - dv0, 0, dh - 1)
                c_ = np.clip(uu - du0, 0, dw - 1)
                inside = (vv >= dv0) & (vv < dv0 + dh) & (uu >= du0) & (uu < du0 + dw)
                dm = np.where(inside, depth_mesh[r_, c_], np.inf)[:, :, None, None]
                vis &= z < dm
            samples.append((x, y, z, vis))
            views.append(MarkerView(names[i], C.copy(), uvc, (u0, v0, u1, v1),
                                    np.zeros((v1 - v0, u1 - u0), np.float32), float(total), 0.0))
        # nearer spheres (later in the list) hide farther ones
        for a in range(len(views)):
            xa, ya, za, visa = samples[a]
            ba = views[a].box
            for b in range(a + 1, len(views)):
                bb = views[b].box
                if bb[0] >= ba[2] or bb[2] <= ba[0] or bb[1] >= ba[3] or bb[3] <= ba[1]:
                    continue
                hit_b, zb = _sphere_hit(xa, ya, views[b].centre_cam, radius)
                visa &= ~(hit_b & (zb < za))
        for view, (_, _, _, vis) in zip(views, samples, strict=True):
            view.coverage = vis.mean(axis=(2, 3)).astype(np.float32)
            view.area_px = float(vis.sum() / ss ** 2)
        return views

    def _target_layer(self, snap: ExposureSnapshot, dim: float, draw_markers: bool = True):
        """The target (mesh + marker spheres) over its ROI: colour, alpha, crisp mask, views.

        With ``draw_markers`` False the marker spheres are located (views) but not drawn
        (the calibration scene draws them as bright discs itself).
        """
        cam = self.camera
        s = self.settings
        pad = 6 + int(3 * s.psf_sigma_px)
        roi = self._roi(snap, pad)
        if roi is None:
            return None
        u0, v0, w, h = roi
        T = self.T_cam_built(snap)
        res = render(self.target.vertices, self._faces, T, cam,
                     outputs=("depth", "face_id", "normal"), roi=roi, cull_backfaces=True)
        T_world_cam = self._T_world_cam(snap)
        lamp, fill = self._lamps_cam(T_world_cam)
        colour, alpha = self._shade(res, T, roi, lamp, fill, dim)
        # the target's marker spheres: retro-reflective, bright towards the lamp
        C = g.transform_points(T, self.target.markers_model).reshape(-1, 3)
        views = self._markers(C, list(self.target.marker_names), self._marker_radius,
                              (u0, v0, u0 + w, v0 + h), res.depth, roi, ss=4)
        for mv in views if draw_markers else []:
            a0, b0, a1, b1 = mv.box
            sl = (slice(b0 - v0, b1 - v0), slice(a0 - u0, a1 - u0))
            cov = mv.coverage
            Cn = mv.centre_cam
            n_c = _normalize(-Cn)
            l_c = _normalize(lamp - Cn)
            bright = _MARKER_ALBEDO * (_AMBIENT + 0.9 * max(0.0, float(n_c @ l_c)) + 0.6)
            val = 255.0 * s.gain * dim * bright
            colour[sl] = colour[sl] * (1 - cov[:, :, None]) + (val * cov)[:, :, None]
            alpha[sl] = np.maximum(alpha[sl] * (1 - cov), 0) + cov
        # motion blur: warp the layer along the rigid motion's optical flow
        if s.motion_blur and len(snap.times) > 1:
            colour, alpha = self._motion_blur(snap, roi, res, colour, alpha)
        return roi, colour, alpha, res, views

    def _motion_blur(self, snap, roi, res, colour, alpha):
        cam = self.camera
        T_s, T_e = self.T_cam_built(snap, 0), self.T_cam_built(snap, len(snap.times) - 1)
        T_m = self.T_cam_built(snap)
        V = self.target.vertices
        uv_s = cam.project(g.transform_points(T_s, V).reshape(-1, 3))
        uv_e = cam.project(g.transform_points(T_e, V).reshape(-1, 3))
        disp = float(np.nanmax(np.linalg.norm(uv_e - uv_s, axis=1), initial=0.0))
        if not np.isfinite(disp) or disp < 0.3:
            return colour, alpha
        u0, v0, w, h = roi
        depth = res.depth.astype(float)
        finite = np.isfinite(depth)
        zfill = float(np.median(depth[finite])) if finite.any() else float(T_m[2, 3])
        z = np.where(finite, depth, zfill)
        X = self._X[v0:v0 + h, u0:u0 + w]
        Y = self._Y[v0:v0 + h, u0:u0 + w]
        P = (X * z, Y * z, z)
        inv_m = g.invert(T_m)
        a = cam.project(_transform_columns(T_s @ inv_m, P)).reshape(h, w, 2)
        b = cam.project(_transform_columns(T_e @ inv_m, P)).reshape(h, w, 2)
        flow = np.nan_to_num(b - a).astype(np.float32)
        k = int(np.clip(math.ceil(disp / 0.5) + 1, 2, 7))
        gu, gv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        layer = np.dstack([colour, alpha])
        acc = np.zeros_like(layer)
        for sfrac in np.linspace(-0.5, 0.5, k):
            mx = gu - np.float32(sfrac) * flow[:, :, 0]
            my = gv - np.float32(sfrac) * flow[:, :, 1]
            acc += cv2.remap(layer, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        acc /= k
        return np.ascontiguousarray(acc[:, :, :3]), np.ascontiguousarray(acc[:, :, 3])

    # ---------------------------------------------------------------- noise
    _NOISE_PAD = 48

    def _noise_field(self, seed: int) -> NDArray[np.float32]:
        """A standard-normal (H, W, 3) field for frame ``seed``: a window of a session bank.

        Drawing 6 M normals per frame would cost more than the rest of the frame, so a
        session draws one padded field once and each frame takes it at a seeded offset
        and sign (4608 distinct fields, independent pixel to pixel).
        """
        W, H = self.camera.size
        p = self._NOISE_PAD
        if self._noise_bank is None:
            bank_rng = np.random.default_rng(self._seed + 29)
            self._noise_bank = bank_rng.standard_normal((H + p, W + p, 3), dtype=np.float32)
        r = np.random.default_rng([self._seed & 0x7FFFFFFF, int(seed) & 0x7FFFFFFF])
        dy, dx = (int(v) for v in r.integers(0, p, 2))
        field = self._noise_bank[dy:dy + H, dx:dx + W]
        return field if r.random() < 0.5 else -field

    def _add_noise(self, img: NDArray[np.float32], seed: int) -> NDArray[np.uint8]:
        """Shot noise (variance ``shot_noise_gain`` x signal) plus read noise, then 8 bits."""
        s = self.settings
        if s.pixel_noise_dn <= 0 and s.shot_noise_gain <= 0:
            return _to_uint8(img.copy())
        noise = self._noise_field(seed)
        sigma = cv2.sqrt(np.maximum(img, 0) * np.float32(s.shot_noise_gain)
                         + np.float32(s.pixel_noise_dn ** 2))
        out = cv2.add(img, cv2.multiply(noise, sigma))
        return _to_uint8(out)

    # ---------------------------------------------------------------- frames
    def render_eye(self, snap: ExposureSnapshot, noise: bool = True,
                   record: bool = True) -> RenderedEye:
        """The left eye's image of one exposure (see :class:`RenderedEye`)."""
        with self._lock:
            return self._render_eye(snap, noise, record)

    def _render_eye(self, snap: ExposureSnapshot, noise: bool, record: bool) -> RenderedEye:
        s = self.settings
        cam = self.camera
        W, H = cam.size
        T_world_cam = self._T_world_cam(snap)
        bg = self.background(T_world_cam, snap.scene)
        out = bg.copy()
        mask = np.zeros((H, W), bool)
        calib = snap.scene == "calibration"
        layer = self._target_layer(snap, dim=0.3 if calib else 1.0, draw_markers=not calib)
        roi = None
        target_views: list[MarkerView] = []
        if layer is not None:
            roi, colour, alpha, res, target_views = layer
            u0, v0, w, h = roi
            mask[v0:v0 + h, u0:u0 + w] = res.mask
            if s.psf_sigma_px > 0:
                colour = cv2.GaussianBlur(colour, (0, 0), s.psf_sigma_px)
                alpha = cv2.GaussianBlur(alpha, (0, 0), s.psf_sigma_px)
            vig = self._vignette[v0:v0 + h, u0:u0 + w]
            sl = (slice(v0, v0 + h), slice(u0, u0 + w))
            out[sl] = out[sl] * (1 - alpha[:, :, None]) + colour * vig
        views: list[MarkerView] = []
        full_scale = None
        if calib:
            bg = out.copy()  # the markers' background: everything else, the dim target too
            views, full_scale = self._draw_calibration_markers(snap, out, mask, roi, layer, target_views)
        img = self._add_noise(out, snap.counter) if noise else _to_uint8(out.copy())
        rec = self._record(snap)
        if record:
            self.world.record_render(rec)
        Z = float(self.T_cam_built(snap)[2, 3])
        disparity = int(round(cam.fx * s.baseline_m / Z)) if Z > 0 else 0
        return RenderedEye(img, bg, mask, roi, views or target_views, full_scale, disparity, rec)

    def _draw_calibration_markers(self, snap, out, mask, roi, layer, target_views):
        """Bright retro-reflective discs: the marker field and the target's markers."""
        s = self.settings
        W, H = self.camera.size
        T_cw = g.invert(self._T_world_cam(snap))
        field_w = self.world.geometry.marker_field_world
        C_field = g.transform_points(T_cw, field_w).reshape(-1, 3)
        C_target = np.array([mv.centre_cam for mv in target_views]).reshape(-1, 3)
        names = [f"field_{i}" for i in range(len(C_field))]
        depth_mesh, depth_roi = None, None
        if layer is not None:
            depth_mesh, depth_roi = layer[3].depth, roi
        R_field = float(self.world.geometry.marker_radius_m)
        views = self._markers(C_field, names, R_field, (0, 0, W, H), depth_mesh, depth_roi, ss=8)
        # the target's markers (radius of the target's) compete with the field's for pixels
        tv = self._markers(C_target, [mv.name for mv in target_views], self._marker_radius,
                           (0, 0, W, H), depth_mesh, depth_roi, ss=8) if len(C_target) else []
        allv = views + tv
        radii = [R_field] * len(views) + [self._marker_radius] * len(tv)
        self._occlude_between(allv, radii)
        bright = np.float32(235.0 * s.gain)
        cov_total = np.zeros((H, W), np.float32)
        for mv in allv:
            u0, v0, u1, v1 = mv.box
            cov_total[v0:v1, u0:u1] += mv.coverage
        np.clip(cov_total, 0, 1, out=cov_total)
        if s.psf_sigma_px > 0:
            cov_total = cv2.GaussianBlur(cov_total, (0, 0), s.psf_sigma_px)
        full = (bright * self._vignette[:, :, 0]).astype(np.float32)
        c3 = cov_total[:, :, None]
        out *= 1 - c3
        out += full[:, :, None] * c3
        return allv, full

    def _occlude_between(self, views: list[MarkerView], radii: list[float]) -> None:
        """Remove coverage hidden by a nearer sphere of another group (pixel-level test)."""
        for a, va in enumerate(views):
            for b, vb in enumerate(views):
                if a == b or vb.centre_cam[2] >= va.centre_cam[2]:
                    continue
                ba, bb = va.box, vb.box
                if bb[0] >= ba[2] or bb[2] <= ba[0] or bb[1] >= ba[3] or bb[3] <= ba[1]:
                    continue
                if va.name.startswith("field_") == vb.name.startswith("field_"):
                    continue  # within one group this was done per sub-sample
                vv, uu = np.mgrid[ba[1]:ba[3], ba[0]:ba[2]]
                x, y = _rays_at(self._X, self._Y, uu.astype(float), vv.astype(float))
                hit, _ = _sphere_hit(x, y, vb.centre_cam, radii[b])
                va.coverage = va.coverage * (~hit)
                va.area_px = float(va.coverage.sum())

    def render_side_by_side(self, snap: ExposureSnapshot, noise: bool = True) -> NDArray[np.uint8]:
        """The (H, 2W, 3) side-by-side frame a ZED delivers (right eye: shifted left eye)."""
        eye = self.render_eye(snap, noise=noise)
        return side_by_side(eye.image, eye.disparity_px)

    def render_at(self, t_mid: float, scene: str = "target", counter: int = 0,
                  noise: bool = True) -> RenderedEye:
        """Convenience: snapshot at ``t_mid`` and render the left eye."""
        return self.render_eye(self.snapshot(t_mid, counter, scene), noise=noise)


def side_by_side(left: NDArray[np.uint8], disparity_px: int) -> NDArray[np.uint8]:
    """A ZED side-by-side frame from one eye: the right eye sees the scene shifted left."""
    H, W = left.shape[:2]
    d = int(np.clip(disparity_px, 0, W - 1))
    out = np.empty((H, 2 * W, 3), np.uint8)
    out[:, :W] = left
    out[:, W:2 * W - d] = left[:, d:]
    if d:
        out[:, 2 * W - d:] = left[:, -1:]
    return out


# =========================================================================== capture source


class LazySimFrame:
    """A side-by-side frame that renders on first ``numpy.asarray`` (not cached: pure)."""

    __array_priority__ = 10

    def __init__(self, source: SimulatedZedSource, snap: ExposureSnapshot, garbage: bool = False) -> None:
        self._source = source
        self.snapshot = snap
        W, H = source.renderer.camera.size
        self.shape = (H, W if garbage else 2 * W, 3)
        self.dtype = np.dtype(np.uint8)
        self._garbage = garbage

    def __array__(self, dtype=None, copy=None):
        if self._garbage:
            a = np.zeros(self.shape, np.uint8)
        else:
            a = self._source.renderer.render_side_by_side(self.snapshot, noise=self._source.noise)
        return a if dtype is None else a.astype(dtype)


class SimulatedZedSource:
    """A simulated ZED behind the ``cv2.VideoCapture`` interface (see the module docstring).

    Frame ``k`` (k = 1, 2, ...) is exposed from ``t0 + k / fps - exposure / 2`` to
    ``t0 + k / fps + exposure / 2`` on the world clock; its buffer timestamp
    (``CAP_PROP_POS_MSEC``) is the end of the exposure and it reaches the reader
    ``transfer_s`` later. ``read()`` blocks until then (at most ``read_timeout_real_s``
    real seconds: then it fails, as a V4L2 ``select`` timeout does).

    Faults on demand: :meth:`drop_next`, :attr:`drop_probability`, :meth:`stall`,
    :meth:`garbage_next` (a frame of the wrong size).
    """

    def __init__(self, world: SimWorld, settings: SimCameraSettings | None = None,
                 renderer: SimRenderer | None = None, scene: str = "target",
                 read_timeout_real_s: float = 0.5, noise: bool = True) -> None:
        self.world = world
        self.settings = settings or SimCameraSettings()
        self.renderer = renderer or SimRenderer(world, self.settings)
        self.clock = world.clock
        mode = ZED_MODES[self.settings.mode]
        self._props: dict[int, float] = {
            cv2.CAP_PROP_FRAME_WIDTH: float(2 * mode.width),
            cv2.CAP_PROP_FRAME_HEIGHT: float(mode.height),
            cv2.CAP_PROP_FPS: float(self.settings.fps),
            cv2.CAP_PROP_FOURCC: float(cv2.VideoWriter_fourcc(*"YUYV")),
        }
        self.period_s = 1.0 / self.settings.fps
        self.exposure_s = self.settings.exposure
        self.t0 = float(self.clock.now())
        self.read_timeout_real_s = float(read_timeout_real_s)
        self.noise = noise
        self.scene = scene
        self.drop_probability = 0.0
        self._rng = np.random.default_rng(world.seed + 101)
        self._next = max(1, int(math.floor((self.clock.now() - self.t0) / self.period_s)) + 1)
        self._drops_pending = 0
        self._garbage_pending = 0
        self._stalled = False
        self._released = False
        self._stamp_ms = 0.0
        self._counter = 0.0
        self._lock = threading.Lock()
        self.dropped_slots: list[int] = []

    # ---------------------------------------------------------------- faults
    def drop_next(self, n: int = 1) -> None:
        """Drop the next ``n`` frames (the camera exposes them, the host never gets them)."""
        with self._lock:
            self._drops_pending += int(n)

    def stall(self, on: bool = True) -> None:
        """Stop (or resume) delivering frames."""
        self._stalled = bool(on)

    def garbage_next(self, n: int = 1) -> None:
        """Deliver the next ``n`` frames at the wrong size."""
        with self._lock:
            self._garbage_pending += int(n)

    def set_scene(self, scene: str) -> None:
        """Show the target (``'target'``) or the calibration markers (``'calibration'``)."""
        if scene not in SCENES:
            raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
        self.scene = scene

    # ---------------------------------------------------------------- timeline
    def slot_mid(self, k: int) -> float:
        """Mid-exposure world time of frame ``k``."""
        return self.t0 + k * self.period_s

    def next_slot_after(self, t: float) -> int:
        """The first frame whose mid-exposure is at or after world time ``t``."""
        return max(1, int(math.ceil((t - self.t0) / self.period_s - 1e-9)))

    def _wait_until(self, t: float) -> bool:
        clock = self.clock
        real = getattr(clock, "real_seconds", lambda dt: dt)
        start = time.monotonic()
        while not self._released:
            now = clock.now()
            if now >= t:
                return True
            if time.monotonic() - start > self.read_timeout_real_s:
                return False
            dt = real(t - now)
            time.sleep(min(max(dt, 0.0), 0.05) if dt > 0 else 0.001)
        return False

    # ---------------------------------------------------------------- VideoCapture subset
    def isOpened(self) -> bool:  # noqa: N802 - the cv2.VideoCapture name
        return not self._released

    def read(self) -> tuple[bool, Any]:
        if self._released:
            return False, None
        if self._stalled:
            self._wait_until(math.inf)
            return False, None
        with self._lock:
            k = self._next
            while self._drops_pending > 0 or (self.drop_probability > 0 and self._rng.random() < self.drop_probability):
                if self._drops_pending > 0:
                    self._drops_pending -= 1
                self.dropped_slots.append(k)
                k += 1
            self._next = k
        mid = self.slot_mid(k)
        end = mid + 0.5 * self.exposure_s
        if not self._wait_until(end + self.settings.transfer_s):
            return False, None
        snap = self.renderer.snapshot(mid, counter=k, scene=self.scene)
        with self._lock:
            self._next = k + 1
            self._stamp_ms = end * 1000.0
            self._counter = float(k)
            garbage = self._garbage_pending > 0
            if garbage:
                self._garbage_pending -= 1
        return True, LazySimFrame(self, snap, garbage)

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self._stamp_ms
        if prop == cv2.CAP_PROP_POS_FRAMES:
            return self._counter
        if prop == cv2.CAP_PROP_EXPOSURE:
            return self.exposure_s * 1e4  # V4L2 exposure_time_absolute: 100 us units
        return self._props.get(prop, 0.0)

    def set(self, prop: int, value: float) -> bool:
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT, cv2.CAP_PROP_FPS):
            # the simulated sensor is built for one mode: other requests are refused, as
            # a real camera answers an unsupported format with the nearest one it has
            return float(value) == self._props[prop]
        self._props[prop] = float(value)
        return True

    def release(self) -> None:
        self._released = True


# =========================================================================== factory calibration


def sim_factory_calibration(world: SimWorld, settings: SimCameraSettings | None = None,
                            rng: np.random.Generator | int | None = None) -> ZedCalibration:
    """The simulated camera's factory calibration file, ``SN<serial>.conf``, parsed.

    A factory calibration is good but not perfect: the values are the world's TRUE
    intrinsics (``world.camera``, the 1080p model) with seeded errors of the size a
    factory calibration has (focal lengths 1.5 px, principal point 1 px, k1 0.002,
    k2 0.0005, one sigma), written in the vendor's format for every mode and parsed
    back, so the simulated rig reads its intrinsics through the same parser as the real one.
    """
    settings = settings or SimCameraSettings()
    r = np.random.default_rng(world.seed + 53 if rng is None else rng)
    true = world.camera
    if true.size != (1920, 1080):
        true = true.scaled(1920, 1080)
    left = CameraModel(
        fx=true.fx + r.normal(0, 1.5), fy=true.fy + r.normal(0, 1.5),
        cx=true.cx + r.normal(0, 1.0), cy=true.cy + r.normal(0, 1.0),
        width=1920, height=1080, k1=true.k1 + r.normal(0, 0.002), k2=true.k2 + r.normal(0, 0.0005),
        p1=true.p1, p2=true.p2, k3=true.k3,
    )
    right = CameraModel(**{**left.to_dict(), "cx": left.cx + r.normal(0, 4.0), "cy": left.cy + r.normal(0, 4.0)})
    suffix_size = {"2K": (2208, 1242), "FHD": (1920, 1080), "HD": (1280, 720), "VGA": (672, 376)}
    lm = {k: left.scaled(*wh) for k, wh in suffix_size.items()}
    rm = {k: right.scaled(*wh) for k, wh in suffix_size.items()}
    serial = 10_000_000 + int(world.seed)
    text = format_zed_conf(lm, rm, settings.baseline_m * 1000.0, (0.0012, 0.0051, -0.0008))
    return parse_zed_conf(text, f"<simulated>/SN{serial}.conf")
