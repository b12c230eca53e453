"""labrig doctor: every verdict of every check from constructed facts; the command end to end.

The checks are pure functions of facts, so each situation (a controller without a
driver, a ZED on a USB 2 port, bodies under other names, a jittery clock...) is a
constructed :class:`RigFacts`. Two runs of the real gathering: the built-in
simulated rig (everything OK, the stage does not move) and a configuration naming
real devices that are absent (every device check FAIL or WARN with a hint, no
traceback).
"""

from __future__ import annotations

import dataclasses
import json
import math
import socket
from pathlib import Path

import numpy as np
import pytest

from labrig.doctor import checks as C
from labrig.doctor.facts import (
    CalibrationFacts,
    CameraFacts,
    DiskFacts,
    Failure,
    MocapFacts,
    PathAccess,
    RigFacts,
    SerialPortFact,
    StageFacts,
    UsbDeviceFact,
    UsbInterfaceFact,
    UsbListing,
    UserFacts,
)
from rigcore.config import RigConfig, from_dict

REPO = Path(__file__).resolve().parents[2]


def rig(**sections) -> RigConfig:
    return from_dict(RigConfig, sections)


REAL = rig(stage={"driver": "apt", "port": "/dev/ttyUSB0"},
           camera={"driver": "zed", "calibration_file": "/cal/SN12345.conf"},
           mocap={"driver": "natnet", "server_address": "192.168.1.2",
                  "local_address": "192.168.1.10"})
SIM = RigConfig()
USER = UserFacts("ann", ("ann",), ("ann",), False)


def rw(path: str, **kw) -> PathAccess:
    base = dict(resolved=path, exists=True, is_char_device=True, readable=True, writable=True,
                mode=0o660, owner="root", group="dialout")
    base.update(kw)
    return PathAccess(path, **base)


def thorlabs(driver: str | None = "ftdi_sio", ttys=("ttyUSB0",), serial="55000001",
             interfaces: bool = True) -> UsbDeviceFact:
    serial_driver = driver in ("ftdi_sio", "usbserial_generic")
    ifs = (UsbInterfaceFact("1-2:1.0", driver, ttys if serial_driver else ()),) if interfaces \
        else ()
    return UsbDeviceFact(0x0403, 0xFAF0, "2.00", 12.0, 1, 5, serial, "Thorlabs",
                         "Kinesis K10CR1", "1-2", ifs)


def zed(speed: float = 5000.0, pid: int = 0xF880, serial: str | None = "12345") -> UsbDeviceFact:
    return UsbDeviceFact(0x2B03, pid, "3.00" if speed >= 5000 else "2.10", speed, 2, 3, serial,
                         "Stereolabs", "ZED 2i", "2-1")


THORLABS_PORT = SerialPortFact("/dev/ttyUSB0", 0x0403, 0xFAF0, "55000001", "Thorlabs",
                               "Kinesis K10CR1", "Kinesis K10CR1")

#: the facts of a healthy real rig; each test breaks one thing
GOOD = RigFacts(
    user=USER,
    serial_ports=(THORLABS_PORT,),
    usb=UsbListing((thorlabs(), zed(), zed(pid=0xF881)), "sysfs"),
    stage=StageFacts(False, "/dev/ttyUSB0", rw("/dev/ttyUSB0"),
                     identity={"vendor": "Thorlabs", "model": "K10CR1", "serial_number": "55000001",
                               "firmware": "3.0.10", "stage_model": "K10CR1"},
                     status={"homed": True, "moving": False, "fault": None, "limit": None,
                             "position_deg": 12.5},
                     attempted=True, identify_s=0.01, counts_per_deg=409600 / 3),
    camera=CameraFacts(False, rw("/dev/video0", group="video"),
                       identity={"serial": "12345"},
                       calibration=CalibrationFacts("/cal/SN12345.conf", None,
                                                    loaded_from="/cal/SN12345.conf",
                                                    file_serial="12345",
                                                    sections=("LEFT_CAM_FHD",)),
                       frame_shape=(1080, 1920, 3), frames_in_window=30, window_s=1.0),
    mocap=MocapFacts(False, False, "192.168.1.10", "", (("eth0", "192.168.1.10"),), None,
                     "Motive", "3.1.0.0", "4.1", "4.1", "", ("cubesat", "camera_support"),
                     {"cubesat": True, "camera_support": True},
                     {"cubesat": 240, "camera_support": 240}, {"cubesat": 0, "camera_support": 0},
                     frames_in_window=120, window_s=1.0, frames=240,
                     echoes=tuple((t, t + 2e-4, t + 5.0 + 1e-4) for t in np.arange(16) * 0.1),
                     clock_source="echo"),
    disk=DiskFacts("/data", "/data", 50_000_000_000, True),
)


def with_(facts: RigFacts = GOOD, **sections) -> RigFacts:
    """``facts`` with some fields of some sections replaced: with_(stage={"error": ...})."""
    changes = {}
    for name, value in sections.items():
        if isinstance(value, dict):
            changes[name] = dataclasses.replace(getattr(facts, name), **value)
        else:
            changes[name] = value
    return dataclasses.replace(facts, **changes)


