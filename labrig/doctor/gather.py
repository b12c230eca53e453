"""Gather the facts of ``labrig doctor``: the only part that touches the system and the devices.

Everything is read, nothing is moved: the stage is opened, asked to identify
itself and for its status, and closed (no enable, no home, no motion); the
camera streams for about a second; the mocap client connects, synchronises its
clock and counts frames. Each device is gathered on its own, and every failure
is recorded as data (:class:`~labrig.doctor.facts.Failure`), so that one absent
device never hides the others and the command never ends in a traceback.

On the simulated rig the devices are opened as ``labrig acquire`` opens them
(:func:`labrig.acquire.make_world`, then ``open_stage``, ``open_mocap`` and
``open_camera``: the real drivers in front of the simulators). Two deliberate
differences: the mocap client records every rigid body the server describes
(so a name that does not match is reported with the names that exist, instead
of stopping the connection), and its clock model keeps each echo round trip
(for the jitter).

System facts come from Linux's sysfs (``/sys/bus/usb/devices``: vendor and
product ids, ``version`` = bcdUSB, ``speed`` in Mb/s, the driver bound to each
interface and its tty), with pyusb as the fallback where sysfs is missing;
serial ports from pyserial's listing; permissions from ``os.access`` and
``stat``; groups from ``os.getgroups`` and the group database.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import socket
import stat
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.camera import open_camera
from drivers.camera.zed_calibration import load_zed_conf
from drivers.mocap import open_mocap
from drivers.mocap.client import NatNetClient
from drivers.mocap.clock import ClockModel
from drivers.stage import open_stage
from labrig.acquire import make_world, uses_simulation
from labrig.doctor.checks import zed_cameras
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
from rigcore.clock import MONOTONIC, Clock
from rigcore.config import RigConfig
from rigcore.errors import CalibrationError
from sessions.images import encode_image

try:  # POSIX only; elsewhere user and group facts stay unknown
    import grp
    import pwd
except ImportError:  # pragma: no cover - Windows
    grp = pwd = None

#: host-clock seconds over which camera and mocap frames are counted
DEFAULT_WINDOW_S = 1.0


# =========================================================================== system


def _group_name(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except (KeyError, AttributeError):
        return str(gid)


def _owner_name(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except (KeyError, AttributeError):
        return str(uid)


def gather_user() -> UserFacts:
    """The user running labrig, the groups this process has, and those the database lists."""
    if pwd is None or not hasattr(os, "geteuid"):  # pragma: no cover - Windows
        return UserFacts(os.environ.get("USERNAME", ""), platform=sys.platform)
    uid = os.geteuid()
    try:
        pw = pwd.getpwuid(uid)
        user, primary = pw.pw_name, pw.pw_gid
    except KeyError:
        user, primary = str(uid), os.getegid()
    process = tuple(sorted({_group_name(g) for g in (*os.getgroups(), os.getegid())}))
    member = {_group_name(primary)}
    with contextlib.suppress(Exception):
        member |= {g.gr_name for g in grp.getgrall() if user in g.gr_mem}
    return UserFacts(user, process, tuple(sorted(member)), uid == 0, sys.platform)


def path_access(path: str | os.PathLike) -> PathAccess:
    """How ``path`` (a device node) looks to this process: existence, kind, rights, owner."""
    p = str(path)
    resolved = os.path.realpath(p)
    try:
        st = os.stat(p)
    except OSError:
        return PathAccess(p, resolved)
    return PathAccess(p, resolved, True, stat.S_ISCHR(st.st_mode), os.access(p, os.R_OK),
                      os.access(p, os.W_OK), stat.S_IMODE(st.st_mode), _owner_name(st.st_uid),
                      _group_name(st.st_gid))


def list_serial_ports(
    list_ports: Callable[[], Any] | None = None,
) -> tuple[tuple[SerialPortFact, ...], str]:
    """pyserial's port listing (no port is opened), and the reason if it could not be made."""
    try:
        if list_ports is None:
            # in the try: a listing that cannot even be imported is a reported fact
            from serial.tools import list_ports as lp

            ports = list(lp.comports())
        else:
            ports = list(list_ports())
    except Exception as e:  # noqa: BLE001 - any failure of the OS listing is a fact
        return (), f"serial ports were not listed: {e}"
    return tuple(
        SerialPortFact(str(getattr(p, "device", "?")), getattr(p, "vid", None),
                       getattr(p, "pid", None), getattr(p, "serial_number", None) or None,
                       getattr(p, "manufacturer", None), getattr(p, "product", None),
                       str(getattr(p, "description", "") or ""))
        for p in ports
    ), ""


