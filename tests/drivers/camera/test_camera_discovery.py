"""USB discovery of Stereolabs cameras (pyusb) and the choice of the factory calibration file."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from drivers.camera.discovery import (
    STEREOLABS_VENDOR_ID,
    calibration_file_for,
    discover_zed_cameras,
)
from rigcore.errors import DeviceNotFound


@dataclass
class FakeUsb:
    idVendor: int
    idProduct: int
    serial: object = None
    bus: int = 2
    address: int = 5

    @property
    def serial_number(self):
        if isinstance(self.serial, Exception):
            raise self.serial
        return self.serial


def finder(*devs):
    return lambda: list(devs)


def test_video_and_sensor_functions_merge_into_one_camera():
    devs = finder(
        FakeUsb(STEREOLABS_VENDOR_ID, 0xF781, "28000017", address=7),  # ZED 2 sensor MCU
        FakeUsb(STEREOLABS_VENDOR_ID, 0xF780, "28000017", address=6),  # ZED 2 video
        FakeUsb(0x046D, 0x0825, "ABC"),  # a webcam of another vendor
    )
    cams = discover_zed_cameras(devs)
    assert len(cams) == 1
    c = cams[0]
    assert (c.model, c.serial, c.address, c.calibration_name) == ("ZED 2", "28000017", 6, "SN28000017.conf")
    assert set(c.product_ids) == {0xF780, 0xF781}


def test_unreadable_serial_is_reported_not_raised():
    cams = discover_zed_cameras(finder(FakeUsb(STEREOLABS_VENDOR_ID, 0xF582, PermissionError("Access denied"))))
    assert cams[0].serial is None and "udev" in cams[0].problem


def test_picks_the_calibration_file_of_the_connected_camera(tmp_path):
    (tmp_path / "SN1010.conf").write_text("[LEFT_CAM_FHD]\nfx=1\n")
    (tmp_path / "SN2020.conf").write_text("[LEFT_CAM_FHD]\nfx=1\n")
    path = calibration_file_for(tmp_path, find=finder(FakeUsb(STEREOLABS_VENDOR_ID, 0xF582, "SN2020")))
    assert path == tmp_path / "SN2020.conf"
    assert calibration_file_for(tmp_path, serial="1010") == tmp_path / "SN1010.conf"


def test_missing_or_ambiguous_cameras_and_files(tmp_path):
    (tmp_path / "SN1010.conf").write_text("x")
    with pytest.raises(DeviceNotFound, match=r"no factory calibration SN3030.conf .*found: SN1010.conf"):
        calibration_file_for(tmp_path, find=finder(FakeUsb(STEREOLABS_VENDOR_ID, 0xF880, "3030")))
    with pytest.raises(DeviceNotFound, match="no Stereolabs camera"):
        calibration_file_for(tmp_path, find=finder())
    with pytest.raises(DeviceNotFound, match="several Stereolabs cameras"):
        calibration_file_for(tmp_path, find=finder(FakeUsb(STEREOLABS_VENDOR_ID, 0xF880, "1"),
                                                   FakeUsb(STEREOLABS_VENDOR_ID, 0xF780, "2")))


def test_pyusb_without_backend_reports(monkeypatch):
    import usb.core

    def no_backend(*a, **k):
        raise usb.core.NoBackendError("No backend available")

    monkeypatch.setattr(usb.core, "find", no_backend)
    with pytest.raises(DeviceNotFound, match="libusb"):
        discover_zed_cameras()