def verdict(check: C.Check, cfg: RigConfig, facts: RigFacts, status: str) -> C.Verdict:
    v = check(cfg, facts)
    assert v.status == status, f"{v.status}: {v.summary} / {v.hint}"
    if status != "OK":
        assert v.hint
    return v


# =========================================================================== verdict type


def test_verdict_needs_a_hint_unless_ok_and_a_known_status():
    with pytest.raises(ValueError, match="what to do"):
        C.Verdict("x", "WARN", "found")
    with pytest.raises(ValueError, match="status"):
        C.Verdict("x", "MAYBE", "found", "hint")
    assert C.Verdict("x", "OK", "fine").hint == ""


def test_good_facts_pass_every_check_and_ready_counts_fails_only():
    vs = C.run_checks(REAL, GOOD)
    assert [v.check for v in vs] == [n for n, _ in C.CHECKS]
    assert all(v.status == "OK" for v in vs), [(v.check, v.summary) for v in vs if v.status != "OK"]
    warn = [C.Verdict("a", "WARN", "w", "h"), C.Verdict("b", "OK", "o")]
    assert C.ready(warn) and not C.ready(warn, strict=True)
    assert not C.ready([*warn, C.Verdict("c", "FAIL", "f", "h")])


def test_a_check_that_breaks_is_a_fail_not_a_crash(monkeypatch):
    def broken(cfg, facts):
        raise KeyError("oops")

    monkeypatch.setattr(C, "CHECKS", (("broken", broken),))
    (v,) = C.run_checks(REAL, GOOD)
    assert v.status == "FAIL" and "KeyError" in v.summary and "--json" in v.hint


# =========================================================================== stage.port


def test_stage_port_ok_on_real_port_and_on_simulator_pty():
    verdict(C.check_stage_port, REAL, GOOD, "OK")
    sim = with_(stage=StageFacts(True, "/tmp/x/apt-sim", rw("/tmp/x/apt-sim", resolved="/dev/pts/3")))
    assert "pty" in verdict(C.check_stage_port, SIM, sim, "OK").summary


def test_stage_port_warns_when_the_port_is_another_device():
    ftdi = SerialPortFact("/dev/ttyUSB0", 0x0403, 0x6001, "A1", "FTDI", "FT232R", "FT232R USB UART")
    v = verdict(C.check_stage_port, REAL, with_(serial_ports=(ftdi,)), "WARN")
    assert "0403:6001" in v.summary
    zaber_cfg = rig(stage={"driver": "zaber", "port": "/dev/ttyUSB0", "model": "X-RSW60C"})
    assert "apt" in verdict(C.check_stage_port, zaber_cfg, GOOD, "WARN").hint


def test_stage_port_fails_when_unset_absent_or_not_a_tty_and_lists_controllers():
    unset = rig(stage={"driver": "apt"})
    v = verdict(C.check_stage_port, unset, with_(stage={"port_access": None}), "FAIL")
    assert "stage.port is not set" in v.summary and "/dev/ttyUSB0 (Thorlabs K10CR1" in v.hint
    gone = with_(stage={"port_access": PathAccess("/dev/ttyUSB3", "/dev/ttyUSB3")})
    v = verdict(C.check_stage_port, REAL, gone, "FAIL")
    assert "does not exist" in v.summary and "by-id" in v.hint and "/dev/ttyUSB0" in v.hint
    nothing = with_(gone, serial_ports=())
    assert "power" in verdict(C.check_stage_port, REAL, nothing, "FAIL").hint
    plain = with_(stage={"port_access": rw("/tmp/file", is_char_device=False)})
    assert "not a serial device" in verdict(C.check_stage_port, REAL, plain, "FAIL").summary


@pytest.mark.parametrize("group, user, says", [
    ("dialout", UserFacts("ann", ("ann",), ("ann",)), "usermod -aG dialout"),
    ("dialout", UserFacts("ann", ("ann",), ("ann", "dialout")), "log out"),
    ("uucp", UserFacts("ann", ("ann",), ("ann",)), "usermod -aG uucp"),
    ("root", UserFacts("ann", ("ann",), ("ann",)), "udev rule"),
])
def test_stage_port_fails_without_rights_with_the_group_hint(group, user, says):
    locked = with_(user=user, stage={"port_access": rw("/dev/ttyUSB0", readable=False,
                                                        writable=False, group=group, mode=0o660)})
    v = verdict(C.check_stage_port, REAL, locked, "FAIL")
    assert "may not" in v.summary and f"group {group}" in v.summary and says in v.hint


# =========================================================================== stage.usb_driver


def test_usb_driver_ok_when_bound_or_not_needed():
    v = verdict(C.check_stage_usb_driver, REAL, GOOD, "OK")
    assert "ftdi_sio" in v.summary and "/dev/ttyUSB0" in v.summary
    verdict(C.check_stage_usb_driver, SIM, GOOD, "OK")
    zaber_cfg = rig(stage={"driver": "zaber", "port": "/dev/ttyUSB0", "model": "X-RSW60C"})
    verdict(C.check_stage_usb_driver, zaber_cfg, GOOD, "OK")
    unlisted = with_(usb=UsbListing((), "none", "no /sys"))
    assert "exists" in verdict(C.check_stage_usb_driver, REAL, unlisted, "OK").summary


