"""The one image synthesizer: camera images of the target in a lab, for every simulation.

The simulated ZED (:mod:`drivers.camera.sim`), the calibration tests and the pose
initializer tests all draw their images here, so there is one look of the simulated
world, one set of lighting and background variations, one noise model. Pure
numpy/OpenCV over plain arrays (no world, no clock, no files): the caller says where
the camera is (``T_world_cam``), where the as-built target is over the exposure
(``T_cam_target`` samples), what else of the lab stands in view (:class:`LabProps`) and
how the scene looks (:class:`SceneLook`).

What is drawn
-------------
* **The target** (a :class:`rigcore.target.TargetModel`, normally the as-built one): the
  exact z-buffer of its mesh under the true distortion (:func:`rigcore.render.render`),
  shaded with its materials (solar-cell panels with their cell grid under glass,
  anodised rails, aluminium end plates, tape antennas, retro-reflective marker spheres
  on posts): diffuse and specular light from a key light with shadows from a shadow map,
  an ambient term and a weak fill light (Phong / Blinn); motion blur by warping the
  layer along the rigid motion's optical flow over the exposure.
* **The lighting** (``SceneLook.lighting``): ``lamp``, a lamp beside and above the camera
  (inverse-square falloff, soft 256 px shadow map, fill light); ``sun``, a hard, sun-like
  collimated light (a point 100 m away: parallel rays, sharp 1024 px shadows, almost no
  ambient or fill, and specular glints on the solar panels' glass: a sharp, strong
  highlight that saturates where the panel mirrors the light into the camera); ``dim``,
  the lamp at a third of its power with the room lights off. The key light's direction
  (``lamp_azimuth_deg``, ``lamp_elevation_deg``, seen from the target, from the line to
  the camera) and power (``lamp_power``) can be set.
* **The background** (``SceneLook.background``): ``clutter``, a cluttered dark lab
  (cabinets, racks with LEDs, shelves, papers, light fixtures, mocap cameras with LED
  rings, cables, textured walls: seeded and static for a session); ``curtain``, a black
  velvet curtain with soft folds, as behind the reference experiment's target;
  ``wall``, a bright painted wall (an inverted contrast: the dark panels in front of a
  light background). In front of any of them :class:`LabProps` adds the table with its
  optical breadboard, the rotary stage and the rod that holds the target. The
  background is a 2D picture drawn undistorted and then distorted.
* **The camera**: exposure (``exposure_ev``: stops of signal, under / over exposed; 8-bit
  saturation), the optics' blur, vignetting, the true lens distortion of the camera
  model, shot and read noise (Healey and Kondepudy), 8-bit quantisation.
* **Calibration scene**: retro-reflective markers lit from the camera's side (bright
  discs, exact ray-sphere coverage with supersampling and occlusion) of the lab's marker
  field and of the target, over the dimmed scene.

Geometric where it matters to the tests (the mask is the exact z-buffer of the mesh
under the distortion, marker discs exact coverage), an approximation where it does not
(the background is procedural, the motion blur a warp).

Frames: camera frame x right, y down, z forward (OpenCV); metres, radians inside,
degrees in :class:`SceneLook` (people's units). Pixels ``(u, v)`` = (column, row),
centres at integer coordinates, images indexed ``[row, col]``.

References
----------
Phong, "Illumination for computer generated pictures", CACM 1975; Blinn, "Models of
light reflection for computer synthesized pictures", SIGGRAPH 1977 (specular term).
Williams, "Casting curved shadows on curved surfaces", SIGGRAPH 1978 (shadow maps).
Healey and Kondepudy, "Radiometric CCD camera calibration and noise estimation",
PAMI 1994 (shot + read noise model).
Chiodini et al., Sec. III (the reference experiment: a black curtain behind the target).
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore import geometry as g
from rigcore.config import check_limits, limits
from rigcore.optics import CameraModel
from rigcore.render import ray_map, render
from rigcore.target import TargetModel

Array = NDArray[np.float64]

__all__ = ["LIGHTINGS", "BACKGROUNDS", "SCENES", "SceneLook", "LabProps", "SceneView",
           "SceneImage", "MarkerView", "SceneRenderer", "render_target_image", "backdrop_image",
           "draw_disc", "finish_image", "render_plane_image"]

#: Lightings, backgrounds and scenes the synthesizer draws.
LIGHTINGS = ("lamp", "sun", "dim")
BACKGROUNDS = ("clutter", "curtain", "wall")
SCENES = ("target", "calibration")


# =========================================================================== the look


@dataclass(frozen=True)
class SceneLook:
    """How a synthetic image looks (defaults: the built-in simulated lab, today's sweep).

    Attributes
    ----------
    lighting : ``lamp``, ``sun`` or ``dim`` (see the module docstring).
    lamp_azimuth_deg, lamp_elevation_deg : direction of the key light seen from the
        target, from the line to the camera (azimuth positive to the camera's right,
        elevation positive up), degrees; None: the lighting's own (the lamp stands
        0.45 m right of, 0.35 m above and 0.1 m behind the camera; the sun comes from
        30 deg right, 10 deg up).
    lamp_power : key light's power, relative to the lighting's own; None: 1.
    background : ``clutter``, ``curtain`` or ``wall``.
    clutter : how much of the lab's clutter is drawn (``clutter`` background): 1 all of
        it, 0 none (a plain dark wall), in between fewer objects.
    exposure_ev : exposure relative to the nominal, stops (-1: half the signal, +1:
        twice, saturating at 255).
    pixel_noise_dn : read noise, DN (standard deviation).
    shot_noise_gain : shot noise variance per DN of signal (DN).
    motion_blur : blur the target by its motion during the exposure.
    vignetting : relative brightness loss at the image corners (0: none).
    psf_sigma_px : Gaussian blur of the optics, pixels.
    gain : overall brightness of the lit scene.
    """

    # the ranges are declared with the fields (rigcore.config.limits) and checked by the
    # configuration's own range check (check_limits)
    lighting: Literal["lamp", "sun", "dim"] = "lamp"
    lamp_azimuth_deg: float | None = field(default=None, metadata=limits(ge=-90, le=90, unit="deg"))
    lamp_elevation_deg: float | None = field(default=None, metadata=limits(ge=-90, le=90, unit="deg"))
    lamp_power: float | None = field(default=None, metadata=limits(ge=0, le=100))
    background: Literal["clutter", "curtain", "wall"] = "clutter"
    clutter: float = field(default=1.0, metadata=limits(ge=0, le=1))
    exposure_ev: float = field(default=0.0, metadata=limits(ge=-6, le=6, unit="EV"))
    pixel_noise_dn: float = field(default=2.0, metadata=limits(ge=0, le=255, unit="DN"))
    shot_noise_gain: float = field(default=0.04, metadata=limits(ge=0, le=100, unit="DN"))
    motion_blur: bool = True
    vignetting: float = field(default=0.35, metadata=limits(ge=0, le=1))
    psf_sigma_px: float = field(default=0.6, metadata=limits(ge=0, le=20, unit="px"))
    gain: float = field(default=1.0, metadata=limits(ge=0, le=100))

    def __post_init__(self) -> None:
        if self.lighting not in LIGHTINGS:
            raise ValueError(f"lighting must be one of {LIGHTINGS}, got {self.lighting!r}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"background must be one of {BACKGROUNDS}, got {self.background!r}")
        check_limits(self)


@dataclass(frozen=True)
class _Light:
    """A lighting preset: key light power, ambient, fill, room light, shadow map, glints."""

    power: float
    ambient: float
    fill: float
    room: float  # brightness of the room (the background) relative to the lamp set-up
    distance_m: float  # key light's distance from the target when its direction is set
    azimuth_deg: float  # its direction when none is set (sun; the lamp has a fixed place)
    elevation_deg: float
    shadow_px: int
    glint: tuple[float, float]  # (specular weight, exponent) factors of the solar panels


_LIGHTS = {
    "lamp": _Light(1.0, 0.16, 0.30, 1.0, 1.82, 14.6, 11.1, 256, (1.0, 1.0)),
    "sun": _Light(1.4, 0.03, 0.0, 1.0, 100.0, 30.0, 10.0, 1024, (4.0, 3.0)),
    "dim": _Light(0.3, 0.05, 0.10, 0.3, 1.82, 14.6, 11.1, 256, (1.0, 1.0)),
}
#: the lamp's place in the camera frame (metres): beside and above the camera, slightly
#: behind it; the fill light, a dim bounce from the other side
_LAMP_CAM = (0.45, -0.35, -0.10)
_FILL_CAM = (-0.9, 0.1, 0.2)


@dataclass(frozen=True)
class LabProps:
    """What of the lab besides the target stands in view (lab frame, metres).

    Attributes
    ----------
    T_world_stage : (4, 4) the rotary stage's base (z along its axis): drawn with its table
        and the rod up to ``aim_world``; None: no stage in the picture.
    aim_world : (3,) the target's centre (the top of the rod; the lamp is aimed there).
    marker_field_world : (M, 3) calibration marker centres (the calibration scene).
    marker_radius_m : their radius.
    """

    T_world_stage: Array | None = None
    aim_world: Array | None = None
    marker_field_world: Array = field(default_factory=lambda: np.zeros((0, 3)))
    marker_radius_m: float = 0.007


@dataclass(frozen=True)
class SceneView:
    """One exposure to draw.

    Attributes
    ----------
    T_world_cam : (4, 4) the camera in the lab frame (background, stage, lamp aim).
    T_cam_target : the target's pose in the camera frame at instants across the exposure,
        as ``T_cam_model`` (maps the points of its mesh's model frame, the frame of
        ``TargetModel.vertices``, into the camera frame), an odd number of them, the middle
        one at mid-exposure (one: no blur).
    scene : ``target`` or ``calibration``.
    counter : the frame's number (seeds its noise).
    """

    T_world_cam: Array
    T_cam_target: tuple[Array, ...]
    scene: str = "target"
    counter: int = 0

    def __post_init__(self) -> None:
        if self.scene not in SCENES:
            raise ValueError(f"scene must be one of {SCENES}, got {self.scene!r}")
        if len(self.T_cam_target) % 2 != 1:
            raise ValueError(f"T_cam_target needs an odd number of poses, got {len(self.T_cam_target)}")

    @property
    def T_cam_target_mid(self) -> Array:
        return self.T_cam_target[len(self.T_cam_target) // 2]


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
class SceneImage:
    """One synthesized image and what is behind it (for tests and the pictures).

    Attributes
    ----------
    image : (H, W, 3) uint8 BGR, raw (distorted), as the camera gives it.
    background : (H, W, 3) float32 DN: the frame without its foreground (the target in the
        target scene, the marker discs in the calibration scene), noise-free.
    target_mask : (H, W) crisp mask of the target mesh at mid-exposure.
    roi : (u0, v0, w, h) of the target layer, or None when the target is not in view.
    markers : the marker spheres as drawn.
    full_scale : (H, W) a marker pixel's value (calibration scene).
    """

    image: NDArray[np.uint8]
    background: NDArray[np.float32]
    target_mask: NDArray[np.bool_]
    roi: tuple[int, int, int, int] | None
    markers: list[MarkerView] = field(default_factory=list)
    full_scale: NDArray[np.float32] | None = None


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


class SceneRenderer:
    """Images of the as-built target in the lab (see the module docstring).

    Parameters
    ----------
    camera : the camera's TRUE model (size, intrinsics, distortion).
    target : the target to draw (normally :func:`rigcore.target.as_built`'s mock-up), or
        None for the lab alone (the calibration tests' marker field).
    look : how the scene looks.
    seed : seeds the lab's clutter (static for a renderer) and the noise (per frame,
        with the frame's counter).
    lab : what else of the lab stands in view (none by default: the background only).

    Thread-safe: one lock serializes renders.
    """

    def __init__(self, camera: CameraModel, target: TargetModel | None, look: SceneLook | None = None,
                 seed: int = 0, lab: LabProps | None = None) -> None:
        if not isinstance(camera, CameraModel):
            raise ValueError(f"camera must be a CameraModel, got {type(camera).__name__}")
        self.camera = camera
        self.target = target
        self.look = look or SceneLook()
        self.lab = lab or LabProps()
        self._light = _LIGHTS[self.look.lighting]
        s = self.look
        self._lock = threading.RLock()
        self._seed = int(seed)
        # exposure: stops of signal on everything the camera sees
        self._gain = s.gain * 2.0 ** s.exposure_ev
        if target is not None:
            built = target
            marker_parts = set(built.marker_names)
            keep = np.array([built.part_names[p] not in marker_parts for p in built.face_part], bool)
            self._faces = built.faces[keep]
            self._face_mat = built.face_material[keep]
            self._face_part = built.face_part[keep]
            self._mat_table = self._material_table()
            self._panel_frames = self._panel_parts()
            self._marker_radius = float(built.marker_radius_m)
        else:  # the lab only (the calibration tests' marker field)
            self._faces = np.zeros((0, 3), np.int64)
            self._marker_radius = float(self.lab.marker_radius_m)
        self._clutter: NDArray[np.float32] | None = None
        self._bg_cache: OrderedDict = OrderedDict()
        self._noise_bank: NDArray[np.float32] | None = None
        self._scratch_buf: NDArray[np.float32] | None = None
        self._frame_buf: NDArray[np.float32] | None = None
        X, Y = ray_map(self.camera)
        self._X, self._Y = X, Y
        r2 = (X * self.camera.fx) ** 2 + (Y * self.camera.fy) ** 2
        rmax2 = float(r2.max())
        self._vignette = (1.0 - s.vignetting * (r2 / rmax2)).astype(np.float32)[:, :, None]

    @property
    def faces(self) -> NDArray:
        """(F, 3) the target's faces that are drawn as mesh (the marker spheres are drawn apart)."""
        return self._faces

    # ---------------------------------------------------------------- set-up
    def _material_table(self) -> NDArray:
        mats = self.target.materials
        tab = np.zeros((len(mats), 5))
        for i, m in enumerate(mats):
            alb, ks, sh = _MATERIALS.get(m, _DEFAULT_MATERIAL)
            if m == "solar_panel":  # the cells' cover glass: glints under a hard light
                ks, sh = ks * self._light.glint[0], sh * self._light.glint[1]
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
        if self.look.clutter <= 0:
            self._clutter = np.ascontiguousarray(img)
            return self._clutter
        density = float(self.look.clutter)

        def count(lo: int, hi: int) -> int:
            n = int(r.integers(lo, hi))
            return n if density >= 1.0 else int(round(n * density))

        def col(lo, hi, tint=0.05):
            base = r.uniform(lo, hi)
            return tuple(float(base * (1 + r.uniform(-tint, tint))) for _ in range(3))

        # cabinets and racks, some with rack units and status LEDs
        for _ in range(count(9, 14)):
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
        # outline crosses background edges of similar brightness (not in a lab with
        # half its clutter or less)
        if density >= 0.5:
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
        for _ in range(count(2, 4)):
            y = int(r.uniform(0.08, 0.6) * H)
            x0, x1 = int(r.uniform(0, 0.5) * W), int(r.uniform(0.5, 1.0) * W)
            cv2.rectangle(img, (x0, y), (x1, y + int(8 * s)), col(70, 120), -1)
            x = x0
            while x < x1 - 40 * s:
                bw, bh = int(r.uniform(30, 140) * s), int(r.uniform(25, 120) * s)
                cv2.rectangle(img, (x, y - bh), (x + bw, y), col(20, 110, 0.15), -1)
                x += bw + int(r.uniform(5, 60) * s)
        # papers and labels: small bright rectangles with sharp edges
        for _ in range(count(6, 12)):
            x0, y0 = int(r.uniform(0, W)), int(r.uniform(0, H * 0.8))
            cv2.rectangle(img, (x0, y0), (x0 + int(r.uniform(15, 90) * s), y0 + int(r.uniform(10, 70) * s)), col(120, 210), -1)
        # light fixtures and their reflections: long bright bars
        for _ in range(count(1, 3)):
            y = int(r.uniform(0.02, 0.25) * H)
            x0 = int(r.uniform(0, 0.6) * W)
            cv2.rectangle(img, (x0, y), (x0 + int(r.uniform(250, 700) * s), y + int(r.uniform(6, 16) * s)), col(200, 250, 0.02), -1)
        # motion-capture cameras on the walls: dark bodies with a ring of red LEDs
        for _ in range(count(3, 6)):
            cx, cy = int(r.uniform(0.05, 0.95) * W), int(r.uniform(0.05, 0.45) * H)
            rad = int(r.uniform(10, 20) * s)
            cv2.rectangle(img, (cx - 2 * rad, cy - 2 * rad), (cx + 2 * rad, cy + 2 * rad), col(12, 22), -1)
            for k in range(10):
                a = 2 * math.pi * k / 10
                cv2.circle(img, (int(cx + rad * math.cos(a)), int(cy + rad * math.sin(a))), max(1, int(2 * s)), (60, 60, 250), -1)
        # cables hanging between things: sagging curves, mostly dark, a few coloured
        for _ in range(count(5, 9)):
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

    def _backdrop(self) -> NDArray[np.float32]:
        """The look's background (undistorted, before the stage is drawn), (H, W, 3) DN."""
        kind = self.look.background
        if kind == "clutter":
            return self._lab_clutter()
        if self._clutter is None:
            self._clutter = self._curtain() if kind == "curtain" else self._wall()
        return self._clutter

    def _curtain(self) -> NDArray[np.float32]:
        """A black velvet curtain: a few DN, soft vertical folds, almost no texture."""
        W, H = self.camera.size
        r = np.random.default_rng(self._seed + 19)
        s = H / 1080.0
        u = np.arange(W, dtype=np.float32)
        folds = np.zeros(W, np.float32)
        for _ in range(6):  # folds some 60-250 px apart, random phases
            period = float(r.uniform(60, 250) * s)
            folds += np.float32(r.uniform(0.4, 1.0)) * np.sin(2 * np.pi * u / period + r.uniform(0, 2 * np.pi)).astype(np.float32)
        folds = 1.0 + 0.08 * folds / 3.0
        yy = np.linspace(0, 1, H, dtype=np.float32)[:, None]
        lum = np.float32(6.0) * (1.1 - 0.25 * yy) * folds[None, :]
        tex = cv2.GaussianBlur(r.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 2.0 * s)
        lum = lum * (1.0 + 0.05 * tex)
        img = lum[:, :, None] * np.array([1.0, 0.97, 0.95], np.float32)
        return np.ascontiguousarray(img, dtype=np.float32)

    def _wall(self) -> NDArray[np.float32]:
        """A bright painted wall: smooth light falloff, a skirting board, a door frame."""
        W, H = self.camera.size
        r = np.random.default_rng(self._seed + 23)
        s = H / 1080.0
        yy = np.linspace(0, 1, H, dtype=np.float32)[:, None, None]
        xx = np.linspace(-1, 1, W, dtype=np.float32)[None, :, None]
        tint = np.array([0.93, 0.97, 1.0], np.float32) * np.float32(r.uniform(150, 185))
        img = tint * (1.08 - 0.22 * yy - 0.08 * float(r.uniform(-1, 1)) * xx)
        low = cv2.resize(r.normal(0, 1, (6, 10)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
        img = img * (1.0 + 0.03 * low[:, :, None])
        x0 = int(r.uniform(0.05, 0.3) * W) if r.random() < 0.5 else int(r.uniform(0.7, 0.95) * W)
        cv2.rectangle(img, (x0, int(0.05 * H)), (x0 + int(14 * s), H), tuple(float(v) * 0.8 for v in tint), -1)
        y0 = int(r.uniform(0.8, 0.9) * H)
        cv2.rectangle(img, (0, y0), (W, y0 + int(18 * s)), tuple(float(v) * 0.7 for v in tint), -1)
        tex = cv2.GaussianBlur(r.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 1.5 * s)
        img = img * (1.0 + 0.02 * tex)[:, :, None]
        img = cv2.GaussianBlur(img, (0, 0), 1.0 * s)
        return np.ascontiguousarray(img, dtype=np.float32)

    def _project_world(self, T_cam_world: Array, pts_w: NDArray) -> NDArray:
        cam = self.camera.without_distortion()
        return cam.project(g.transform_points(T_cam_world, pts_w).reshape(-1, 3), distort=False)

    def _draw_rig(self, img: NDArray[np.float32], T_world_cam: Array) -> None:
        """The table, the rotary stage and the rod that holds the target (undistorted image)."""
        lab = self.lab
        if lab.T_world_stage is None:
            return
        T_cw = g.invert(T_world_cam)
        stage = np.asarray(lab.T_world_stage, dtype=float)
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
        target_c = origin if lab.aim_world is None else np.asarray(lab.aim_world, dtype=float)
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
            img = self._backdrop().copy()
            self._draw_rig(img, T_world_cam)
            cam = self.camera
            if cam.has_distortion:
                mx = (self._X * cam.fx + cam.cx).astype(np.float32)
                my = (self._Y * cam.fy + cam.cy).astype(np.float32)
                img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            if scene == "calibration":
                img *= 0.3  # short exposure: only the retro-reflectors are bright
            img *= self._vignette * (self._gain * self._light.room)
            img = np.ascontiguousarray(img, dtype=np.float32)
            img.setflags(write=False)  # cached and handed out: no caller may change it
            self._bg_cache[key] = img
            while len(self._bg_cache) > 3:
                self._bg_cache.popitem(last=False)
            return img

    # ---------------------------------------------------------------- lights
    def _lamps_cam(self, view: SceneView) -> tuple[Array, Array]:
        """Key light and fill light positions in the camera frame (metres).

        The lamp has its place beside the camera unless the look sets its direction; a
        direction puts the key light ``distance_m`` from the target's centre (the lab's
        ``aim_world``, else the target's mid-exposure position) along it: azimuth about
        the camera's up axis from the line to the camera, then elevation up.
        """
        L, s = self._light, self.look
        fill = np.array(_FILL_CAM)
        if s.lighting != "sun" and s.lamp_azimuth_deg is None and s.lamp_elevation_deg is None:
            return np.array(_LAMP_CAM), fill
        az = math.radians(L.azimuth_deg if s.lamp_azimuth_deg is None else s.lamp_azimuth_deg)
        el = math.radians(L.elevation_deg if s.lamp_elevation_deg is None else s.lamp_elevation_deg)
        if self.lab.aim_world is not None:
            aim = g.transform_points(g.invert(view.T_world_cam), np.asarray(self.lab.aim_world, float)).reshape(3)
        else:
            aim = view.T_cam_target_mid[:3, 3]
        # camera frame: x right, y down, z forward; towards the camera is -z
        d = np.array([math.sin(az) * math.cos(el), -math.sin(el), -math.cos(az) * math.cos(el)])
        return aim + L.distance_m * d, fill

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
    def _roi(self, poses: tuple[Array, ...], pad: int) -> tuple[int, int, int, int] | None:
        cam = self.camera
        pts = []
        for T in poses:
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
        L = self._light
        if dim >= 1.0:
            scam, T_lc, sdepth = self._shadow_map(T_cam_built, lamp, L.shadow_px)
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
        pf = self._key_power() * falloff
        light = L.ambient + pf * ndl * lit + L.fill * ndf
        rgb = albedo * light[:, None] + (spec * lit * pf * 0.9)[:, None]
        colour[rr, cc] = (255.0 * self._gain * dim * rgb).astype(np.float32)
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
            bu0, bv0 = uvc - rho
            bu1, bv1 = uvc + rho
            # off axis a sphere's image is stretched (perspective) and squeezed (distortion):
            # the box also holds the projected outline of its tangent cone
            rim = g.sphere_rim(C, radius)
            if rim is not None:
                uvr = cam.project(rim)
                if np.all(np.isfinite(uvr)):
                    bu0, bv0 = np.minimum([bu0, bv0], uvr.min(axis=0) - 3)
                    bu1, bv1 = np.maximum([bu1, bv1], uvr.max(axis=0) + 3)
            u0 = max(lu0, int(math.floor(bu0)))
            v0 = max(lv0, int(math.floor(bv0)))
            u1 = min(lu1, int(math.ceil(bu1)) + 1)
            v1 = min(lv1, int(math.ceil(bv1)) + 1)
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

    def _key_power(self) -> float:
        """The key light's power: the lighting's, times the look's ``lamp_power``."""
        p = self.look.lamp_power
        return self._light.power * (1.0 if p is None else float(p))

    def _target_layer(self, view: SceneView, dim: float, draw_markers: bool = True):
        """The target (mesh + marker spheres) over its ROI: colour, alpha, crisp mask, views.

        With ``draw_markers`` False the marker spheres are located (views) but not drawn
        (the calibration scene draws them as bright discs itself).
        """
        cam = self.camera
        s = self.look
        pad = 6 + int(3 * s.psf_sigma_px)
        roi = self._roi(view.T_cam_target, pad)
        if roi is None:
            return None
        u0, v0, w, h = roi
        T = view.T_cam_target_mid
        res = render(self.target.vertices, self._faces, T, cam,
                     outputs=("depth", "face_id", "normal"), roi=roi, cull_backfaces=True)
        lamp, fill = self._lamps_cam(view)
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
            bright = _MARKER_ALBEDO * (self._light.ambient + 0.9 * self._key_power() * max(0.0, float(n_c @ l_c)) + 0.6)
            val = 255.0 * self._gain * dim * bright
            colour[sl] = colour[sl] * (1 - cov[:, :, None]) + (val * cov)[:, :, None]
            alpha[sl] = np.maximum(alpha[sl] * (1 - cov), 0) + cov
        # motion blur: warp the layer along the rigid motion's optical flow
        if s.motion_blur and len(view.T_cam_target) > 1:
            colour, alpha = self._motion_blur(view.T_cam_target, roi, res, colour, alpha)
        return roi, colour, alpha, res, views

    def _motion_blur(self, poses: tuple[Array, ...], roi, res, colour, alpha):
        cam = self.camera
        T_s, T_e = poses[0], poses[-1]
        T_m = poses[len(poses) // 2]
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

    def _noise_field(self, seed: int) -> tuple[NDArray[np.float32], float]:
        """A standard-normal (H, W, 3) field for frame ``seed``: a window of a session bank.

        Drawing 6 M normals per frame would cost more than the rest of the frame, so a
        session draws one padded field once and each frame takes it at a seeded offset
        and sign (4608 distinct fields, independent pixel to pixel). Returns the window
        (a view of the bank: not to be written) and the sign (+1 or -1) to apply to it.
        """
        W, H = self.camera.size
        p = self._NOISE_PAD
        if self._noise_bank is None:
            bank_rng = np.random.default_rng(self._seed + 29)
            self._noise_bank = bank_rng.standard_normal((H + p, W + p, 3), dtype=np.float32)
        r = np.random.default_rng([self._seed & 0x7FFFFFFF, int(seed) & 0x7FFFFFFF])
        dy, dx = (int(v) for v in r.integers(0, p, 2))
        field = self._noise_bank[dy:dy + H, dx:dx + W]
        return field, (1.0 if r.random() < 0.5 else -1.0)

    def _scratch(self, like: NDArray[np.float32]) -> NDArray[np.float32]:
        """A float32 work array of ``like``'s shape, kept between frames (renders hold the lock).

        A fresh 25 MB array per full-frame step costs its page faults on every frame.
        """
        buf = self._scratch_buf
        if buf is None or buf.shape != like.shape:
            buf = self._scratch_buf = np.empty(like.shape, np.float32)
        return buf

    def _add_noise(self, img: NDArray[np.float32], seed: int) -> NDArray[np.uint8]:
        """Shot noise (variance ``shot_noise_gain`` x signal) plus read noise, then 8 bits.

        ``img`` (float32 DN) is consumed: it holds the noisy values afterwards. The steps
        are done in place, in the same float32 operations as ``img + sign * field *
        sqrt(max(img, 0) * gain + read**2)``: ``img - field * sigma`` for a negative sign,
        which is the same number as ``img + (-field) * sigma`` (IEEE negation is exact).
        """
        s = self.look
        if s.pixel_noise_dn <= 0 and s.shot_noise_gain <= 0:
            return _to_uint8(img)
        field, sign = self._noise_field(seed)
        sigma = self._scratch(img)
        np.maximum(img, 0, out=sigma)
        sigma *= np.float32(s.shot_noise_gain)
        sigma += np.float32(s.pixel_noise_dn ** 2)
        cv2.sqrt(sigma, dst=sigma)
        cv2.multiply(field, sigma, dst=sigma)
        out = cv2.add(img, sigma, dst=img) if sign > 0 else cv2.subtract(img, sigma, dst=img)
        return _to_uint8(out)

    # ---------------------------------------------------------------- calibration scene
    def _draw_calibration_markers(self, view: SceneView, out, layer, target_views):
        """Bright retro-reflective discs: the marker field and the target's markers."""
        s = self.look
        W, H = self.camera.size
        T_cw = g.invert(view.T_world_cam)
        field_w = np.asarray(self.lab.marker_field_world, dtype=float).reshape(-1, 3)
        C_field = g.transform_points(T_cw, field_w).reshape(-1, 3)
        C_target = np.array([mv.centre_cam for mv in target_views]).reshape(-1, 3)
        names = [f"field_{i}" for i in range(len(C_field))]
        depth_mesh, depth_roi = None, None
        if layer is not None:
            depth_mesh, depth_roi = layer[3].depth, layer[0]
        R_field = float(self.lab.marker_radius_m)
        views = self._markers(C_field, names, R_field, (0, 0, W, H), depth_mesh, depth_roi, ss=8)
        # the target's markers (radius of the target's) compete with the field's for pixels
        tv = self._markers(C_target, [mv.name for mv in target_views], self._marker_radius,
                           (0, 0, W, H), depth_mesh, depth_roi, ss=8) if len(C_target) else []
        allv = views + tv
        radii = [R_field] * len(views) + [self._marker_radius] * len(tv)
        self._occlude_between(allv, radii)
        bright = np.float32(235.0 * self._gain)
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


    # ---------------------------------------------------------------- frames
    def render(self, view: SceneView, noise: bool = True) -> SceneImage:
        """The image of one exposure (see :class:`SceneImage`)."""
        with self._lock:
            return self._render(view, noise)

    def _render(self, view: SceneView, noise: bool) -> SceneImage:
        s = self.look
        W, H = self.camera.size
        bg = self.background(view.T_world_cam, view.scene)
        # the frame is composed in a buffer kept between frames (nothing keeps it: the
        # returned image is a new uint8 array), which spares a fresh 25 MB array's page faults
        out = self._frame_buf
        if out is None or out.shape != bg.shape:
            out = self._frame_buf = np.empty(bg.shape, np.float32)
        np.copyto(out, bg)
        mask = np.zeros((H, W), bool)
        calib = view.scene == "calibration"
        layer = None if self.target is None else \
            self._target_layer(view, dim=0.3 if calib else 1.0, draw_markers=not calib)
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
            views, full_scale = self._draw_calibration_markers(view, out, layer, target_views)
        img = self._add_noise(out, view.counter) if noise else _to_uint8(out)
        return SceneImage(img, bg, mask, roi, views or target_views, full_scale)



# =========================================================================== 2D primitives
# for the detector tests that need a disc of a given pixel radius at a given sub-pixel
# centre, and a plane seen through the lens (calibration boards)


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


def finish_image(img: Array, noise_dn: float, rng: np.random.Generator | int | None = None) -> NDArray[np.uint8]:
    """Add Gaussian read noise (DN, 1 sigma) and quantise to uint8 with saturation."""
    r = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    out = img + r.normal(0.0, noise_dn, img.shape) if noise_dn > 0 else img
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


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


def render_plane_image(
    camera: CameraModel, T_cam_board: ArrayLike, texture: NDArray[np.uint8], origin_m: ArrayLike,
    px_per_m: float, *, background: float = 90.0, noise_dn: float = 1.5, blur_px: float = 0.6,
    supersample: int = 2, rng: np.random.Generator | int | None = None,
) -> NDArray[np.uint8]:
    """A textured plane (a calibration board's print, for example) seen by a distorted camera.

    Every (sub-)pixel's ray (``camera.bearing``, distortion undone) is intersected
    with the board plane z = 0 of the board frame, and the texture is sampled there
    (bilinear); rays that miss the board see a flat ``background``. Then optics
    blur, read noise and 8-bit quantisation.
    """
    r = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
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


def render_target_image(
    target: TargetModel,
    T_cam_model: ArrayLike,
    camera: CameraModel,
    look: SceneLook | None = None,
    seed: int = 0,
    *,
    noise: bool = True,
    color: bool = True,
) -> NDArray[np.uint8]:
    """One raw (distorted) 8-bit image of ``target`` at ``T_cam_model`` (no stage in view).

    A convenience for tests: a :class:`SceneRenderer` with ``look`` and ``seed``, one pose
    (no motion blur), the background of the look (the lab's clutter by default).

    Parameters
    ----------
    target : the target to draw (the as-built mock-up for an initializer's input).
    T_cam_model : (4, 4) pose of ``target``'s model frame in the camera frame, metres.
    camera : the camera; the image is distorted by its lens model.
    look : how the scene looks (default :class:`SceneLook`).
    seed : seeds the background and the noise.
    color : BGR (H, W, 3) if True, else grey (H, W).
    """
    T = np.asarray(T_cam_model, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_cam_model must be a finite (4, 4) transform, got shape {T.shape}")
    r = SceneRenderer(camera, target, look, seed)
    img = r.render(SceneView(np.eye(4), (T,)), noise=noise).image
    return img if color else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def backdrop_image(camera: CameraModel, look: SceneLook | None = None, seed: int = 0) -> Array:
    """The look's background alone, grey, (H, W) float64 DN (distorted and vignetted as the
    camera sees it; no stage, no target): the backdrop for the detector tests' discs."""
    bg = SceneRenderer(camera, None, look, seed).background(np.eye(4))
    return bg.mean(axis=2).astype(np.float64)
