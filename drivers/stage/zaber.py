"""Zaber ASCII protocol: codec, rotary-stage table and driver.

Reference: Zaber Technologies, "ASCII Protocol Manual" (firmware 6 and 7).

Messages are lines of printable ASCII. The host sends commands::

    /[device] [axis] [message id] command [data][:checksum]\\n      e.g. /1 1 07 move vel 10486

and the device answers with a reply (``@``), and may send info (``#``) and
alert (``!``) lines::

    @01 1 07 OK IDLE -- 0              device, axis, id, flag OK|RJ, IDLE|BUSY, warning, data
    @01 1 07 RJ IDLE -- BADCOMMAND     a rejection: the data is the reason
    #01 1 07 some text                 info (multi-line output)
    !01 1 IDLE --                      alert (comm.alert 1: a motion finished)

The warning field holds the highest-priority active flag (``--`` for none):
``F*`` faults (FS stalled and stopped, FQ encoder error, FE limit error, ...),
``W*`` warnings (WR no reference position, WL unexpected limit trigger, ...),
``N*`` notices (NI command interrupted, NC manual control, ...); ``warnings``
lists them all. The checksum is the two's complement of the byte sum of the
text between the leading character and ``:``, as two upper-case hex digits.

Units: positions in microsteps; speeds (``maxspeed``, ``move vel``) in
microsteps/s x 1.6384; accelerations (``accel``) in microsteps/s^2 x 1.6384 / 10000.

Distance-interval triggering (firmware 6.x ``trigger dist``): digital output
``n`` toggles each time the axis travels ``distance`` microsteps::

    /1 trigger dist 1 1 3584      output 1, axis 1, every 3584 microsteps (0.84 deg on X-RSW60C)
    /1 trigger dist 1 enable      (optionally ``enable <count>``)
    /1 trigger dist 1 disable

Serial settings: 115200 baud 8N1 (X-series default), no flow control.
Zaber ASCII has no periodic status stream: the driver polls ``get pos`` at the
configured rate and also takes the device's alerts, so its status stream is
polled replies plus alerts.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rigcore.clock import pace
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
    TriggerStep,
    quantize_step,
)

log = logging.getLogger(__name__)

SPEED_UNITS = 1.6384  # data units per microstep/s
ACCEL_UNITS = 1.6384 / 10000.0  # data units per microstep/s^2
MAX_LINE = 256  # longest line the decoder accepts

REJECT_REASONS = frozenset({
    "AGAIN", "BADAXIS", "BADCOMMAND", "BADDATA", "BADMESSAGEID", "DEVICEONLY", "FULL", "LOCKSTEP",
    "NOACCESS", "PARKED", "STATUSBUSY", "DRIVERDISABLED",
})
#: warning flags, highest priority first
WARNING_FLAGS: dict[str, str] = {
    "FD": "driver disabled (over-temperature)",
    "FQ": "encoder error",
    "FS": "stalled and stopped",
    "FT": "excessive twist",
    "FB": "stream bounds error",
    "FP": "interpolated path deviation",
    "FE": "limit error",
    "WH": "device not homed",
    "WL": "unexpected limit trigger",
    "WP": "invalid calibration type",
    "WV": "voltage out of range",
    "WT": "controller temperature high",
    "WM": "displaced when stationary",
    "WR": "no reference position",
    "NC": "manual control",
    "NI": "command interrupted",
    "ND": "stream discontinuity",
    "NU": "setting update pending",
    "NJ": "joystick calibrating",
}
FAULT_FLAGS = frozenset(f for f in WARNING_FLAGS if f.startswith("F"))

_TOKEN = re.compile(r"^[!-~]+$")  # printable, no space


def checksum(body: bytes) -> int:
    """Zaber LRC: ``(-sum(body)) & 0xFF`` over the text between the leading character and ``:``."""
    return (-sum(body)) & 0xFF


def _split_checksum(text: str) -> tuple[str, int | None]:
    if ":" not in text:
        return text, None
    body, cs = text.rsplit(":", 1)
    if not re.fullmatch(r"[0-9A-Fa-f]{2}", cs):
        raise ProtocolError(f"bad checksum field {cs!r} in {text!r}")
    return body, int(cs, 16)


def _check_line(line: bytes) -> str:
    if len(line) > MAX_LINE:
        raise ProtocolError(f"Zaber line of {len(line)} bytes exceeds {MAX_LINE}")
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(f"non-ASCII bytes in a Zaber line: {line[:40]!r}") from None
    text = text.rstrip("\r\n")
    if not text or any(not (32 <= ord(c) < 127) for c in text):
        raise ProtocolError(f"unprintable or empty Zaber line: {line[:40]!r}")
    return text


# =========================================================================== commands


@dataclass(frozen=True)
class ZaberCommand:
    """A host command; ``device`` 0 addresses all devices, ``axis`` 0 the whole device."""

    device: int
    axis: int
    message_id: int | None
    words: tuple[str, ...]

    @property
    def text(self) -> str:
        return " ".join(self.words)


def format_command(device: int, axis: int, command: str, message_id: int | None = None,
                   with_checksum: bool = True) -> bytes:
    """``/device axis [id] command[:CC]\\n`` as bytes."""
    if not 0 <= device <= 99 or not 0 <= axis <= 9:
        raise ValueError(f"device must be 0..99 and axis 0..9, got {device}, {axis}")
    if message_id is not None and not 0 <= message_id <= 99:
        raise ValueError(f"message id must be 0..99, got {message_id}")
    words = command.split()
    if not words or any(not _TOKEN.match(w) or ":" in w for w in words) or not words[0][0].isalpha():
        raise ValueError(f"not a Zaber command: {command!r}")
    body = f"{device} {axis}" + (f" {message_id:02d}" if message_id is not None else "") + " " + " ".join(words)
    if with_checksum:
        body += f":{checksum(body.encode('ascii')):02X}"
    return ("/" + body + "\n").encode("ascii")


def parse_command(line: bytes) -> ZaberCommand:
    """A host command line (what the device parses); malformed raises :class:`ProtocolError`."""
    text = _check_line(line)
    if not text.startswith("/"):
        raise ProtocolError(f"a Zaber command starts with '/': {text!r}")
    body, cs = _split_checksum(text[1:])
    if cs is not None and checksum(body.encode("ascii")) != cs:
        raise ProtocolError(f"command checksum mismatch in {text!r}")
    tokens = body.split()
    nums: list[int] = []
    while tokens and tokens[0].isdigit() and len(nums) < 3:
        nums.append(int(tokens.pop(0)))
    if tokens and tokens[0].isdigit():
        raise ProtocolError(f"too many numbers before the command in {text!r}")
    device = nums[0] if nums else 0
    axis = nums[1] if len(nums) > 1 else 0
    mid = nums[2] if len(nums) > 2 else None
    if device > 99 or axis > 9 or (mid is not None and mid > 99):
        raise ProtocolError(f"device, axis or message id out of range in {text!r}")
    return ZaberCommand(device, axis, mid, tuple(tokens))


# =========================================================================== replies


@dataclass(frozen=True)
class ZaberReply:
    """A device message: ``kind`` is ``"reply"`` (@), ``"info"`` (#) or ``"alert"`` (!)."""

    kind: str
    device: int
    axis: int
    message_id: int | None = None
    flag: str = ""
    status: str = ""
    warning: str = "--"
    data: str = ""
    info: list[str] = field(default_factory=list)

    @property
    def rejected(self) -> bool:
        return self.flag == "RJ"

    @property
    def busy(self) -> bool:
        return self.status == "BUSY"

    def int_data(self) -> int:
        try:
            return int(self.data.split()[0])
        except (ValueError, IndexError):
            raise ProtocolError(f"expected an integer in Zaber reply data, got {self.data!r}") from None

    def float_data(self) -> float:
        try:
            return float(self.data.split()[0])
        except (ValueError, IndexError):
            raise ProtocolError(f"expected a number in Zaber reply data, got {self.data!r}") from None


def _parse_address(tokens: list[str], text: str) -> tuple[int, int]:
    if len(tokens) < 2 or not re.fullmatch(r"\d\d", tokens[0]) or not re.fullmatch(r"\d", tokens[1]):
        raise ProtocolError(f"a Zaber message starts with a 2-digit device and 1-digit axis: {text!r}")
    return int(tokens[0]), int(tokens[1])


def _parse_warning(tok: str, text: str) -> str:
    if tok != "--" and tok not in WARNING_FLAGS:
        if re.fullmatch(r"[FWN][A-Z]", tok):
            # a flag of the manual's form (F* fault, W* warning, N* notice) that is
            # not in the table, e.g. from newer firmware: kept, ranked below the known
            log.debug("Zaber warning flag %s is not in labrig's table; kept as %s", tok,
                      "a fault" if tok[0] == "F" else "a warning or notice")
            return tok
        raise ProtocolError(f"unknown Zaber warning flag {tok!r} in {text!r}")
    return tok


def flag_text(flag: str) -> str:
    """The manual's meaning of a warning flag (or a note that the table lacks it)."""
    return WARNING_FLAGS.get(flag, "not in labrig's table: see the Zaber ASCII protocol manual")


def is_fault_flag(flag: str) -> bool:
    """F* flags are faults (the manual's classes: F fault, W warning, N notice)."""
    return flag.startswith("F")


def parse_reply(line: bytes) -> ZaberReply:
    """A device line (reply, info or alert); malformed raises :class:`ProtocolError`."""
    text = _check_line(line)
    kind = {"@": "reply", "#": "info", "!": "alert"}.get(text[0])
    if kind is None:
        raise ProtocolError(f"a Zaber device line starts with @, # or !: {text!r}")
    body, cs = _split_checksum(text[1:])
    if cs is not None and checksum(body.encode("ascii")) != cs:
        raise ProtocolError(f"checksum mismatch in {text!r}: the line was corrupted")
    tokens = body.split(" ")
    device, axis = _parse_address(tokens, text)
    rest = tokens[2:]
    if kind == "info":
        mid = None
        if rest and re.fullmatch(r"\d\d", rest[0]):
            mid = int(rest.pop(0))
        return ZaberReply("info", device, axis, mid, data=" ".join(rest))
    if kind == "alert":
        if len(rest) < 2 or rest[0] not in ("IDLE", "BUSY"):
            raise ProtocolError(f"a Zaber alert carries status and warning: {text!r}")
        return ZaberReply("alert", device, axis, None, status=rest[0],
                          warning=_parse_warning(rest[1], text), data=" ".join(rest[2:]))
    mid = None
    if rest and re.fullmatch(r"\d\d", rest[0]):
        mid = int(rest.pop(0))
    if len(rest) < 4:
        raise ProtocolError(f"a Zaber reply carries flag, status, warning and data: {text!r}")
    flag, status, warning = rest[0], rest[1], rest[2]
    if flag not in ("OK", "RJ"):
        raise ProtocolError(f"Zaber reply flag must be OK or RJ, got {flag!r} in {text!r}")
    if status not in ("IDLE", "BUSY"):
        raise ProtocolError(f"Zaber reply status must be IDLE or BUSY, got {status!r} in {text!r}")
    data = " ".join(rest[3:])
    if flag == "RJ" and data not in REJECT_REASONS:
        raise ProtocolError(f"unknown Zaber rejection reason {data!r} in {text!r}")
    return ZaberReply("reply", device, axis, mid, flag, status, _parse_warning(warning, text), data)


def format_reply(device: int, axis: int, flag: str, status: str, warning: str, data: str,
                 message_id: int | None = None, with_checksum: bool = False) -> bytes:
    body = f"{device:02d} {axis}" + (f" {message_id:02d}" if message_id is not None else "")
    body += f" {flag} {status} {warning} {data}"
    return _finish("@", body, with_checksum)


def format_alert(device: int, axis: int, status: str, warning: str, with_checksum: bool = False) -> bytes:
    return _finish("!", f"{device:02d} {axis} {status} {warning}", with_checksum)


def format_info(device: int, axis: int, text: str, message_id: int | None = None,
                with_checksum: bool = False) -> bytes:
    body = f"{device:02d} {axis}" + (f" {message_id:02d}" if message_id is not None else "") + f" {text}"
    return _finish("#", body, with_checksum)


def _finish(lead: str, body: str, with_checksum: bool) -> bytes:
    if with_checksum:
        body += f":{checksum(body.encode('ascii')):02X}"
    return (lead + body + "\r\n").encode("ascii")


class LineDecoder(BufferedDecoder):
    """Splits a byte stream into lines (CR, LF or CRLF) and parses each with ``parse``.

    Lines delimit themselves, so a line that does not parse (bad checksum,
    garbage) is dropped alone: it comes back in the returned list as the
    :class:`ProtocolError` it raised, in its place among the messages, and
    every line after it is kept. A line longer than :data:`MAX_LINE` raises
    :class:`ProtocolError` (and the buffer is emptied), so a stream without
    line ends cannot grow without bound.
    """

    def __init__(self, parse: Callable[[bytes], Any] = parse_reply, name: str = "Zaber") -> None:
        super().__init__()
        self._parse = parse
        self.name = name

    def feed(self, data: bytes) -> list[Any]:
        self._buf += data
        out: list[Any] = []
        while True:
            idx = [i for i in (self._buf.find(b"\n"), self._buf.find(b"\r")) if i >= 0]
            if not idx:
                break
            i = min(idx)
            line = bytes(self._buf[:i])
            del self._buf[: i + 1]
            if not line:
                continue
            if log.isEnabledFor(logging.DEBUG):
                log.debug("%s < %s", self.name, line.hex(" "))
            try:
                out.append(self._parse(line))
            except ProtocolError as e:
                log.debug("%s: dropped a line of %d bytes: %s", self.name, len(line), e)
                out.append(e)
        if len(self._buf) > MAX_LINE:
            n = len(self._buf)
            self._buf.clear()
            raise ProtocolError(f"{n} bytes without a line end: not Zaber ASCII")
        return out


# =========================================================================== trigger commands


def trigger_dist(output: int, axis: int, distance_usteps: int) -> str:
    """``trigger dist <n> <axis> <distance>``: toggle output ``n`` every ``distance`` microsteps."""
    if output < 1 or axis < 1 or distance_usteps < 1:
        raise ValueError("output, axis and distance must be >= 1")
    return f"trigger dist {output} {axis} {distance_usteps}"


def trigger_dist_enable(output: int, count: int | None = None) -> str:
    return f"trigger dist {output} enable" + (f" {count}" if count is not None else "")


def trigger_dist_disable(output: int) -> str:
    return f"trigger dist {output} disable"


# =========================================================================== stage table


@dataclass(frozen=True)
class ZaberStageSpec:
    """A Zaber rotary stage: microsteps per degree and limits of its motion."""

    name: str
    microsteps_per_deg: float
    max_velocity_deg_s: float
    max_acceleration_deg_s2: float
    default_velocity_deg_s: float
    default_acceleration_deg_s2: float
    home_velocity_deg_s: float
    device_id: int
    enable_may_move: bool = False
    note: str = ""

    @property
    def counts_per_deg(self) -> float:
        """The stage's counts per degree (:class:`drivers.stage.base.StageSpec`): microsteps."""
        return self.microsteps_per_deg


# X-RSW60: 1 536 000 microsteps per turn (0.000234375 deg per microstep)
_RSW60_UPD = 1_536_000 / 360.0
ZABER_STAGES: dict[str, ZaberStageSpec] = {
    "X-RSW60C": ZaberStageSpec("X-RSW60C", _RSW60_UPD, 115.0, 500.0, 10.0, 10.0, 10.0, 50419,
                               note="motorized rotary stage, 60 mm, integrated controller"),
    "X-RSW60A": ZaberStageSpec("X-RSW60A", _RSW60_UPD, 115.0, 500.0, 10.0, 10.0, 10.0, 50418,
                               note="motorized rotary stage, 60 mm, integrated controller"),
}


def zaber_stage(model: str) -> ZaberStageSpec:
    key = {k.upper(): k for k in ZABER_STAGES}.get(model.strip().upper())
    if key is None:
        raise ConfigError(f"unknown Zaber stage {model!r}; known: {', '.join(ZABER_STAGES)}",
                          "stage.model")
    return ZABER_STAGES[key]


# =========================================================================== driver


def open_zaber_port(url: str, baudrate: int = 115200, **kwargs: Any) -> Any:
    """Open a Zaber port: 8N1, no flow control, purged."""
    import serial

    port = serial.serial_for_url(url, baudrate=baudrate, bytesize=8, parity="N", stopbits=1,
                                 timeout=0.02, write_timeout=1.0, **kwargs)
    port.reset_input_buffer()
    port.reset_output_buffer()
    return port


class ZaberStage(Stage):
    """A Zaber rotary stage over ASCII (see the module docstring).

    Parameters
    ----------
    port : port URL/path, or an open serial-like object.
    model : stage-table entry (:data:`ZABER_STAGES`).
    device, axis : the device address in the daisy chain and the axis number.
    status_rate_hz : rate of the ``get pos`` polls, in host-clock Hz.
    """

    protocol = "zaber"

    def __init__(self, port: Any, *, model: str = "X-RSW60C", device: int = 1, axis: int = 1,
                 clock: Clock | None = None,
                 timeout_s: float = 2.0, allow_homing: bool = True, status_rate_hz: float = 10.0,
                 baudrate: int = 115200, query_retries: int = 1,
                 trigger_step_deg: float | None = None) -> None:
        self.spec: ZaberStageSpec
        super().__init__(zaber_stage(model), clock=clock, allow_homing=allow_homing)
        self.device = int(device)
        self.axis = int(axis)
        self.timeout_s = float(timeout_s)
        self.status_rate_hz = float(status_rate_hz)
        self.query_retries = int(query_retries)
        self._cmd_lock = threading.RLock()
        self._next_id = 0
        self._flags: set[str] = set()
        self._enabled = True
        self._homing_now = False
        self._id_lock = threading.Lock()
        self._async_ids: set[int] = set()
        if isinstance(port, str):
            url = port

            def opener() -> Any:
                return open_zaber_port(url, baudrate)
        else:
            def opener() -> Any:
                return port
        self.port_name = port if isinstance(port, str) else repr(port)
        self._link = SerialLink(opener, lambda: LineDecoder(name=f"Zaber {self.port_name}"),
                                self._on_message, self._post_error, clock=self.clock,
                                name=f"Zaber {self.spec.name}")
        if trigger_step_deg is not None:
            quantize_step(trigger_step_deg, self.counts_per_deg, what=self.spec.name)
        self._poll_stop = threading.Event()
        self._poller: threading.Thread | None = None
        try:
            self._link.open()
            self._initialise()
        except BaseException:
            self._link.close()
            raise
        if self.status_rate_hz > 0:
            self._poller = threading.Thread(target=self._poll, name="zaber-poll", daemon=True)
            self._poller.start()

    # ------------------------------------------------------------------ connection
    def _initialise(self) -> None:
        # replies with checksums make a corrupted line detectable; alerts report motion ends
        self._command("set comm.checksum 1", axis=0)
        self._command("set comm.alert 1", axis=0)
        self._refresh_flags()
        self._do_motion_params()
        self._do_request_status()

    def _ensure_link(self) -> None:
        if self._link.ensure_open():
            self._initialise()

    # ------------------------------------------------------------------ messages in
    def _on_message(self, msg: ZaberReply, t: float, consumed: bool) -> None:
        if consumed:
            return
        if msg.kind == "alert" and msg.device == self.device and msg.axis in (0, self.axis):
            # an alert says a motion ended but carries no position: ask for one at once
            self._note_flag(msg.warning)
            self._async_poll()
            return
        if msg.kind == "info":
            # info lines outside a request carry nothing the stage needs
            log.debug("%s: info line outside a request skipped (%d characters)", self.port_name,
                      len(msg.data))
            return
        if msg.kind == "reply" and msg.device == self.device and msg.message_id in self._async_ids:
            with self._id_lock:
                self._async_ids.discard(msg.message_id)
            if msg.rejected:
                raise self._rejection("get pos", msg)
            self._note_flag(msg.warning)
            if not msg.busy:
                self._homing_now = False
            self._publish(self._status(msg.int_data() / self.counts_per_deg, msg.busy, msg.warning,
                                       t, "alert"))
            return
        raise ProtocolError(f"{self.port_name}: unexpected Zaber message from device {msg.device} "
                            f"axis {msg.axis} (id {msg.message_id}); another program may share the "
                            "chain, or two devices have the same address")

    def _new_id(self) -> int:
        with self._id_lock:
            for _ in range(100):
                mid = self._next_id
                self._next_id = (self._next_id + 1) % 100
                if mid not in self._async_ids:
                    return mid
        raise DeviceStateError("no free Zaber message id: 100 requests are outstanding")

    def _async_poll(self) -> None:
        """Send ``get pos`` without waiting; the reply is published when it arrives."""
        mid = self._new_id()
        with self._id_lock:
            self._async_ids.add(mid)
        try:
            self._link.send(format_command(self.device, self.axis, "get pos", mid))
        except DeviceError:
            with self._id_lock:
                self._async_ids.discard(mid)

    def _latest_or_none(self) -> StageStatus | None:
        return self.latest_status

    # ------------------------------------------------------------------ flags and status
    def _note_flag(self, top: str) -> None:
        """Update the set of active flags from the highest-priority one a reply shows."""
        if top == "--":
            self._flags = set()
        elif top not in self._flags:
            # only the top flag shows: lower ones are unknown until ``warnings`` is read
            self._flags = {f for f in self._flags if _priority(f) > _priority(top)} | {top}

    def _refresh_flags(self) -> None:
        r = self._command("warnings")
        parts = r.data.split()
        try:
            n = int(parts[0])
        except (ValueError, IndexError):
            raise ProtocolError(f"bad reply to 'warnings': {r.data!r}") from None
        flags = parts[1:]
        try:
            flags = [_parse_warning(f, r.data) for f in flags]
        except ProtocolError:
            raise ProtocolError(f"bad reply to 'warnings': {r.data!r}") from None
        if n != len(flags):
            raise ProtocolError(f"bad reply to 'warnings': {r.data!r}")
        self._flags = set(flags)

    def _status(self, position_deg: float, busy: bool, top: str, t: float, source: str) -> StageStatus:
        self._note_flag(top)
        flags = self._flags
        faults = sorted(f for f in flags if is_fault_flag(f))
        return StageStatus(
            host_time_s=t, position_deg=position_deg, moving=busy and not self._homing_flag(),
            homed="WR" not in flags and "WH" not in flags, homing=busy and self._homing_flag(),
            enabled=self._enabled and "FD" not in flags, velocity_deg_s=None,
            limit="unknown" if "WL" in flags or "FE" in flags else None,
            fault="; ".join(f"{f} {flag_text(f)}" for f in faults) or None, source=source,
            raw=" ".join(sorted(flags)) or "--")

    def _homing_flag(self) -> bool:
        return self._homing_now

    # ------------------------------------------------------------------ requests
    def _command(self, text: str, *, axis: int | None = None, retries: int = 0,
                 accept_reject: bool = False) -> ZaberReply:
        reply, _, _ = self._command_t(text, axis=axis, retries=retries, accept_reject=accept_reject)
        return reply

    def _command_t(self, text: str, *, axis: int | None = None, retries: int = 0,
                   accept_reject: bool = False) -> tuple[ZaberReply, float, float]:
        ax = self.axis if axis is None else axis
        with self._cmd_lock:
            self._ensure_link()
            for attempt in range(retries + 1):
                mid = self._new_id()
                payload = format_command(self.device, ax, text, mid)

                def match(m: ZaberReply, mid: int = mid) -> bool:
                    # replies are matched by message id; one with another id reaches
                    # _on_message, which fails this request as unexpected
                    return m.kind == "reply" and m.message_id == mid

                try:
                    reply, t, t0 = self._link.request(payload, match, self.timeout_s, repr(text))
                except DeviceTimeout:
                    if attempt < retries:
                        continue
                    raise
                if reply.message_id != mid or reply.device != self.device or reply.axis != ax:
                    raise ProtocolError(
                        f"{self.port_name}: reply @{reply.device:02d} {reply.axis} id {reply.message_id} "
                        f"does not answer {text!r} (sent to {self.device} {ax} id {mid:02d})")
                if reply.rejected and not accept_reject:
                    raise self._rejection(text, reply)
                if ax in (0, self.axis):
                    self._note_flag(reply.warning)
                return reply, t, t0
        raise AssertionError("unreachable")

    def _rejection(self, text: str, reply: ZaberReply) -> DeviceError:
        reason = reply.data
        if reason in ("BADCOMMAND", "BADDATA", "BADAXIS", "DEVICEONLY", "BADMESSAGEID"):
            return ProtocolError(f"the Zaber device rejected {text!r}: {reason}; the firmware may not "
                                 "support it (check the device's firmware version)")
        return DeviceStateError(f"the Zaber device rejected {text!r}: {reason}; "
                                + ("enable the driver first" if reason == "DRIVERDISABLED" else
                                   "wait until the axis is idle and retry"))

    def _poll(self) -> None:
        period = 1.0 / self.status_rate_hz
        failures = 0
        while not self._poll_stop.is_set():
            try:
                self._do_request_status()
                failures = 0
            except DeviceError as e:
                failures += 1
                if failures == 1:
                    self._post_error(e)
                time.sleep(min(0.05 * failures, 0.5))
            except Exception:  # never let the poller die silently
                log.exception("Zaber status poll failed")
                time.sleep(0.1)
            if self._poll_stop.is_set():
                return
            pace(self.clock, period)  # host-clock polls; real seconds on a manual clock

    # ------------------------------------------------------------------ hooks
    def _do_identify(self) -> StageIdentity:
        dev_id = self._command("get deviceid", axis=0).int_data()
        serial = self._command("get system.serial", axis=0).data.strip()
        version = self._command("get version", axis=0).data.strip()
        return StageIdentity(protocol="zaber", vendor="Zaber", model=self.spec.name,
                             serial_number=serial, firmware=version, stage_model=self.spec.name,
                             details={"device_id": dev_id, "device": self.device, "axis": self.axis,
                                      "port": self.port_name})

    def _do_enable(self, enabled: bool) -> None:
        self._command("driver enable" if enabled else "driver disable")
        self._enabled = enabled

    def _do_home(self) -> None:
        self._homing_now = True
        self._command("home")

    def _usteps(self, angle_deg: float) -> int:
        u = round(angle_deg * self.counts_per_deg)
        if not -(2**31) <= u < 2**31:
            raise ValueError(f"{angle_deg} deg is beyond the device's position range")
        return u

    def _do_move_to(self, angle_deg: float) -> None:
        self._homing_now = False
        self._command(f"move abs {self._usteps(angle_deg)}")

    def _do_move_by(self, delta_deg: float) -> None:
        self._homing_now = False
        self._command(f"move rel {self._usteps(delta_deg)}")

    def _speed_data(self, velocity_deg_s: float) -> int:
        return round(velocity_deg_s * self.counts_per_deg * SPEED_UNITS)

    def _do_move_velocity(self, velocity_deg_s: float) -> None:
        self._homing_now = False
        data = self._speed_data(velocity_deg_s)
        if data == 0:
            raise ValueError(f"{velocity_deg_s} deg/s is below the device's speed resolution")
        self._command(f"move vel {data}")

    def _do_stop(self, immediate: bool) -> None:
        self._command("estop" if immediate else "stop")

    def _do_set_motion(self, velocity_deg_s: float | None, acceleration_deg_s2: float | None) -> None:
        if velocity_deg_s is not None:
            self._command(f"set maxspeed {max(1, self._speed_data(velocity_deg_s))}")
        if acceleration_deg_s2 is not None:
            a = max(1, round(acceleration_deg_s2 * self.counts_per_deg * ACCEL_UNITS))
            self._command(f"set accel {a}")

    def _do_motion_params(self) -> MotionParams:
        v = self._command("get maxspeed", retries=self.query_retries).float_data()
        a = self._command("get accel", retries=self.query_retries).float_data()
        p = MotionParams(v / SPEED_UNITS / self.counts_per_deg, a / ACCEL_UNITS / self.counts_per_deg)
        self._velocity_deg_s, self._acceleration_deg_s2 = p.velocity_deg_s, p.acceleration_deg_s2
        return p

    def _do_request_status(self) -> StageStatus:
        with self._cmd_lock:
            known = set(self._flags)
            r, t, _ = self._command_t("get pos", retries=self.query_retries)
            if r.warning not in ("--", "WR") and r.warning not in known:
                self._refresh_flags()  # a new flag: read them all, lower ones may hide under it
            if not r.busy:
                self._homing_now = False
            st = self._status(r.int_data() / self.counts_per_deg, r.busy, r.warning, t, "reply")
            self._publish(st)
        return st

    def _do_read_position(self) -> PositionReading:
        r, t, t0 = self._command_t("get pos", retries=self.query_retries)
        return PositionReading(r.int_data() / self.counts_per_deg, t, t0)

    def _do_clear_fault(self) -> None:
        self._command("warnings clear")
        self._refresh_flags()

    def _do_close(self) -> None:
        self._poll_stop.set()
        if self._poller is not None and self._poller is not threading.current_thread():
            self._poller.join(timeout=2.0)
        self._link.close()

    # ------------------------------------------------------------------ position triggers
    def arm_distance_trigger(self, step_deg: float, output: int = 1, count: int | None = None) -> TriggerStep:
        """Toggle digital ``output`` every ``step_deg`` of travel (``trigger dist``); warns if inexact."""
        self._check_open()
        step = self.check_trigger_step(step_deg)
        self._command(trigger_dist(output, self.axis, step.counts), axis=0)
        self._command(trigger_dist_enable(output, count), axis=0)
        return step

    def disarm_distance_trigger(self, output: int = 1) -> None:
        self._check_open()
        self._command(trigger_dist_disable(output), axis=0)


def _priority(flag: str) -> int:
    """Lower is more important (the manual's order)."""
    order = list(WARNING_FLAGS)
    return order.index(flag) if flag in order else len(order)


__all__ = [
    "ZaberStage", "ZaberReply", "ZaberCommand", "ZaberStageSpec", "ZABER_STAGES", "LineDecoder",
    "format_command", "parse_command", "parse_reply", "format_reply", "format_alert", "format_info",
    "checksum", "trigger_dist", "trigger_dist_enable", "trigger_dist_disable", "zaber_stage",
    "StageFaultError",
]