def test_usb_driver_warns_on_partial_knowledge():
    no_ctrl = with_(usb=UsbListing((zed(),), "sysfs"))
    assert "0403:faf0" in verdict(C.check_stage_usb_driver, REAL, no_ctrl, "WARN").summary
    two = with_(usb=UsbListing((thorlabs(), thorlabs(serial="55000002", interfaces=False)),
                               "sysfs"))
    v = verdict(C.check_stage_usb_driver, REAL, two, "WARN")
    assert "55000001" in v.summary and "55000002" in v.summary


def test_usb_driver_fails_unbound_with_the_udev_rule():
    unbound = with_(usb=UsbListing((thorlabs(driver=None),), "sysfs"))
    v = verdict(C.check_stage_usb_driver, REAL, unbound, "FAIL")
    assert "no driver" in v.summary
    assert "new_id" in v.hint and 'ATTR{idProduct}=="faf0"' in v.hint and "modprobe" in v.hint


@pytest.mark.parametrize("driver, says", [("usbfs", "libusb"), ("ftdi_foo", "ftdi_foo")])
def test_usb_driver_fails_when_claimed_by_something_else(driver, says):
    other = with_(usb=UsbListing((thorlabs(driver=driver),), "sysfs"))
    v = verdict(C.check_stage_usb_driver, REAL, other, "FAIL")
    assert says in v.summary


def test_usb_driver_fails_with_no_controller_or_no_listing_and_no_port():
    gone = with_(usb=UsbListing((), "sysfs"), stage={"port_access": PathAccess("/dev/ttyUSB0")})
    assert "power supply" in verdict(C.check_stage_usb_driver, REAL, gone, "FAIL").hint
    blind = with_(gone, usb=UsbListing((), "none", "no /sys/bus/usb"))
    v = verdict(C.check_stage_usb_driver, REAL, blind, "FAIL")
    assert "no /sys/bus/usb" in v.summary and "container" in v.hint


# =========================================================================== stage.identify


def test_identify_ok_slow_and_failures():
    v = verdict(C.check_stage_identify, REAL, GOOD, "OK")
    assert "K10CR1" in v.summary and "55000001" in v.summary and "3.0.10" in v.summary
    slow = with_(stage={"identify_s": 1.5})  # stage.timeout_s 2 s
    assert "hubs" in verdict(C.check_stage_identify, REAL, slow, "WARN").hint
    mute = with_(stage={"identity": None, "error": Failure("DeviceTimeout", "no reply")})
    assert "powered" in verdict(C.check_stage_identify, REAL, mute, "FAIL").hint
    garbage = with_(stage={"identity": None, "error": Failure("ProtocolError", "bad bytes")})
    assert "stage.driver" in verdict(C.check_stage_identify, REAL, garbage, "FAIL").hint
    never = with_(stage={"identity": None, "attempted": False,
                         "error": Failure("DeviceNotFound", "/dev/ttyUSB0 does not exist")})
    assert "not asked" in verdict(C.check_stage_identify, REAL, never, "FAIL").summary


# =========================================================================== stage.state


def test_state_ok_homed_or_homing_allowed():
    assert "homed at 12.500" in verdict(C.check_stage_state, REAL, GOOD, "OK").summary
    unhomed = with_(stage={"status": {**GOOD.stage.status, "homed": False}})
    assert "homes it first" in verdict(C.check_stage_state, REAL, unhomed, "OK").summary


def test_state_warns_on_limit_or_foreign_motion():
    limit = with_(stage={"status": {**GOOD.stage.status, "limit": "forward"}})
    assert "forward limit" in verdict(C.check_stage_state, REAL, limit, "WARN").summary
    moving = with_(stage={"status": {**GOOD.stage.status, "moving": True}})
    verdict(C.check_stage_state, REAL, moving, "WARN")


def test_state_fails_on_fault_no_homing_or_no_status():
    fault = with_(stage={"status": {**GOOD.stage.status, "fault": "motion error"}})
    assert "motion error" in verdict(C.check_stage_state, REAL, fault, "FAIL").summary
    no_home = dataclasses.replace(REAL, stage=dataclasses.replace(REAL.stage, allow_homing=False))
    unhomed = with_(stage={"status": {**GOOD.stage.status, "homed": False}})
    assert "allow_homing" in verdict(C.check_stage_state, no_home, unhomed, "FAIL").hint
    verdict(C.check_stage_state, REAL, with_(stage={"status": None}), "FAIL")


# =========================================================================== stage.trigger


def test_trigger_exact_inexact_unknown():
    assert "114688" in verdict(C.check_stage_trigger, REAL, GOOD, "OK").summary
    prm = with_(stage={"counts_per_deg": 1919.64})
    v = verdict(C.check_stage_trigger, REAL, prm, "WARN")
    assert f"{0.84 * 1919.64:.4f} counts" in v.summary and "multiple of" in v.hint
    verdict(C.check_stage_trigger, REAL, with_(stage={"counts_per_deg": None}), "FAIL")


# =========================================================================== camera.usb


