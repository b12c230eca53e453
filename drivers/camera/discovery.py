"""Find Stereolabs cameras on the USB bus (pyusb) and pick their factory calibration files.

A ZED enumerates as USB vendor ``0x2b03`` (Stereolabs). The video function has
product ids ``0xf580``/``0xf582`` (ZED), ``0xf680``/``0xf682`` (ZED Mini),
``0xf780`` (ZED 2), ``0xf880`` (ZED 2i); the newer cameras add a sensor
microcontroller (``0xf681``, ``0xf781``, ``0xf881``) whose USB serial-number
string is the camera's serial number (product ids from Stereolabs' ZED Open
Capture, ``include/defines.hpp``). The factory calibration of serial ``N`` is
the file ``SN<N>.conf``.

Reading string descriptors needs access rights to the device (a udev rule);
without them the serial number is reported as unknown, with the reason.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rigcore.errors import DeviceNotFound

STEREOLABS_VENDOR_ID = 0x2B03

#: product id -> (camera model, function)
STEREOLABS_PRODUCTS: dict[int, tuple[str, str]] = {
    0xF580: ("ZED", "video"),
    0xF582: ("ZED", "video"),
    0xF680: ("ZED Mini", "video"),
    0xF682: ("ZED Mini", "video"),
    0xF780: ("ZED 2", "video"),
    0xF880: ("ZED 2i", "video"),
    0xF681: ("ZED Mini", "sensors"),
    0xF781: ("ZED 2", "sensors"),
    0xF881: ("ZED 2i", "sensors"),
}


@dataclass(frozen=True)
class UsbCamera:
    """One Stereolabs camera found on the bus."""

    model: str
    serial: str | None
    product_ids: tuple[int, ...]
    bus: int | None
    address: int | None
    problem: str | None = None  # why the serial number could not be read

    @property
    def calibration_name(self) -> str | None:
        return f"SN{self.serial}.conf" if self.serial else None


def _read_serial(dev: Any) -> tuple[str | None, str | None]:
    try:
        s = dev.serial_number
    except Exception as e:  # noqa: BLE001 - pyusb raises USBError/ValueError/NotImplementedError
        return None, f"cannot read the USB serial number ({e}): install the Stereolabs udev rule"
    if not s:
        return None, "the device reports no serial number"
    digits = re.sub(r"\D", "", str(s))
    return (digits or None), (None if digits else f"serial number {s!r} has no digits")


def _usb_find() -> Iterable[Any]:
    import usb.core  # pyusb, a declared dependency

    try:
        return list(usb.core.find(find_all=True, idVendor=STEREOLABS_VENDOR_ID))
    except usb.core.NoBackendError:
        raise DeviceNotFound(
            "pyusb found no USB backend (libusb-1.0 is not installed): install it "
            "(Debian/Ubuntu: apt install libusb-1.0-0) or set camera.calibration_file explicitly"
        ) from None


def discover_zed_cameras(find: Callable[[], Iterable[Any]] | None = None) -> list[UsbCamera]:
    """Stereolabs cameras on the USB bus, one entry per camera (video + sensor functions merged).

    ``find`` returns pyusb-like devices (``idVendor``, ``idProduct``, ``serial_number``,
    ``bus``, ``address``); default: pyusb on vendor 0x2b03. Raises
    :class:`~rigcore.errors.DeviceNotFound` (with what to do) when pyusb has no backend.
    """
    devices = list((find or _usb_find)())
    cams: dict[str, dict[str, Any]] = {}
    anonymous: list[UsbCamera] = []
    for dev in devices:
        if getattr(dev, "idVendor", None) != STEREOLABS_VENDOR_ID:
            continue
        pid = int(getattr(dev, "idProduct", 0))
        model, _function = STEREOLABS_PRODUCTS.get(pid, (f"Stereolabs 0x{pid:04x}", "unknown"))
        serial, problem = _read_serial(dev)
        bus, addr = getattr(dev, "bus", None), getattr(dev, "address", None)
        if serial is None:
            anonymous.append(UsbCamera(model, None, (pid,), bus, addr, problem))
            continue
        entry = cams.setdefault(serial, {"model": model, "pids": [], "bus": bus, "addr": addr})
        entry["pids"].append(pid)
        if STEREOLABS_PRODUCTS.get(pid, ("", ""))[1] == "video":
            entry.update(model=model, bus=bus, addr=addr)
    found = [UsbCamera(e["model"], s, tuple(e["pids"]), e["bus"], e["addr"]) for s, e in cams.items()]
    # a video function without readable serial that belongs to a camera already found is no news
    models_found = {c.model for c in found}
    found += [a for a in anonymous if a.model not in models_found]
    return found


def calibration_file_for(folder: str | Path, serial: str | None = None,
                         find: Callable[[], Iterable[Any]] | None = None) -> Path:
    """The factory calibration file ``SN<serial>.conf`` in ``folder`` for the connected ZED.

    With ``serial`` None the camera is discovered on the USB bus; exactly one
    camera with a readable serial number must be connected. Raises
    :class:`~rigcore.errors.DeviceNotFound` saying what is missing.
    """
    folder = Path(folder)
    if serial is None:
        cams = discover_zed_cameras(find)
        with_serial = [c for c in cams if c.serial]
        if not with_serial:
            why = "; ".join(c.problem or "" for c in cams if c.problem)
            raise DeviceNotFound(
                "no Stereolabs camera with a readable serial number on the USB bus"
                + (f" ({why})" if why else "")
                + ": connect the ZED, or set camera.calibration_file explicitly"
            )
        if len(with_serial) > 1:
            raise DeviceNotFound(
                "several Stereolabs cameras connected (serials "
                + ", ".join(c.serial or "?" for c in with_serial)
                + "): set camera.calibration_file to the one in use"
            )
        serial = with_serial[0].serial
    path = folder / f"SN{serial}.conf"
    if not path.is_file():
        have = sorted(p.name for p in folder.glob("SN*.conf")) if folder.is_dir() else []
        raise DeviceNotFound(
            f"no factory calibration {path.name} in {folder} (found: {', '.join(have) or 'none'}): "
            f"download it from Stereolabs for serial {serial} into that folder"
        )
    return path
