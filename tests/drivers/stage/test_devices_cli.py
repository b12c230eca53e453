"""``labrig devices``: recognising controllers and cameras from their USB descriptors."""

from __future__ import annotations

from click.testing import CliRunner

from drivers.camera.discovery import STEREOLABS_VENDOR_ID
from labrig.cli import cli
from labrig.cli.devices import discover, format_report
from labrig.doctor.facts import SerialPortFact, UsbDeviceFact
from rigcore.errors import DeviceNotFound

# the listings as the doctor records them (pyserial's and pyusb's attributes)
Port = SerialPortFact


def Usb(vendor_id: int, product_id: int, serial: str | None) -> UsbDeviceFact:  # noqa: N802
    return UsbDeviceFact(vendor_id, product_id, serial=serial, bus=1, address=4)


def test_recognises_thorlabs_zaber_and_zed_with_serial_numbers() -> None:
    ports = [
        Port("/dev/ttyUSB0", 0x0403, 0xFAF0, "55001234", "Thorlabs", "Kinesis K10CR1"),
        Port("/dev/ttyUSB1", 0x0403, 0xFAF0, "27500111", "Thorlabs", "Brushed Motor Controller"),
        Port("/dev/ttyUSB2", 0x0403, 0x6001, "AB12CD", "Zaber Technologies Inc.", "X-RSW60C"),
        Port("/dev/ttyACM0", 0x2341, 0x0043, "X1", "Arduino", "Uno", "Arduino Uno"),
        Port("/dev/ttyS0"),  # a built-in UART: no USB ids, not listed
    ]
    cams = [Usb(STEREOLABS_VENDOR_ID, 0xF780, "28000017"), Usb(0x046D, 0x0825, "ABC")]
    rep = discover(lambda: ports, lambda: cams)
    found = [(d.kind, d.vendor, d.model, d.serial_number, d.port, d.protocol) for d in rep.devices]
    assert found == [
        ("stage", "Thorlabs", "K10CR1", "55001234", "/dev/ttyUSB0", "apt"),
        ("stage", "Thorlabs", "KDC101", "27500111", "/dev/ttyUSB1", "apt"),
        ("stage", "Zaber", "X-RSW60C", "AB12CD", "/dev/ttyUSB2", "zaber"),
        ("camera", "Stereolabs", "ZED 2", "28000017", "bus 1 address 4", None),
    ]
    assert rep.other_ports == ["/dev/ttyACM0 (USB 2341:0043 Arduino Uno)"]
    text = format_report(rep)
    assert "Thorlabs K10CR1, serial number 55001234 at /dev/ttyUSB0" in text
    assert "ZED 2, serial number 28000017" in text


def test_says_plainly_when_nothing_is_connected() -> None:
    rep = discover(lambda: [], lambda: [])
    assert rep.devices == [] and rep.problems == []
    assert format_report(rep).startswith("no stage controller or ZED camera is connected")


def test_a_missing_usb_backend_is_reported_not_raised() -> None:
    def no_backend():
        raise DeviceNotFound("pyusb found no USB backend (libusb-1.0 is not installed)")

    rep = discover(lambda: [Port("/dev/ttyUSB0", 0x0403, 0xFAF0, "83000001")], no_backend)
    assert [d.model for d in rep.devices] == ["TDC001"]
    assert any("no USB backend" in p for p in rep.problems)
    assert "note: USB cameras were not scanned" in format_report(rep)


def test_cli_runs_on_this_machine() -> None:
    res = CliRunner().invoke(cli, ["devices"])
    assert res.exit_code == 0, res.output
    assert res.output.strip()
