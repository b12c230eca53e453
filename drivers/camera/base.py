"""What the acquisition runner needs from a camera, and nothing more.

A camera is free-running (the ZED has no hardware trigger input): it exposes
frames on its own timeline and the runner *picks* frames by time with
:meth:`Camera.frame_after`. Every frame carries the camera's frame counter
(the index on the sensor's timeline, so gaps are dropped frames), a host-clock
estimate of the middle of its exposure, the exposure time, and how many frames
the camera dropped just before it.

Public methods validate their arguments and state; the ``_do_*`` hooks act
(the python-microscope pattern, ``microscope/abc.py``).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.checks import finite
from rigcore.clock import Clock, as_clock
from rigcore.errors import DeviceStateError
from rigcore.optics import CameraModel


@dataclass(frozen=True)
class Frame:
    """One image of the camera, with its timing.

    Attributes
    ----------
    image : (H, W, 3) uint8 BGR array, indexed ``[row, col]``: the selected eye.
    counter : index of the frame on the camera's free-running timeline (gaps are drops).
    host_time_s : host-clock estimate of the middle of the exposure, seconds.
    exposure_s : exposure time, seconds.
    dropped_before : frames the camera dropped between the previous frame and this one.
    other_eye : the other eye's image of a stereo camera (same shape), or None.
    driver_time_s : the driver's own buffer timestamp on the host clock, if the
        capture back-end gives one (else None).
    arrival_time_s : host time at which the frame reached the driver.
    """

    image: NDArray[np.uint8]
    counter: int
    host_time_s: float
    exposure_s: float
    dropped_before: int = 0
    other_eye: NDArray[np.uint8] | None = None
    driver_time_s: float | None = None
    arrival_time_s: float | None = None
    meta: dict[str, Any] = field(default_factory=dict, compare=False)


@dataclass(frozen=True)
class CameraInfo:
    """What :meth:`Camera.identify` reports."""

    vendor: str
    model: str
    serial: str | None
    mode: str
    width: int
    height: int
    fps: float
    eye: str = "left"
    extra: dict[str, Any] = field(default_factory=dict)


class Camera(abc.ABC):
    """A free-running camera the runner triggers by time (see the module docstring)."""

    def __init__(self, clock: Clock | None = None) -> None:
        #: the host clock frames are stamped with (:mod:`rigcore.clock`)
        self.clock: Clock = as_clock(clock)
        self._streaming = False
        self._closed = False

    # ---------------------------------------------------------------- public API
    def identify(self) -> CameraInfo:
        """Vendor, model, serial number and mode of the camera."""
        self._check_open()
        return self._do_identify()

    @property
    def camera_model(self) -> CameraModel:
        """Intrinsics of the delivered images (the factory or configured calibration)."""
        return self._do_camera_model()

    @property
    def streaming(self) -> bool:
        return self._streaming

    def start(self) -> None:
        """Start streaming (idempotent)."""
        self._check_open()
        if not self._streaming:
            self._do_start()
            self._streaming = True

    def stop(self) -> None:
        """Stop streaming (idempotent)."""
        if self._streaming:
            self._do_stop()
            self._streaming = False

    def frame_after(self, host_time_s: float, timeout_s: float = 2.0) -> Frame:
        """The first frame whose mid-exposure host time is at or after ``host_time_s``.

        Waits for it up to ``timeout_s`` (on the host clock) and raises
        :class:`~rigcore.errors.DeviceTimeout` if it does not come.
        """
        self._check_open()
        if not self._streaming:
            raise DeviceStateError("camera is not streaming: call start() before frame_after()")
        host_time_s = finite(host_time_s, "host_time_s")
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s must be a positive number, got {timeout_s!r}")
        return self._do_frame_after(float(host_time_s), float(timeout_s))

    @property
    def dropped(self) -> int:
        """Frames the camera dropped since streaming started."""
        return self._do_dropped()

    def close(self) -> None:
        """Stop streaming and release the device (idempotent)."""
        if self._closed:
            return
        try:
            self.stop()
        finally:
            self._do_close()
            self._closed = True

    def __enter__(self) -> Camera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise DeviceStateError("camera is closed: open a new one")

    # ---------------------------------------------------------------- hooks
    @abc.abstractmethod
    def _do_identify(self) -> CameraInfo: ...

    @abc.abstractmethod
    def _do_camera_model(self) -> CameraModel: ...

    @abc.abstractmethod
    def _do_start(self) -> None: ...

    @abc.abstractmethod
    def _do_stop(self) -> None: ...

    @abc.abstractmethod
    def _do_frame_after(self, host_time_s: float, timeout_s: float) -> Frame: ...

    @abc.abstractmethod
    def _do_dropped(self) -> int: ...

    def _do_close(self) -> None:
        return None
