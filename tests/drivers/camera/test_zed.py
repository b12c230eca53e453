"""ZED driver: mode set-up, side-by-side split, grabber, frame-after-time, dropped frames."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest
from zed_scripted_source import LazyImage, ScriptedCapture, Shot, regular_shots

from drivers.camera.zed import ZED_MODES, ZedCamera, split_side_by_side, zed_mode
from rigcore.errors import (
    CalibrationError,
    ConfigError,
    DeviceStateError,
    DeviceTimeout,
    ProtocolError,
)
from rigcore.optics import CameraModel

PERIOD = 1 / 30
EXPOSURE = 0.01
T0 = 10.0


def mid(k: int) -> float:
    """Mid-exposure time of scripted frame k (exposure ends at T0 + k * PERIOD)."""
    return T0 + k * PERIOD - EXPOSURE / 2


def make(shots, buffer_frames=64, **kw):
    src = ScriptedCapture(shots, **{k: kw.pop(k) for k in ("gate", "refuse_size", "exposure") if k in kw})
    cam = ZedCamera(src, mode="VGA", fps=30, clock=src.clock, buffer_frames=buffer_frames,
                    exposure_s=kw.pop("exposure_s", EXPOSURE), real_wait_grace_s=0.5, **kw)
    return src, cam


def test_modes_table_matches_the_zed():
    assert (ZED_MODES["HD2K"].width, ZED_MODES["HD2K"].height, ZED_MODES["HD2K"].fps) == (2208, 1242, (15,))
    assert ZED_MODES["HD1080"].stream_size == (3840, 1080)
    assert ZED_MODES["HD720"].fps == (15, 30, 60)
    assert ZED_MODES["VGA"].fps == (15, 30, 60, 100)
    assert ZED_MODES["HD1080"].conf_suffix == "FHD"
    with pytest.raises(ConfigError, match="camera.fps"):
        zed_mode("HD1080", 60)
    with pytest.raises(ConfigError, match="camera.mode"):
        zed_mode("4K")


def test_configures_side_by_side_size_and_rate():
    src, cam = make([])
    props = dict(src.set_calls)
    assert props[cv2.CAP_PROP_FRAME_WIDTH] == 1344
    assert props[cv2.CAP_PROP_FRAME_HEIGHT] == 376
    assert props[cv2.CAP_PROP_FPS] == 30
    assert props[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"YUYV")
    info = cam.identify()
    assert (info.width, info.height, info.mode, info.vendor) == (672, 376, "VGA", "Stereolabs")
    cam.close()


def test_refused_mode_is_a_clear_error():
    with pytest.raises(DeviceStateError, match="refused mode VGA"):
        make([], refuse_size=(2560, 720))


def test_split_side_by_side():
    frame = np.zeros((4, 10, 3), np.uint8)
    frame[:, 5:] = 7
    left, right = split_side_by_side(frame, 5)
    assert left.shape == right.shape == (4, 5, 3)
    assert left.max() == 0 and right.min() == 7
    with pytest.raises(ProtocolError):
        split_side_by_side(frame, 4)


def test_frame_after_picks_the_first_mid_exposure_after_t():
    src, cam = make(regular_shots(20, period=PERIOD, t0=T0))
    with cam:
        cam.start()
        f = cam.frame_after(mid(5) + 1e-6, timeout_s=1.0)
        assert f.counter == 6
        assert f.host_time_s == pytest.approx(mid(6), abs=1e-9)
        assert f.driver_time_s == pytest.approx(T0 + 6 * PERIOD, abs=1e-9)
        assert f.exposure_s == EXPOSURE
        assert f.image.shape == (376, 672, 3) and f.other_eye.shape == (376, 672, 3)
        # exactly at a frame's mid-exposure: that frame
        assert cam.frame_after(mid(9), timeout_s=1.0).counter == 9
        # before the first frame: the first frame
        assert cam.frame_after(0.0, timeout_s=1.0).counter == 0
        assert cam.dropped == 0


def test_without_buffer_stamps_the_arrival_time_is_used():
    shots = regular_shots(10, period=PERIOD, t0=T0, latency=0.004, stamps=False)
    src, cam = make(shots, arrival_latency_s=0.004)
    with cam:
        cam.start()
        f = cam.frame_after(mid(3) + 1e-6, timeout_s=1.0)
        assert f.counter == 4 and f.driver_time_s is None
        assert f.host_time_s == pytest.approx(mid(4), abs=1e-9)


def test_stamps_on_another_clock_are_ignored():
    shots = regular_shots(10, period=PERIOD, t0=T0, latency=0.004)
    for s in shots:
        s.stamp_ms += 5e6  # some back-ends stamp since boot / epoch: not the host clock
    src, cam = make(shots, arrival_latency_s=0.004)
    with cam:
        cam.start()
        f = cam.frame_after(mid(3) + 1e-6, timeout_s=1.0)
        assert f.driver_time_s is None
        assert f.host_time_s == pytest.approx(mid(4), abs=1e-9)


def test_dropped_frames_from_timestamp_gaps():
    src, cam = make(regular_shots(20, period=PERIOD, t0=T0, skip=(5, 9, 10)))
    with cam:
        cam.start()
        f6 = cam.frame_after(mid(4) + 1e-6, timeout_s=1.0)  # 5 was dropped: 6 is next
        assert (f6.counter, f6.dropped_before) == (6, 1)
        assert f6.host_time_s == pytest.approx(mid(6), abs=1e-9)
        f11 = cam.frame_after(mid(8) + 1e-6, timeout_s=1.0)
        assert (f11.counter, f11.dropped_before) == (11, 2)
        assert cam.frame_after(mid(12) - 1e-6, timeout_s=1.0).dropped_before == 0
        cam.frame_after(mid(19), timeout_s=1.0)
        assert cam.dropped == 3


def test_dropped_frames_from_a_hardware_counter():
    # bursty delivery without stamps: the timestamps alone would see no gap
    shots = [Shot(arrival_s=T0 + k * 0.001, counter=float(k + 1)) for k in range(12) if k not in (3, 4)]
    src, cam = make(shots)
    with cam:
        cam.start()
        frames = [cam.frame_after(-1.0, timeout_s=1.0)]
        for _ in range(9):
            frames.append(cam.frame_after(frames[-1].host_time_s + 1e-9, timeout_s=1.0))
        counters = [f.counter for f in frames]
        assert counters == [1, 2, 3, 6, 7, 8, 9, 10, 11, 12]  # the camera's own numbers
        assert [f.dropped_before for f in frames][3] == 2
        assert cam.dropped == 2


def test_a_frame_that_left_the_ring_buffer_is_reported():
    src, cam = make(regular_shots(20, period=PERIOD, t0=T0), buffer_frames=4)
    with cam:
        cam.start()
        assert cam.frame_after(mid(19), timeout_s=1.0).counter == 19
        assert cam.frames_grabbed == 20
        with pytest.raises(DeviceStateError, match="left the ring buffer"):
            cam.frame_after(mid(2), timeout_s=1.0)
        assert cam.frame_after(mid(16) + 1e-6, timeout_s=1.0).counter == 17


def test_frames_grabbed_before_a_time_count_on_the_frames_own_times():
    src, cam = make(regular_shots(20, period=PERIOD, t0=T0, skip=(5, 9, 10)), buffer_frames=6)
    with cam:
        cam.start()
        assert cam.grabbed_before(mid(30)) is None  # no frame that late yet: ask again
        cam.frame_after(mid(19), timeout_s=1.0)
        # 17 frames grabbed (0-19 less 5, 9 and 10); the buffer holds the last 6: 14..19
        assert cam.grabbed_before(mid(19) + 1e-6) is None  # nothing grabbed after it yet
        assert cam.grabbed_before(mid(15)) == (12, 3)  # 0-14 less the 3 dropped
        assert cam.grabbed_before(mid(14)) == (11, 3)
        with pytest.raises(DeviceStateError, match="left the ring buffer"):
            cam.grabbed_before(mid(12))  # 13 has left the buffer: ask sooner


def test_frame_after_waits_for_a_future_frame():
    src, cam = make(regular_shots(10, period=PERIOD, t0=T0), gate=True)
    out = {}
    with cam:
        cam.start()
        src.release_frames(2)
        th = threading.Thread(target=lambda: out.setdefault("f", cam.frame_after(mid(5) + 1e-6, 1.0)))
        th.start()
        th.join(0.2)
        assert th.is_alive()  # frame 6 has not come yet
        src.release_frames(8)
        th.join(2.0)
        assert out["f"].counter == 6


def test_no_frame_is_a_bounded_timeout():
    src, cam = make([Shot(T0, ok=False)] * 3)
    with cam:
        cam.start()
        with pytest.raises(DeviceTimeout, match="no frame after"):
            cam.frame_after(T0, timeout_s=0.1)
        assert cam.read_failures >= 3


def test_wrong_frame_shape_is_a_protocol_error():
    shots = [Shot(T0, image=np.zeros((376, 672, 3), np.uint8))]
    src, cam = make(shots)
    with cam:
        cam.start()
        with pytest.raises(ProtocolError, match="side by side"):
            cam.frame_after(0.0, timeout_s=1.0)


def test_only_taken_frames_are_materialized_and_eyes_split():
    imgs = [LazyImage((376, 1344, 3), value=10 + k) for k in range(20)]
    shots = regular_shots(20, period=PERIOD, t0=T0, image_factory=lambda k: imgs[k])
    src, cam = make(shots, eye="right")
    with cam:
        cam.start()
        f = cam.frame_after(mid(7), timeout_s=1.0)
        g = cam.frame_after(mid(12), timeout_s=1.0)
        cam.frame_after(mid(19), timeout_s=1.0)
    assert sum(i.materialized for i in imgs) == 3
    assert imgs[7].materialized == 1 and imgs[12].materialized == 1
    assert f.image.max() == 255 - 17 and f.other_eye.max() == 17
    assert g.image.min() == 255 - 22


def test_exposure_from_the_v4l2_property():
    src, cam = make([], exposure=100.0, exposure_s=None)  # 100 x 100 us
    assert cam.exposure_s == pytest.approx(0.01)
    src, cam = make([], exposure_s=None)
    assert cam.exposure_s == pytest.approx(PERIOD / 2)
    with pytest.raises(ConfigError, match="exposure"):
        make([], exposure_s=0.5)


def test_misuse_and_state():
    src, cam = make(regular_shots(3, period=PERIOD, t0=T0))
    with pytest.raises(DeviceStateError, match="start"):
        cam.frame_after(T0)
    cam.start()
    with pytest.raises(ValueError):
        cam.frame_after(float("nan"))
    with pytest.raises(ValueError):
        cam.frame_after(T0, timeout_s=0)
    cam.close()
    assert src.released
    with pytest.raises(DeviceStateError, match="closed"):
        cam.frame_after(T0)


def test_camera_model_needs_a_matching_calibration():
    src, cam = make([])
    with pytest.raises(CalibrationError, match="calibration_file"):
        _ = cam.camera_model
    src, cam = make([], calibration=CameraModel(700, 700, 640, 360, 1280, 720))
    with pytest.raises(CalibrationError, match="1280x720"):
        _ = cam.camera_model
    m = CameraModel(350, 350, 336, 188, 672, 376)
    src, cam = make([], calibration=m)
    assert cam.camera_model == m


def test_frame_counters_are_logged_at_debug(caplog):
    """The camera's side of the conversation for an operator's -vv log: one record per frame."""
    src, cam = make(regular_shots(8, period=PERIOD, t0=T0))
    with caplog.at_level("DEBUG", logger="drivers.camera.zed"), cam:
        cam.start()
        f = cam.frame_after(mid(5) + 1e-6, timeout_s=1.0)
    assert f.counter == 6
    text = caplog.text
    assert "camera frame 6: arrival" in text and "0 dropped before it" in text
    assert f"camera frame 6 delivered for t={mid(5) + 1e-6:.6f} s" in text