def test_camera_usb_ok_on_usb3_or_simulated():
    v = verdict(C.check_camera_usb, REAL, GOOD, "OK")
    assert "5000 Mb/s" in v.summary and "12345" in v.summary
    verdict(C.check_camera_usb, SIM, with_(usb=UsbListing()), "OK")


def test_camera_usb2_is_a_warning_when_the_mode_fits_and_a_failure_when_not():
    usb2 = with_(usb=UsbListing((zed(480.0),), "sysfs"))
    v = verdict(C.check_camera_usb, REAL, usb2, "FAIL")  # HD1080 at 30 fps: ~2 Gb/s
    assert "USB 2" in v.summary and "1991 Mb/s" in v.summary and "USB 3 port" in v.hint
    vga = dataclasses.replace(REAL, camera=dataclasses.replace(REAL.camera, mode="VGA", fps=15))
    assert "fits" in verdict(C.check_camera_usb, vga, usb2, "WARN").summary


def test_camera_usb_warns_with_two_cameras_and_fails_without_any():
    two = with_(usb=UsbListing((zed(), zed(serial="777")), "sysfs"))
    assert "2 ZED" in verdict(C.check_camera_usb, REAL, two, "WARN").summary
    none = with_(usb=UsbListing((thorlabs(),), "sysfs"))
    assert "lsusb -d 2b03:" in verdict(C.check_camera_usb, REAL, none, "FAIL").hint
    sensors_only = with_(usb=UsbListing((zed(pid=0xF881),), "sysfs"))
    verdict(C.check_camera_usb, REAL, sensors_only, "FAIL")
    verdict(C.check_camera_usb, REAL, with_(usb=UsbListing((), "none", "no bus")), "FAIL")


# =========================================================================== camera.calibration


def _cal(**kw) -> RigFacts:
    return with_(camera={"calibration": dataclasses.replace(GOOD.camera.calibration, **kw)})


DIR_CFG = dataclasses.replace(REAL, camera=dataclasses.replace(
    REAL.camera, calibration_file=None, calibration_dir="/cal"))


def test_calibration_ok_matching_file_folder_or_simulated():
    assert "SN12345" in verdict(C.check_camera_calibration, REAL, GOOD, "OK").summary
    in_dir = _cal(calibration_file=None, calibration_dir="/cal", dir_exists=True,
                  dir_listing=("SN12345.conf", "SN999.conf"))
    verdict(C.check_camera_calibration, DIR_CFG, in_dir, "OK")
    sim = with_(camera={"calibration": CalibrationFacts(builtin=True),
                        "identity": {"serial": "10000000"}})
    assert "10000000" in verdict(C.check_camera_calibration, SIM, sim, "OK").summary


def test_calibration_warns_when_the_camera_serial_cannot_confirm_it():
    anonymous = with_(usb=UsbListing((zed(serial=None),), "sysfs"))
    verdict(C.check_camera_calibration, REAL, anonymous, "WARN")


def test_calibration_fails_missing_wrong_or_broken():
    none_cfg = dataclasses.replace(REAL, camera=dataclasses.replace(REAL.camera,
                                                                    calibration_file=None))
    v = verdict(C.check_camera_calibration, none_cfg, _cal(calibration_file=None), "FAIL")
    assert "calib.stereolabs.com/?SN=12345" in v.hint
    no_dir = _cal(calibration_file=None, calibration_dir="/cal", dir_exists=False)
    assert "does not exist" in verdict(C.check_camera_calibration, DIR_CFG, no_dir, "FAIL").summary
    not_there = _cal(calibration_file=None, calibration_dir="/cal", dir_exists=True,
                     dir_listing=("SN999.conf",))
    v = verdict(C.check_camera_calibration, DIR_CFG, not_there, "FAIL")
    assert "no SN12345.conf" in v.summary and "SN999.conf" in v.summary
    anonymous = with_(not_there, usb=UsbListing((zed(serial=None),), "sysfs"))
    verdict(C.check_camera_calibration, DIR_CFG, anonymous, "FAIL")
    broken = _cal(load_error=Failure("CalibrationError", "line 3: damaged"))
    assert "damaged" in verdict(C.check_camera_calibration, REAL, broken, "FAIL").summary
    no_mode = _cal(model_error=Failure("CalibrationError", "section [LEFT_CAM_FHD] is missing"))
    verdict(C.check_camera_calibration, REAL, no_mode, "FAIL")
    other = _cal(file_serial="999", loaded_from="/cal/SN999.conf")
    v = verdict(C.check_camera_calibration, REAL, other, "FAIL")
    assert "SN999" in v.summary and "SN12345" in v.summary


# =========================================================================== camera.stream


def test_stream_ok_at_rate():
    assert "30.0 fps" in verdict(C.check_camera_stream, REAL, GOOD, "OK").summary


def test_stream_warns_slow_or_dropping():
    slow = with_(camera={"frames_in_window": 24})
    assert "24.0 fps" in verdict(C.check_camera_stream, REAL, slow, "WARN").summary
    drops = with_(camera={"dropped_in_window": 2})
    assert "2 frame(s) dropped" in verdict(C.check_camera_stream, REAL, drops, "WARN").summary


