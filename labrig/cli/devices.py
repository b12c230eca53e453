"""``labrig devices``: list the rig's controllers and cameras that are plugged in.

Serial ports come from pyserial's port listing (``serial.tools.list_ports``),
which reads USB vendor/product ids and serial numbers from the system without
opening the ports. Recognised:

* Thorlabs APT controllers: FTDI chip with Thorlabs' product id ``0403:faf0``;
  the first two digits of the 8-digit serial number name the controller type
  (55 K10CR1, 27 KDC101, 28 KBD101, 83 TDC001, 26 KST101, 40 benchtop stepper).
* Zaber devices: a USB serial port whose manufacturer or product string names
  Zaber (their USB-serial chips use generic vendor ids).
* Stereolabs ZED cameras: USB vendor ``0x2b03``, found with pyusb
  (:mod:`drivers.camera.discovery`); without a libusb backend this part is
  skipped with a message saying so.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import click

THORLABS_FTDI = (0x0403, 0xFAF0)
#: first two digits of a Thorlabs serial number -> controller
THORLABS_PREFIXES = {55: "K10CR1", 27: "KDC101", 28: "KBD101", 83: "TDC001", 26: "KST101",
                     40: "benchtop stepper (BSC101/SSC20x)", 73: "BBD10x brushless benchtop"}


@dataclass(frozen=True)
class FoundDevice:
    """A recognised device: ``kind`` is ``"stage"`` or ``"camera"``."""

    kind: str
    vendor: str
    model: str
    serial_number: str | None
    port: str | None = None
    protocol: str | None = None
    note: str = ""


@dataclass
class DiscoveryReport:
    devices: list[FoundDevice] = field(default_factory=list)
    other_ports: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def _thorlabs_model(serial: str | None) -> str:
    if serial and len(serial) >= 2 and serial[:2].isdigit():
        return THORLABS_PREFIXES.get(int(serial[:2]), f"APT controller (serial prefix {serial[:2]})")
    return "APT controller"


def _is_zaber(port: Any) -> bool:
    text = " ".join(str(getattr(port, a, "") or "") for a in ("manufacturer", "product", "description"))
    return "zaber" in text.lower()


def _list_serial_ports() -> list[Any]:
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from serial.tools import list_ports

    return list(list_ports.comports())


def discover(list_ports: Callable[[], Iterable[Any]] | None = None,
             find_cameras: Callable[[], Iterable[Any]] | None = None) -> DiscoveryReport:
    """Recognised stage controllers (serial ports) and ZED cameras (USB), with serial numbers.

    ``list_ports`` returns pyserial ``ListPortInfo``-like objects (``device``,
    ``vid``, ``pid``, ``serial_number``, ``manufacturer``, ``product``,
    ``description``); ``find_cameras`` is passed to
    :func:`drivers.camera.discovery.discover_zed_cameras`. A missing USB backend
    or an unreadable bus is recorded in ``problems``, never raised.
    """
    report = DiscoveryReport()
    try:
        ports = list((list_ports or _list_serial_ports)())
    except Exception as e:  # noqa: BLE001 - any failure of the OS listing is reported, not raised
        ports = []
        report.problems.append(f"serial ports were not listed: {e}")
    for p in ports:
        vid, pid = getattr(p, "vid", None), getattr(p, "pid", None)
        serial = getattr(p, "serial_number", None) or None
        dev = getattr(p, "device", "?")
        if (vid, pid) == THORLABS_FTDI:
            report.devices.append(FoundDevice("stage", "Thorlabs", _thorlabs_model(serial), serial, dev,
                                              "apt", "stage.driver: apt"))
        elif _is_zaber(p):
            report.devices.append(FoundDevice("stage", "Zaber", getattr(p, "product", None) or "Zaber device",
                                              serial, dev, "zaber", "stage.driver: zaber"))
        elif vid is not None:
            report.other_ports.append(f"{dev} (USB {vid:04x}:{pid or 0:04x} {getattr(p, 'description', '')})")
    try:
        # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
        from drivers.camera.discovery import discover_zed_cameras

        for cam in discover_zed_cameras(find_cameras):
            where = f"bus {cam.bus} address {cam.address}" if cam.bus is not None else None
            report.devices.append(FoundDevice("camera", "Stereolabs", cam.model, cam.serial, where,
                                              None, cam.problem or ""))
    except Exception as e:  # noqa: BLE001 - DeviceNotFound (no libusb backend), USBError (rights)
        report.problems.append(f"USB cameras were not scanned: {e}")
    return report


def format_report(report: DiscoveryReport) -> str:
    """The report as the lines ``labrig devices`` prints."""
    lines = []
    if report.devices:
        for d in report.devices:
            serial = d.serial_number or "unknown"
            at = f" at {d.port}" if d.port else ""
            extra = f"  ({d.note})" if d.note else ""
            lines.append(f"{d.kind:6s} {d.vendor} {d.model}, serial number {serial}{at}{extra}")
    else:
        lines.append("no stage controller or ZED camera is connected (none recognised on the serial "
                     "ports or the USB bus)")
    if report.other_ports:
        lines.append("other USB serial ports: " + "; ".join(report.other_ports))
    lines += [f"note: {p}" for p in report.problems]
    return "\n".join(lines)


@click.command("devices", short_help="List connected stages and cameras.")
def devices() -> None:
    """List the connected stage controllers (Thorlabs APT, Zaber) and ZED cameras."""
    click.echo(format_report(discover()))