def _read(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        return None


def _int(text: str | None, base: int = 10) -> int | None:
    try:
        return int(text, base) if text is not None else None
    except ValueError:
        return None


def _float(text: str | None) -> float | None:
    try:
        return float(text) if text is not None else None
    except ValueError:
        return None


def _interface(iface: Path) -> UsbInterfaceFact:
    driver = None
    link = iface / "driver"
    if link.exists():
        driver = Path(os.path.realpath(link)).name
    ttys: list[str] = []
    with contextlib.suppress(OSError):
        for child in sorted(iface.iterdir()):
            # usb-serial drivers make <iface>/ttyUSB0/, cdc_acm makes <iface>/tty/ttyACM0
            if child.name.startswith("tty") and child.name != "tty":
                ttys.append(child.name)
            elif child.name == "tty" and child.is_dir():
                ttys += sorted(t.name for t in child.iterdir())
    return UsbInterfaceFact(iface.name, driver, tuple(dict.fromkeys(ttys)))


def list_usb_sysfs(sysfs_root: str | os.PathLike = "/sys") -> UsbListing:
    """USB devices from ``<sysfs_root>/bus/usb/devices`` (readable by every user, no libusb)."""
    base = Path(sysfs_root) / "bus" / "usb" / "devices"
    if not base.is_dir():
        return UsbListing((), "none", f"{base} does not exist")
    devices = []
    for dev in sorted(base.iterdir()):
        if ":" in dev.name:
            continue  # an interface; listed under its device
        vid = _int(_read(dev / "idVendor"), 16)
        pid = _int(_read(dev / "idProduct"), 16)
        if vid is None or pid is None:
            continue
        real = Path(os.path.realpath(dev))
        ifaces = []
        with contextlib.suppress(OSError):
            ifaces = [_interface(c) for c in sorted(real.iterdir())
                      if c.name.startswith(dev.name + ":")]
        devices.append(UsbDeviceFact(
            vid, pid, _read(dev / "version"), _float(_read(dev / "speed")),
            _int(_read(dev / "busnum")), _int(_read(dev / "devnum")), _read(dev / "serial"),
            _read(dev / "manufacturer"), _read(dev / "product"), dev.name, tuple(ifaces)))
    return UsbListing(tuple(devices), "sysfs")


#: pyusb's speed codes (usb.util.SPEED_*) -> Mb/s
_PYUSB_SPEED = {1: 1.5, 2: 12.0, 3: 480.0, 4: 5000.0, 5: 10000.0}


def list_usb_pyusb(find: Callable[[], Any] | None = None) -> UsbListing:
    """USB devices from pyusb (libusb): the fallback where sysfs is missing."""
    try:
        if find is None:
            # in the try: pyusb without a libusb backend is a reported fact
            import usb.core

            devs = list(usb.core.find(find_all=True))
        else:
            devs = list(find())
    except Exception as e:  # noqa: BLE001 - NoBackendError, USBError: a fact
        return UsbListing((), "none", f"pyusb cannot list the bus ({e})")
    out = []
    for d in devs:
        vid, pid = int(d.idVendor), int(d.idProduct)
        bcd = getattr(d, "bcdUSB", None)
        serial = None
        if vid in (0x2B03, 0x0403):  # string descriptors need rights: only where they matter
            with contextlib.suppress(Exception):
                serial = d.serial_number
        out.append(UsbDeviceFact(
            vid, pid, f"{bcd >> 8:x}.{bcd & 0xFF:02x}" if isinstance(bcd, int) else None,
            _PYUSB_SPEED.get(getattr(d, "speed", None)), getattr(d, "bus", None),
            getattr(d, "address", None), serial))
    return UsbListing(tuple(out), "pyusb")


def list_usb(sysfs_root: str | os.PathLike = "/sys") -> UsbListing:
    """The USB devices present: sysfs first, else pyusb; ``source == "none"`` says why neither."""
    listing = list_usb_sysfs(sysfs_root)
    if listing.source != "none":
        return listing
    fallback = list_usb_pyusb()
    if fallback.source != "none":
        return fallback
    return UsbListing((), "none", f"{listing.problem}, and {fallback.problem}")


def gather_disk(out_dir: str | os.PathLike) -> DiskFacts:
    """Free space and write permission at ``out_dir`` (or its nearest existing parent)."""
    p = Path(out_dir).absolute()
    q = p
    while not q.exists() and q != q.parent:
        q = q.parent
    try:
        free = shutil.disk_usage(q).free
    except OSError as e:
        return DiskFacts(str(p), str(q), None, False, str(e))
    return DiskFacts(str(p), str(q), int(free), os.access(q, os.W_OK | os.X_OK))


def interface_addresses() -> tuple[tuple[str, str], ...]:
    """This computer's IPv4 addresses per interface (Linux ``SIOCGIFADDR``); empty elsewhere."""
    try:
        import fcntl
        import struct

        names = [n for _, n in socket.if_nameindex()]
    except (ImportError, OSError):
        return ()
    out = []
    for name in names:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            req = struct.pack("256s", name[:15].encode())
            res = fcntl.ioctl(s.fileno(), 0x8915, req)  # SIOCGIFADDR
            out.append((name, socket.inet_ntoa(res[20:24])))
        except OSError:
            pass  # an interface without an IPv4 address
        finally:
            s.close()
    return tuple(out)


def bind_error(address: str) -> str:
    """Why a UDP socket cannot bind to ``address`` on this computer ('' when it can)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((address, 0))
    except OSError as e:
        return e.strerror or str(e)
    finally:
        s.close()
    return ""


# =========================================================================== devices


def _plain(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if isinstance(v, (str, int, float, bool)) or v is None}


def _counts_per_deg(cfg: RigConfig) -> tuple[float | None, str]:
    sc = cfg.stage
    protocol = sc.protocol if sc.driver == "simulated" else sc.driver
    try:
        if protocol == "apt":
            # in the try: an unknown model is a fact (either protocol's table, as configured)
            from drivers.stage.apt import apt_stage

            return float(apt_stage(sc.model).counts_per_deg), ""
        from drivers.stage.zaber import zaber_stage

        return float(zaber_stage(sc.model).microsteps_per_deg), ""
    except Exception as e:  # noqa: BLE001 - an unknown model is a fact
        return None, str(e)


def gather_stage(cfg: RigConfig, world: Any, clock: Clock) -> StageFacts:
    """Open the stage, ask its identity and status, close it. Never moves, never raises."""
    sc = cfg.stage
    cpd, model_error = _counts_per_deg(cfg)
    base = StageFacts(simulated=sc.driver == "simulated", counts_per_deg=cpd,
                      model_error=model_error)
    if not base.simulated:
        if not sc.port:
            return dataclasses.replace(base, error=Failure(
                "ConfigError", f"stage.port is not set (stage.driver: {sc.driver})"))
        acc = path_access(sc.port)
        base = dataclasses.replace(base, port=sc.port, port_access=acc)
        if not acc.exists:
            return dataclasses.replace(base, error=Failure("DeviceNotFound",
                                                           f"{sc.port} does not exist"))
        if not (acc.readable and acc.writable):
            return dataclasses.replace(base, error=Failure(
                "PermissionError", f"{sc.port} may not be read and written by this user"))
    try:
        opened = open_stage(sc, world=world, clock=clock)
    except Exception as e:  # noqa: BLE001 - recorded, reported by the checks
        return dataclasses.replace(base, error=Failure.of(e), attempted=True)
    stage = opened.device
    try:
        port = getattr(stage, "port_name", None) or sc.port
        if base.simulated and port:
            base = dataclasses.replace(base, port=port, port_access=path_access(port))
        t0 = time.perf_counter()
        ident = stage.identify()
        identify_s = time.perf_counter() - t0
        status = stage.status()
        return dataclasses.replace(
            base, attempted=True, identify_s=identify_s,
            identity={**_plain(vars(ident)), "details": _plain(dict(ident.details))},
            status=_plain(vars(status)))
    except Exception as e:  # noqa: BLE001
        return dataclasses.replace(base, error=Failure.of(e), attempted=True)
    finally:
        with contextlib.suppress(Exception):
            opened.close()


def gather_calibration(cfg: RigConfig, serial: str | None) -> CalibrationFacts:
    """The configured factory calibration: the folder's files, and the one that would be used."""
    c = cfg.camera
    if c.driver == "simulated" and not c.calibration_file and not c.calibration_dir:
        return CalibrationFacts(builtin=True)
    facts = CalibrationFacts(calibration_file=c.calibration_file, calibration_dir=c.calibration_dir)
    if c.calibration_dir:
        d = Path(c.calibration_dir)
        facts = dataclasses.replace(facts, dir_exists=d.is_dir(), dir_listing=tuple(
            sorted(p.name for p in d.glob("SN*.conf"))) if d.is_dir() else ())
    path = c.calibration_file or (
        str(Path(c.calibration_dir) / f"SN{serial}.conf") if c.calibration_dir and serial else None)
    if path is None or (not c.calibration_file and not Path(path).is_file()):
        return facts
    try:
        cal = load_zed_conf(path)
    except Exception as e:  # noqa: BLE001
        return dataclasses.replace(facts, loaded_from=path, load_error=Failure.of(e))
    facts = dataclasses.replace(facts, loaded_from=path, file_serial=cal.serial,
                                sections=tuple(sorted(s for s in cal.sections if s)))
    try:
        cal.camera_model(c.mode, c.eye)
    except Exception as e:  # noqa: BLE001
        facts = dataclasses.replace(facts, model_error=Failure.of(e))
    return facts


def _video_node(device: int | str) -> str:
    if isinstance(device, int) or (isinstance(device, str) and device.isdigit()):
        return f"/dev/video{int(device)}"
    return str(device)


@contextlib.contextmanager
def _quiet_opencv():
    """OpenCV's own warnings (a V4L2 device that will not open) say nothing the checks do not."""
    log = cv2.utils.logging
    old = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_ERROR)
    try:
        yield
    finally:
        log.setLogLevel(old)


