"""The facts that ``labrig doctor`` gathers: plain, frozen data, nothing live.

Every check of :mod:`labrig.doctor.checks` is a pure function of a
:class:`RigFacts` (and the rig configuration), so a test builds the facts of any
situation (a controller without a driver, a ZED on a USB 2 port, a mocap stream
on the wrong interface) and asserts the verdict. Only
:mod:`labrig.doctor.gather` touches the system and the devices to fill them in.

Units: seconds (``*_s``), bytes (``*_bytes``), megabits per second
(``speed_mbps``, as sysfs reports a USB link). Host times are on the host clock
of the rig (``time.monotonic``, or the simulated world's clock).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Failure:
    """An operation that raised: the exception's type name and message."""

    kind: str
    message: str

    @classmethod
    def of(cls, exc: BaseException) -> Failure:
        return cls(type(exc).__name__, str(exc) or type(exc).__name__)

    def __str__(self) -> str:
        return f"{self.kind}: {self.message}"


@dataclass(frozen=True)
class UserFacts:
    """Who runs labrig, and which groups the process has now and will have at the next login."""

    user: str = ""
    process_groups: tuple[str, ...] = ()
    member_groups: tuple[str, ...] = ()  # the group database's view (after a fresh login)
    is_root: bool = False
    platform: str = "linux"


@dataclass(frozen=True)
class PathAccess:
    """A device node (serial port, video node) as the file system shows it to this process."""

    path: str
    resolved: str = ""
    exists: bool = False
    is_char_device: bool = False
    readable: bool = False
    writable: bool = False
    mode: int | None = None  # permission bits (st_mode & 0o777)
    owner: str | None = None
    group: str | None = None


@dataclass(frozen=True)
class SerialPortFact:
    """One entry of the serial port listing (pyserial's ``list_ports``): no port is opened."""

    device: str
    vid: int | None = None
    pid: int | None = None
    serial_number: str | None = None
    manufacturer: str | None = None
    product: str | None = None
    description: str = ""


@dataclass(frozen=True)
class UsbInterfaceFact:
    """One interface of a USB device: the kernel driver bound to it and its tty nodes."""

    name: str  # sysfs name, e.g. "1-2:1.0"
    driver: str | None = None
    ttys: tuple[str, ...] = ()


@dataclass(frozen=True)
class UsbDeviceFact:
    """One USB device's descriptors and link (sysfs ``/sys/bus/usb/devices`` or pyusb).

    ``speed_mbps`` is the negotiated link: 1.5, 12 (USB 1), 480 (USB 2), 5000,
    10000, 20000 (USB 3). ``bcd_usb`` is the device descriptor's USB release
    ("3.00"); a USB 3 device on a USB 2 link usually reports "2.10".
    """

    vendor_id: int
    product_id: int
    bcd_usb: str | None = None
    speed_mbps: float | None = None
    bus: int | None = None
    address: int | None = None
    serial: str | None = None
    manufacturer: str | None = None
    product: str | None = None
    path: str = ""
    interfaces: tuple[UsbInterfaceFact, ...] = ()

    # the attributes of a pyusb device, so discovery code can take these facts directly
    @property
    def idVendor(self) -> int:  # noqa: N802 - pyusb's name
        return self.vendor_id

    @property
    def idProduct(self) -> int:  # noqa: N802
        return self.product_id

    @property
    def serial_number(self) -> str | None:
        return self.serial


@dataclass(frozen=True)
class UsbListing:
    """The USB devices present; ``source`` says how they were listed (``"none"``: they were not)."""

    devices: tuple[UsbDeviceFact, ...] = ()
    source: str = "none"  # "sysfs", "pyusb", "none"
    problem: str = ""


@dataclass(frozen=True)
class StageFacts:
    """The stage: its port, its answer to the identification request (and how long it took),
    its state.

    ``identity`` holds the fields of :class:`drivers.stage.base.StageIdentity`;
    ``status`` those of the controller's status (``homed``, ``moving``,
    ``fault``, ``limit``, ...). ``counts_per_deg`` comes from the stage table of
    the configured model (no device needed); ``model_error`` says why it could not.
    """

    simulated: bool = False
    port: str | None = None
    port_access: PathAccess | None = None
    identity: dict[str, Any] | None = None
    status: dict[str, Any] | None = None
    error: Failure | None = None
    attempted: bool = False  # the driver was opened (False: not tried, see ``error``)
    identify_s: float | None = None  # real seconds the identification request took
    counts_per_deg: float | None = None
    model_error: str = ""


