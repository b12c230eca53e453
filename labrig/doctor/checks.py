"""The checks of ``labrig doctor``: pure functions from gathered facts to a verdict.

Each check takes the rig configuration and the :class:`~labrig.doctor.facts.RigFacts`
and returns one :class:`Verdict` (``OK``, ``WARN`` or ``FAIL``, what was found and,
unless OK, what to do). No check touches the system or a device: the facts say
everything (:mod:`labrig.doctor.gather` collects them), so every verdict is tested
with constructed facts.

A check that does not apply to the configured rig (the USB link of a simulated
camera) is ``OK`` and says why it was not needed; a check whose facts could not be
gathered because an earlier step failed is ``FAIL`` and points at that step.

The checks, in the order printed (:data:`CHECKS`):

==================== ========================================================
``stage.port``       the stage's serial port is present, readable and writable
``stage.usb_driver`` the Thorlabs controller (FTDI, ``0403:faf0``) is bound to a
                     serial driver (``ftdi_sio``)
``stage.identify``   the controller answers its identification request
``stage.state``      no fault or limit; homed, or homing allowed
``stage.trigger``    the frame step is a whole number of encoder counts
``camera.usb``       a ZED (USB vendor ``0x2b03``) on a USB 3 link
``camera.calibration`` its factory calibration ``SN<serial>.conf``
``camera.stream``    frames in the configured mode at the configured rate
``mocap.server``     the NatNet server answers; protocol version
``mocap.bodies``     the configured rigid bodies are streamed and tracked
``mocap.stream``     frames arrive on the chosen transport and interface
``mocap.clock``      host-to-mocap clock offset and its jitter
``disk``             free space for a full sweep at the configured image format
==================== ========================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from drivers.camera.discovery import STEREOLABS_PRODUCTS, discover_zed_cameras
from drivers.camera.zed import ZED_MODES
from drivers.stage.base import quantize_step
from labrig.acquire import frame_count
from labrig.cli.devices import discover
from labrig.doctor.facts import PathAccess, RigFacts, SerialPortFact, UsbDeviceFact, UserFacts
from rigcore.config import RigConfig

Status = Literal["OK", "WARN", "FAIL"]
STATUSES: tuple[str, ...] = ("OK", "WARN", "FAIL")

#: Thorlabs APT controllers: an FTDI chip with Thorlabs' own product id. The Linux
#: ftdi_sio driver lists it (``FTDI_THORLABS_PID`` in ftdi_sio_ids.h), so it binds
#: unless the module is missing, blacklisted or the device was claimed by a program.
THORLABS_FTDI = (0x0403, 0xFAF0)
STEREOLABS_VENDOR_ID = 0x2B03

#: the udev rules that make a Thorlabs controller a serial port this user may open:
#: load ftdi_sio and teach it the product id (for kernels without it), then give the
#: tty to the serial group with a stable name. Arch and some others call the group uucp.
THORLABS_UDEV_RULES = (
    "# /etc/udev/rules.d/99-labrig-thorlabs.rules\n"
    "# Thorlabs APT controllers (FTDI chip, product id 0403:faf0): bind ftdi_sio to them\n"
    'ACTION=="add", SUBSYSTEM=="usb", ATTR{idVendor}=="0403", ATTR{idProduct}=="faf0", '
    'RUN+="/sbin/modprobe ftdi_sio", '
    "RUN+=\"/bin/sh -c 'echo 0403 faf0 > /sys/bus/usb-serial/drivers/ftdi_sio/new_id || true'\"\n"
    "# ... and let the dialout group open the port, also as /dev/thorlabs-<serial number>\n"
    'SUBSYSTEM=="tty", ATTRS{idVendor}=="0403", ATTRS{idProduct}=="faf0", '
    'GROUP="dialout", MODE="0660", SYMLINK+="thorlabs-$attr{serial}"\n'
)

#: the udev rule that lets the video group read a Stereolabs camera's USB descriptors
#: and sensors (the ZED SDK installs an equivalent 99-slabs.rules)
ZED_UDEV_RULES = (
    "# /etc/udev/rules.d/99-labrig-zed.rules\n"
    "# Stereolabs cameras (USB vendor 2b03): descriptors and sensors for the video group\n"
    'SUBSYSTEM=="usb", ATTR{idVendor}=="2b03", GROUP="video", MODE="0660"\n'
    'KERNEL=="hidraw*", ATTRS{idVendor}=="2b03", GROUP="video", MODE="0660"\n'
)

THORLABS_DRIVER_FIX = (
    "load the driver and teach it the id: `sudo modprobe ftdi_sio && echo 0403 faf0 | sudo tee "
    "/sys/bus/usb-serial/drivers/ftdi_sio/new_id`; to make it permanent install this udev rule "
    "(docs/operator-guide.md, 'udev rules'), then `sudo udevadm control --reload-rules` and "
    "re-plug the controller:\n" + THORLABS_UDEV_RULES
)

#: what a link carries in practice (bulk transfers, protocol overhead), Mb/s
USB2_USABLE_MBPS = 280.0
USB3_LINK_MBPS = 5000.0

#: PNG of a 1920 x 1080 colour camera frame is about 3.4 MB (sensor noise defeats most
#: compression; the fast encoder's size on the simulated rig's frames, sessions.images):
#: 0.55 of the raw bytes. TIFF: counted uncompressed (an upper bound).
NOMINAL_COMPRESSION = {"png": 0.55, "tiff": 1.0}
#: bytes of one row of the mocap stream (per body per NatNet frame), of the stage
#: stream and of frames.csv (session-format.md), rounded up
MOCAP_ROW_BYTES = 200
STAGE_ROW_BYTES = 80
FRAME_ROW_BYTES = 700


@dataclass(frozen=True)
class Verdict:
    """The outcome of one check: ``status``, what was found, and (unless OK) what to do."""

    check: str
    status: Status
    summary: str
    hint: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")
        if self.status != "OK" and not self.hint:
            raise ValueError(f"a {self.status} verdict of {self.check} must say what to do")


def _ok(check: str, summary: str) -> Verdict:
    return Verdict(check, "OK", summary)


def _warn(check: str, summary: str, hint: str) -> Verdict:
    return Verdict(check, "WARN", summary, hint)


def _fail(check: str, summary: str, hint: str) -> Verdict:
    return Verdict(check, "FAIL", summary, hint)


def _combine(check: str, ok_summary: str, issues: list[tuple[str, str, str]]) -> Verdict:
    """One verdict from several findings ``(status, summary, hint)``: the worst one wins."""
    if not issues:
        return _ok(check, ok_summary)
    worst = "FAIL" if any(s == "FAIL" for s, _, _ in issues) else "WARN"
    return Verdict(check, worst, "; ".join(m for _, m, _ in issues),
                   " ".join(dict.fromkeys(h for _, _, h in issues if h)))


def ready(verdicts: list[Verdict], strict: bool = False) -> bool:
    """The rig is ready when no check failed (``strict``: and none warned)."""
    bad = ("FAIL", "WARN") if strict else ("FAIL",)
    return not any(v.status in bad for v in verdicts)


# =========================================================================== helpers


def group_hint(access: PathAccess, user: UserFacts, usual_group: str) -> str:
    """What to do about a device node this user may not open (group membership, udev)."""
    grp = access.group
    if user.is_root:
        return (f"even root cannot open {access.path}: another program may hold it exclusively "
                "(`fuser -v " + access.path + "`)")
    if grp and grp != "root":
        if grp in user.member_groups and grp not in user.process_groups:
            return (f"you were added to group '{grp}' after this login: log out and back in "
                    f"(or start a shell with `newgrp {grp}`)")
        return (f"add yourself to group '{grp}': `sudo usermod -aG {grp} $USER`, then log out "
                "and back in")
    return (f"{access.path} belongs to root only: install the udev rule of "
            f"docs/operator-guide.md that gives it to group '{usual_group}' "
            "('uucp' on Arch Linux), or run `sudo chgrp "
            f"{usual_group} {access.path} && sudo chmod g+rw {access.path}` for this session")


def _port_entry(facts: RigFacts) -> SerialPortFact | None:
    acc = facts.stage.port_access
    if acc is None:
        return None
    for p in facts.serial_ports:
        if p.device in (acc.path, acc.resolved):
            return p
    return None


def _usb_id(vid: int | None, pid: int | None) -> str:
    return f"{vid or 0:04x}:{pid or 0:04x}"


def stage_candidates(facts: RigFacts) -> list[str]:
    """Recognised stage controllers among the serial ports, as 'labrig devices' lists them."""
    report = discover(list_ports=lambda: facts.serial_ports, find_cameras=lambda: [])
    return [f"{d.port} ({d.vendor} {d.model}, serial {d.serial_number or 'unknown'}, "
            f"{d.note})" for d in report.devices if d.kind == "stage"]


def zed_cameras(facts: RigFacts) -> list:
    """The Stereolabs cameras in the USB listing (:class:`drivers.camera.discovery.UsbCamera`)."""
    devs = [d for d in facts.usb.devices if d.vendor_id == STEREOLABS_VENDOR_ID]
    return discover_zed_cameras(lambda: devs)


def _zed_video_devices(facts: RigFacts) -> list[UsbDeviceFact]:
    return [d for d in facts.usb.devices if d.vendor_id == STEREOLABS_VENDOR_ID
            and STEREOLABS_PRODUCTS.get(d.product_id, ("", ""))[1] == "video"]


def zed_bandwidth_mbps(mode: str, fps: int) -> float:
    """USB bandwidth of a ZED stream, Mb/s: side-by-side YUYV (2 bytes per pixel)."""
    w, h = ZED_MODES[mode].stream_size
    return w * h * 2 * fps * 8 / 1e6


def _listing_problem_hint(facts: RigFacts) -> str:
    return ("run labrig on the rig computer itself (a container needs the USB bus passed "
            "through and /sys mounted); where /sys is missing, install libusb-1.0 so that pyusb "
            "can list the bus")


# =========================================================================== stage


def check_stage_port(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The stage's serial port exists, is a character device, and this user may read and write it."""
    name = "stage.port"
    st = facts.stage
    acc = st.port_access
    candidates = stage_candidates(facts)
    listed = ("connected controllers: " + "; ".join(candidates)) if candidates else (
        f"the serial ports could not be listed ({facts.serial_ports_error})"
        if facts.serial_ports_error else
        "no Thorlabs or Zaber controller is among the serial ports: check its USB cable and "
        "its power supply (`labrig devices` lists them)")
    if acc is None:
        if cfg.stage.driver != "simulated" and not cfg.stage.port:
            return _fail(name, f"stage.port is not set (stage.driver: {cfg.stage.driver})",
                         f"set stage.port in the rig configuration; {listed}")
        why = st.error.message if st.error else "no port to check"
        return _fail(name, f"no serial port to check: {why}",
                     "see the error above; for the simulated stage this is a labrig bug")
    where = f"{acc.path}" + (f" (-> {acc.resolved})" if acc.resolved and acc.resolved != acc.path
                             else "")
    if not acc.exists:
        return _fail(name, f"{where} does not exist",
                     f"set stage.port to the controller's port; prefer its /dev/serial/by-id/... "
                     f"name, which survives re-plugging; {listed}")
    if not acc.is_char_device:
        return _fail(name, f"{where} is not a serial device (not a character device)",
                     f"set stage.port to the controller's tty; {listed}")
    if not (acc.readable and acc.writable):
        perm = f"mode {acc.mode:o}" if acc.mode is not None else "unknown mode"
        return _fail(name, f"{where} exists but {facts.user.user or 'this user'} may not "
                     f"{'read and write' if not acc.readable else 'write'} it "
                     f"(owner {acc.owner}, group {acc.group}, {perm})",
                     group_hint(acc, facts.user, "dialout"))
    if st.simulated:
        return _ok(name, f"{where}: the simulated controller's pty, readable and writable")
    entry = _port_entry(facts)
    protocol = cfg.stage.driver
    if entry is not None and entry.vid is not None:
        is_thorlabs = (entry.vid, entry.pid) == THORLABS_FTDI
        text = " ".join(str(x or "") for x in (entry.manufacturer, entry.product, entry.description))
        is_zaber = "zaber" in text.lower()
        if protocol == "apt" and not is_thorlabs:
            return _warn(name, f"{where} is USB {_usb_id(entry.vid, entry.pid)} "
                         f"({entry.description or 'unknown'}), not a Thorlabs APT controller "
                         "(0403:faf0)", f"check stage.port; {listed}")
        if protocol == "zaber" and is_thorlabs:
            return _warn(name, f"{where} is a Thorlabs APT controller (0403:faf0), but "
                         "stage.driver is zaber", "set stage.driver: apt, or stage.port to the "
                         f"Zaber controller; {listed}")
        if protocol == "zaber" and not is_zaber:
            return _ok(name, f"{where}: present, readable and writable (USB "
                       f"{_usb_id(entry.vid, entry.pid)}; Zaber adapters may not name Zaber)")
    return _ok(name, f"{where}: present, readable and writable")