def open_camera_for_doctor(cfg: RigConfig, world: Any) -> tuple[Any, Failure | None]:
    """The camera as ``labrig acquire`` opens it; if only its calibration is at fault, without it.

    The calibration has a check of its own: a missing file must not hide whether
    the camera streams. Returns ``(camera or None, open failure or None)``.
    """
    clock = world.clock if world is not None else None
    with _quiet_opencv():
        try:
            return open_camera(cfg.camera, world=world, clock=clock,
                               simulation=cfg.simulation).device, None
        except CalibrationError:
            bare = dataclasses.replace(cfg.camera, calibration_file=None, calibration_dir=None)
        except Exception as e:  # noqa: BLE001
            if cfg.camera.calibration_dir and "calibration" in str(e).lower():
                bare = dataclasses.replace(cfg.camera, calibration_file=None,
                                           calibration_dir=None)
            else:
                return None, Failure.of(e)
        try:
            return open_camera(bare, world=world, clock=clock,
                               simulation=cfg.simulation).device, None
        except Exception as e:  # noqa: BLE001
            return None, Failure.of(e)


def _recording_clock_model():
    """A mocap clock model that also keeps every echo round trip (for the jitter)."""
    class RecordingClockModel(ClockModel):
        def __init__(self) -> None:
            super().__init__()
            self.echoes: list[tuple[float, float, float]] = []

        def add_echo(self, host_send_s: float, host_recv_s: float, server_s: float) -> None:
            self.echoes.append((float(host_send_s), float(host_recv_s), float(server_s)))
            super().add_echo(host_send_s, host_recv_s, server_s)

    return RecordingClockModel()