@dataclass(frozen=True)
class CalibrationFacts:
    """The camera's factory calibration as configured and as found on disk."""

    calibration_file: str | None = None
    calibration_dir: str | None = None
    dir_exists: bool = False
    dir_listing: tuple[str, ...] = ()  # SN*.conf names in calibration_dir
    loaded_from: str | None = None
    file_serial: str | None = None
    sections: tuple[str, ...] = ()
    load_error: Failure | None = None
    model_error: Failure | None = None  # the model for the configured mode and eye
    builtin: bool = False  # the simulated camera's own factory calibration


@dataclass(frozen=True)
class CameraFacts:
    """The camera: its node, identity, calibration and a short run of frames.

    Rates are counted over ``window_s`` seconds of the host clock: the frames exposed in
    that window (by their mid-exposure stamps), grabbed or dropped.
    """

    simulated: bool = False
    video_node: PathAccess | None = None
    identity: dict[str, Any] | None = None
    open_error: Failure | None = None
    calibration: CalibrationFacts = field(default_factory=CalibrationFacts)
    frame_shape: tuple[int, ...] | None = None
    frame_error: Failure | None = None
    frames_in_window: int = 0
    window_s: float = 0.0
    dropped_in_window: int = 0
    read_failures: int = 0
    encoded_frame_bytes: int | None = None


@dataclass(frozen=True)
class MocapFacts:
    """The NatNet stream: the server's answer, the bodies, the frames, the clock echoes.

    ``echoes`` are clock round trips ``(host_send_s, host_receive_s, server_s)``;
    frames arriving are counted over ``window_s`` seconds of the host clock (those
    exposed in it, by the server's clock, when a body is recorded);
    ``server_rate_hz`` is the server's own frame rate over that window (frame
    numbers per second of its clock: free of network and scheduling bunching).
    """

    simulated: bool = False
    multicast: bool = False
    local_address: str = ""
    local_address_error: str = ""  # binding a socket to local_address failed with this
    interface_addresses: tuple[tuple[str, str], ...] = ()  # (interface, IPv4 address)
    error: Failure | None = None
    server_app: str = ""
    server_app_version: str = ""
    server_natnet_version: str = ""
    streaming_version: str = ""
    version_note: str = ""
    described_bodies: tuple[str, ...] = ()
    tracked_now: dict[str, bool] = field(default_factory=dict)
    samples: dict[str, int] = field(default_factory=dict)
    untracked: dict[str, int] = field(default_factory=dict)
    frames_in_window: int = 0
    window_s: float = 0.0
    server_rate_hz: float | None = None  # frame numbers per server second over the window
    frames: int = 0
    missing: int = 0
    malformed: int = 0
    duplicates: int = 0
    echoes: tuple[tuple[float, float, float], ...] = ()
    clock_source: str | None = None  # "echo", "one-way" or None (no estimate)


@dataclass(frozen=True)
class DiskFacts:
    """Where sessions will be written and the room there."""

    out_dir: str = "."
    checked_dir: str = ""  # the nearest existing folder of out_dir
    free_bytes: int | None = None
    writable: bool = False
    error: str = ""


@dataclass(frozen=True)
class RigFacts:
    """Everything the checks look at."""

    user: UserFacts = field(default_factory=UserFacts)
    serial_ports: tuple[SerialPortFact, ...] = ()
    serial_ports_error: str = ""
    usb: UsbListing = field(default_factory=UsbListing)
    stage: StageFacts = field(default_factory=StageFacts)
    camera: CameraFacts = field(default_factory=CameraFacts)
    mocap: MocapFacts = field(default_factory=MocapFacts)
    disk: DiskFacts = field(default_factory=DiskFacts)


def to_plain(obj: Any) -> Any:
    """Plain data (dicts, lists, numbers, text) of facts, for ``labrig doctor --json``."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, float) and obj != obj:
        return None
    return obj