def check_stage_usb_driver(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """A Thorlabs controller's FTDI function (0403:faf0) is bound to a serial driver (ftdi_sio)."""
    name = "stage.usb_driver"
    if cfg.stage.driver == "simulated":
        return _ok(name, "not needed: the simulated controller is on a pty, not USB")
    if cfg.stage.driver != "apt":
        return _ok(name, f"not needed: {cfg.stage.driver} controllers use standard USB-serial "
                   "adapters, which the kernel binds by itself (see stage.port)")
    acc = facts.stage.port_access
    port_ok = acc is not None and acc.exists and acc.is_char_device
    if facts.usb.source == "none":
        if port_ok:
            return _ok(name, f"{acc.path} exists, so a serial driver serves it (the USB bus "
                       f"itself could not be listed: {facts.usb.problem})")
        return _fail(name, "cannot tell whether a Thorlabs controller is connected: "
                     + (facts.usb.problem or "USB devices not listed"), _listing_problem_hint(facts))
    ctrls = [d for d in facts.usb.devices if (d.vendor_id, d.product_id) == THORLABS_FTDI]
    if not ctrls:
        if port_ok:
            return _warn(name, f"no USB device 0403:faf0 (Thorlabs APT) on the bus, yet "
                         f"{acc.path} exists", "check that stage.port is the Thorlabs controller "
                         "(`labrig devices`, `lsusb -d 0403:`)")
        return _fail(name, "no Thorlabs APT controller (USB 0403:faf0) on the bus",
                     "connect the controller's USB cable (directly, or through a powered hub) "
                     "and switch it on (a K10CR1 needs its own power supply as well); "
                     "`lsusb -d 0403:faf0` must list it")
    found, problems = [], []
    for d in ctrls:
        who = f"serial {d.serial or 'unknown'}" + (f" ({d.path})" if d.path else "")
        ttys = [t for i in d.interfaces for t in i.ttys]
        drivers = sorted({i.driver for i in d.interfaces if i.driver})
        if ttys:
            found.append(f"{who} bound to {', '.join(drivers) or 'a serial driver'} as "
                         + ", ".join(f"/dev/{t}" for t in ttys))
        elif not d.interfaces:
            problems.append(("WARN", f"{who}: its interfaces are not listed",
                             "re-plug the controller; if it persists, " + THORLABS_DRIVER_FIX))
        elif "usbfs" in drivers:
            problems.append(("FAIL", f"{who} is claimed by a program through libusb (driver "
                             "usbfs), not by ftdi_sio",
                             "close the program that holds it (Kinesis under Wine, a D2XX/libftdi "
                             "script), then re-plug the controller"))
        elif drivers:
            problems.append(("FAIL", f"{who} is bound to {', '.join(drivers)}, which makes no "
                             "serial port", "unbind it and " + THORLABS_DRIVER_FIX))
        else:
            problems.append(("FAIL", f"{who} is bound to no driver (no serial port)",
                             THORLABS_DRIVER_FIX))
    summary = "Thorlabs controller " + "; ".join(found) if found else ""
    if problems and found:
        problems.insert(0, ("WARN", summary, ""))
    return _combine(name, summary, problems)


_STAGE_ERROR_HINTS = {
    "DeviceTimeout": ("the controller does not answer: check that it is powered and that "
                      "stage.port is this controller; close any other program using it "
                      "(Kinesis, another labrig); power-cycle the controller"),
    "ProtocolError": ("the controller answers with unexpected bytes: check stage.driver "
                      "(apt for Thorlabs, zaber for Zaber) and that no other program shares "
                      "the port"),
    "ConfigError": "correct the rig configuration as the message says",
    "DeviceNotFound": "check the cable and stage.port (see stage.port above)",
}


def check_stage_identify(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The controller answers its identification request (model, serial number, firmware)."""
    name = "stage.identify"
    st = facts.stage
    if st.identity:
        i = st.identity
        where = f" on {st.port}" if st.port else ""
        sim = " (simulated)" if st.simulated else ""
        took = f" in {st.identify_s * 1e3:.0f} ms" if st.identify_s is not None else ""
        found = (f"{i.get('vendor', '')} {i.get('model', '?')}{sim}, serial "
                 f"{i.get('serial_number') or 'unknown'}, firmware {i.get('firmware') or '?'}, "
                 f"stage table {i.get('stage_model', cfg.stage.model)}{where}, answered{took}")
        if st.identify_s is not None and st.identify_s > 0.5 * cfg.stage.timeout_s:
            return _warn(name, f"{found}: slow against stage.timeout_s {cfg.stage.timeout_s:g} s",
                         "connect the controller directly (not through a chain of hubs), close "
                         "any other program polling it; raise stage.timeout_s if it persists")
        return _ok(name, found)
    if st.error is None:
        return _fail(name, "the stage was not asked", "see stage.port above")
    if not st.attempted:
        return _fail(name, f"not asked: {st.error.message}", "fix stage.port first")
    hint = _STAGE_ERROR_HINTS.get(st.error.kind, "see the message; power-cycle the controller")
    return _fail(name, f"no identification: {st.error}", hint)


def check_stage_state(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The controller reports no fault and no limit; it is homed, or homing is allowed."""
    name = "stage.state"
    s = facts.stage.status
    if not s:
        return _fail(name, "unknown: the controller did not report its status",
                     "see stage.identify above")
    issues: list[tuple[str, str, str]] = []
    if s.get("fault"):
        issues.append(("FAIL", f"the controller reports a fault: {s['fault']}",
                       "check that nothing blocks the platter and the cable to the stage, then "
                       "power-cycle the controller"))
    if s.get("limit"):
        issues.append(("WARN", f"the stage is at its {s['limit']} limit",
                       "move it off the limit (Kinesis, or the controller's jog buttons)"))
    if s.get("moving"):
        issues.append(("WARN", "the stage is moving while labrig is not driving it",
                       "another program may drive it: close it before acquiring"))
    pos = s.get("position_deg")
    at = f" at {pos:.3f} deg" if isinstance(pos, (int, float)) and math.isfinite(pos) else ""
    if s.get("homed"):
        state = f"homed{at}"
    elif cfg.stage.allow_homing:
        state = (f"not homed{at}: `labrig acquire` homes it first (the platter turns: keep "
                 "cables clear)")
    else:
        state = f"not homed{at}"
        issues.append(("FAIL", f"the stage is not homed{at} and stage.allow_homing is false",
                       "home it by hand (Kinesis), or set stage.allow_homing: true"))
    if issues and not any(st == "FAIL" for st, _, _ in issues):
        issues.insert(0, ("WARN", state, ""))
    return _combine(name, f"no fault, no limit; {state}", issues)


def check_stage_trigger(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The frame step is a whole number of encoder counts of the configured stage."""
    name = "stage.trigger"
    cpd = facts.stage.counts_per_deg
    step = cfg.acquisition.step_deg
    if cpd is None:
        return _fail(name, f"unknown stage model {cfg.stage.model!r}: "
                     + (facts.stage.model_error or "no counts per degree"),
                     "set stage.model to the stage actually connected")
    q = quantize_step(step, cpd, warn=False)
    if q.exact:
        return _ok(name, f"step {step} deg = {q.counts} encoder counts of the {cfg.stage.model} "
                   "(exact)")
    drift = (q.actual_step_deg - step) * 3600
    frames = _frames(cfg)
    return _warn(name, f"step {step} deg is {q.counts_exact:.4f} counts of the {cfg.stage.model}: "
                 f"frames {drift:+.3f} arcsec each from nominal ({drift * frames / 3600:+.4f} deg "
                 f"after {frames} frames)",
                 f"choose acquisition.step_deg as a multiple of {1 / cpd:.8f} deg, or accept the "
                 "drift (the recorded angles are the measured ones)")


# =========================================================================== camera


def check_camera_usb(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """A ZED (USB vendor 0x2b03) is connected, on a USB 3 link fast enough for the mode."""
    name = "camera.usb"
    if cfg.camera.driver == "simulated":
        return _ok(name, "not needed: the simulated camera has no USB link")
    if facts.usb.source == "none":
        return _fail(name, "cannot tell whether a ZED is connected: "
                     + (facts.usb.problem or "USB devices not listed"), _listing_problem_hint(facts))
    zeds = [d for d in facts.usb.devices if d.vendor_id == STEREOLABS_VENDOR_ID]
    if not zeds:
        return _fail(name, "no Stereolabs camera (USB vendor 2b03) on the bus",
                     "plug the ZED into a USB 3 port of the computer (blue, or marked SS) with "
                     "its own cable, no USB 2 hub or extension; `lsusb -d 2b03:` must list it")
    video = _zed_video_devices(facts)
    if not video:
        return _fail(name, "a Stereolabs device is connected but no ZED video function ("
                     + ", ".join(_usb_id(d.vendor_id, d.product_id) for d in zeds) + ")",
                     "re-plug the camera; if it persists, update its firmware with ZED Explorer")
    d = video[0]
    need = zed_bandwidth_mbps(cfg.camera.mode, cfg.camera.fps)
    cams = zed_cameras(facts)
    serial = next((c.serial for c in cams if c.serial), None)
    who = (f"ZED (USB {_usb_id(d.vendor_id, d.product_id)}, serial {serial or 'unreadable'}"
           + (f", bus {d.bus} device {d.address}" if d.bus is not None else "") + ")")
    link = (f"{d.speed_mbps:g} Mb/s" if d.speed_mbps else "unknown speed") + (
        f", bcdUSB {d.bcd_usb}" if d.bcd_usb else "")
    mode = f"{cfg.camera.mode} at {cfg.camera.fps} fps needs about {need:.0f} Mb/s"
    issues: list[tuple[str, str, str]] = []
    if len(video) > 1:
        issues.append(("WARN", f"{len(video)} ZED cameras are connected",
                       "leave only the rig's camera connected, or check that camera.device "
                       "names its video node"))
    if d.speed_mbps is None:
        issues.append(("WARN", f"{who}: link speed unknown ({link})",
                       "check the link with `lsusb -t` (5000M is USB 3)"))
    elif d.speed_mbps < USB3_LINK_MBPS:
        usb = "USB 2" if d.speed_mbps >= 480 else "USB 1"
        fix = ("plug it into a USB 3 port directly (blue, or marked SS), with the camera's own "
               "cable: a USB 2 port, hub or extension cable limits it to 480 Mb/s")
        if need <= USB2_USABLE_MBPS * d.speed_mbps / 480:
            issues.append(("WARN", f"{who} is on a {usb} link ({link}); {mode}, which fits", fix))
        else:
            issues.append(("FAIL", f"{who} is on a {usb} link ({link}), but {mode}",
                           fix + "; or choose a smaller camera.mode (VGA at 15 fps fits USB 2)"))
    if issues and not any(s == "FAIL" for s, _, _ in issues) and d.speed_mbps is not None \
            and d.speed_mbps >= USB3_LINK_MBPS:
        issues.insert(0, ("WARN", f"{who} on a USB 3 link ({link})", ""))
    return _combine(name, f"{who} on a USB 3 link ({link}); {mode}", issues)


def _calibration_url(serial: str | None) -> str:
    return f"https://calib.stereolabs.com/?SN={serial or '<serial>'}"


def check_camera_calibration(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The ZED's factory calibration ``SN<serial>.conf`` is there, parses, has the mode, is its own."""
    name = "camera.calibration"
    cal = facts.camera.calibration
    if cal.builtin:
        serial = (facts.camera.identity or {}).get("serial")
        return _ok(name, f"the simulated camera's own factory calibration (serial {serial})")
    serial = None
    if cfg.camera.driver != "simulated":
        serial = next((c.serial for c in zed_cameras(facts) if c.serial), None)
    url = _calibration_url(serial)
    eye = f"{cfg.camera.eye} eye, {cfg.camera.mode}"
    if not cal.calibration_file and not cal.calibration_dir:
        return _fail(name, "no factory calibration is configured (camera.calibration_file and "
                     "camera.calibration_dir are not set)",
                     f"download the camera's SN{serial or '<serial>'}.conf from {url} (ZED "
                     "Explorer keeps it in /usr/local/zed/settings/) and set "
                     "camera.calibration_file to it, or camera.calibration_dir to its folder")
    if not cal.calibration_file:
        if not cal.dir_exists:
            return _fail(name, f"camera.calibration_dir {cal.calibration_dir} does not exist",
                         f"create it and download SN<serial>.conf into it from {url}")
        if serial is None:
            return _fail(name, "the camera's serial number is unknown, so SN<serial>.conf cannot "
                         f"be chosen in {cal.calibration_dir} (found: "
                         f"{', '.join(cal.dir_listing) or 'none'})",
                         "connect the ZED (see camera.usb), or set camera.calibration_file "
                         "explicitly")
        want = f"SN{serial}.conf"
        if want not in cal.dir_listing:
            return _fail(name, f"no {want} in {cal.calibration_dir} (found: "
                         f"{', '.join(cal.dir_listing) or 'none'})",
                         f"download it from {url} into {cal.calibration_dir}")
    if cal.load_error is not None:
        return _fail(name, f"the calibration file cannot be used: {cal.load_error.message}",
                     f"download the factory file again from {url}")
    if cal.model_error is not None:
        return _fail(name, f"{cal.loaded_from}: no usable calibration for the {eye}: "
                     f"{cal.model_error.message}",
                     f"use the factory file of this camera ({url}) or another camera.mode")
    where = cal.loaded_from or cal.calibration_file or "?"
    if serial and cal.file_serial and cal.file_serial != serial:
        return _fail(name, f"{where} is the calibration of camera SN{cal.file_serial}, but the "
                     f"connected camera is SN{serial}",
                     f"download SN{serial}.conf from {url} and configure it")
    if cfg.camera.driver != "simulated" and serial is None:
        return _warn(name, f"{where} has the {eye} calibration, but the connected camera's "
                     "serial number could not be read to confirm that it is its own",
                     "check camera.usb; compare the file name with the serial number on the "
                     "camera's label")
    return _ok(name, f"{where}: {eye} calibration present" + (
        f", matches the connected camera SN{serial}" if serial else ""))


def check_camera_stream(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The camera delivers frames of the configured mode at the configured rate."""
    name = "camera.stream"
    cam = facts.camera
    if cam.open_error is not None:
        node = cam.video_node
        if node is not None and not node.exists:
            hint = (f"no video node {node.path}: connect the ZED (see camera.usb) and set "
                    "camera.device to its video node index (`v4l2-ctl --list-devices`)")
        elif node is not None and not (node.readable and node.writable):
            hint = group_hint(node, facts.user, "video")
        else:
            hint = ("close any other program using the camera (ZED Explorer, a second labrig); "
                    "check camera.mode and camera.fps")
        return _fail(name, f"the camera did not open: {cam.open_error.message}", hint)
    if cam.frame_error is not None:
        return _fail(name, f"no frame: {cam.frame_error.message}",
                     "check the USB 3 link (camera.usb) and that no other program reads the "
                     "camera; re-plug it")
    mode = ZED_MODES[cfg.camera.mode]
    want = (mode.height, mode.width, 3)
    if cam.frame_shape is not None and tuple(cam.frame_shape) != want:
        return _fail(name, f"frames of shape {tuple(cam.frame_shape)}, expected {want} for "
                     f"{mode.name}", "check camera.mode and camera.eye; is the device a ZED?")
    if cam.window_s <= 0 or cam.frames_in_window <= 0:
        return _fail(name, "no frames arrived while counting",
                     "check the USB 3 link (camera.usb); re-plug the camera")
    rate = cam.frames_in_window / cam.window_s
    fps = cfg.camera.fps
    found = (f"{mode.width}x{mode.height} ({mode.name}, {cfg.camera.eye} eye) at {rate:.1f} fps "
             f"(configured {fps}) over {cam.window_s:.1f} s")
    issues: list[tuple[str, str, str]] = []
    slow_hint = ("give the camera a USB 3 controller of its own, close other programs (CPU), or "
                 "lower camera.fps")
    if rate < 0.5 * fps:
        issues.append(("FAIL", found, slow_hint))
    elif abs(rate / fps - 1) > 0.1:
        issues.append(("WARN", found, slow_hint))
    if cam.dropped_in_window:
        issues.append(("WARN", f"{cam.dropped_in_window} frame(s) dropped while counting",
                       slow_hint))
    if issues and issues[0][1] != found:
        issues.insert(0, ("WARN", found, ""))
    return _combine(name, found + ", none dropped", issues)


# =========================================================================== mocap


def _transport(cfg: RigConfig) -> str:
    m = cfg.mocap
    if m.multicast:
        return f"multicast {m.multicast_group}:{m.data_port} on {m.local_address}"
    return f"unicast to {m.local_address}"


def _motive_hint(cfg: RigConfig) -> str:
    m = cfg.mocap
    kind = "Multicast" if m.multicast else "Unicast"
    return (f"in Motive (Edit > Settings > Streaming, or the Data Streaming pane): Broadcast "
            f"Frame Data on, Transmission Type {kind}, Local Interface = Motive's address on the "
            f"network to this computer (= mocap.server_address {m.server_address}), command "
            f"port {m.command_port}, data port {m.data_port}"
            + (f", multicast group {m.multicast_group}" if m.multicast else "")
            + f"; allow UDP ports {m.command_port} and {m.data_port} through the firewalls of "
            "both computers")


def check_mocap_server(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The NatNet server answers the connect request; the protocol version streamed."""
    name = "mocap.server"
    m = facts.mocap
    where = ("the simulated NatNet server" if m.simulated
             else f"NatNet server {cfg.mocap.server_address}:{cfg.mocap.command_port}")
    if not m.server_app:
        if m.error is None:
            return _fail(name, f"{where} was not asked", "see the messages above")
        if m.malformed:
            return _fail(name, f"{where} answers, but with {m.malformed} datagram(s) that are "
                               f"not NatNet ({m.error.kind}: {m.error.message})",
                         "another program may own that port, or the server speaks another "
                         "NatNet version: check mocap.server_address, mocap.command_port and "
                         "mocap.version against Motive's Streaming settings")
        if m.error.kind == "ProtocolError":
            return _fail(name, f"{where}: {m.error.message}",
                         "set Motive's NatNet version (Streaming settings) to one labrig "
                         "parses, or mocap.version to the server's")
        return _fail(name, f"{where}: no answer ({m.error.kind}: {m.error.message})",
                     _motive_hint(cfg))
    found = (f"{where}: {m.server_app} {m.server_app_version}, NatNet {m.server_natnet_version}, "
             f"streaming NatNet {m.streaming_version}")
    if m.version_note:
        return _warn(name, f"{found} ({m.version_note})",
                     f"set Motive's streaming NatNet version to {cfg.mocap.version}, or "
                     f"mocap.version to {m.streaming_version}")
    return _ok(name, found)


def check_mocap_bodies(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The target and support rigid bodies are streamed under their configured names, and tracked."""
    name = "mocap.bodies"
    m = facts.mocap
    if not m.server_app:
        return _fail(name, "not checked: the NatNet server did not answer", "see mocap.server")
    wanted = {"target": cfg.mocap.target_body, "support": cfg.mocap.support_body}
    if m.frames <= 0 and all(m.samples.get(b, 0) <= 0 for b in wanted.values()) \
            and all(b in m.described_bodies for b in wanted.values()):
        return _fail(name, f"both bodies are described ({', '.join(m.described_bodies)}), but "
                     "no frames arrive to track them", "see mocap.stream")
    described = ", ".join(m.described_bodies) or "no rigid bodies"
    missing = [f"{role} body {body!r}" for role, body in wanted.items()
               if body not in m.described_bodies]
    if missing:
        return _fail(name, f"{' and '.join(missing)} not streamed; the server streams {described}",
                     "in Motive, name the rigid bodies (Assets pane) exactly "
                     f"{cfg.mocap.target_body!r} (target) and {cfg.mocap.support_body!r} (camera "
                     "support) and enable them for streaming, or set mocap.target_body / "
                     "mocap.support_body to the names Motive uses")
    issues: list[tuple[str, str, str]] = []
    parts = []
    visible_hint = ("make its markers visible to at least three cameras (no occlusion, no "
                    "reflections: Motive's 3D view); if markers moved, recreate the rigid body")
    for role, body in wanted.items():
        n = m.samples.get(body, 0)
        lost = m.untracked.get(body, 0)
        if n <= 0:
            issues.append(("FAIL", f"no samples of the {role} body {body!r}", visible_hint))
            continue
        frac = 1.0 - lost / n
        parts.append(f"{body!r} tracked in {100 * frac:.1f}% of {n} frames")
        if not m.tracked_now.get(body, False):
            issues.append(("FAIL", f"the {role} body {body!r} is not tracked now", visible_hint))
        elif frac < 0.95:
            issues.append(("WARN", f"the {role} body {body!r} was lost in {100 * (1 - frac):.1f}% "
                           "of the frames", visible_hint))
    summary = "; ".join(parts)
    if issues and parts and not any(s == "FAIL" for s, _, _ in issues):
        issues.insert(0, ("WARN", summary, ""))
    return _combine(name, summary, issues)


def check_mocap_stream(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """Frames arrive on the chosen transport and interface, at the configured rate, without loss."""
    name = "mocap.stream"
    m = facts.mocap
    transport = "loopback (simulated)" if m.simulated else _transport(cfg)
    addrs = ", ".join(f"{i} {a}" for i, a in m.interface_addresses) or "none found"
    if m.local_address_error:
        return _fail(name, f"mocap.local_address {cfg.mocap.local_address} is not an address of "
                     f"this computer ({m.local_address_error})",
                     f"set mocap.local_address to this computer's address on the mocap network "
                     f"(this computer has: {addrs})")
    if not m.server_app:
        return _fail(name, "not checked: the NatNet server did not answer", "see mocap.server")
    if m.frames <= 0 and m.frames_in_window <= 0:
        why = f": {m.error.message}" if m.error else ""
        net = ("the group must reach this computer's interface "
               f"{cfg.mocap.local_address} (switches must pass multicast: IGMP snooping)"
               if cfg.mocap.multicast else
               "Motive sends unicast frames back to the address the request came from")
        return _fail(name, f"no frames arrive ({transport}){why}",
                     f"{_motive_hint(cfg)}; {net}; this computer's addresses: {addrs}")
    # the server's own rate when known: arrivals bunch up behind a busy network or host
    arriving = m.frames_in_window / m.window_s if m.window_s > 0 else 0.0
    rate = m.server_rate_hz if m.server_rate_hz else arriving
    found = f"{rate:.0f} Hz ({transport}; mocap.rate_hz {cfg.mocap.rate_hz:g})"
    issues: list[tuple[str, str, str]] = []
    if m.frames_in_window <= 0:
        issues.append(("FAIL", f"frames arrived at first, then stopped ({transport})",
                       _motive_hint(cfg)))
    elif abs(rate / cfg.mocap.rate_hz - 1) > 0.1:
        issues.append(("WARN", f"frames at {rate:.0f} Hz, but mocap.rate_hz is "
                       f"{cfg.mocap.rate_hz:g}",
                       "set Motive's camera frame rate to mocap.rate_hz, or mocap.rate_hz to "
                       "Motive's rate"))
    total = m.frames + m.missing
    if total > 0 and m.missing / total > 0.01:
        issues.append(("WARN", f"{m.missing} of {total} frames lost "
                       f"({100 * m.missing / total:.1f}%)",
                       "use a wired gigabit link (no Wi-Fi), a switch of its own, and a larger "
                       "receive buffer (`sudo sysctl -w net.core.rmem_max=8388608`)"))
    if m.malformed:
        issues.append(("WARN", f"{m.malformed} malformed datagram(s)",
                       "another sender uses the NatNet ports, or the server's version differs "
                       "from mocap.version"))
    if issues and all(s == "WARN" for s, _, _ in issues):
        issues.insert(0, ("WARN", found, ""))
    return _combine(name, f"{found}, none lost", issues)


@dataclass(frozen=True)
class ClockStats:
    """Host-to-mocap clock from echo round trips (seconds).

    Only the faster half of the echoes is used for the offset and the jitter, as
    the clock model itself keeps the fastest round trips (a reply that queued
    behind other traffic says more about the network than about the clocks; the
    median round trip shows that). ``offset_s`` is ``server - host`` at the newest
    echo, from a straight line fitted to the single-echo offsets against host time
    (the drift); ``jitter_s`` the RMS of the offsets about that line; ``min_rtt_s``
    bounds a single echo's offset error (half of it). With fewer than five echoes:
    their median offset and standard deviation.
    """

    samples: int
    offset_s: float
    jitter_s: float
    min_rtt_s: float
    median_rtt_s: float


def clock_stats(echoes: tuple[tuple[float, float, float], ...] | list) -> ClockStats | None:
    """:class:`ClockStats` of echo samples ``(host_send_s, host_receive_s, server_s)``; None if none.

    Reference: D. L. Mills, "Internet time synchronization: the Network Time
    Protocol", IEEE Trans. Communications 39(10), 1991 (offset and jitter from
    round trips; minimum-delay samples are the most trustworthy).
    """
    a = np.asarray(list(echoes), dtype=float).reshape(-1, 3)
    a = a[np.all(np.isfinite(a), axis=1) & (a[:, 1] >= a[:, 0])]
    if len(a) == 0:
        return None
    rtt_all = a[:, 1] - a[:, 0]
    fast = a[np.argsort(rtt_all, kind="stable")[: max(min(len(a), 5), len(a) // 2)]]
    mid = 0.5 * (fast[:, 0] + fast[:, 1])
    off = fast[:, 2] - mid
    newest = 0.5 * (a[:, 0] + a[:, 1]).max()
    if len(fast) >= 5 and np.ptp(mid) > 0:
        coef = np.polyfit(mid - mid.mean(), off, 1)
        jitter = float(np.sqrt(np.mean((off - np.polyval(coef, mid - mid.mean())) ** 2)))
        offset = float(np.polyval(coef, newest - mid.mean()))
    else:
        offset = float(np.median(off))
        jitter = float(np.std(off))
    return ClockStats(len(a), offset, jitter, float(rtt_all.min()), float(np.median(rtt_all)))


def check_mocap_clock(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """The host-to-mocap clock offset is known from echoes, with a jitter small against a frame."""
    name = "mocap.clock"
    m = facts.mocap
    if not m.server_app:
        return _fail(name, "not checked: the NatNet server did not answer", "see mocap.server")
    stats = clock_stats(m.echoes)
    period_s = 1.0 / cfg.mocap.rate_hz
    if stats is None:
        if m.clock_source == "one-way":
            return _warn(name, "the server answers no echo requests: its clock is mapped from "
                         "frame arrival times (one-way, delays included)",
                         "update Motive (NatNet 3.0 or later answers echo requests) and allow "
                         "its replies through the firewall")
        return _fail(name, "no clock estimate: neither echo replies nor frames",
                     "see mocap.server and mocap.stream")
    speed = cfg.acquisition.speed_deg_s
    found = (f"offset {stats.offset_s:+.6f} s (server - host), jitter {stats.jitter_s * 1e3:.3f} "
             f"ms over {stats.samples} echoes, round trip {stats.min_rtt_s * 1e3:.3f} ms min / "
             f"{stats.median_rtt_s * 1e3:.3f} ms median; at {speed:g} deg/s the jitter is "
             f"{speed * stats.jitter_s:.5f} deg")
    net = ("a busy or wireless network delays the replies: use a wired link of its own; check "
           "that Motive's computer is not overloaded")
    if stats.jitter_s > period_s:
        return _fail(name, f"{found}: more than a mocap frame ({period_s * 1e3:.2f} ms)", net)
    if stats.jitter_s > 0.25 * period_s or stats.median_rtt_s > period_s:
        return _warn(name, f"{found}: large against a mocap frame ({period_s * 1e3:.2f} ms)",
                     net)
    if stats.samples < 4:
        return _warn(name, f"{found}: too few echoes to judge", "run the doctor again; " + net)
    return _ok(name, found)


# =========================================================================== disk


def _frames(cfg: RigConfig) -> int:
    return frame_count(cfg.acquisition.sweep_deg, cfg.acquisition.step_deg)


def sweep_bytes(cfg: RigConfig, encoded_frame_bytes: int | None = None) -> tuple[int, int, int]:
    """Bytes one full sweep writes: ``(total, per image, frames)``.

    Images: ``encoded_frame_bytes`` (one real frame encoded as the session writer
    does) or the nominal size of the configured mode and format
    (:data:`NOMINAL_COMPRESSION`); plus the mocap and stage streams over the
    sweep's duration and ``frames.csv``.
    """
    a = cfg.acquisition
    frames = _frames(cfg)
    mode = ZED_MODES[cfg.camera.mode]
    raw = mode.width * mode.height * 3
    per_image = int(encoded_frame_bytes or raw * NOMINAL_COMPRESSION[cfg.camera.image_format])
    duration_s = a.sweep_deg / a.speed_deg_s + 2 * a.speed_deg_s / a.acceleration_deg_s2 + 30.0
    streams = duration_s * (cfg.mocap.rate_hz * 2 * MOCAP_ROW_BYTES
                            + cfg.stage.status_rate_hz * STAGE_ROW_BYTES)
    total = frames * (per_image + FRAME_ROW_BYTES) + int(streams)
    return int(total), per_image, frames


def check_disk(cfg: RigConfig, facts: RigFacts) -> Verdict:
    """Room for a full sweep (twice, to be comfortable) where the sessions will be written."""
    name = "disk"
    d = facts.disk
    if d.free_bytes is None:
        return _fail(name, f"cannot tell the free space at {d.out_dir}: {d.error or 'unknown'}",
                     "choose another folder for the sessions (--out)")
    if not d.writable:
        return _fail(name, f"{d.checked_dir or d.out_dir} is not writable by this user",
                     "choose a folder of yours for the sessions (--out), or fix its permissions")
    need, per_image, frames = sweep_bytes(cfg, facts.camera.encoded_frame_bytes)
    how = ("measured on a frame" if facts.camera.encoded_frame_bytes
           else f"nominal for {cfg.camera.mode} {cfg.camera.image_format}")
    found = (f"{d.free_bytes / 1e9:.1f} GB free at {d.checked_dir or d.out_dir}; a full sweep "
             f"needs {need / 1e9:.2f} GB ({frames} frames x {per_image / 1e6:.2f} MB "
             f"{cfg.camera.image_format}, {how}; room for {d.free_bytes // max(need, 1)} sweeps)")
    free_hint = "free some space, or write the sessions to a larger disk (--out)"
    if d.free_bytes < need:
        return _fail(name, found, free_hint)
    if d.free_bytes < 2 * need:
        return _warn(name, found + ": room for one sweep only", free_hint)
    return _ok(name, found)


# =========================================================================== registry


Check = Callable[[RigConfig, RigFacts], Verdict]

CHECKS: tuple[tuple[str, Check], ...] = (
    ("stage.port", check_stage_port),
    ("stage.usb_driver", check_stage_usb_driver),
    ("stage.identify", check_stage_identify),
    ("stage.state", check_stage_state),
    ("stage.trigger", check_stage_trigger),
    ("camera.usb", check_camera_usb),
    ("camera.calibration", check_camera_calibration),
    ("camera.stream", check_camera_stream),
    ("mocap.server", check_mocap_server),
    ("mocap.bodies", check_mocap_bodies),
    ("mocap.stream", check_mocap_stream),
    ("mocap.clock", check_mocap_clock),
    ("disk", check_disk),
)


def run_checks(cfg: RigConfig, facts: RigFacts) -> list[Verdict]:
    """Every check's verdict, in :data:`CHECKS` order; a check that breaks is a FAIL, not a crash."""
    out = []
    for name, fn in CHECKS:
        try:
            out.append(fn(cfg, facts))
        except Exception as e:  # noqa: BLE001 - the doctor reports, it does not crash
            out.append(_fail(name, f"the check itself failed ({type(e).__name__}: {e})",
                             "report this labrig bug with the output of `labrig doctor --json`"))
    return out
