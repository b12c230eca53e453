"""Opt-in test against a real ZED: ``pytest tests/drivers/camera --camera-device /dev/video0``.

With ``--camera-device`` unset (the default) it is skipped. Set ``LABRIG_ZED_CONF`` to
the camera's ``SN<serial>.conf`` to check the intrinsics too.
"""

from __future__ import annotations

import os

import pytest

from drivers.camera import open_camera
from rigcore.config import CameraConfig


@pytest.fixture
def device(request):
    dev = request.config.getoption("--camera-device")
    if not dev:
        pytest.skip("no --camera-device given (real ZED test is opt-in)")
    return dev


def test_real_zed_streams_and_triggers_by_time(device):
    cfg = CameraConfig(driver="zed", device=device, mode="HD720", fps=30,
                       calibration_file=os.environ.get("LABRIG_ZED_CONF"))
    cam = open_camera(cfg).device
    with cam:
        cam.start()
        first = cam.frame_after(cam.clock.now(), timeout_s=3.0)
        second = cam.frame_after(first.host_time_s + 1e-6, timeout_s=3.0)
        assert first.image.shape == (720, 1280, 3)
        assert second.counter == first.counter + 1 + second.dropped_before
        assert 0.5 / 30 < second.host_time_s - first.host_time_s < 3.5 / 30
        if cfg.calibration_file:
            assert cam.camera_model.size == (1280, 720)