def open_mocap_for_doctor(cfg: RigConfig, world: Any, clock: Clock
                          ) -> tuple[Any, Any, Failure | None, Callable[[], None] | None]:
    """A started NatNet client recording every described body:
    ``(client, clock model, failure, close)`` (``close`` also stops a simulated server).

    On failure the client is returned too (closed): it still holds what the
    server answered before the failure (server info, model definitions).
    """
    model = _recording_clock_model()
    if cfg.mocap.driver == "simulated":
        try:
            opened = open_mocap(cfg.mocap, world=world, clock=clock, simulation=cfg.simulation,
                                clock_model=model, bodies=())
        except Exception as e:  # noqa: BLE001
            return None, model, Failure.of(e), None
        return opened.device, model, None, opened.close
    # open_mocap's real branch, keeping the client: it holds what the server said
    try:
        client = NatNetClient.from_config(cfg.mocap, clock=clock, clock_model=model, bodies=())
    except Exception as e:  # noqa: BLE001
        return None, model, Failure.of(e), None
    try:
        client.start()
    except Exception as e:  # noqa: BLE001
        return client, model, Failure.of(e), client.close
    return client, model, None, client.close


def _version(v: Any) -> str:
    return ".".join(str(x) for x in v) if v else ""


def _mocap_facts(cfg: RigConfig, client: Any, model: Any, error: Failure | None,
                 base: MocapFacts) -> MocapFacts:
    if client is None:
        return dataclasses.replace(base, error=error)
    info = client.server_info
    defs = client.model_definitions
    st = client.stats()
    est = client.clock_estimate
    return dataclasses.replace(
        base, error=error,
        server_app=getattr(info, "app_name", "") if info else "",
        server_app_version=_version(getattr(info, "app_version", ())) if info else "",
        server_natnet_version=_version(getattr(info, "natnet_version", ())[:2]) if info else "",
        streaming_version=_version(client.version), version_note=client.version_note,
        described_bodies=tuple(defs.rigid_body_ids()) if defs is not None else (),
        samples=dict(st.samples), untracked=dict(st.untracked), frames=st.frames,
        missing=st.missing, malformed=st.malformed, duplicates=st.duplicates,
        echoes=tuple(model.echoes), clock_source=est.source if est is not None else None)


