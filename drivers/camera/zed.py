"""Stereolabs ZED as a plain UVC camera, captured through OpenCV (V4L2), without the vendor SDK.

Over UVC the ZED streams both eyes side by side in one frame (left eye in the
left half), in four modes (Stereolabs, "ZED camera: video modes"):

=======  =================  ==================  ==========================
mode     one eye (W x H)    streamed (2W x H)   frame rates (fps)
=======  =================  ==================  ==========================
HD2K     2208 x 1242        4416 x 1242         15
HD1080   1920 x 1080        3840 x 1080         15, 30
HD720    1280 x 720         2560 x 720          15, 30, 60
VGA      672 x 376          1344 x 376          15, 30, 60, 100
=======  =================  ==================  ==========================

The ZED has no trigger input: it free-runs. :class:`ZedCamera` runs a background
grabber that reads every frame as it arrives and keeps a short ring buffer of
them, each with a frame counter, the host arrival time and, where the capture
back-end gives one, the driver's buffer timestamp (``CAP_PROP_POS_MSEC``: on
Linux V4L2 stamps buffers with ``CLOCK_MONOTONIC``, the clock of
``time.monotonic``). Dropped frames show up as gaps of more than 1.5 frame
periods between consecutive timestamps (or as jumps of a hardware counter
``CAP_PROP_POS_FRAMES`` where the back-end gives one). The frame counter is that
hardware counter when there is one, else the index on the stream's timeline
counted from the first frame (a gap of ``n`` dropped frames adds ``n + 1``). Position triggering picks
the frame whose mid-exposure time follows the time the stage passed a position:
:meth:`ZedCamera.frame_after`.

Timing model (documented assumptions, all overridable):

* the buffer timestamp marks the end of the exposure plus ``stamp_latency_s``;
* without a usable buffer timestamp, the frame reached the host
  ``arrival_latency_s`` after the end of its exposure (USB transfer);
* the mid-exposure estimate is that instant minus half the exposure time.

The capture source is injected: a ``cv2.VideoCapture`` or any object with
``read() -> (ok, image)``, ``get(prop)``, ``set(prop, value)`` and ``release()``
(tests use a scripted one; the simulated rig a rendering one). The frame that a
source returns only has to be array-like with a ``shape``: it is turned into
pixels (``numpy.asarray``) only when :meth:`~ZedCamera.frame_after` hands it
out, so a simulated source can render lazily.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.camera.base import Camera, CameraInfo, Frame
from rigcore.clock import Clock
from rigcore.errors import (
    CalibrationError,
    ConfigError,
    DeviceError,
    DeviceStateError,
    DeviceTimeout,
    ProtocolError,
)
from rigcore.optics import CameraModel

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ZedMode:
    """One UVC video mode of the ZED: size of ONE eye, allowed rates, calibration section suffix."""

    name: str
    width: int
    height: int
    fps: tuple[int, ...]
    conf_suffix: str

    @property
    def stream_size(self) -> tuple[int, int]:
        """(width, height) of the side-by-side frame."""
        return 2 * self.width, self.height


ZED_MODES: dict[str, ZedMode] = {
    "HD2K": ZedMode("HD2K", 2208, 1242, (15,), "2K"),
    "HD1080": ZedMode("HD1080", 1920, 1080, (15, 30), "FHD"),
    "HD720": ZedMode("HD720", 1280, 720, (15, 30, 60), "HD"),
    "VGA": ZedMode("VGA", 672, 376, (15, 30, 60, 100), "VGA"),
}


def zed_mode(name: str, fps: int | None = None) -> ZedMode:
    """The mode called ``name``; checks that it allows ``fps``. Raises ConfigError naming the key."""
    try:
        mode = ZED_MODES[name]
    except KeyError:
        raise ConfigError(
            f"unknown ZED mode {name!r}; allowed: {', '.join(ZED_MODES)}", "camera.mode"
        ) from None
    if fps is not None and int(fps) not in mode.fps:
        raise ConfigError(
            f"{fps} fps is not available in mode {name}; allowed: "
            f"{', '.join(str(f) for f in mode.fps)} fps",
            "camera.fps",
        )
    return mode


def split_side_by_side(frame: NDArray, eye_width: int) -> tuple[NDArray, NDArray]:
    """Split a side-by-side stereo frame (H, 2W[, C]) into (left, right), each (H, W[, C]).

    The halves are views of ``frame`` (no copy). Raises ProtocolError when the
    frame is not exactly two eyes wide.
    """
    if frame.ndim not in (2, 3) or frame.shape[1] != 2 * eye_width:
        raise ProtocolError(
            f"frame of shape {tuple(frame.shape)} is not a side-by-side pair of "
            f"{eye_width}-pixel-wide eyes: is the device a ZED, in the configured mode?"
        )
    return frame[:, :eye_width], frame[:, eye_width:]


class CaptureSource(Protocol):
    """What the driver needs of its capture back-end (the ``cv2.VideoCapture`` subset)."""

    def read(self) -> tuple[bool, Any]: ...

    def get(self, prop: int) -> float: ...

    def set(self, prop: int, value: float) -> bool: ...

    def release(self) -> None: ...


@dataclass
class _Grabbed:
    raw: Any  # array-like (H, 2W, 3); pixels only on np.asarray (lazy sources render then)
    counter: int
    arrival_s: float
    driver_s: float | None
    mid_s: float
    exposure_s: float
    dropped_before: int


#: A buffer timestamp later than the arrival by more than this, or older by more than
#: that, is on another clock (epoch, boot time...): ignored. A reader may lag behind
#: the stream (a busy host, an accelerated simulated clock), hence the long late bound.
_STAMP_EARLY_S = 0.5
_STAMP_LATE_S = 60.0


class ZedCamera(Camera):
    """A ZED over UVC: side-by-side capture, background grabber, position triggering by time.

    Parameters
    ----------
    source : the capture back-end (see :class:`CaptureSource`), already opened.
    mode, fps : a ZED video mode (see the module table) and a rate it allows.
    eye : which eye :class:`~drivers.camera.base.Frame.image` holds.
    calibration : the intrinsics of the delivered eye (a :class:`CameraModel`, or a
        :class:`~drivers.camera.zed_calibration.ZedCalibration` from the factory
        ``SN<serial>.conf``); None if unknown (then :attr:`camera_model` raises).
    clock : the host clock (:class:`rigcore.clock.Clock`; default
        :data:`rigcore.clock.MONOTONIC`, the clock V4L2 stamps buffers with).
    buffer_frames : ring buffer length; frames older than that are forgotten.
    exposure_s : exposure time; None reads ``CAP_PROP_EXPOSURE`` (V4L2 units of
        100 us) when the source reports a positive value, else assumes half a frame period.
    stamp_latency_s, arrival_latency_s : see the module's timing model.
    serial, model_name : what :meth:`identify` reports.
    """

    vendor = "Stereolabs"

    def __init__(
        self,
        source: CaptureSource,
        mode: str = "HD1080",
        fps: int = 30,
        eye: str = "left",
        calibration: Any = None,
        clock: Clock | None = None,
        buffer_frames: int = 8,
        exposure_s: float | None = None,
        stamp_latency_s: float = 0.0,
        arrival_latency_s: float = 0.02,
        serial: str | None = None,
        model_name: str = "ZED",
        real_wait_grace_s: float = 5.0,
    ) -> None:
        super().__init__(clock)
        if eye not in ("left", "right"):
            raise ConfigError(f"eye must be 'left' or 'right', got {eye!r}", "camera.eye")
        if int(buffer_frames) < 1:
            raise ValueError(f"buffer_frames must be >= 1, got {buffer_frames}")
        self.mode = zed_mode(mode, fps)
        self.fps = int(fps)
        self.period_s = 1.0 / self.fps
        self.eye = eye
        self._source = source
        self._calibration = calibration
        self.buffer_frames = int(buffer_frames)
        self._exposure_cfg = exposure_s
        self.exposure_s = self._resolve_exposure(exposure_s)
        self.stamp_latency_s = float(stamp_latency_s)
        self.arrival_latency_s = float(arrival_latency_s)
        self.serial = serial
        self.model_name = model_name
        self.real_wait_grace_s = float(real_wait_grace_s)

        self._cond = threading.Condition()
        self._buffer: collections.deque[_Grabbed] = collections.deque()
        self._last_evicted_mid: float | None = None
        self._thread: threading.Thread | None = None
        self._stop_flag = threading.Event()
        self._error: DeviceError | None = None
        self._read_failures = 0
        self._consecutive_failures = 0
        self._dropped = 0
        self._frames_grabbed = 0
        self._prev_stamp: float | None = None
        self._prev_counter: int | None = None
        self._prev_hw: float | None = None
        self._hw_counter_ok = True
        self._configure()

    # ---------------------------------------------------------------- configuration
    def _configure(self) -> None:
        w, h = self.mode.stream_size
        src = self._source
        # the ZED streams YUYV; ask for it first, then the size, then the rate (V4L2 order)
        src.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"YUYV"))
        src.set(cv2.CAP_PROP_FRAME_WIDTH, w)
        src.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
        src.set(cv2.CAP_PROP_FPS, self.fps)
        got_w, got_h = src.get(cv2.CAP_PROP_FRAME_WIDTH), src.get(cv2.CAP_PROP_FRAME_HEIGHT)
        # a back-end that cannot report sizes answers 0: then the first frame is checked
        if got_w and got_h and (int(got_w), int(got_h)) != (w, h):
            raise DeviceStateError(
                f"the camera refused mode {self.mode.name} ({w}x{h} side by side at {self.fps} "
                f"fps) and streams {int(got_w)}x{int(got_h)}: is it a ZED on a USB 3 port? "
                "Try a lower mode or rate."
            )

    def _resolve_exposure(self, exposure_s: float | None) -> float:
        if exposure_s is not None:
            if not (0 < exposure_s <= self.period_s):
                raise ConfigError(
                    f"exposure {exposure_s * 1e3:.3g} ms must be > 0 and at most one frame "
                    f"period ({self.period_s * 1e3:.3g} ms)",
                    "camera.exposure_ms",
                )
            return float(exposure_s)
        try:
            v = float(self._source.get(cv2.CAP_PROP_EXPOSURE))
        except Exception:  # noqa: BLE001 - a back-end without the property
            v = 0.0
        if math.isfinite(v) and v > 0:
            return min(v * 1e-4, self.period_s)  # V4L2 exposure_time_absolute: 100 us units
        return 0.5 * self.period_s

    # ---------------------------------------------------------------- Camera hooks
    def _do_identify(self) -> CameraInfo:
        return CameraInfo(
            vendor=self.vendor,
            model=self.model_name,
            serial=self.serial,
            mode=self.mode.name,
            width=self.mode.width,
            height=self.mode.height,
            fps=float(self.fps),
            eye=self.eye,
            extra={"stream_size": list(self.mode.stream_size), "exposure_s": self.exposure_s},
        )

    def _do_camera_model(self) -> CameraModel:
        cal = self._calibration
        if cal is None:
            raise CalibrationError(
                "no factory calibration for this ZED: set camera.calibration_file to its "
                "SN<serial>.conf, or camera.calibration_dir to the folder that holds it"
            )
        if isinstance(cal, CameraModel):
            model = cal
        else:
            model = cal.camera_model(self.mode.name, self.eye)
        if model.size != (self.mode.width, self.mode.height):
            raise CalibrationError(
                f"calibration is for {model.width}x{model.height} images but mode "
                f"{self.mode.name} delivers {self.mode.width}x{self.mode.height}"
            )
        return model

    def _do_start(self) -> None:
        self._stop_flag.clear()
        with self._cond:
            self._error = None
            self._prev_stamp = None
            self._prev_counter = None
            self._prev_hw = None
        self._thread = threading.Thread(target=self._grab_loop, name="zed-grabber", daemon=True)
        self._thread.start()

    def _do_stop(self) -> None:
        self._stop_flag.set()
        if self._thread is not None:
            self._thread.join(timeout=self.real_wait_grace_s + 5.0)
            self._thread = None
        with self._cond:
            self._buffer.clear()
            self._last_evicted_mid = None
            self._cond.notify_all()

    def _do_close(self) -> None:
        self._source.release()

    @property
    def source(self) -> CaptureSource:
        """The capture back-end (the simulated one has scene and fault controls)."""
        return self._source

    def _do_dropped(self) -> int:
        with self._cond:
            return self._dropped

    @property
    def frames_grabbed(self) -> int:
        """Frames the grabber received since the camera was opened."""
        with self._cond:
            return self._frames_grabbed

    def grabbed_before(self, host_time_s: float) -> tuple[int, int] | None:
        """(frames grabbed, frames dropped) among those exposed before ``host_time_s``.

        Counted on the frames' own mid-exposure times, so a grabber that the host's
        scheduler held back counts the same frames once it has caught up. None until the
        grabber holds a frame exposed at or after ``host_time_s`` (ask again); a
        :class:`DeviceStateError` when the ring buffer no longer reaches back to that time
        (ask sooner after it).
        """
        with self._cond:
            if not self._buffer or self._buffer[-1].mid_s < host_time_s:
                return None
            if self._last_evicted_mid is not None and self._last_evicted_mid >= host_time_s:
                raise DeviceStateError(
                    f"the frames exposed around t={host_time_s:.6f} s have left the ring "
                    f"buffer ({self.buffer_frames} frames): ask sooner after that time")
            later = [item for item in self._buffer if item.mid_s >= host_time_s]
            return (self._frames_grabbed - len(later),
                    self._dropped - sum(item.dropped_before for item in later))

    @property
    def read_failures(self) -> int:
        """Reads that returned no frame since the camera was opened."""
        with self._cond:
            return self._read_failures

    # ---------------------------------------------------------------- grabber
    def _grab_loop(self) -> None:
        src = self._source
        while not self._stop_flag.is_set():
            try:
                ok, raw = src.read()
            except Exception as e:  # noqa: BLE001 - the back-end's fault, reported to the caller
                with self._cond:
                    self._error = DeviceError(f"camera read failed: {e}")
                    self._cond.notify_all()
                return
            arrival = self.clock.now()
            if not ok or raw is None:
                with self._cond:
                    self._read_failures += 1
                    self._consecutive_failures += 1
                # a device that fails at once would otherwise spin the core
                time.sleep(0.002)
                continue
            shape = getattr(raw, "shape", None)
            w, h = self.mode.stream_size
            if shape is None or len(shape) != 3 or tuple(shape[:2]) != (h, w) or shape[2] != 3:
                with self._cond:
                    self._error = ProtocolError(
                        f"the camera delivered a frame of shape {shape}, expected ({h}, {w}, 3) "
                        f"for mode {self.mode.name} side by side: check camera.mode, or the "
                        "device is not a ZED"
                    )
                    self._cond.notify_all()
                return
            self._accept(raw, arrival)

    def _driver_stamp(self, arrival: float) -> float | None:
        try:
            ms = float(self._source.get(cv2.CAP_PROP_POS_MSEC))
        except Exception:  # noqa: BLE001
            return None
        if not math.isfinite(ms) or ms <= 0:
            return None
        t = ms / 1000.0
        lag = arrival - t
        return t if -_STAMP_EARLY_S < lag < _STAMP_LATE_S else None

    def _hardware_counter(self) -> float | None:
        if not self._hw_counter_ok:
            return None
        try:
            c = float(self._source.get(cv2.CAP_PROP_POS_FRAMES))
        except Exception:  # noqa: BLE001
            c = -1.0
        if not math.isfinite(c) or c <= 0 or c != int(c):
            return None
        return c

    def _accept(self, raw: Any, arrival: float) -> None:
        driver_s = self._driver_stamp(arrival)
        hw = self._hardware_counter()
        if driver_s is not None:
            end = driver_s - self.stamp_latency_s
        else:
            end = arrival - self.arrival_latency_s
        mid = end - 0.5 * self.exposure_s
        stamp = driver_s if driver_s is not None else arrival
        dropped = 0
        if self._prev_hw is not None and hw is not None:
            if hw > self._prev_hw:
                dropped = int(hw - self._prev_hw) - 1
            else:  # a counter that does not increase is no counter: use the timestamps
                self._hw_counter_ok = False
                hw = None
        if (hw is None or self._prev_hw is None) and self._prev_stamp is not None:
            gap = (stamp - self._prev_stamp) / self.period_s
            if gap > 1.5:
                dropped = int(round(gap)) - 1
        if hw is not None:
            counter = int(hw)  # the camera's own frame number
        else:
            counter = 0 if self._prev_counter is None else self._prev_counter + 1 + dropped
        self._prev_stamp, self._prev_counter, self._prev_hw = stamp, counter, hw
        item = _Grabbed(raw, counter, arrival, driver_s, mid, self.exposure_s, dropped)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("camera frame %d: arrival %.6f s, driver stamp %s, mid-exposure %.6f s, "
                      "%d dropped before it (%s counter)", counter, arrival,
                      "none" if driver_s is None else f"{driver_s:.6f} s", mid, dropped,
                      "hardware" if hw is not None else "timeline")
        with self._cond:
            if len(self._buffer) >= self.buffer_frames:
                self._last_evicted_mid = self._buffer.popleft().mid_s
            self._buffer.append(item)
            self._dropped += dropped
            self._frames_grabbed += 1
            self._consecutive_failures = 0
            self._cond.notify_all()

    # ---------------------------------------------------------------- triggering
    def _do_frame_after(self, host_time_s: float, timeout_s: float) -> Frame:
        now = self.clock.now()
        deadline = max(now, host_time_s) + timeout_s
        real_deadline = (time.monotonic() + self.clock.real_seconds(deadline - now)
                         + self.real_wait_grace_s)
        with self._cond:
            while True:
                if self._error is not None:
                    raise self._error
                item = self._find(host_time_s)
                if item is not None:
                    break
                if self._thread is None or not self._thread.is_alive():
                    raise DeviceStateError("the camera's grabber has stopped: call start() again")
                if self.clock.now() > deadline or time.monotonic() > real_deadline:
                    raise DeviceTimeout(
                        f"no frame after t={host_time_s:.6f} s within {timeout_s:g} s "
                        f"({self._read_failures} failed reads, {self._frames_grabbed} frames so "
                        f"far): check that the ZED is connected to a USB 3 port and streaming"
                    )
                self._cond.wait(timeout=0.02)
        log.debug("camera frame %d delivered for t=%.6f s (mid-exposure %.6f s)", item.counter,
                  host_time_s, item.mid_s)
        return self._materialize(item)

    def _find(self, t: float) -> _Grabbed | None:
        for item in self._buffer:
            if item.mid_s >= t:
                if item is self._buffer[0] and (
                    self._last_evicted_mid is not None and self._last_evicted_mid >= t
                ):
                    raise DeviceStateError(
                        f"the frame after t={t:.6f} s has already left the ring buffer "
                        f"({self.buffer_frames} frames, oldest now at {item.mid_s:.6f} s): ask "
                        "for frames sooner after the stage passes, or enlarge the buffer"
                    )
                return item
        return None

    def _materialize(self, item: _Grabbed) -> Frame:
        pixels = np.asarray(item.raw)
        left, right = split_side_by_side(pixels, self.mode.width)
        image, other = (left, right) if self.eye == "left" else (right, left)
        return Frame(
            image=np.ascontiguousarray(image),
            counter=item.counter,
            host_time_s=item.mid_s,
            exposure_s=item.exposure_s,
            dropped_before=item.dropped_before,
            other_eye=np.ascontiguousarray(other),
            driver_time_s=item.driver_s,
            arrival_time_s=item.arrival_s,
        )
