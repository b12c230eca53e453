"""Thorlabs APT (Kinesis) binary protocol: codec, rotation-stage table and driver.

Reference: Thorlabs, "APT Controllers Host-Controller Communications Protocol"
(issues 15 to 39; message ids, layouts and status bits below are from it).

Framing
-------
Every message starts with a 6-byte header, little-endian::

    short:  | msg id (u16) | param1 (u8) | param2 (u8) | dest (u8)        | source (u8) |
    long:   | msg id (u16) | data length (u16)        | dest | 0x80 (u8) | source (u8) | data...

A set bit 7 of the destination byte marks a long message; its data packet
follows. Addresses: host 0x01, rack motherboard 0x11, bays 0x21..0x2A, a
generic USB unit (K-Cube, T-Cube, K10CR1, benchtop single channel) 0x50.

The parser trusts no field: a short/long form the id does not have, a data
length other than the id's layout, an invalid address or an out-of-range
enumeration raises :class:`~rigcore.errors.ProtocolError`, so a corrupted
stream is detected, never mis-read. A message whose id this codec does not
implement but whose header is well formed (valid addresses; a long form's data
length at most :data:`MAX_UNKNOWN_DATA_LENGTH`) is skipped whole by the stream
decoder, as the controllers skip what they do not implement: the header gives
every message's length, so every byte after it is kept (logged at DEBUG with
its id and length). :func:`parse_message` on such a single frame still raises.

Parameter messages (``SET``/``REQ``/``GET`` triples) the set-up of public
clients uses are implemented: velocity 0x0413-5, jog 0x0416-8, limit switches
0x0423-5, power 0x0426-8, general move (backlash) 0x043A-C, home 0x0440-2,
encoder counter 0x0409-B, position counter 0x0410-2 and the stored relative
and absolute move distances 0x0445-7 / 0x0450-2.

Status messages carry a 14-byte block ``chan(u16) position(i32) X(4 bytes)
status bits(u32)``; X is ``encoder count(i32)`` in the stepper form
(``MOT_GET_STATUSUPDATE``) and ``velocity(i16) motor current(i16)`` in the DC
servo form (``MOT_GET_DCSTATUSUPDATE``, named ``GET_USTATUSUPDATE`` in later
issues). ``MOT_MOVE_COMPLETED``/``MOT_MOVE_STOPPED`` carry the block in the
controller's own form. The DC velocity word's scaling is not used by labrig.

Serial settings: 115200 baud 8N1, RTS/CTS flow control; on open the host
purges the FTDI buffers between 50 ms dwells and toggles RTS, then sends
``HW_NO_FLASH_PROGRAMMING``. DC servo controllers streaming status updates
expect ``MOT_ACK_DCSTATUSUPDATE`` from the host at least about once a second.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from rigcore.errors import ConfigError, DeviceError, DeviceStateError, DeviceTimeout, ProtocolError

from ._link import BufferedDecoder, SerialLink
from .base import (
    Clock,
    MotionParams,
    PositionReading,
    Stage,
    StageFaultError,
    StageIdentity,
    StageStatus,
    quantize_step,
)

log = logging.getLogger(__name__)

HOST = 0x01
RACK = 0x11
USB_UNIT = 0x50
BAYS = tuple(range(0x21, 0x2B))
VALID_ADDRESSES = frozenset((HOST, RACK, USB_UNIT, *BAYS))
HEADER_SIZE = 6


class MsgId(IntEnum):
    """APT message ids (the ``MGMSG_`` prefix dropped)."""

    HW_DISCONNECT = 0x0002
    HW_REQ_INFO = 0x0005
    HW_GET_INFO = 0x0006
    HW_START_UPDATEMSGS = 0x0011
    HW_STOP_UPDATEMSGS = 0x0012
    HW_NO_FLASH_PROGRAMMING = 0x0018
    HW_RESPONSE = 0x0080
    HW_RICHRESPONSE = 0x0081
    MOD_SET_CHANENABLESTATE = 0x0210
    MOD_REQ_CHANENABLESTATE = 0x0211
    MOD_GET_CHANENABLESTATE = 0x0212
    MOD_IDENTIFY = 0x0223
    MOT_SET_ENCCOUNTER = 0x0409
    MOT_REQ_ENCCOUNTER = 0x040A
    MOT_GET_ENCCOUNTER = 0x040B
    MOT_SET_POSCOUNTER = 0x0410
    MOT_REQ_POSCOUNTER = 0x0411
    MOT_GET_POSCOUNTER = 0x0412
    MOT_SET_VELPARAMS = 0x0413
    MOT_REQ_VELPARAMS = 0x0414
    MOT_GET_VELPARAMS = 0x0415
    MOT_SET_JOGPARAMS = 0x0416
    MOT_REQ_JOGPARAMS = 0x0417
    MOT_GET_JOGPARAMS = 0x0418
    MOT_SET_LIMSWITCHPARAMS = 0x0423
    MOT_REQ_LIMSWITCHPARAMS = 0x0424
    MOT_GET_LIMSWITCHPARAMS = 0x0425
    MOT_SET_POWERPARAMS = 0x0426
    MOT_REQ_POWERPARAMS = 0x0427
    MOT_GET_POWERPARAMS = 0x0428
    MOT_REQ_STATUSBITS = 0x0429
    MOT_GET_STATUSBITS = 0x042A
    MOT_SET_GENMOVEPARAMS = 0x043A
    MOT_REQ_GENMOVEPARAMS = 0x043B
    MOT_GET_GENMOVEPARAMS = 0x043C
    MOT_SET_HOMEPARAMS = 0x0440
    MOT_REQ_HOMEPARAMS = 0x0441
    MOT_GET_HOMEPARAMS = 0x0442
    MOT_MOVE_HOME = 0x0443
    MOT_MOVE_HOMED = 0x0444
    MOT_SET_MOVERELPARAMS = 0x0445
    MOT_REQ_MOVERELPARAMS = 0x0446
    MOT_GET_MOVERELPARAMS = 0x0447
    MOT_MOVE_RELATIVE = 0x0448
    MOT_SET_MOVEABSPARAMS = 0x0450
    MOT_REQ_MOVEABSPARAMS = 0x0451
    MOT_GET_MOVEABSPARAMS = 0x0452
    MOT_MOVE_ABSOLUTE = 0x0453
    MOT_MOVE_VELOCITY = 0x0457
    MOT_MOVE_COMPLETED = 0x0464
    MOT_MOVE_STOP = 0x0465
    MOT_MOVE_STOPPED = 0x0466
    MOT_REQ_STATUSUPDATE = 0x0480
    MOT_GET_STATUSUPDATE = 0x0481
    MOT_REQ_DCSTATUSUPDATE = 0x0490
    MOT_GET_DCSTATUSUPDATE = 0x0491
    MOT_ACK_DCSTATUSUPDATE = 0x0492


# param1 / param2 enumerations
ENABLE, DISABLE = 0x01, 0x02
FORWARD, REVERSE = 0x01, 0x02
STOP_IMMEDIATE, STOP_PROFILED = 0x01, 0x02

# status bits (MOT_GET_STATUSUPDATE / DCSTATUSUPDATE / STATUSBITS)
SB_FWD_HW_LIMIT = 0x00000001  # forward (CW) hardware limit switch active
SB_REV_HW_LIMIT = 0x00000002
SB_FWD_SW_LIMIT = 0x00000004
SB_REV_SW_LIMIT = 0x00000008
SB_MOVING_FWD = 0x00000010
SB_MOVING_REV = 0x00000020
SB_JOGGING_FWD = 0x00000040
SB_JOGGING_REV = 0x00000080
SB_CONNECTED = 0x00000100
SB_HOMING = 0x00000200
SB_HOMED = 0x00000400
SB_INITIALISING = 0x00000800  # brushless phase initialisation
SB_TRACKING = 0x00001000
SB_SETTLED = 0x00002000
SB_MOTION_ERROR = 0x00004000  # excessive position error
SB_INSTRUMENT_ERROR = 0x00008000
SB_INTERLOCK = 0x00010000
SB_OVERTEMP = 0x00020000
SB_BUS_VOLTAGE_FAULT = 0x00040000
SB_COMMUTATION_ERROR = 0x00080000
SB_CURRENT_LIMIT = 0x01000000
SB_ENABLED = 0x80000000
SB_MOVING = SB_MOVING_FWD | SB_MOVING_REV | SB_JOGGING_FWD | SB_JOGGING_REV
_FAULT_BITS = {
    SB_MOTION_ERROR: "motion error (excessive position error: stalled or blocked)",
    SB_INSTRUMENT_ERROR: "instrument error",
    SB_OVERTEMP: "over-temperature",
    SB_BUS_VOLTAGE_FAULT: "bus voltage fault",
    SB_COMMUTATION_ERROR: "commutation error",
    SB_CURRENT_LIMIT: "motor current limit",
}


# =========================================================================== codec


@dataclass(frozen=True)
class _Layout:
    fmt: str
    names: tuple[str, ...]

    @property
    def size(self) -> int:
        return struct.calcsize(self.fmt)


_STATUS_BLOCK = _Layout("<Hl4sI", ("chan_ident", "position", "middle", "status_bits"))
_INFO = _Layout("<l8sH4B48s12sHHH", ("serial_number", "model_number", "hw_type", "fw_minor",
                                      "fw_interim", "fw_major", "fw_unused", "notes", "empty",
                                      "hw_version", "mod_state", "n_channels"))
_CHAN_POS = _Layout("<Hl", ("chan_ident", "position"))
_VELPARAMS = _Layout("<Hlll", ("chan_ident", "min_velocity", "acceleration", "max_velocity"))
_HOMEPARAMS = _Layout("<HHHll", ("chan_ident", "home_dir", "limit_switch", "home_velocity",
                                 "offset_distance"))
#: jog_mode 1 continuous / 2 single step; stop_mode 1 immediate / 2 profiled
_JOGPARAMS = _Layout("<HHllllH", ("chan_ident", "jog_mode", "step_size", "min_velocity",
                                  "acceleration", "max_velocity", "stop_mode"))
#: hard limits: 1 ignore, 2 make on contact, 3 break on contact, ...; soft limits in
#: position counts; soft_limit_mode 1 ignore, 2 stop immediate, 3 stop profiled
_LIMSWITCH = _Layout("<HHHllH", ("chan_ident", "cw_hardlimit", "ccw_hardlimit", "cw_softlimit",
                                 "ccw_softlimit", "soft_limit_mode"))
#: phase power while resting / moving, percent of full
_POWERPARAMS = _Layout("<HHH", ("chan_ident", "rest_factor", "move_factor"))
_GENMOVE = _Layout("<Hl", ("chan_ident", "backlash_distance"))
_ENCCOUNT = _Layout("<Hl", ("chan_ident", "encoder_count"))
_MOVEREL = _Layout("<Hl", ("chan_ident", "relative_distance"))
_MOVEABS = _Layout("<Hl", ("chan_ident", "absolute_position"))

#: data-packet layout of every long message (its exact length)
LONG_LAYOUTS: dict[int, _Layout] = {
    MsgId.HW_GET_INFO: _INFO,
    MsgId.HW_RICHRESPONSE: _Layout("<HH64s", ("msg_ident", "code", "notes")),
    MsgId.MOT_SET_ENCCOUNTER: _ENCCOUNT,
    MsgId.MOT_GET_ENCCOUNTER: _ENCCOUNT,
    MsgId.MOT_SET_POSCOUNTER: _CHAN_POS,
    MsgId.MOT_GET_POSCOUNTER: _CHAN_POS,
    MsgId.MOT_SET_VELPARAMS: _VELPARAMS,
    MsgId.MOT_GET_VELPARAMS: _VELPARAMS,
    MsgId.MOT_SET_JOGPARAMS: _JOGPARAMS,
    MsgId.MOT_GET_JOGPARAMS: _JOGPARAMS,
    MsgId.MOT_SET_LIMSWITCHPARAMS: _LIMSWITCH,
    MsgId.MOT_GET_LIMSWITCHPARAMS: _LIMSWITCH,
    MsgId.MOT_SET_POWERPARAMS: _POWERPARAMS,
    MsgId.MOT_GET_POWERPARAMS: _POWERPARAMS,
    MsgId.MOT_GET_STATUSBITS: _Layout("<HI", ("chan_ident", "status_bits")),
    MsgId.MOT_SET_GENMOVEPARAMS: _GENMOVE,
    MsgId.MOT_GET_GENMOVEPARAMS: _GENMOVE,
    MsgId.MOT_SET_HOMEPARAMS: _HOMEPARAMS,
    MsgId.MOT_GET_HOMEPARAMS: _HOMEPARAMS,
    MsgId.MOT_SET_MOVERELPARAMS: _MOVEREL,
    MsgId.MOT_GET_MOVERELPARAMS: _MOVEREL,
    MsgId.MOT_SET_MOVEABSPARAMS: _MOVEABS,
    MsgId.MOT_GET_MOVEABSPARAMS: _MOVEABS,
    MsgId.MOT_MOVE_RELATIVE: _CHAN_POS,
    MsgId.MOT_MOVE_ABSOLUTE: _CHAN_POS,
    MsgId.MOT_MOVE_COMPLETED: _STATUS_BLOCK,
    MsgId.MOT_MOVE_STOPPED: _STATUS_BLOCK,
    MsgId.MOT_GET_STATUSUPDATE: _STATUS_BLOCK,
    MsgId.MOT_GET_DCSTATUSUPDATE: _STATUS_BLOCK,
}

#: header-only messages, with the meaning of param1/param2 (None: unused, must be 0)
SHORT_PARAMS: dict[int, tuple[str | None, str | None]] = {
    MsgId.HW_DISCONNECT: (None, None),
    MsgId.HW_REQ_INFO: (None, None),
    MsgId.HW_START_UPDATEMSGS: (None, None),
    MsgId.HW_STOP_UPDATEMSGS: (None, None),
    MsgId.HW_NO_FLASH_PROGRAMMING: (None, None),
    MsgId.HW_RESPONSE: (None, None),
    MsgId.MOD_SET_CHANENABLESTATE: ("chan_ident", "enable_state"),
    MsgId.MOD_REQ_CHANENABLESTATE: ("chan_ident", None),
    MsgId.MOD_GET_CHANENABLESTATE: ("chan_ident", "enable_state"),
    MsgId.MOD_IDENTIFY: ("chan_ident", None),
    MsgId.MOT_REQ_ENCCOUNTER: ("chan_ident", None),
    MsgId.MOT_REQ_POSCOUNTER: ("chan_ident", None),
    MsgId.MOT_REQ_VELPARAMS: ("chan_ident", None),
    MsgId.MOT_REQ_JOGPARAMS: ("chan_ident", None),
    MsgId.MOT_REQ_LIMSWITCHPARAMS: ("chan_ident", None),
    MsgId.MOT_REQ_POWERPARAMS: ("chan_ident", None),
    MsgId.MOT_REQ_GENMOVEPARAMS: ("chan_ident", None),
    MsgId.MOT_REQ_MOVERELPARAMS: ("chan_ident", None),
    MsgId.MOT_REQ_MOVEABSPARAMS: ("chan_ident", None),
    MsgId.MOT_REQ_STATUSBITS: ("chan_ident", None),
    MsgId.MOT_REQ_HOMEPARAMS: ("chan_ident", None),
    MsgId.MOT_MOVE_HOME: ("chan_ident", None),
    MsgId.MOT_MOVE_HOMED: ("chan_ident", None),
    MsgId.MOT_MOVE_RELATIVE: ("chan_ident", None),  # uses the stored relative distance
    MsgId.MOT_MOVE_ABSOLUTE: ("chan_ident", None),  # uses the stored absolute position
    MsgId.MOT_MOVE_VELOCITY: ("chan_ident", "direction"),
    MsgId.MOT_MOVE_STOP: ("chan_ident", "stop_mode"),
    MsgId.MOT_REQ_STATUSUPDATE: ("chan_ident", None),
    MsgId.MOT_REQ_DCSTATUSUPDATE: ("chan_ident", None),
    MsgId.MOT_ACK_DCSTATUSUPDATE: (None, None),
}

_PARAM_ALLOWED = {
    "chan_ident": range(1, 5),
    "enable_state": (ENABLE, DISABLE),
    "direction": (FORWARD, REVERSE),
    "stop_mode": (STOP_IMMEDIATE, STOP_PROFILED),
}

#: the longest data packet a message not implemented here may declare: the protocol
#: manual states that no data packet exceeds 255 bytes
MAX_UNKNOWN_DATA_LENGTH = 255
#: the longest data packet the stream decoder accepts (bounds its buffer)
MAX_DATA_LENGTH = max(MAX_UNKNOWN_DATA_LENGTH, *(lay.size for lay in LONG_LAYOUTS.values()))


def is_implemented(msg_id: int) -> bool:
    """True when this codec knows ``msg_id``'s layout."""
    return msg_id in SHORT_PARAMS or msg_id in LONG_LAYOUTS