# =========================================================================== all together


def gather_facts(cfg: RigConfig, out_dir: str | os.PathLike = ".", *,
                 window_s: float = DEFAULT_WINDOW_S, sysfs_root: str | os.PathLike = "/sys",
                 progress: Callable[[str], None] | None = None, world: Any = None) -> RigFacts:
    """Every fact the checks need, for the rig ``cfg``; sessions would go to ``out_dir``.

    Camera and mocap frames are counted over ``window_s`` seconds of the rig's
    host clock. ``world``: the simulated lab to use (default: a new one from
    ``cfg`` when a device is simulated). Bounded in time by the devices'
    configured timeouts; never raises for an absent or faulty device.
    """
    say = progress or (lambda msg: None)
    say("listing ports and USB devices")
    user = gather_user()
    ports, ports_error = list_serial_ports()
    usb = list_usb(sysfs_root)
    disk = gather_disk(out_dir)
    world_error: Failure | None = None
    if world is None and uses_simulation(cfg):
        try:
            world = make_world(cfg)
        except Exception as e:  # noqa: BLE001
            world_error = Failure.of(e)
    clock: Clock = world.clock if world is not None else MONOTONIC

    def sim_failed(section: str) -> Failure | None:
        if world_error is not None and getattr(cfg, section).driver == "simulated":
            return world_error
        return None

    say("asking the stage")
    stage = (StageFacts(simulated=True, error=sim_failed("stage"), attempted=True)
             if sim_failed("stage") else gather_stage(cfg, world, clock))

    say("connecting to the mocap")
    m = cfg.mocap
    mocap_base = MocapFacts(simulated=m.driver == "simulated", multicast=m.multicast,
                            local_address=m.local_address)
    if not mocap_base.simulated:
        mocap_base = dataclasses.replace(mocap_base, interface_addresses=interface_addresses(),
                                         local_address_error=bind_error(m.local_address))
    client, model, mocap_error, close_mocap = (None, None, sim_failed("mocap"), None) \
        if sim_failed("mocap") else open_mocap_for_doctor(cfg, world, clock)

    say("starting the camera")
    serial = None
    if cfg.camera.driver != "simulated":
        with contextlib.suppress(Exception):
            serial = next((c.serial for c in zed_cameras(RigFacts(usb=usb)) if c.serial), None)
    cam = CameraFacts(simulated=cfg.camera.driver == "simulated",
                      calibration=gather_calibration(cfg, serial),
                      video_node=None if cfg.camera.driver == "simulated"
                      else path_access(_video_node(cfg.camera.device)))
    camera, cam_error = (None, sim_failed("camera")) if sim_failed("camera") \
        else open_camera_for_doctor(cfg, world)
    cam = dataclasses.replace(cam, open_error=cam_error)
    try:
        if camera is not None:
            cam = _first_frame(cfg, camera, clock, cam)
        if camera is not None or client is not None:
            say(f"counting frames for {window_s:g} s")
        cam, mocap_counts = _count_frames(camera, client if mocap_error is None else None,
                                          clock, window_s, cam)
        mocap = _mocap_facts(cfg, client, model, mocap_error, mocap_base)
        mocap = dataclasses.replace(mocap, **mocap_counts)
        if client is not None and mocap_error is None:
            tracked = {body: _tracked_now(client, body, clock, m.timeout_s)
                       for body in (m.target_body, m.support_body) if body in client.bodies}
            mocap = dataclasses.replace(mocap, tracked_now=tracked)
    finally:
        for close in (camera.close if camera is not None else None, close_mocap):
            if close is not None:
                with contextlib.suppress(Exception):
                    close()
    return RigFacts(user, ports, ports_error, usb, stage, cam, mocap, disk)