def test_stream_fails_with_the_right_hint():
    opened = {"open_error": Failure("DeviceNotFound", "cannot open the ZED")}
    no_node = with_(camera={**opened, "video_node": PathAccess("/dev/video0")})
    assert "v4l2-ctl" in verdict(C.check_camera_stream, REAL, no_node, "FAIL").hint
    locked = with_(camera={**opened, "video_node": rw("/dev/video0", group="video",
                                                      readable=False, writable=False)})
    assert "usermod -aG video" in verdict(C.check_camera_stream, REAL, locked, "FAIL").hint
    busy = with_(camera=opened)
    assert "ZED Explorer" in verdict(C.check_camera_stream, REAL, busy, "FAIL").hint
    nothing = with_(camera={"frame_error": Failure("DeviceTimeout", "no frame after t=1")})
    verdict(C.check_camera_stream, REAL, nothing, "FAIL")
    wrong = with_(camera={"frame_shape": (720, 1280, 3)})
    assert "(1080, 1920, 3)" in verdict(C.check_camera_stream, REAL, wrong, "FAIL").summary
    verdict(C.check_camera_stream, REAL, with_(camera={"frames_in_window": 0}), "FAIL")
    verdict(C.check_camera_stream, REAL, with_(camera={"frames_in_window": 10}), "FAIL")


# =========================================================================== mocap.server


def test_mocap_server_ok_version_note_and_failures():
    assert "Motive 3.1.0.0" in verdict(C.check_mocap_server, REAL, GOOD, "OK").summary
    note = with_(mocap={"version_note": "cannot switch", "streaming_version": "3.1"})
    assert "mocap.version to 3.1" in verdict(C.check_mocap_server, REAL, note, "WARN").hint
    silent = with_(mocap={"server_app": "", "error": Failure("DeviceTimeout", "no answer")})
    v = verdict(C.check_mocap_server, REAL, silent, "FAIL")
    assert "Transmission Type Unicast" in v.hint and "1510" in v.hint and "firewall" in v.hint
    old = with_(silent, mocap={"error": Failure("ProtocolError", "version 2.9")})
    assert "NatNet version" in verdict(C.check_mocap_server, REAL, old, "FAIL").hint
    # a server that answers with garbage is not "no answer"
    garbage = with_(silent, mocap={"malformed": 3})
    v = verdict(C.check_mocap_server, REAL, garbage, "FAIL")
    assert "not NatNet" in v.summary and "3 datagram" in v.summary
    assert v.summary.startswith("NatNet server") and "answers, but" in v.summary
    assert "another program" in v.hint


def test_stage_port_says_when_the_serial_ports_cannot_be_listed():
    unset = rig(stage={"driver": "apt"})
    facts = with_(stage={"port_access": None}, serial_ports=(),
                  serial_ports_error="pyserial: permission denied")
    v = verdict(C.check_stage_port, unset, facts, "FAIL")
    assert "could not be listed (pyserial: permission denied)" in v.hint


# =========================================================================== mocap.bodies


def test_mocap_bodies_ok_lossy_missing_untracked():
    assert "100.0%" in verdict(C.check_mocap_bodies, REAL, GOOD, "OK").summary
    lossy = with_(mocap={"untracked": {"cubesat": 24, "camera_support": 0}})
    assert "10.0%" in verdict(C.check_mocap_bodies, REAL, lossy, "WARN").summary
    renamed = with_(mocap={"described_bodies": ("CubeSat", "camera_support", "wand")})
    v = verdict(C.check_mocap_bodies, REAL, renamed, "FAIL")
    assert "'cubesat'" in v.summary and "CubeSat, camera_support, wand" in v.summary
    assert "mocap.target_body" in v.hint
    hidden = with_(mocap={"tracked_now": {"cubesat": True, "camera_support": False}})
    assert "three cameras" in verdict(C.check_mocap_bodies, REAL, hidden, "FAIL").hint
    verdict(C.check_mocap_bodies, REAL, with_(mocap={"server_app": ""}), "FAIL")
    no_frames = with_(mocap={"frames": 0, "samples": {}, "untracked": {}})
    assert "mocap.stream" in verdict(C.check_mocap_bodies, REAL, no_frames, "FAIL").hint


# =========================================================================== mocap.stream


def test_mocap_stream_ok_and_warnings():
    assert "120 Hz" in verdict(C.check_mocap_stream, REAL, GOOD, "OK").summary
    slow = with_(mocap={"frames_in_window": 100})
    assert "rate_hz" in verdict(C.check_mocap_stream, REAL, slow, "WARN").hint
    # the server's own rate wins over arrivals that bunch up behind a busy host
    bunched = with_(mocap={"frames_in_window": 170, "server_rate_hz": 120.0})
    verdict(C.check_mocap_stream, REAL, bunched, "OK")
    other_rate = with_(mocap={"server_rate_hz": 100.0})
    assert "100 Hz" in verdict(C.check_mocap_stream, REAL, other_rate, "WARN").summary
    lossy = with_(mocap={"missing": 12})
    assert "rmem_max" in verdict(C.check_mocap_stream, REAL, lossy, "WARN").hint
    garbled = with_(mocap={"malformed": 3})
    verdict(C.check_mocap_stream, REAL, garbled, "WARN")