@dataclass(frozen=True)
class AptMessage:
    """One decoded APT message.

    ``fields`` holds the named values of a long message's data packet (or the
    named params of a short one); ``long`` tells which form it came in.
    """

    msg_id: int
    dest: int
    source: int
    long: bool
    param1: int = 0
    param2: int = 0
    data: bytes = b""
    fields: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return _msg_name(self.msg_id)

    def __getitem__(self, key: str) -> Any:
        return self.fields[key]


def _msg_name(msg_id: int) -> str:
    try:
        return MsgId(msg_id).name
    except ValueError:
        return f"0x{msg_id:04X}"


def _check_address(value: int, what: str) -> None:
    if value not in VALID_ADDRESSES:
        raise ProtocolError(f"invalid APT {what} address 0x{value:02X}")


def pack_short(msg_id: int, param1: int = 0, param2: int = 0, *, dest: int = USB_UNIT,
               source: int = HOST) -> bytes:
    """A header-only message (``dest`` must not have bit 7 set)."""
    if msg_id not in SHORT_PARAMS:
        raise ValueError(f"{_msg_name(msg_id)} has no header-only form")
    for v, nm in ((param1, "param1"), (param2, "param2")):
        if not 0 <= v <= 0xFF:
            raise ValueError(f"{nm} must be a byte, got {v}")
    if dest not in VALID_ADDRESSES or source not in VALID_ADDRESSES:
        raise ValueError(f"invalid APT address dest=0x{dest:02X} source=0x{source:02X}")
    return struct.pack("<HBBBB", msg_id, param1, param2, dest, source)


