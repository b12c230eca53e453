"""The simulated ZED: renders the simulated lab (:mod:`drivers.world`) at any instant.

Two pieces:

* :class:`SimRenderer` makes images of the world through the one image synthesizer,
  :class:`rigcore.synth.SceneRenderer`: at each exposure it reads the world's state (the
  as-built target's pose at a few instants across the exposure, for the motion blur; the
  camera's pose on its support; the stage, its table and rod, the marker field) and hands
  it to the synthesizer, which draws the target with its materials under the scene's
  lighting in front of its background, with the optics' blur, vignetting, the camera's
  TRUE lens distortion (``world.camera``) and sensor noise (see :mod:`rigcore.synth`). How
  the scene looks (lighting, background, exposure, noise) is ``SimCameraSettings.look``,
  from the rig configuration's ``simulation`` section (:func:`look_from_simulation`). It
  also renders the calibration scene: retro-reflective markers lit from the camera's side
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
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.camera.zed import ZED_MODES, zed_mode
from drivers.camera.zed_calibration import ZedCalibration, format_zed_conf, parse_zed_conf
from drivers.world import RenderRecord, SimWorld
from rigcore import geometry as g
from rigcore.config import SimulationConfig
from rigcore.optics import CameraModel
from rigcore.synth import SCENES, LabProps, MarkerView, SceneLook, SceneRenderer, SceneView

Array = NDArray[np.float64]

__all__ = ["SCENES", "SimCameraSettings", "ExposureSnapshot", "RenderedEye", "SimRenderer",
           "SimulatedZedSource", "look_from_simulation", "side_by_side", "sim_factory_calibration"]


# =========================================================================== settings


@dataclass(frozen=True)
class SimCameraSettings:
    """How the simulated camera works and looks (defaults: a ZED at 1080p, 30 fps).

    Attributes
    ----------
    mode, fps : ZED video mode and rate.
    exposure_s : exposure time (None: half a frame period).
    transfer_s : end of exposure to arrival at the host (USB transfer).
    look : how the scene looks: lighting, background, exposure, noise, blur
        (:class:`rigcore.synth.SceneLook`).
    seed : seeds the background and the noise (with the world's seed).
    baseline_m : stereo baseline (for the right eye's disparity and the factory file).
    """

    mode: str = "HD1080"
    fps: int = 30
    exposure_s: float | None = None
    transfer_s: float = 0.012
    look: SceneLook = field(default_factory=SceneLook)
    seed: int = 0
    baseline_m: float = 0.12

    @property
    def exposure(self) -> float:
        return 0.5 / self.fps if self.exposure_s is None else float(self.exposure_s)


def look_from_simulation(sim: SimulationConfig) -> SceneLook:
    """The scene's look from the rig configuration's ``simulation`` section."""
    return SceneLook(
        lighting=sim.lighting, lamp_azimuth_deg=sim.lamp_azimuth_deg,
        lamp_elevation_deg=sim.lamp_elevation_deg, lamp_power=sim.lamp_power,
        background=sim.background, clutter=1.0 if sim.clutter else 0.0,
        exposure_ev=sim.exposure_ev, pixel_noise_dn=sim.pixel_noise, motion_blur=sim.motion_blur,
    )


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


# =========================================================================== renderer


class SimRenderer:
    """Images of a :class:`~drivers.world.SimWorld` (see the module docstring).

    Thread-safe: the synthesizer serializes renders.
    """

    def __init__(self, world: SimWorld, settings: SimCameraSettings | None = None) -> None:
        self.world = world
        self.settings = settings or SimCameraSettings()
        s = self.settings
        mode = zed_mode(s.mode, s.fps)
        cam = world.camera
        self.camera: CameraModel = cam if cam.size == (mode.width, mode.height) else cam.scaled(mode.width, mode.height)
        built = world.target_as_built
        if built is None:
            raise ValueError("the world has no target_as_built to render")
        self.target = built
        G = world.geometry
        lab = LabProps(T_world_stage=G.T_world_stage,
                       aim_world=(G.T_world_stage @ G.T_platter_target)[:3, 3],
                       marker_field_world=G.marker_field_world, marker_radius_m=G.marker_radius_m)
        self.scene = SceneRenderer(self.camera, built, s.look, int(world.seed) * 7919 + int(s.seed), lab)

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

    def view(self, snap: ExposureSnapshot) -> SceneView:
        """What the synthesizer draws for ``snap``: camera pose, target poses, scene."""
        return SceneView(self._T_world_cam(snap),
                         tuple(self.T_cam_built(snap, i) for i in range(len(snap.times))),
                         snap.scene, snap.counter)

    def background(self, T_world_cam: Array, scene: str = "target") -> NDArray[np.float32]:
        """The frame's background without the target, distorted and vignetted, (H, W, 3) DN."""
        return self.scene.background(T_world_cam, scene)

    # ---------------------------------------------------------------- frames
    def render_eye(self, snap: ExposureSnapshot, noise: bool = True,
                   record: bool = True) -> RenderedEye:
        """The left eye's image of one exposure (see :class:`RenderedEye`)."""
        img = self.scene.render(self.view(snap), noise=noise)
        rec = self._record(snap)
        if record:
            self.world.record_render(rec)
        Z = float(self.T_cam_built(snap)[2, 3])
        disparity = int(round(self.camera.fx * self.settings.baseline_m / Z)) if Z > 0 else 0
        return RenderedEye(img.image, img.background, img.target_mask, img.roi, img.markers,
                           img.full_scale, disparity, rec)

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

    Faults on demand: :meth:`drop_next`, :attr:`drop_probability`, :attr:`drop_when` (the
    frames exposed while a condition on the world holds), :meth:`stall`,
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
        #: drop every frame whose mid-exposure world time ``t`` gives ``drop_when(t)`` true
        #: (asked once the exposure is over, so it may read the world at ``t``): a fault
        #: placed on the world's timeline (while the stage crosses given angles, say),
        #: whenever the host reads the frames
        self.drop_when: Callable[[float], bool] | None = None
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
        while True:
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
            drop_when = self.drop_when
            if drop_when is None or not drop_when(mid):
                break
            with self._lock:
                self.dropped_slots.append(k)
                self._next = k + 1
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