def _tracked_now(client: Any, body: str, clock: Clock, timeout_s: float) -> bool:
    """Whether ``body`` has a valid pose at the present host time, asked as the acquisition
    asks before a sweep: again every 20 ms for up to ``timeout_s`` real seconds."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if client.pose_at(body, clock.now()).valid:
                return True
        except Exception:  # noqa: BLE001 - a body the client does not record
            return False
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)


def _first_frame(cfg: RigConfig, camera: Any, clock: Clock,
                 cam: CameraFacts) -> CameraFacts:
    try:
        info = camera.identify()
        cam = dataclasses.replace(cam, identity=_plain(vars(info)))
        camera.start()  # a new simulated camera shows the target scene, as a sweep does
        frame = camera.frame_after(clock.now(), timeout_s=cfg.camera.frame_timeout_s)
    except Exception as e:  # noqa: BLE001
        return dataclasses.replace(cam, frame_error=Failure.of(e))
    size = None
    with contextlib.suppress(Exception):
        size = len(encode_image(frame.image, cfg.camera.image_format))
    return dataclasses.replace(cam, frame_shape=tuple(int(s) for s in frame.image.shape),
                               encoded_frame_bytes=size)


def _count_frames(camera: Any, client: Any, clock: Clock, window_s: float,
                  cam: CameraFacts) -> tuple[CameraFacts, dict[str, Any]]:
    """Frames the camera grabbed and the mocap accepted, of those exposed within ``window_s``
    host seconds.

    Both are counted on the frames' own times (the camera's mid-exposure stamps, the
    server's clock), not on when the host happened to handle them: a grabber or a receiver
    that the host's scheduler held back at either end of the window has caught up with the
    same frames once each device has one exposed after that end.
    """
    streaming = camera is not None and cam.frame_error is None
    if not streaming and client is None:
        return cam, {}
    t0 = clock.now()
    c0 = _camera_mark(camera, t0) if streaming else (0, 0)
    m0 = client.stats().frames if client is not None else 0
    n0 = _server_frame(client)
    clock.sleep(window_s)
    t1 = clock.now()
    c1 = _camera_mark(camera, t1) if streaming else (0, 0)
    n1 = _server_frame(client)
    dt = t1 - t0 if math.isfinite(t1 - t0) else 0.0
    if streaming:
        cam = dataclasses.replace(cam, frames_in_window=c1[0] - c0[0],
                                  dropped_in_window=c1[1] - c0[1], window_s=dt,
                                  read_failures=camera.read_failures)
    counts = {}
    if client is not None:
        exposed = _mocap_frames_between(client, t0, t1)
        counts = {"frames_in_window": client.stats().frames - m0 if exposed is None else exposed,
                  "window_s": dt}
        if n0 is not None and n1 is not None and n1[1] > n0[1] and n1[0] > n0[0]:
            counts["server_rate_hz"] = (n1[0] - n0[0]) / (n1[1] - n0[1])
    return cam, counts


#: real seconds a count waits at each end of its window for the first frame exposed after it
_MARK_WAIT_S = 2.0


def _camera_mark(camera: Any, t: float) -> tuple[int, int]:
    """(frames grabbed, frames dropped) of the camera, of those exposed before host time ``t``.

    Waits (at most :data:`_MARK_WAIT_S` real seconds, plus two frame periods) until the
    grabber holds a frame exposed after ``t``; a camera that gives no such count, or no
    such frame in time: what it grabbed and dropped so far.
    """
    before = getattr(camera, "grabbed_before", None)
    period_s = getattr(camera, "period_s", 0.0)
    deadline = time.monotonic() + _MARK_WAIT_S + camera.clock.real_seconds(2 * period_s)
    while before is not None:
        try:
            counts = before(t)
        except Exception:  # noqa: BLE001 - those frames left its buffer: count them as grabbed
            break
        if counts is not None:
            return counts
        if time.monotonic() > deadline:
            break
        time.sleep(0.005)
    return camera.frames_grabbed, camera.dropped


def _mocap_frames_between(client: Any, t0: float, t1: float) -> int | None:
    """Frames the client accepted of those exposed between host times ``t0`` and ``t1`` (the
    samples of its first body, on the server's clock), once one exposed after ``t1`` has
    arrived (at most :data:`_MARK_WAIT_S` real seconds); None without a body or a clock
    estimate, or when none arrives."""
    body = next(iter(client.bodies), None)
    if body is None:
        return None
    deadline = time.monotonic() + _MARK_WAIT_S
    while True:
        est = client.clock_estimate
        if est is not None:
            try:
                s = np.asarray(client.samples(body)["server_time_s"])
            except Exception:  # noqa: BLE001
                return None
            s0, s1 = (float(x) for x in est.to_server(np.array([t0, t1])))
            if len(s) and s.max() >= s1:
                return int(np.count_nonzero((s >= s0) & (s < s1)))
        if time.monotonic() > deadline:
            return None
        time.sleep(0.005)


def _server_frame(client: Any) -> tuple[int, float] | None:
    """(frame number, server time) of the newest frame the client handled, if it knows both."""
    if client is None or not client.bodies:
        return None
    try:
        n = client.stats().last_frame_number
        t = client.samples(next(iter(client.bodies)))["server_time_s"]
    except Exception:  # noqa: BLE001
        return None
    if n is None or len(t) == 0:
        return None
    return int(n), float(t[-1])