def pack_long(msg_id: int, *values: Any, dest: int = USB_UNIT, source: int = HOST) -> bytes:
    """A message with a data packet built from ``values`` in the id's layout order."""
    lay = LONG_LAYOUTS.get(msg_id)
    if lay is None:
        raise ValueError(f"{_msg_name(msg_id)} has no data-packet form")
    if dest not in VALID_ADDRESSES or source not in VALID_ADDRESSES:
        raise ValueError(f"invalid APT address dest=0x{dest:02X} source=0x{source:02X}")
    try:
        data = struct.pack(lay.fmt, *values)
    except struct.error as e:
        raise ValueError(f"cannot pack {_msg_name(msg_id)} {values!r}: {e}") from None
    return struct.pack("<HHBB", msg_id, len(data), dest | 0x80, source) + data


def frame_length(header: bytes) -> int:
    """Total length of the frame that ``header`` (>= 6 bytes) starts; validates the header."""
    if len(header) < HEADER_SIZE:
        raise ProtocolError(f"APT header needs {HEADER_SIZE} bytes, got {len(header)}")
    msg_id, length, dest, source = struct.unpack_from("<HHBB", header)
    _check_address(dest & 0x7F, "destination")
    _check_address(source, "source")
    if not is_implemented(msg_id):
        if not dest & 0x80:
            return HEADER_SIZE
        if length > MAX_UNKNOWN_DATA_LENGTH:
            raise ProtocolError(f"APT message 0x{msg_id:04X} declares {length} data bytes; no "
                                f"message has more than {MAX_UNKNOWN_DATA_LENGTH}")
        return HEADER_SIZE + length
    if dest & 0x80:
        lay = LONG_LAYOUTS.get(msg_id)
        if lay is None:
            raise ProtocolError(f"{_msg_name(msg_id)} arrived in the long form, which it does not have")
        if length != lay.size:
            raise ProtocolError(f"{_msg_name(msg_id)} declares {length} data bytes; its layout "
                                f"has {lay.size}")
        return HEADER_SIZE + length
    if msg_id not in SHORT_PARAMS:
        raise ProtocolError(f"{_msg_name(msg_id)} arrived header-only but needs a data packet")
    return HEADER_SIZE