def test_mocap_stream_fails_wrong_interface_no_frames_or_not_checked():
    away = with_(mocap={"local_address_error": "Cannot assign requested address"})
    v = verdict(C.check_mocap_stream, REAL, away, "FAIL")
    assert "not an address" in v.summary and "eth0 192.168.1.10" in v.hint
    mc = dataclasses.replace(REAL, mocap=dataclasses.replace(REAL.mocap, multicast=True))
    quiet = with_(mocap={"frames": 0, "frames_in_window": 0,
                         "error": Failure("DeviceTimeout", "no frame within 2 s")})
    v = verdict(C.check_mocap_stream, mc, quiet, "FAIL")
    assert "multicast 239.255.42.99:1511" in v.summary and "IGMP" in v.hint
    stopped = with_(mocap={"frames_in_window": 0})
    assert "stopped" in verdict(C.check_mocap_stream, REAL, stopped, "FAIL").summary
    verdict(C.check_mocap_stream, REAL, with_(mocap={"server_app": ""}), "FAIL")


# =========================================================================== mocap.clock


def _echoes(n: int, offset_s: float, jitter_s: float, drift_ppm: float = 0.0, rtt_s=2e-4,
            seed: int = 0):
    rng = np.random.default_rng(seed)
    h0 = np.arange(n) * 0.5
    h1 = h0 + rtt_s + rng.exponential(rtt_s, n)
    mid = 0.5 * (h0 + h1)
    server = mid + offset_s + drift_ppm * 1e-6 * mid + rng.normal(0, jitter_s, n)
    return tuple(zip(h0.tolist(), h1.tolist(), server.tolist(), strict=True))


def test_clock_stats_recover_offset_and_jitter_through_drift():
    echoes = _echoes(200, 1234.5, 3e-4, drift_ppm=80.0)
    s = C.clock_stats(echoes)
    assert s.samples == 200
    newest_mid = 0.5 * (echoes[-1][0] + echoes[-1][1])
    # the offset now (after 8 ms of drift), to a fraction of the jitter
    assert s.offset_s == pytest.approx(1234.5 + 80e-6 * newest_mid, abs=1e-4)
    assert s.jitter_s == pytest.approx(3e-4, rel=0.15)  # the 8 ms drift is removed
    assert s.min_rtt_s >= 2e-4 and s.median_rtt_s > s.min_rtt_s
    assert C.clock_stats(()) is None
    assert C.clock_stats([(1.0, 0.5, 2.0)]) is None  # a negative round trip is no sample


def test_mocap_clock_verdicts():
    v = verdict(C.check_mocap_clock, REAL, GOOD, "OK")
    assert "offset +5.000" in v.summary and "deg" in v.summary
    period = 1 / 120
    warn = with_(mocap={"echoes": _echoes(40, 5.0, 0.5 * period)})
    assert "large" in verdict(C.check_mocap_clock, REAL, warn, "WARN").summary
    # a few replies that queued behind other traffic (late, skewed) do not make it jittery
    queued = list(_echoes(40, 5.0, 5e-5))
    queued[::8] = [(h0, h0 + 0.03, s + 0.015) for h0, _, s in queued[::8]]
    verdict(C.check_mocap_clock, REAL, with_(mocap={"echoes": tuple(queued)}), "OK")
    # ... but a network that delays most of them is worth a warning
    slow = with_(mocap={"echoes": _echoes(40, 5.0, 5e-5, rtt_s=6e-3)})
    assert "wired" in verdict(C.check_mocap_clock, REAL, slow, "WARN").hint
    few = with_(mocap={"echoes": GOOD.mocap.echoes[:2]})
    verdict(C.check_mocap_clock, REAL, few, "WARN")
    one_way = with_(mocap={"echoes": (), "clock_source": "one-way"})
    assert "echo" in verdict(C.check_mocap_clock, REAL, one_way, "WARN").summary
    bad = with_(mocap={"echoes": _echoes(40, 5.0, 3 * period)})
    assert "wired" in verdict(C.check_mocap_clock, REAL, bad, "FAIL").hint
    verdict(C.check_mocap_clock, REAL, with_(mocap={"echoes": (), "clock_source": None}), "FAIL")
    verdict(C.check_mocap_clock, REAL, with_(mocap={"server_app": ""}), "FAIL")


# =========================================================================== disk


def test_sweep_bytes_from_the_configuration():
    total, per_image, frames = C.sweep_bytes(REAL)
    assert frames == 429  # 360 / 0.84, rounded up
    assert per_image == int(1920 * 1080 * 3 * 0.55)  # ~3.4 MB per PNG
    assert 429 * per_image < total < 429 * per_image * 1.05  # plus the streams
    tiff = dataclasses.replace(REAL, camera=dataclasses.replace(REAL.camera, image_format="tiff"))
    assert C.sweep_bytes(tiff)[1] == 1920 * 1080 * 3
    assert C.sweep_bytes(REAL, encoded_frame_bytes=1_000_000)[1] == 1_000_000


