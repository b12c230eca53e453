"""One contract, every camera implementation: what the acquisition runner relies on.

The ZED driver (:class:`drivers.camera.zed.ZedCamera`) is the one camera driver; it
runs in front of two capture back-ends, and the contract runs against both:

* ``zed-simulated``: :func:`drivers.camera.open_camera` on a simulated world (the
  simulated ZED renders the lab; real-time :class:`drivers.world.SimClock`), as the
  runner opens it;
* ``zed-v4l2-scripted``: the driver in front of a scripted ``cv2.VideoCapture``
  (:mod:`zed_scripted_source`), the V4L2 path of the real rig, on a manual clock that
  the reads move.

Tolerances: both back-ends stamp the end of each exposure exactly, so mid-exposure
times are whole frame periods apart to float round-off (1e-6 s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from zed_scripted_source import ScriptedCapture, regular_shots

from drivers.camera import open_camera
from drivers.camera.base import Camera, CameraInfo
from drivers.camera.zed import ZedCamera
from drivers.world import SimClock, SimWorld
from rigcore.clock import Clock
from rigcore.config import CameraConfig, SimulationConfig
from rigcore.errors import DeviceStateError, DeviceTimeout
from rigcore.optics import CameraModel

FPS = 30
PERIOD_S = 1.0 / FPS
SCRIPTED_FRAMES = 40


class SimulatedZed:
    """The simulated rig's camera: the ZED driver over the simulated ZED source."""

    def __init__(self) -> None:
        self.world = SimWorld.create(clock=SimClock(1.0), seed=0)
        self.opened = open_camera(CameraConfig(driver="simulated", mode="VGA", fps=FPS),
                                  world=self.world,
                                  simulation=SimulationConfig(clutter=False, motion_blur=False))
        self.camera: Camera = self.opened.device
        self.clock: Clock = self.world.clock
        self.t0 = self.clock.now()

    def starve(self) -> None:
        """No more frames reach the driver (a stalled USB stream)."""
        self.opened.simulator.stall(True)

    def close(self) -> None:
        self.opened.close()


class ScriptedZed:
    """The real rig's path: the ZED driver over a (scripted) V4L2 capture."""

    def __init__(self) -> None:
        src = ScriptedCapture(regular_shots(SCRIPTED_FRAMES, period=PERIOD_S, t0=10.0), gate=True)
        src.release_frames(SCRIPTED_FRAMES)
        self.source = src
        self.camera: Camera = ZedCamera(src, mode="VGA", fps=FPS, clock=src.clock,
                                        buffer_frames=2 * SCRIPTED_FRAMES, exposure_s=0.01,
                                        real_wait_grace_s=0.5,
                                        calibration=CameraModel(350, 350, 336, 188, 672, 376))
        self.clock: Clock = src.clock
        self.t0 = self.clock.now()

    def starve(self) -> None:
        """The script is played: the gated reads wait, and no frame comes."""

    def close(self) -> None:
        self.camera.close()


IMPLEMENTATIONS = [
    pytest.param(SimulatedZed, id="zed-simulated"),
    pytest.param(ScriptedZed, id="zed-v4l2-scripted"),
]


@pytest.fixture(params=IMPLEMENTATIONS)
def rig(request):
    r = request.param()
    yield r
    r.close()


def _first(rig) -> object:
    """The first frame after the rig was made, before ``start()`` (the scripted clock
    starts at 0). Not after the clock's present: the scripted grabber moves the clock as
    it reads, and on a loaded host it can read the whole script before the test asks,
    leaving no frame after "now"."""
    return rig.camera.frame_after(rig.t0, timeout_s=2.0)


class TestCameraContract:
    """The behaviour the acquisition relies on, for every camera back-end."""

    def test_is_a_camera_on_the_given_clock(self, rig):
        assert isinstance(rig.camera, Camera)
        assert rig.camera.clock is rig.clock

    def test_identity_and_intrinsics_describe_the_delivered_images(self, rig):
        info = rig.camera.identify()
        assert isinstance(info, CameraInfo)
        assert (info.mode, info.fps, info.eye) == ("VGA", FPS, "left")
        assert (info.width, info.height) == rig.camera.camera_model.size == (672, 376)
        rig.camera.start()
        f = _first(rig)
        assert f.image.shape == (info.height, info.width, 3) and f.image.dtype == np.uint8
        assert f.other_eye is not None and f.other_eye.shape == f.image.shape

    def test_frame_after_needs_streaming_and_good_arguments(self, rig):
        cam = rig.camera
        with pytest.raises(DeviceStateError, match="start"):
            cam.frame_after(0.0)
        cam.start()
        cam.start()  # idempotent
        assert cam.streaming
        for bad_t in (math.nan, math.inf):
            with pytest.raises(ValueError, match="host_time_s"):
                cam.frame_after(bad_t)
        for bad_timeout in (0.0, -1.0, math.nan):
            with pytest.raises(ValueError, match="timeout_s"):
                cam.frame_after(0.0, timeout_s=bad_timeout)

    def test_frames_follow_each_other_on_the_frame_timeline(self, rig):
        cam = rig.camera
        cam.start()
        first = _first(rig)
        prev = first
        for _ in range(3):
            f = cam.frame_after(prev.host_time_s + 1e-6, timeout_s=2.0)
            assert f.host_time_s > prev.host_time_s
            steps = f.counter - prev.counter
            # a gap in the counter is exactly the frames dropped before this one
            assert steps == 1 + f.dropped_before
            assert f.host_time_s - prev.host_time_s == pytest.approx(steps * PERIOD_S, abs=1e-6)
            assert 0 < f.exposure_s < PERIOD_S
            prev = f
        # asking again for a time already passed gives the same frame (picked by time)
        again = cam.frame_after(first.host_time_s, timeout_s=2.0)
        assert again.counter == first.counter and again.host_time_s == first.host_time_s
        assert cam.dropped >= 0

    def test_a_silent_camera_is_a_timeout(self, rig):
        cam = rig.camera
        cam.start()
        f = _first(rig)
        rig.starve()
        with pytest.raises(DeviceTimeout, match="no frame after"):
            # far enough past what was delivered that no buffered frame answers
            cam.frame_after(f.host_time_s + SCRIPTED_FRAMES * PERIOD_S + 1.0, timeout_s=0.2)

    def test_stop_and_close(self, rig):
        cam = rig.camera
        cam.start()
        _first(rig)
        cam.stop()
        cam.stop()  # idempotent
        assert not cam.streaming
        with pytest.raises(DeviceStateError, match="start"):
            cam.frame_after(0.0)
        cam.close()
        cam.close()  # idempotent
        with pytest.raises(DeviceStateError, match="closed"):
            cam.identify()
        with pytest.raises(DeviceStateError, match="closed"):
            cam.start()