def parse_message(frame: bytes) -> AptMessage:
    """Decode exactly one frame; anything malformed raises :class:`ProtocolError`."""
    frame = bytes(frame)
    n = frame_length(frame)
    if len(frame) != n:
        raise ProtocolError(f"APT frame of {len(frame)} bytes, its header says {n}")
    msg_id, p12, dest, source = struct.unpack_from("<HHBB", frame)
    if not is_implemented(msg_id):
        raise ProtocolError(f"unknown APT message id 0x{msg_id:04X}")
    if dest & 0x80:
        lay = LONG_LAYOUTS[msg_id]
        values = struct.unpack_from(lay.fmt, frame, HEADER_SIZE)
        fields = dict(zip(lay.names, values, strict=True))
        _postprocess(msg_id, fields)
        return AptMessage(msg_id, dest & 0x7F, source, True, data=frame[HEADER_SIZE:], fields=fields)
    p1, p2 = frame[2], frame[3]
    names = SHORT_PARAMS[msg_id]
    fields = {}
    for nm, v in zip(names, (p1, p2), strict=True):
        if nm is None:
            continue  # unused params are not checked: controllers leave them arbitrary
        allowed = _PARAM_ALLOWED[nm]
        if v not in allowed:
            raise ProtocolError(f"{_msg_name(msg_id)}: {nm} 0x{v:02X} is not one of "
                                f"{', '.join(f'0x{a:02X}' for a in allowed)}")
        fields[nm] = v
    return AptMessage(msg_id, dest, source, False, p1, p2, fields=fields)


def _text(raw: bytes, what: str) -> str:
    raw = raw.split(b"\x00", 1)[0]
    try:
        return raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} is not ASCII text: {raw!r}") from None


def _postprocess(msg_id: int, f: dict[str, Any]) -> None:
    if "chan_ident" in f and f["chan_ident"] not in _PARAM_ALLOWED["chan_ident"]:
        raise ProtocolError(f"{_msg_name(msg_id)}: channel {f['chan_ident']} is not 1..4")
    if msg_id == MsgId.HW_GET_INFO:
        f["model_number"] = _text(f["model_number"], "HW_GET_INFO model number")
        f["notes"] = _text(f["notes"], "HW_GET_INFO notes")
        f["firmware"] = f"{f['fw_major']}.{f['fw_interim']}.{f['fw_minor']}"
        del f["empty"]
    elif msg_id == MsgId.HW_RICHRESPONSE:
        f["notes"] = _text(f["notes"], "HW_RICHRESPONSE notes")
    elif "middle" in f:
        mid = f.pop("middle")
        f["enc_count"] = struct.unpack("<l", mid)[0]
        f["velocity"], f["motor_current"] = struct.unpack("<hh", mid)


class AptDecoder(BufferedDecoder):
    """Splits a byte stream into :class:`AptMessage` s.

    Bytes of an incomplete frame wait in the buffer (never more than one
    frame's worth). A well-formed message this codec does not implement is
    skipped whole (its header gives its length), logged at DEBUG with its id and
    length, and counted in :attr:`skipped`; the bytes after it are kept. A bad
    header raises :class:`ProtocolError` and empties the buffer: after garbage
    the position of the next frame is unknown, so the caller purges the port and
    starts afresh.

    ``name`` labels the log records (the port, or the simulator).
    """

    def __init__(self, name: str = "APT") -> None:
        super().__init__()
        self.name = name
        self.skipped = 0

    def feed(self, data: bytes) -> list[AptMessage]:
        self._buf += data
        out: list[AptMessage] = []
        while len(self._buf) >= HEADER_SIZE:
            try:
                n = frame_length(self._buf)
                if len(self._buf) < n:
                    break
                msg_id = self._buf[0] | self._buf[1] << 8
                if log.isEnabledFor(logging.DEBUG):
                    log.debug("%s < %s", self.name, self._buf[:n].hex(" "))
                if is_implemented(msg_id):
                    out.append(parse_message(bytes(self._buf[:n])))
                else:
                    self.skipped += 1
                    log.debug("%s: skipped APT message 0x%04X (%d bytes, %s form): not implemented",
                              self.name, msg_id, n, "long" if self._buf[4] & 0x80 else "short")
            except ProtocolError:
                self._buf.clear()
                raise
            del self._buf[:n]
        return out


# ---------------------------------------------------------------- host -> controller helpers


def hw_req_info(dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.HW_REQ_INFO, dest=dest)


def hw_start_updatemsgs(dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.HW_START_UPDATEMSGS, dest=dest)


def hw_stop_updatemsgs(dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.HW_STOP_UPDATEMSGS, dest=dest)


def hw_no_flash_programming(dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.HW_NO_FLASH_PROGRAMMING, dest=dest)


def mod_set_chanenablestate(enabled: bool, chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOD_SET_CHANENABLESTATE, chan, ENABLE if enabled else DISABLE, dest=dest)


def mod_req_chanenablestate(chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOD_REQ_CHANENABLESTATE, chan, dest=dest)


def mot_move_home(chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOT_MOVE_HOME, chan, dest=dest)