def test_disk_verdicts():
    need = C.sweep_bytes(REAL)[0]
    assert "room for" in verdict(C.check_disk, REAL, GOOD, "OK").summary
    tight = with_(disk={"free_bytes": int(1.5 * need)})
    assert "one sweep only" in verdict(C.check_disk, REAL, tight, "WARN").summary
    full = with_(disk={"free_bytes": need // 2})
    verdict(C.check_disk, REAL, full, "FAIL")
    verdict(C.check_disk, REAL, with_(disk={"writable": False}), "FAIL")
    verdict(C.check_disk, REAL, with_(disk={"free_bytes": None, "error": "EIO"}), "FAIL")


# =========================================================================== gathering pieces


def _sysfs_device(root: Path, name: str, vid: int, pid: int, speed: str, version: str,
                  serial: str | None, iface_driver: str | None = None, tty: str | None = None):
    dev = root / "devices" / "pci0000:00" / name
    dev.mkdir(parents=True)
    for key, value in (("idVendor", f"{vid:04x}"), ("idProduct", f"{pid:04x}"),
                       ("speed", speed), ("version", version), ("busnum", "1"), ("devnum", "4")):
        (dev / key).write_text(value + "\n")
    if serial is not None:
        (dev / "serial").write_text(serial + "\n")
    iface = dev / f"{name}:1.0"
    iface.mkdir()
    if iface_driver:
        drv = root / "bus" / "usb" / "drivers" / iface_driver
        drv.mkdir(parents=True, exist_ok=True)
        (iface / "driver").symlink_to(drv)
    if tty:
        (iface / tty / "tty" / tty).mkdir(parents=True)
    links = root / "bus" / "usb" / "devices"
    links.mkdir(parents=True, exist_ok=True)
    (links / name).symlink_to(dev)
    (links / f"{name}:1.0").symlink_to(iface)


def test_sysfs_listing_gives_ids_speed_driver_and_tty(tmp_path):
    from labrig.doctor.gather import list_usb_sysfs

    _sysfs_device(tmp_path, "1-2", 0x0403, 0xFAF0, "12", " 2.00", "55000001", "ftdi_sio",
                  "ttyUSB0")
    _sysfs_device(tmp_path, "2-1", 0x2B03, 0xF880, "480", " 2.10", None)
    listing = list_usb_sysfs(tmp_path)
    assert listing.source == "sysfs"
    ctrl, cam = listing.devices
    assert (ctrl.vendor_id, ctrl.product_id, ctrl.serial, ctrl.speed_mbps) == (
        0x0403, 0xFAF0, "55000001", 12.0)
    assert ctrl.interfaces == (UsbInterfaceFact("1-2:1.0", "ftdi_sio", ("ttyUSB0",)),)
    assert cam.bcd_usb == "2.10" and cam.interfaces[0].driver is None
    facts = with_(usb=listing)
    assert C.check_stage_usb_driver(REAL, facts).status == "OK"
    assert C.check_camera_usb(REAL, facts).status == "FAIL"  # a ZED on USB 2 at HD1080
    assert list_usb_sysfs(tmp_path / "nothing").source == "none"


def test_disk_facts_use_the_nearest_existing_folder(tmp_path):
    from labrig.doctor.gather import gather_disk, path_access

    d = gather_disk(tmp_path / "not" / "yet")
    assert d.checked_dir == str(tmp_path) and d.free_bytes > 0 and d.writable
    a = path_access(tmp_path / "absent")
    assert not a.exists and not a.readable
    assert path_access(tmp_path).exists and not path_access(tmp_path).is_char_device


# =========================================================================== the command


def _lines(text: str) -> dict[str, str]:
    """check name -> status, from the report."""
    out = {}
    names = {n for n, _ in C.CHECKS}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0] in C.STATUSES and parts[1] in names:
            out[parts[1]] = parts[0]
    return out


def test_doctor_passes_on_the_builtin_simulated_rig(tmp_path, capsys):
    from labrig.cli import main

    assert main(["doctor", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    status = _lines(out)
    assert status == {n: "OK" for n, _ in C.CHECKS}, out
    assert "the rig is ready" in out


def test_doctor_reads_the_simulated_rig_without_moving_the_stage(tmp_path):
    from labrig.acquire import make_world
    from labrig.doctor import diagnose

    world = make_world(SIM)
    angle0, homed0 = world.stage_angle_rad(), world.stage.homed
    report = diagnose(SIM, tmp_path, world=world, window_s=0.5)
    assert report.ready, [(v.check, v.summary) for v in report.verdicts if v.status != "OK"]
    assert world.stage_angle_rad() == angle0 and world.stage.homed == homed0
    assert not world.stage.is_moving()
    f = report.facts
    assert f.stage.identity["model"] == "K10CR1" and f.stage.port_access.exists
    assert f.camera.frame_shape == (1080, 1920, 3) and f.camera.encoded_frame_bytes > 0
    assert set(f.mocap.described_bodies) >= {"cubesat", "camera_support"}
    assert len(f.mocap.echoes) >= 4 and f.mocap.clock_source == "echo"
    # the frames exposed in the counting window (0.5 s of the world clock, and however long
    # the host took around it) at the configured rates, to the window's rounding to a frame
    # (and, for the mocap, its clock estimate's error, well under a frame on loopback)
    dt = f.camera.window_s
    assert dt >= 0.5 and f.mocap.window_s == dt
    assert f.camera.frames_in_window == pytest.approx(SIM.camera.fps * dt, abs=1)
    assert f.camera.dropped_in_window == 0
    assert f.mocap.frames_in_window == pytest.approx(SIM.mocap.rate_hz * dt, abs=2)
    assert f.mocap.server_rate_hz == pytest.approx(120, rel=0.05)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _absent_rig(tmp_path: Path) -> Path:
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(
        "name: lab-rig\n"
        f"stage: {{driver: apt, port: {tmp_path / 'ttyUSB-absent'}, model: K10CR1}}\n"
        f"camera: {{driver: zed, device: {tmp_path / 'video-absent'}, "
        f"calibration_dir: {tmp_path / 'zed-calibration'}}}\n"
        f"mocap: {{driver: natnet, server_address: 127.0.0.1, local_address: 127.0.0.1, "
        f"command_port: {_free_udp_port()}, timeout_s: 0.5}}\n")
    return cfg


def test_doctor_reports_absent_devices_plainly(tmp_path, capsys, monkeypatch):
    from labrig.cli import main
    from labrig.doctor import gather

    # a bus with nothing on it, whatever the test machine has plugged in
    (tmp_path / "sys" / "bus" / "usb" / "devices").mkdir(parents=True)
    monkeypatch.setattr(gather, "list_usb", lambda root="/sys": gather.list_usb_sysfs(
        tmp_path / "sys"))
    cfg = _absent_rig(tmp_path)
    assert main(["doctor", "--config", str(cfg), "--out", str(tmp_path)]) == 3  # device error
    captured = capsys.readouterr()
    assert "Traceback" not in captured.out + captured.err
    status = _lines(captured.out)
    assert set(status) == {n for n, _ in C.CHECKS}
    config_only = {"stage.trigger", "disk"}  # need no device
    for name, st in status.items():
        assert st in (("OK",) if name in config_only else ("WARN", "FAIL")), (name, st)
    assert "the rig is NOT ready" in captured.out
    # every non-OK line is followed by what to do
    assert captured.out.count("-> ") == sum(st != "OK" for st in status.values())


def test_doctor_json_holds_facts_and_verdicts(tmp_path, capsys):
    from labrig.cli import main

    cfg = _absent_rig(tmp_path)
    assert main(["doctor", "--config", str(cfg), "--out", str(tmp_path), "--json"]) == 3
    data = json.loads(capsys.readouterr().out)
    assert data["ready"] is False
    assert [v["check"] for v in data["verdicts"]] == [n for n, _ in C.CHECKS]
    assert data["facts"]["stage"]["port_access"]["exists"] is False
    assert data["facts"]["mocap"]["error"]["kind"] in ("DeviceTimeout", "DeviceNotFound")
    assert math.isfinite(data["facts"]["disk"]["free_bytes"])


def test_doctor_on_a_natnet_server_with_other_body_names_and_no_echo(tmp_path):
    """The real mocap driver against a NatNet server on loopback: facts, not an exception."""
    from drivers.mocap.sim import NatNetSimulator, SimBody
    from labrig.doctor import diagnose
    from rigcore import geometry as g

    bodies = [SimBody(5, "CubeSat", lambda t: g.translation([0, 0, 1.0])),
              SimBody(6, "camera_support", lambda t: np.eye(4))]
    with NatNetSimulator(bodies, rate_hz=100, rng=1, answer_echo=False) as sim:
        cfg = rig(stage={"driver": "apt", "port": str(tmp_path / "ttyUSB-absent")},
                  camera={"driver": "zed", "device": str(tmp_path / "video-absent")},
                  mocap={"driver": "natnet", "command_port": sim.command_port,
                         "rate_hz": 100.0, "timeout_s": 1.0})
        report = diagnose(cfg, tmp_path, window_s=0.5)
    v = {x.check: x for x in report.verdicts}
    assert v["mocap.server"].status == "OK" and "Motive" in v["mocap.server"].summary
    assert v["mocap.bodies"].status == "FAIL" and "CubeSat" in v["mocap.bodies"].summary
    assert v["mocap.stream"].status == "OK", v["mocap.stream"].summary
    assert v["mocap.clock"].status == "WARN" and "one-way" in v["mocap.clock"].summary
    m = report.facts.mocap
    assert m.window_s >= 0.5 and m.frames_in_window == pytest.approx(100 * m.window_s, abs=2)
    assert report.facts.mocap.server_rate_hz == pytest.approx(100, rel=0.05)


def test_the_operator_guide_carries_the_rules_the_doctor_prints():
    guide = (REPO / "docs" / "operator-guide.md").read_text(encoding="utf-8")
    for rule in (C.THORLABS_UDEV_RULES + C.ZED_UDEV_RULES).splitlines():
        if rule and not rule.startswith("#"):
            assert rule in guide, rule
    for name, _ in C.CHECKS:
        assert f"`{name}`" in guide, name
    for image in ("sim_full_frame.png", "sim_calibration.png"):
        assert f"images/{image}" in guide