def mot_move_absolute(position: int, chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_long(MsgId.MOT_MOVE_ABSOLUTE, chan, position, dest=dest)


def mot_move_relative(distance: int, chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_long(MsgId.MOT_MOVE_RELATIVE, chan, distance, dest=dest)


def mot_move_velocity(forward: bool, chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOT_MOVE_VELOCITY, chan, FORWARD if forward else REVERSE, dest=dest)


def mot_move_stop(immediate: bool, chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOT_MOVE_STOP, chan, STOP_IMMEDIATE if immediate else STOP_PROFILED,
                      dest=dest)


def mot_set_velparams(min_velocity: int, acceleration: int, max_velocity: int, chan: int = 1,
                      dest: int = USB_UNIT) -> bytes:
    return pack_long(MsgId.MOT_SET_VELPARAMS, chan, min_velocity, acceleration, max_velocity,
                     dest=dest)


def mot_req_velparams(chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOT_REQ_VELPARAMS, chan, dest=dest)


def mot_req_poscounter(chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOT_REQ_POSCOUNTER, chan, dest=dest)


def mot_req_statusupdate(chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOT_REQ_STATUSUPDATE, chan, dest=dest)


def mot_req_dcstatusupdate(chan: int = 1, dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOT_REQ_DCSTATUSUPDATE, chan, dest=dest)


def mot_ack_dcstatusupdate(dest: int = USB_UNIT) -> bytes:
    return pack_short(MsgId.MOT_ACK_DCSTATUSUPDATE, dest=dest)


# ---------------------------------------------------------------- controller -> host helpers


def hw_get_info(serial_number: int, model: str, hw_type: int, firmware: tuple[int, int, int],
                notes: str = "", hw_version: int = 1, mod_state: int = 0, n_channels: int = 1,
                source: int = USB_UNIT) -> bytes:
    major, interim, minor = firmware
    return pack_long(MsgId.HW_GET_INFO, serial_number, model.encode("ascii")[:8], hw_type, minor,
                     interim, major, 0, notes.encode("ascii")[:48], b"", hw_version, mod_state,
                     n_channels, dest=HOST, source=source)


def status_block(msg_id: int, position: int, status_bits: int, *, enc_count: int = 0,
                 velocity: int = 0, motor_current: int = 0, dc_form: bool = False, chan: int = 1,
                 source: int = USB_UNIT) -> bytes:
    """A status-carrying message (GET_STATUSUPDATE, GET_DCSTATUSUPDATE, MOVE_COMPLETED/STOPPED)."""
    middle = struct.pack("<hh", velocity, motor_current) if dc_form else struct.pack("<l", enc_count)
    return pack_long(msg_id, chan, position, middle, status_bits, dest=HOST, source=source)


# =========================================================================== stage table


@dataclass(frozen=True)
class AptStageSpec:
    """A Thorlabs rotation stage on its controller.

    ``counts_per_deg``: encoder counts (or microsteps) per degree;
    ``velocity_scale``/``acceleration_scale``: APT units per deg/s and per
    deg/s^2 (Thorlabs protocol, "Position, velocity and acceleration scaling").
    ``dc_status``: the controller streams the DC servo status form.
    """

    name: str
    controllers: tuple[str, ...]
    counts_per_deg: float
    velocity_scale: float
    acceleration_scale: float
    dc_status: bool
    max_velocity_deg_s: float
    max_acceleration_deg_s2: float
    default_velocity_deg_s: float
    default_acceleration_deg_s2: float
    home_velocity_deg_s: float
    enable_may_move: bool
    serial_prefix: int
    hw_type: int
    note: str = ""


def _stepper(counts_per_deg: float) -> tuple[float, float]:
    # Trinamic-based stepper drives (K10CR1, KST101, BSC20x): velocity and
    # acceleration scale with the microstep count by 53.68 and 53.68 * 204.94e-6
    return counts_per_deg * 53.68, counts_per_deg * 53.68 * 204.94e-6


def _servo(counts_per_deg: float, sample_s: float) -> tuple[float, float]:
    # DC and brushless servo loops: APT velocity = counts/s * T * 65536, acceleration
    # = counts/s^2 * T^2 * 65536, with T the loop's sample interval
    return counts_per_deg * sample_s * 65536, counts_per_deg * sample_s**2 * 65536


_K10CR1_CPD = 409600 / 3  # 200 full steps x 2048 microsteps x 120:1 worm / 360 deg
_HDR50_CPD = 409600 * 66 / 360  # 409600 microsteps per motor turn, 66:1 worm gear
_DDR100_CPD = 3276800 / 360  # direct-drive encoder counts per turn
_PRM1_CPD = 1919.6418578623391  # 512-count encoder x 67.49:1 gearhead / 18 (protocol manual)

APT_STAGES: dict[str, AptStageSpec] = {
    "K10CR1": AptStageSpec("K10CR1", ("K10CR1",), _K10CR1_CPD, *_stepper(_K10CR1_CPD), False,
                           10.0, 20.0, 10.0, 10.0, 10.0, False, 55, 44,
                           "integrated stepper cage rotator: 136533.33 usteps/deg, 7329109 per deg/s, "
                           "1502 per deg/s^2"),
    "HDR50": AptStageSpec("HDR50", ("BSC201", "BSC202", "BSC203", "BSC101", "KST201"), _HDR50_CPD,
                          *_stepper(_HDR50_CPD), False, 50.0, 50.0, 10.0, 10.0, 10.0, False, 40, 44,
                          "heavy-duty rotation stage on its benchtop stepper controller"),
    "DDR100": AptStageSpec("DDR100", ("KBD101", "TBD001", "BBD201"), _DDR100_CPD,
                           *_servo(_DDR100_CPD, 102.4e-6), True, 1000.0, 5000.0, 10.0, 10.0, 10.0,
                           True, 28, 16,
                           "direct-drive brushless stage: enabling runs the phase initialisation"),
    "PRM1-Z8": AptStageSpec("PRM1-Z8", ("KDC101", "TDC001"), _PRM1_CPD,
                            *_servo(_PRM1_CPD, 2048 / 6e6), True, 25.0, 25.0, 10.0, 10.0, 10.0,
                            False, 27, 16, "DC servo rotation mount (Z8 motor) on a K-Cube"),
}


def apt_stage(model: str) -> AptStageSpec:
    """The stage-table entry for ``model`` (case-insensitive); ConfigError when unknown."""
    key = {k.upper(): k for k in APT_STAGES}.get(model.strip().upper().replace("PRM1Z8", "PRM1-Z8"))
    if key is None:
        raise ConfigError(f"unknown Thorlabs stage {model!r}; known: {', '.join(APT_STAGES)}",
                          "stage.model")
    return APT_STAGES[key]


# =========================================================================== driver


_ASYNC = frozenset({MsgId.MOT_GET_STATUSUPDATE, MsgId.MOT_GET_DCSTATUSUPDATE, MsgId.MOT_MOVE_COMPLETED,
                    MsgId.MOT_MOVE_STOPPED, MsgId.MOT_MOVE_HOMED, MsgId.HW_DISCONNECT})
_ERROR_FRAMES = frozenset({MsgId.HW_RESPONSE, MsgId.HW_RICHRESPONSE})


def open_apt_port(url: str, *, purge_dwell_s: float = 0.05, **kwargs: Any) -> Any:
    """Open an APT controller's port: 115200 8N1, RTS/CTS, purge between dwells, RTS toggled."""
    import serial

    port = serial.serial_for_url(url, baudrate=115200, bytesize=8, parity="N", stopbits=1,
                                 rtscts=True, timeout=0.02, write_timeout=1.0, **kwargs)
    time.sleep(purge_dwell_s)
    port.reset_input_buffer()
    port.reset_output_buffer()
    time.sleep(purge_dwell_s)
    try:
        port.rts = True
        time.sleep(purge_dwell_s)
        port.rts = False
    except (OSError, ValueError, AttributeError):
        pass  # a pty or loop:// has no modem lines
    return port


class AptStage(Stage):
    """A Thorlabs rotation stage over APT (see the module docstring).

    Parameters
    ----------
    port : a port URL/path for :func:`serial.serial_for_url`, or an open
        serial-like object (then a lost connection cannot be reopened).
    model : stage-table entry (:data:`APT_STAGES`).
    clock : host clock for timestamps.
    timeout_s : real seconds to wait for a reply.
    status_updates : ask the controller to stream status updates (10 Hz on
        Thorlabs hardware); the DC-form keepalive is then sent every 0.3 s.
    trigger_step_deg : when given, warn at once if it is not a whole number of counts.
    stall_after_s : host-clock seconds a motion may report moving or homing
        without its position counter changing before the driver names a stall
        (longer when the commanded velocity is so slow that a count takes longer).

    Faults users of these stages report, and what the driver does (the
    simulator has each: :class:`drivers.stage.sim.AptControllerSim`):

    * homing that ends without ``MOT_MOVE_HOMED`` (K10CR1): the end of homing
      is read from the status bits (HOMED set, HOMING and MOVING clear), never
      from that message; its absence is logged at INFO.
    * a channel disabled after power-up (or a power cut mid-run): the
      controller ignores motion commands without a reply; the status bits read
      after each command show it, and a :class:`~rigcore.errors.DeviceStateError`
      says to enable (and home again when the reference was lost).
    * velocity parameters at which a motion reports moving but never
      progresses (a maximum or home velocity of 0 in the controller): after
      ``stall_after_s`` without a count the driver stops the motion and raises
      :class:`~drivers.stage.base.StageFaultError` naming the parameter and the
      fix (:meth:`set_velocity`, :meth:`set_home_velocity`).
    """

    protocol = "apt"

    def __init__(self, port: Any, *, model: str = "K10CR1", clock: Clock | None = None,
                 timeout_s: float = 2.0, allow_homing: bool = True, channel: int = 1,
                 dest: int = USB_UNIT, purge_dwell_s: float = 0.05, status_updates: bool = True,
                 query_retries: int = 1, trigger_step_deg: float | None = None,
                 check_controller: bool = True, stall_after_s: float = 1.0) -> None:
        self.spec: AptStageSpec
        super().__init__(apt_stage(model), clock=clock, allow_homing=allow_homing)
        self.timeout_s = float(timeout_s)
        self.channel = int(channel)
        self.dest = int(dest)
        self.status_updates = bool(status_updates)
        self.query_retries = int(query_retries)
        self.check_controller = check_controller
        self._info: AptMessage | None = None
        self._vel_raw: tuple[int, int, int] | None = None
        self._home_params: AptMessage | None = None
        self.stall_after_s = float(stall_after_s)
        self._motion: str | None = None  # the motion last commanded: move, velocity, home
        self._motion_checked = True  # the status after that command was read
        self._homed_message = False  # MOT_MOVE_HOMED came for the homing in progress
        self._progress: tuple[float, int] | None = None  # (host time, count) of the last change
        self._expect_enabled = False
        self._cmd_lock = threading.RLock()
        self._last_ack = 0.0
        if isinstance(port, str):
            url = port

            def opener() -> Any:
                return open_apt_port(url, purge_dwell_s=purge_dwell_s)
        else:
            def opener() -> Any:
                if getattr(port, "is_open", True) is False:
                    raise DeviceError("the given port object is closed; open the driver with a port URL "
                                      "to allow reconnection")
                return port
        self.port_name = port if isinstance(port, str) else repr(port)
        self._link = SerialLink(opener, lambda: AptDecoder(f"APT {self.port_name}"), self._on_message,
                                self._post_error, clock=self.clock,
                                name=f"APT {self.spec.name}", on_tick=self._on_tick, tick_s=0.1)
        if trigger_step_deg is not None:
            quantize_step(trigger_step_deg, self.counts_per_deg, what=self.spec.name)
        try:
            self._connect()
        except BaseException:
            self._link.close()
            raise

    # ------------------------------------------------------------------ connection
    def _connect(self) -> None:
        self._link.open()
        self._initialise()

    def _initialise(self) -> None:
        link = self._link
        link.send(hw_no_flash_programming(self.dest))
        link.send(hw_stop_updatemsgs(self.dest))
        info = self._query(hw_req_info(self.dest), MsgId.HW_GET_INFO, "HW_REQ_INFO")
        model = info["model_number"]
        if self.check_controller and not any(model.upper().startswith(c) for c in self.spec.controllers):
            raise ConfigError(
                f"the controller reports model {model!r}, which does not drive a {self.spec.name} "
                f"(expected one of {', '.join(self.spec.controllers)}); set stage.model to the stage "
                "actually connected", "stage.model")
        self._info = info
        self._read_velparams()
        self._read_homeparams()
        if self._vel_raw is not None and self._vel_raw[2] <= 0:
            log.warning("%s: the controller's maximum velocity is 0: a move would report moving and "
                        "never progress; set one with set_velocity() (the %s default is %g deg/s)",
                        self.port_name, self.spec.name, self.spec.default_velocity_deg_s)
        if self._home_params is not None and self._home_params["home_velocity"] <= 0:
            log.warning("%s: the controller's home velocity is 0: homing would report homing and "
                        "never move; set one with set_home_velocity() (the %s default is %g deg/s)",
                        self.port_name, self.spec.name, self.spec.home_velocity_deg_s)
        if self.status_updates:
            link.send(hw_start_updatemsgs(self.dest))
        st = self._do_request_status()
        self._expect_enabled = st.enabled

    def _ensure_link(self) -> None:
        if self._link.ensure_open():
            self._initialise()

    # ------------------------------------------------------------------ messages in
    def _on_message(self, msg: AptMessage, t: float, consumed: bool) -> None:
        mid = msg.msg_id
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s: %s %s", self.port_name, msg.name, msg.fields)
        if mid in (MsgId.MOT_GET_STATUSUPDATE, MsgId.MOT_GET_DCSTATUSUPDATE):
            st = self._status_from(msg, t, "reply" if consumed else "update")
            self._publish(st)
            self._watch(st, msg["position"])
            if mid == MsgId.MOT_GET_DCSTATUSUPDATE and not consumed:
                self._keepalive()
        elif mid in (MsgId.MOT_MOVE_COMPLETED, MsgId.MOT_MOVE_STOPPED):
            st = self._status_from(msg, t, "completed" if mid == MsgId.MOT_MOVE_COMPLETED
                                   else "stopped")
            self._publish(st)
            self._watch(st, msg["position"])
        elif mid == MsgId.MOT_MOVE_HOMED:
            self._homed_message = True
        elif consumed or mid in _ASYNC:
            return
        elif mid in _ERROR_FRAMES:
            raise self._error_frame(msg)
        else:
            raise ProtocolError(f"{self.port_name}: unexpected APT message {msg.name} from the "
                                "controller; another program may share the port")

    def _error_frame(self, msg: AptMessage) -> DeviceError:
        if msg.msg_id == MsgId.HW_RICHRESPONSE:
            return DeviceStateError(
                f"the APT controller reports error {msg['code']} for {_msg_name(msg['msg_ident'])}: "
                f"{msg['notes'] or 'no text'}")
        return DeviceError("the APT controller reports a fault (HW_RESPONSE); check the stage and "
                           "power-cycle the controller if it persists")

    def _status_from(self, msg: AptMessage, t: float, source: str) -> StageStatus:
        bits = msg["status_bits"]
        faults = [txt for b, txt in _FAULT_BITS.items() if bits & b]
        limit = ("forward" if bits & (SB_FWD_HW_LIMIT | SB_FWD_SW_LIMIT)
                 else "reverse" if bits & (SB_REV_HW_LIMIT | SB_REV_SW_LIMIT) else None)
        return StageStatus(
            host_time_s=t, position_deg=msg["position"] / self.counts_per_deg,
            moving=bool(bits & SB_MOVING), homed=bool(bits & SB_HOMED), homing=bool(bits & SB_HOMING),
            enabled=bool(bits & SB_ENABLED), velocity_deg_s=None, limit=limit,
            fault="; ".join(faults) or None, source=source, raw=bits)

    # ------------------------------------------------------------------ watching motions
    def _watch(self, st: StageStatus, count: int) -> None:
        """Follow the commanded motion in the status stream (receive thread).

        A motion that reports moving or homing while its position counter stays
        put for the stall window is stopped and named (velocity parameters); the
        end of homing is taken from the status bits, with or without MOVE_HOMED.
        """
        kind = self._motion
        if kind is None or not self._motion_checked:
            # until the status requested after the command is back, a sample may predate it
            # (an update streamed before the controller handled the command)
            return
        if not (st.moving or st.homing):
            if kind == "home" and st.homed:
                if not self._homed_message:
                    log.info("%s: homing ended per the status bits (HOMED) without a MOT_MOVE_HOMED "
                             "message; some K10CR1 firmware omits it, labrig reads the bits",
                             self.port_name)
                self._motion = None
            self._progress = None
            return
        if self._progress is None or self._progress[1] != count:
            self._progress = (st.host_time_s, count)
            return
        if st.host_time_s - self._progress[0] >= self._stall_window_s(kind):
            self._motion = None
            self._progress = None
            try:
                self._link.send(mot_move_stop(True, self.channel, self.dest))
            except DeviceError:
                pass
            self._post_error(StageFaultError(self._stall_text(kind, st), "stalled: no progress"))

    def _commanded_velocity_deg_s(self, kind: str) -> float:
        if kind == "home":
            hp = self._home_params
            return hp["home_velocity"] / self.spec.velocity_scale if hp is not None else 0.0
        return self._vel_raw[2] / self.spec.velocity_scale if self._vel_raw is not None else 0.0

    def _stall_window_s(self, kind: str) -> float:
        v = self._commanded_velocity_deg_s(kind)
        per_count = 1.0 / (v * self.counts_per_deg) if v > 0 else 0.0
        return max(self.stall_after_s, 3.0 * per_count)

    def _stall_text(self, kind: str, st: StageStatus) -> str:
        v = self._commanded_velocity_deg_s(kind)
        sp = self.spec
        what = "homing" if kind == "home" else "moving"
        head = (f"the controller reports {what} but the stage has stayed at {st.position_deg:.5f} deg "
                f"for {self._stall_window_s(kind):.3g} s (host clock); the motion was stopped")
        if kind == "home":
            raw = self._home_params["home_velocity"] if self._home_params is not None else "unknown"
            cause = (f"its home velocity is {v:.3g} deg/s (MOT_GET_HOMEPARAMS home_velocity {raw}): "
                     f"set one with set_home_velocity({sp.home_velocity_deg_s:g}) (the {sp.name} "
                     "default) and home again")
        else:
            raw = "/".join(str(x) for x in self._vel_raw) if self._vel_raw else "unknown"
            cause = (f"its maximum velocity is {v:.3g} deg/s (MOT_GET_VELPARAMS min/acc/max {raw}): "
                     f"set one with set_velocity({sp.default_velocity_deg_s:g}) (the {sp.name} "
                     "default) and move again")
        if v > 0:
            cause = (f"its velocity parameters allow motion ({v:.3g} deg/s), so the axis is blocked "
                     "or the motor unpowered: check the stage and the cable, then move again")
        return f"{head}: {cause}"

    def _keepalive(self) -> None:
        now = time.monotonic()
        if now - self._last_ack >= 0.3 and self._link.connected:
            self._last_ack = now
            try:
                self._link.send(mot_ack_dcstatusupdate(self.dest))
            except DeviceError:
                pass

    def _on_tick(self) -> None:
        if self.status_updates and self.spec.dc_status:
            self._keepalive()

    # ------------------------------------------------------------------ requests
    def _query(self, payload: bytes, reply_id: int, what: str, *, retries: int | None = None) -> AptMessage:
        msg, _, _ = self._query_t(payload, reply_id, what, retries=retries)
        return msg

    def _query_t(self, payload: bytes, reply_id: int, what: str, *,
                 retries: int | None = None) -> tuple[AptMessage, float, float]:
        retries = self.query_retries if retries is None else retries

        def match(m: AptMessage) -> bool:
            if m.msg_id == reply_id:
                return True
            if m.msg_id in _ERROR_FRAMES:
                return True
            # a reply of a kind that is neither awaited nor spontaneous: fail this request
            return m.msg_id not in _ASYNC

        with self._cmd_lock:
            self._ensure_link()
            for attempt in range(retries + 1):
                try:
                    msg, t, t0 = self._link.request(payload, match, self.timeout_s, what)
                except DeviceError as e:
                    if attempt < retries and isinstance(e, DeviceTimeout):
                        log.warning("%s: %s; retrying", self.port_name, e)
                        continue
                    raise
                if msg.msg_id in _ERROR_FRAMES:
                    raise self._error_frame(msg)
                if msg.msg_id != reply_id:
                    raise ProtocolError(f"{self.port_name}: expected {_msg_name(reply_id)} in reply to "
                                        f"{what}, got {msg.name}")
                return msg, t, t0
        raise AssertionError("unreachable")

    def _send(self, payload: bytes) -> None:
        with self._cmd_lock:
            self._ensure_link()
            self._link.send(payload)

    def _read_homeparams(self) -> None:
        self._home_params = self._query(pack_short(MsgId.MOT_REQ_HOMEPARAMS, self.channel, dest=self.dest),
                                        MsgId.MOT_GET_HOMEPARAMS, "MOT_REQ_HOMEPARAMS")

    def set_home_velocity(self, velocity_deg_s: float) -> None:
        """The controller's homing velocity, deg/s (``MOT_SET_HOMEPARAMS``; other home parameters kept)."""
        v = self._finite(velocity_deg_s, "velocity_deg_s")
        if not 0 < v <= self.max_velocity_deg_s:
            raise ValueError(f"home velocity must be in (0, {self.max_velocity_deg_s}] deg/s, got {v}")
        self._check_open()
        with self._cmd_lock:
            self._read_homeparams()
            hp = self._home_params
            assert hp is not None
            self._send(pack_long(MsgId.MOT_SET_HOMEPARAMS, self.channel, hp["home_dir"],
                                 hp["limit_switch"], max(1, round(v * self.spec.velocity_scale)),
                                 hp["offset_distance"], dest=self.dest))
            self._read_homeparams()

    def _read_velparams(self) -> None:
        m = self._query(mot_req_velparams(self.channel, self.dest), MsgId.MOT_GET_VELPARAMS,
                        "MOT_REQ_VELPARAMS")
        self._vel_raw = (m["min_velocity"], m["acceleration"], m["max_velocity"])
        self._velocity_deg_s = m["max_velocity"] / self.spec.velocity_scale
        self._acceleration_deg_s2 = m["acceleration"] / self.spec.acceleration_scale

    # ------------------------------------------------------------------ hooks
    def _do_identify(self) -> StageIdentity:
        info = self._query(hw_req_info(self.dest), MsgId.HW_GET_INFO, "HW_REQ_INFO")
        self._info = info
        return StageIdentity(
            protocol="apt", vendor="Thorlabs", model=info["model_number"],
            serial_number=str(info["serial_number"]), firmware=info["firmware"],
            stage_model=self.spec.name,
            details={"hw_type": info["hw_type"], "hw_version": info["hw_version"],
                     "n_channels": info["n_channels"], "notes": info["notes"], "port": self.port_name})

    def _do_enable(self, enabled: bool) -> None:
        self._send(mod_set_chanenablestate(enabled, self.channel, self.dest))
        self._expect_enabled = enabled
        if enabled and self.status_updates:
            # a controller that was power-cycled has stopped streaming: ask again (harmless if on)
            self._send(hw_start_updatemsgs(self.dest))

    def _commanded(self, kind: str) -> None:
        # (the receive thread reads these without a lock: unchecked first, the kind last)
        self._motion_checked = False
        self._progress = None
        if kind == "home":
            self._homed_message = False
        self._motion = kind

    def _do_home(self) -> None:
        self._commanded("home")
        self._send(mot_move_home(self.channel, self.dest))

    def _counts(self, angle_deg: float) -> int:
        c = round(angle_deg * self.counts_per_deg)
        if not -(2**31) <= c < 2**31:
            raise ValueError(f"{angle_deg} deg is beyond the controller's 32-bit position counter "
                             f"(+-{2**31 / self.counts_per_deg:.0f} deg)")
        return c

    def _restore_velocity(self) -> None:
        # a velocity move changes the profile's maximum velocity; restore the configured one
        if self._vel_raw is not None and self._velocity_deg_s is not None:
            want = round(self._velocity_deg_s * self.spec.velocity_scale)
            if want != self._vel_raw[2]:
                self._set_velparams(want, self._vel_raw[1])

    def _set_velparams(self, max_vel: int, acc: int) -> None:
        self._send(mot_set_velparams(0, acc, max_vel, self.channel, self.dest))
        self._vel_raw = (0, acc, max_vel)

    def _do_move_to(self, angle_deg: float) -> None:
        c = self._counts(angle_deg)
        self._restore_velocity()
        self._commanded("move")
        self._send(mot_move_absolute(c, self.channel, self.dest))

    def _do_move_by(self, delta_deg: float) -> None:
        c = self._counts(delta_deg)
        self._restore_velocity()
        self._commanded("move")
        self._send(mot_move_relative(c, self.channel, self.dest))

    def _do_move_velocity(self, velocity_deg_s: float) -> None:
        raw = self._vel_raw or (0, round(self.spec.default_acceleration_deg_s2
                                         * self.spec.acceleration_scale), 0)
        self._set_velparams(max(1, round(abs(velocity_deg_s) * self.spec.velocity_scale)), raw[1])
        self._commanded("velocity")
        self._send(mot_move_velocity(velocity_deg_s > 0, self.channel, self.dest))

    def _do_stop(self, immediate: bool) -> None:
        self._motion, self._progress = None, None
        self._send(mot_move_stop(immediate, self.channel, self.dest))

    def _do_set_motion(self, velocity_deg_s: float | None, acceleration_deg_s2: float | None) -> None:
        if self._vel_raw is None:
            self._read_velparams()
        assert self._vel_raw is not None
        _, acc, vmax = self._vel_raw
        if velocity_deg_s is not None:
            vmax = max(1, round(velocity_deg_s * self.spec.velocity_scale))
        if acceleration_deg_s2 is not None:
            acc = max(1, round(acceleration_deg_s2 * self.spec.acceleration_scale))
        self._set_velparams(vmax, acc)

    def _do_motion_params(self) -> MotionParams:
        self._read_velparams()
        assert self._vel_raw is not None
        return MotionParams(self._vel_raw[2] / self.spec.velocity_scale,
                            self._vel_raw[1] / self.spec.acceleration_scale)

    def _status_request(self) -> tuple[bytes, int]:
        if self.spec.dc_status:
            return mot_req_dcstatusupdate(self.channel, self.dest), MsgId.MOT_GET_DCSTATUSUPDATE
        return mot_req_statusupdate(self.channel, self.dest), MsgId.MOT_GET_STATUSUPDATE

    def _do_request_status(self) -> StageStatus:
        # The status-update reply has the id of the streamed updates, so on its own it
        # may be an update sent before our last command. MOT_GET_STATUSBITS has an id
        # of its own: once it is back, the controller has handled everything sent
        # before, and the next status update (the reply, or a streamed one) is current.
        with self._cmd_lock:
            self._query(pack_short(MsgId.MOT_REQ_STATUSBITS, self.channel, dest=self.dest),
                        MsgId.MOT_GET_STATUSBITS, "MOT_REQ_STATUSBITS")
            payload, reply = self._status_request()
            msg, t, _ = self._query_t(payload, reply, _msg_name(payload[0] | payload[1] << 8))
        st = self._status_from(msg, t, "reply")
        if not self._motion_checked:
            # the first status after a motion command: the controller has handled it
            self._motion_checked = True
            if not st.enabled and self._motion is not None:
                kind, self._motion = self._motion, None
                raise DeviceStateError(self._disabled_text(kind, st))
        return st

    def _disabled_text(self, kind: str, st: StageStatus) -> str:
        what = {"home": "home", "move": "move", "velocity": "velocity move"}.get(kind, kind)
        text = (f"the controller ignored the {what}: its channel is disabled. A Thorlabs controller "
                "starts with its channel disabled after power-up")
        if self._expect_enabled:
            text += (" and this one had been enabled, so it lost power or its enable button was "
                     "pressed")
        text += "; call enable()"
        if not st.homed:
            text += (", then home() (it does not report the stage homed: after a power cycle the "
                     "position counter restarts at 0)")
        return text + ", and repeat the command"

    def _do_read_position(self) -> PositionReading:
        msg, t, t0 = self._query_t(mot_req_poscounter(self.channel, self.dest), MsgId.MOT_GET_POSCOUNTER,
                                   "MOT_REQ_POSCOUNTER")
        return PositionReading(msg["position"] / self.counts_per_deg, t, t0)

    def _do_clear_fault(self) -> None:
        # re-enabling the channel resets a servo's latched position (motion) error
        self._send(mod_set_chanenablestate(False, self.channel, self.dest))
        self._send(mod_set_chanenablestate(True, self.channel, self.dest))

    def _do_close(self) -> None:
        try:
            if self._link.connected:
                self._link.send(hw_stop_updatemsgs(self.dest))
        except DeviceError:
            pass
        self._link.close()
