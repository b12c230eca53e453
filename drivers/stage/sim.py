"""Stage controllers in miniature: the real protocols' bytes on a pty, a motion model behind them.

Each simulator is the controller's firmware in small: it owns one end of an
``os.openpty()`` pair, parses the host's real bytes with the protocol's codec,
answers with real replies, and drives a :class:`drivers.world.StageAxis` (the
world's ``world.stage`` in a simulated rig, or a standalone one) on the world
clock, so a sweep runs as fast as the clock's ``time_scale`` allows. The
controller layer it adds to the mechanical axis: encoder/microstep
quantisation and unit conversion from the stage table, status bits or warning
flags, message framing, status-update streaming at ``status_rate_hz`` of world
time (capped at ``max_real_rate_hz`` real), end-of-move messages, and faults.

Any client program can connect to :attr:`PtyController.device_path` (the pty)
or :attr:`PtyController.link_path` (a symlink that survives a simulated
unplug: after :meth:`PtyController.clear_faults` it points to the new pty, as
``/dev/serial/by-id`` does for a re-enumerated USB device).

Faults on demand (:meth:`PtyController.inject`, :class:`Fault`):

* ``no_reply``   the controller hangs: reads and ignores everything, sends nothing.
* ``corrupt``    the next ``count`` frames go out garbled (APT: the source
  address byte, as APT has no checksum and only a header naming an address no
  unit has is detectable; Zaber: one character, caught by the reply checksum).
* ``truncate``   the next frame goes out cut in half, then the controller
  falls silent (it died mid-frame) until the fault is cleared.
* ``unexpected`` the next reply is replaced by a well-formed message the host
  did not ask for (APT: ``MOD_GET_CHANENABLESTATE``; Zaber: a reply with
  another message id).
* ``stall``      the axis seizes: it stops where it is and refuses to move;
  the controller detects it (APT: motion-error status bit and
  ``MOVE_STOPPED``; Zaber: ``FS`` stalled-and-stopped flag), as an
  encoder-equipped controller would.
* ``disconnect`` the cable is pulled: the pty closes (the client's port
  fails) and ``link_path`` disappears until the fault is cleared.

The APT simulator adds ``no_homed_message``, ``power_cycle`` and
``zero_velocity`` (see :class:`AptControllerSim`): faults users of these
stages report in public issue trackers.

Simulator behaviour beyond the vendor documents is marked "sim:" in comments.
"""

from __future__ import annotations

import contextlib
import enum
import fcntl
import logging
import math
import os
import select
import tempfile
import threading
import time
import tty
from collections.abc import Iterator
from typing import Any

from rigcore.errors import ProtocolError

from . import apt as A
from . import zaber as Z

log = logging.getLogger(__name__)


class Fault(str, enum.Enum):
    NO_REPLY = "no_reply"
    CORRUPT = "corrupt"
    TRUNCATE = "truncate"
    UNEXPECTED = "unexpected"
    STALL = "stall"
    DISCONNECT = "disconnect"
    # APT only (AptControllerSim)
    NO_HOMED_MESSAGE = "no_homed_message"
    POWER_CYCLE = "power_cycle"
    ZERO_VELOCITY = "zero_velocity"


class PtyController:
    """Common machinery: the pty, the service thread, fault injection, status pacing."""

    protocol = ""

    def __init__(self, axis: Any, *, status_rate_hz: float = 10.0, max_real_rate_hz: float = 500.0,
                 name: str = "stage-sim") -> None:
        self.axis = axis
        self.clock = axis.clock
        self.status_rate_hz = float(status_rate_hz)
        self.max_real_rate_hz = float(max_real_rate_hz)
        self.name = name
        self._lock = threading.RLock()
        self._faults: dict[Fault, int | None] = {}
        self._stop = threading.Event()
        self._master: int | None = None
        self._slave: int | None = None
        self._device_path = ""
        self._dir = tempfile.mkdtemp(prefix="labrig-stage-")
        self.link_path = os.path.join(self._dir, f"{self.protocol or 'stage'}-sim")
        self._want_connected = True
        self._conn_changed = threading.Event()
        self._conn_changed.set()
        self.bytes_in = 0
        self.bytes_out = 0
        self.dropped_bytes = 0
        self.host_errors = 0
        self.commands = 0
        self._next_status = self.clock.now()
        self._thread: threading.Thread | None = None
        self._open_pty()

    # ------------------------------------------------------------------ pty
    @property
    def device_path(self) -> str:
        """The pty slave device a client opens (changes after a simulated unplug)."""
        return self._device_path

    def _open_pty(self) -> None:
        m, s = os.openpty()
        tty.setraw(s)  # no echo, no line editing: bytes pass untouched
        fl = fcntl.fcntl(m, fcntl.F_GETFL)
        fcntl.fcntl(m, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        self._master, self._slave = m, s
        self._device_path = os.ttyname(s)
        tmp = self.link_path + ".tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self._device_path, tmp)
        os.replace(tmp, self.link_path)
        self._on_connect()

    def _close_pty(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.link_path)
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    def _on_connect(self) -> None:
        """Hook: state a power-cycle/reconnect resets (streaming, decoder)."""

    # ------------------------------------------------------------------ lifetime
    def start(self) -> PtyController:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"{self.name}", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_pty()
        with contextlib.suppress(OSError):
            os.rmdir(self._dir)

    close = stop

    def __enter__(self) -> PtyController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ faults
    def inject(self, fault: Fault | str, count: int | None = None) -> None:
        """Start ``fault`` (for the next ``count`` frames where that applies, else until cleared)."""
        fault = Fault(fault)
        with self._lock:
            self._faults[fault] = count
            if fault is Fault.STALL:
                self.axis.stalled = True
                if self.axis.is_moving():
                    self.axis.stop(immediate=True)
                    self._on_stall()
        if fault is Fault.DISCONNECT:
            self._set_connected(False)

    def clear_faults(self, fault: Fault | str | None = None) -> None:
        """End one fault (or all); a pulled cable is plugged back in (a new pty)."""
        with self._lock:
            faults = [Fault(fault)] if fault is not None else list(self._faults)
            for f in faults:
                self._faults.pop(f, None)
                if f is Fault.STALL:
                    self.axis.stalled = False
        if Fault.DISCONNECT in faults:
            self._set_connected(True)

    def _set_connected(self, on: bool) -> None:
        self._conn_changed.clear()
        self._want_connected = on
        if self._thread is None:
            self._apply_connection()
        elif not self._conn_changed.wait(30.0):  # a bound for a broken simulator only
            raise RuntimeError("stage simulator did not apply the connection change")

    def _apply_connection(self) -> None:
        if self._want_connected and self._master is None:
            self._open_pty()
        elif not self._want_connected and self._master is not None:
            self._close_pty()
        self._conn_changed.set()

    def _fault_active(self, fault: Fault) -> bool:
        with self._lock:
            return fault in self._faults

    def _take_fault(self, fault: Fault) -> bool:
        """True when ``fault`` applies to this frame (and count it down)."""
        with self._lock:
            if fault not in self._faults:
                return False
            n = self._faults[fault]
            if n is not None:
                if n <= 1:
                    del self._faults[fault]
                else:
                    self._faults[fault] = n - 1
            return True

    def _on_stall(self) -> None:
        """Hook: the controller noticed the axis seized."""

    # ------------------------------------------------------------------ output
    def _write(self, data: bytes, *, reply: bool = False) -> None:
        if self._master is None or self._fault_active(Fault.NO_REPLY):
            return
        if reply and self._take_fault(Fault.UNEXPECTED):
            data = self._unexpected(data)
        if self._take_fault(Fault.CORRUPT):
            data = self._corrupt(data)
        elif self._fault_active(Fault.TRUNCATE):
            with self._lock:
                if self._faults.get(Fault.TRUNCATE) == -1:
                    return  # already died mid-frame: silence
                self._faults[Fault.TRUNCATE] = -1
            data = data[: max(1, len(data) // 2)]
        try:
            n = os.write(self._master, data)
            self.bytes_out += n
            self.dropped_bytes += len(data) - n
        except BlockingIOError:
            # sim: nobody reads the port; a real line would lose these bytes too
            self.dropped_bytes += len(data)
        except OSError:
            self.dropped_bytes += len(data)

    def _corrupt(self, data: bytes) -> bytes:
        raise NotImplementedError

    def _unexpected(self, data: bytes) -> bytes:
        raise NotImplementedError

    # ------------------------------------------------------------------ service loop
    def _status_period(self) -> float:
        scale = getattr(self.clock, "time_scale", 1.0) or 1.0
        return max(1.0 / self.status_rate_hz, scale / self.max_real_rate_hz)

    def _due_status(self, now: float) -> bool:
        if now < self._next_status:
            return False
        period = self._status_period()
        self._next_status += period
        if self._next_status < now:  # the clock jumped: one sample, not a burst
            self._next_status = now + period
        return True

    def _wakeup_s(self, now: float) -> float:
        events = [self._next_status] + self._event_times(now)
        dt = min(events) - now
        real = self.clock.real_seconds(dt) if dt > 0 else 0.0
        return min(max(real, 0.001), 0.02)

    def _event_times(self, now: float) -> list[float]:
        return []

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._conn_changed.is_set():
                self._apply_connection()
            m = self._master
            if m is None:
                time.sleep(0.005)
                continue
            try:
                r, _, _ = select.select([m], [], [], self._wakeup_s(self.clock.now()))
            except (OSError, ValueError):
                time.sleep(0.005)
                continue
            if r:
                try:
                    data = os.read(m, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    data = b""
                    time.sleep(0.005)
                if data:
                    self.bytes_in += len(data)
                    if not self._fault_active(Fault.NO_REPLY):
                        self._feed(data)
            try:
                with self._lock:
                    self._periodic(self.clock.now())
            except Exception:
                log.exception("%s: periodic task failed", self.name)

    def _feed(self, data: bytes) -> None:
        """Decode the host's bytes (the subclass's ``_decoder``) and serve each whole message,
        the controller's state brought up to date first: replies must be current. Bytes that
        do not decode are counted in ``host_errors`` and dropped, as a controller ignores them."""
        try:
            msgs = self._decoder.feed(data)
        except ProtocolError as e:
            self.host_errors += 1
            log.debug("%s: bad bytes from the host: %s", self.name, e)
            return
        with self._lock:
            self._periodic(self.clock.now())
            for m in msgs:
                self._serve(m)

    def _serve(self, msg: Any) -> None:
        raise NotImplementedError

    def _periodic(self, now: float) -> None:
        raise NotImplementedError


def _rad(deg: float) -> float:
    return math.radians(deg)


# =========================================================================== Thorlabs APT


class AptControllerSim(PtyController):
    """A Thorlabs APT controller driving ``axis`` as the stage ``model`` (:data:`apt.APT_STAGES`).

    Streams ``MOT_GET_STATUSUPDATE`` (stepper) or ``MOT_GET_DCSTATUSUPDATE``
    (DC servo and brushless) after ``HW_START_UPDATEMSGS``; a DC controller
    pauses its stream when no ``MOT_ACK_DCSTATUSUPDATE`` came for
    ``keepalive_timeout_s`` real seconds (sim: it resumes at the next one).

    It answers the set-up requests public clients send with the firmware's
    replies and keeps what the host sets: velocity, jog, home, general-move
    (backlash), limit-switch, power, move-absolute/relative parameters, the
    encoder and position counters, the channel enable state and the hardware
    information. Messages it does not implement are skipped whole (the header
    gives their length), as the controllers do. After power-up the channel is
    disabled (``start_enabled``), as on the hardware: motion commands are then
    ignored without a reply, and only the status bits tell.

    APT-only faults (:meth:`inject`):

    * ``no_homed_message``: homing ends (the status bits say homed) but no
      ``MOT_MOVE_HOMED`` is sent, as K10CR1 units are reported to do
      (moonshot-nagayama-pj/PnPQ issue 104).
    * ``power_cycle``: the controller loses power and restarts at once: the
      motor stops where it is, the channel comes back disabled, the position
      counter reads 0 there and the stage is no longer homed, status streaming
      is off (pyLabLib issue 83: after power-up the channel stays disabled until
      a host enables it).
    * ``zero_velocity``: the stored maximum velocity and home velocity are 0,
      as a controller whose EEPROM holds zeros (Thorlabs Motion_Control_Examples
      issue 33: a home velocity defaulting to 0; qpit/thorlabs_apt issue 24:
      a K10CR1 that would not home until its velocity and home parameters were
      set). A move or home then sets the moving/homing bits and never
      progresses (sim: nothing in the manual says what the firmware does; the
      users' reports say it does not move). The host's ``MOT_SET_VELPARAMS`` /
      ``MOT_SET_HOMEPARAMS`` repair it; :meth:`clear_faults` does not.
    """

    protocol = "apt"

    def __init__(self, axis: Any, model: str = "K10CR1", *, serial_number: int | None = None,
                 firmware: tuple[int, int, int] = (3, 0, 10), start_enabled: bool = False,
                 keepalive_timeout_s: float = 3.0, **kw: Any) -> None:
        self.spec = sp = A.apt_stage(model)
        self.counts_per_rad = sp.counts_per_deg * 180.0 / math.pi
        self.serial_number = serial_number or sp.serial_prefix * 1_000_000 + 4321
        self.firmware = firmware
        self.keepalive_timeout_s = keepalive_timeout_s
        self.enabled = start_enabled
        self.updates = False
        self.fault_bits = 0
        self.kind: str | None = None  # the motion in progress: move, velocity, home, stop
        self.stuck: str | None = None  # a motion that reports moving but cannot progress
        self.home_lost = False  # sim: a power cycle forgets the reference
        self.homed_messages = 0  # MOT_MOVE_HOMED messages sent
        # the position and encoder counters are registers of their own: each is the
        # axis position in counts plus an offset the host (or a power cycle) sets
        self.count_offset = 0
        self.enc_offset = 0
        self._last_ack = time.monotonic()
        self._decoder = A.AptDecoder(f"apt-sim-{sp.name}")
        acc = round(sp.default_acceleration_deg_s2 * sp.acceleration_scale)
        vel = round(sp.default_velocity_deg_s * sp.velocity_scale)
        home_vel = round(sp.home_velocity_deg_s * sp.velocity_scale)
        self.velparams = (0, acc, vel)
        # sim: defaults below are plausible values, not read from a unit
        self.home_params = (2, 1, home_vel, 0)  # reverse, reverse limit switch, velocity, offset
        self.params: dict[int, tuple[int, ...]] = {
            # jog: single step of 1 deg at the default profile, profiled stop
            A.MsgId.MOT_GET_JOGPARAMS: (2, round(sp.counts_per_deg), 0, acc, vel, 2),
            # CW hard limit ignored, CCW switch makes on contact (home only); soft limits off
            A.MsgId.MOT_GET_LIMSWITCHPARAMS: (1, 4, 0, 0, 1),
            A.MsgId.MOT_GET_POWERPARAMS: (10, 30),  # rest / move phase power, percent
            A.MsgId.MOT_GET_GENMOVEPARAMS: (0,),  # backlash distance, counts
            A.MsgId.MOT_GET_MOVERELPARAMS: (0,),
            A.MsgId.MOT_GET_MOVEABSPARAMS: (0,),
        }
        super().__init__(axis, name=f"apt-sim-{sp.name}", **kw)
        self._apply_velparams()
        axis.home_velocity = _rad(sp.home_velocity_deg_s)
        axis.enabled = start_enabled

    def _on_connect(self) -> None:
        self.updates = False  # sim: a replugged controller starts with streaming off
        self._decoder = A.AptDecoder(self.name)

    # ------------------------------------------------------------------ state
    def _apply_velparams(self) -> None:
        _, acc, vel = self.velparams
        if vel > 0:
            self.axis.max_velocity = _rad(vel / self.spec.velocity_scale)
        if acc > 0:
            self.axis.acceleration = _rad(acc / self.spec.acceleration_scale)

    def _raw_counts(self, now: float | None = None) -> int:
        return round(self.axis.state(now)[0] * self.counts_per_rad)

    def position_counts(self, now: float | None = None) -> int:
        return self._raw_counts(now) + self.count_offset

    def encoder_counts(self, now: float | None = None) -> int:
        return self._raw_counts(now) + self.enc_offset

    def status_bits(self, now: float | None = None) -> int:
        """The status word at one instant ``now`` (world time; default: the clock now).

        A motion that ended by ``now`` is retired first (its end-of-move message sent,
        the reference taken), so the word never says "at rest, not homed" for a homing
        that has just finished: the firmware has one state, not two taken apart.
        """
        ax = self.axis
        now = self.clock.now() if now is None else now
        self._retire_motion(now)
        _, v = ax.state(now)
        bits = A.SB_CONNECTED | self.fault_bits
        moving = ax.is_moving(now) or self.stuck is not None  # is_moving counts homing
        if moving:
            bits |= A.SB_MOVING_REV if v < 0 else A.SB_MOVING_FWD
        if moving and (self.kind == "home" or self.stuck == "home"):
            bits |= A.SB_HOMING
        if ax.homed and not self.home_lost and not (moving and self.kind == "home"):
            bits |= A.SB_HOMED
        if self.enabled:
            bits |= A.SB_ENABLED
        if ax.limit_hit == "high":
            bits |= A.SB_FWD_HW_LIMIT
        elif ax.limit_hit == "low":
            bits |= A.SB_REV_HW_LIMIT
        return bits

    def _status_msg(self, msg_id: int, dc_form: bool | None = None) -> bytes:
        dc = self.spec.dc_status if dc_form is None else dc_form
        now = self.clock.now()
        bits = self.status_bits(now)  # first: it may retire a motion that just ended
        _, v = self.axis.state(now)
        vel = max(-32768, min(32767, round(v * self.counts_per_rad)))  # sim: counts/s, clipped
        return A.status_block(msg_id, self.position_counts(now), bits,
                              enc_count=self.encoder_counts(now), velocity=vel, dc_form=dc)

    # ------------------------------------------------------------------ input
    def _serve(self, msg: A.AptMessage) -> None:
        self.commands += 1
        self._handle(msg)

    def _reply(self, data: bytes) -> None:
        self._write(data, reply=True)

    def _get(self, msg_id: int, chan: int, *values: Any) -> None:
        self._reply(A.pack_long(msg_id, chan, *values, dest=A.HOST, source=A.USB_UNIT))

    def _start_motion(self, kind: str) -> bool:
        """Whether a motion command may start; ``kind`` is move, velocity or home."""
        if not self.enabled:
            return False  # sim: ignored without a reply, as users report: only the bits tell
        self.fault_bits &= ~A.SB_MOTION_ERROR  # a new move clears the motion error
        if self.axis.stalled:
            self._on_stall()
            return False
        velocity = self.home_params[2] if kind == "home" else self.velparams[2]
        if velocity <= 0:
            # zero profile velocity: the controller reports the motion and never progresses
            self.axis.stop(immediate=True)
            self.stuck, self.kind = kind, kind
            return False
        self.stuck = None
        return True

    def _on_stall(self) -> None:
        self.fault_bits |= A.SB_MOTION_ERROR
        self.kind = None
        self._write(self._status_msg(A.MsgId.MOT_MOVE_STOPPED))

    #: parameter messages kept in :attr:`params`: set message -> the reply that reports them
    _SETTERS = {
        A.MsgId.MOT_SET_JOGPARAMS: A.MsgId.MOT_GET_JOGPARAMS,
        A.MsgId.MOT_SET_LIMSWITCHPARAMS: A.MsgId.MOT_GET_LIMSWITCHPARAMS,
        A.MsgId.MOT_SET_POWERPARAMS: A.MsgId.MOT_GET_POWERPARAMS,
        A.MsgId.MOT_SET_GENMOVEPARAMS: A.MsgId.MOT_GET_GENMOVEPARAMS,
        A.MsgId.MOT_SET_MOVERELPARAMS: A.MsgId.MOT_GET_MOVERELPARAMS,
        A.MsgId.MOT_SET_MOVEABSPARAMS: A.MsgId.MOT_GET_MOVEABSPARAMS,
    }
    #: request -> the reply that answers it
    _REQUESTS = {
        A.MsgId.MOT_REQ_JOGPARAMS: A.MsgId.MOT_GET_JOGPARAMS,
        A.MsgId.MOT_REQ_LIMSWITCHPARAMS: A.MsgId.MOT_GET_LIMSWITCHPARAMS,
        A.MsgId.MOT_REQ_POWERPARAMS: A.MsgId.MOT_GET_POWERPARAMS,
        A.MsgId.MOT_REQ_GENMOVEPARAMS: A.MsgId.MOT_GET_GENMOVEPARAMS,
        A.MsgId.MOT_REQ_MOVERELPARAMS: A.MsgId.MOT_GET_MOVERELPARAMS,
        A.MsgId.MOT_REQ_MOVEABSPARAMS: A.MsgId.MOT_GET_MOVEABSPARAMS,
    }

    def _handle(self, m: A.AptMessage) -> None:
        M = A.MsgId
        mid = m.msg_id
        ax = self.axis
        chan = m.fields.get("chan_ident", 1)
        if mid in self._SETTERS:
            names = A.LONG_LAYOUTS[mid].names[1:]
            self.params[self._SETTERS[mid]] = tuple(m[n] for n in names)
        elif mid in self._REQUESTS:
            self._get(self._REQUESTS[mid], chan, *self.params[self._REQUESTS[mid]])
        elif mid == M.HW_REQ_INFO:
            self._reply(A.hw_get_info(self.serial_number, self.spec.controllers[0], self.spec.hw_type,
                                      self.firmware, notes=f"APT {self.spec.name} (simulated)"))
        elif mid == M.HW_START_UPDATEMSGS:
            self.updates = True
            self._last_ack = time.monotonic()
            self._next_status = self.clock.now()
        elif mid == M.HW_STOP_UPDATEMSGS:
            self.updates = False
        elif mid == M.MOT_ACK_DCSTATUSUPDATE:
            self._last_ack = time.monotonic()
        elif mid == M.MOD_SET_CHANENABLESTATE:
            self.enabled = m["enable_state"] == A.ENABLE
            ax.enabled = self.enabled
            if self.enabled:
                self.fault_bits &= ~A.SB_MOTION_ERROR  # sim: re-enabling resets the error latch
            else:
                self.stuck = None
                if ax.is_moving():
                    ax.stop(immediate=True)
        elif mid == M.MOD_REQ_CHANENABLESTATE:
            self._reply(A.pack_short(M.MOD_GET_CHANENABLESTATE, chan,
                                     A.ENABLE if self.enabled else A.DISABLE, dest=A.HOST,
                                     source=A.USB_UNIT))
        elif mid == M.MOT_SET_VELPARAMS:
            self.velparams = (m["min_velocity"], m["acceleration"], m["max_velocity"])
            self._apply_velparams()
        elif mid == M.MOT_REQ_VELPARAMS:
            self._get(M.MOT_GET_VELPARAMS, chan, *self.velparams)
        elif mid == M.MOT_SET_HOMEPARAMS:
            self.home_params = (m["home_dir"], m["limit_switch"], m["home_velocity"],
                                m["offset_distance"])
            if m["home_velocity"] > 0:
                ax.home_velocity = _rad(m["home_velocity"] / self.spec.velocity_scale)
        elif mid == M.MOT_REQ_HOMEPARAMS:
            self._get(M.MOT_GET_HOMEPARAMS, chan, *self.home_params)
        elif mid == M.MOT_SET_POSCOUNTER:
            self.count_offset += m["position"] - self.position_counts()
        elif mid == M.MOT_REQ_POSCOUNTER:
            self._get(M.MOT_GET_POSCOUNTER, chan, self.position_counts())
        elif mid == M.MOT_SET_ENCCOUNTER:
            self.enc_offset += m["encoder_count"] - self.encoder_counts()
        elif mid == M.MOT_REQ_ENCCOUNTER:
            self._get(M.MOT_GET_ENCCOUNTER, chan, self.encoder_counts())
        elif mid == M.MOT_MOVE_HOME:
            if self._start_motion("home"):
                ax.home()
                self.kind = "home"
        elif mid in (M.MOT_MOVE_ABSOLUTE, M.MOT_MOVE_RELATIVE):
            if self._start_motion("move"):
                if mid == M.MOT_MOVE_RELATIVE:
                    d = m["position"] if m.long else self.params[M.MOT_GET_MOVERELPARAMS][0]
                    counts = self.position_counts() + d  # relative to the present count
                else:
                    counts = m["position"] if m.long else self.params[M.MOT_GET_MOVEABSPARAMS][0]
                ax.move_to((counts - self.count_offset) / self.counts_per_rad)
                self.kind = "move"
        elif mid == M.MOT_MOVE_VELOCITY:
            if self._start_motion("velocity"):
                v = ax.max_velocity
                ax.move_velocity(v if m["direction"] == A.FORWARD else -v)
                self.kind = "velocity"
        elif mid == M.MOT_MOVE_STOP:
            ax.stop(immediate=m["stop_mode"] == A.STOP_IMMEDIATE)
            if self.kind is not None or self.stuck is not None:
                self.kind = "stop"
            self.stuck = None
        elif mid == M.MOT_REQ_STATUSUPDATE:
            self._reply(self._status_msg(M.MOT_GET_STATUSUPDATE, dc_form=False))
        elif mid == M.MOT_REQ_DCSTATUSUPDATE:
            self._reply(self._status_msg(M.MOT_GET_DCSTATUSUPDATE, dc_form=True))
        elif mid == M.MOT_REQ_STATUSBITS:
            self._get(M.MOT_GET_STATUSBITS, chan, self.status_bits())
        # HW_NO_FLASH_PROGRAMMING, HW_DISCONNECT, MOD_IDENTIFY and controller-to-host
        # messages need no answer

    # ------------------------------------------------------------------ faults
    def inject(self, fault: Fault | str, count: int | None = None) -> None:
        fault = Fault(fault)
        if fault is Fault.POWER_CYCLE:
            with self._lock:
                self._power_cycle()
            return
        if fault is Fault.ZERO_VELOCITY:
            with self._lock:
                self.velparams = (0, self.velparams[1], 0)
                self.home_params = (*self.home_params[:2], 0, self.home_params[3])
            return
        super().inject(fault, count)

    def _power_cycle(self) -> None:
        ax = self.axis
        ax.stop(immediate=True)  # power lost: the motor stops where it is
        self.enabled = ax.enabled = False
        self.updates = False
        self.kind = self.stuck = None
        self.fault_bits = 0
        self.home_lost = True
        self.count_offset = self.enc_offset = -self._raw_counts()  # the counters restart at 0
        self._decoder = A.AptDecoder(self.name)

    def _corrupt(self, data: bytes) -> bytes:
        # a garbled source address: APT has no checksum, only a header that names an
        # address no unit has is detectable (an unknown id would be skipped as unimplemented)
        return data[:5] + b"\x7e" + data[6:]

    def _unexpected(self, data: bytes) -> bytes:
        return A.pack_short(A.MsgId.MOD_GET_CHANENABLESTATE, 1, A.ENABLE, dest=A.HOST,
                            source=A.USB_UNIT)

    # ------------------------------------------------------------------ periodic
    def _event_times(self, now: float) -> list[float]:
        if self.kind is None or self.stuck is not None:
            return []
        end = self.axis.motion_end_time()
        return [end] if math.isfinite(end) else []

    def _periodic(self, now: float) -> None:
        self._retire_motion(now)
        if self.updates and self._due_status(now):
            if self.spec.dc_status and time.monotonic() - self._last_ack > self.keepalive_timeout_s:
                return  # the host stopped acknowledging: pause the stream
            self._write(self._status_msg(A.MsgId.MOT_GET_DCSTATUSUPDATE if self.spec.dc_status
                                         else A.MsgId.MOT_GET_STATUSUPDATE))

    def _retire_motion(self, now: float) -> None:
        """End a motion that has come to rest by ``now``: its end-of-move message, the reference."""
        ax = self.axis
        if self.kind is not None and self.stuck is None and not ax.is_moving(now):
            kind, self.kind = self.kind, None
            if kind == "home":
                if ax.homed:
                    self.home_lost = False
                    self.count_offset = self.enc_offset = 0  # the home switch zeroes the counters
                if not self._fault_active(Fault.NO_HOMED_MESSAGE):
                    self.homed_messages += 1
                    self._write(A.pack_short(A.MsgId.MOT_MOVE_HOMED, 1, dest=A.HOST, source=A.USB_UNIT))
            elif kind == "move":
                self._write(self._status_msg(A.MsgId.MOT_MOVE_COMPLETED))
            else:
                self._write(self._status_msg(A.MsgId.MOT_MOVE_STOPPED))


# =========================================================================== Zaber ASCII


class ZaberControllerSim(PtyController):
    """A Zaber X-series integrated controller (device ``device``, axis 1) driving ``axis``.

    Settings it knows: ``pos``, ``maxspeed``, ``accel``, ``deviceid``,
    ``system.serial``, ``version``, ``system.axiscount``, ``comm.alert``,
    ``comm.checksum``. Distance triggers toggle a (simulated) digital output;
    each toggle is logged in :attr:`trigger_log` as ``(output, world time,
    position in microsteps)``.
    """

    protocol = "zaber"

    def __init__(self, axis: Any, model: str = "X-RSW60C", *, device: int = 1,
                 serial_number: int = 123456, firmware: str = "7.25", **kw: Any) -> None:
        self.spec = Z.zaber_stage(model)
        self.device = device
        self.serial_number = serial_number
        self.firmware = firmware
        self.usteps_per_rad = self.spec.microsteps_per_deg * 180.0 / math.pi
        self.settings: dict[str, int] = {
            "maxspeed": round(self.spec.default_velocity_deg_s * self.spec.microsteps_per_deg
                              * Z.SPEED_UNITS),
            "accel": round(self.spec.default_acceleration_deg_s2 * self.spec.microsteps_per_deg
                           * Z.ACCEL_UNITS),
            "comm.alert": 0,
            "comm.checksum": 0,
        }
        self.driver_enabled = True
        self.flags: set[str] = set() if axis.homed else {"WR"}
        self.busy_kind: str | None = None
        self.triggers: dict[int, dict[str, Any]] = {}
        self.trigger_log: list[tuple[int, float, int]] = []
        self._decoder = Z.LineDecoder(Z.parse_command, name=f"zaber-sim-{self.spec.name}")
        super().__init__(axis, name=f"zaber-sim-{self.spec.name}", **kw)
        self._apply_settings()
        axis.home_velocity = _rad(self.spec.home_velocity_deg_s)

    def _on_connect(self) -> None:
        self._decoder = Z.LineDecoder(Z.parse_command, name=self.name)

    # ------------------------------------------------------------------ state
    def _apply_settings(self) -> None:
        self.axis.max_velocity = self.settings["maxspeed"] / Z.SPEED_UNITS / self.usteps_per_rad
        acc = self.settings["accel"]
        # accel 0 means "as fast as possible": model it as a very large acceleration
        self.axis.acceleration = (acc / Z.ACCEL_UNITS if acc > 0 else 1e12) / self.usteps_per_rad

    def position_usteps(self) -> int:
        return round(self.axis.state()[0] * self.usteps_per_rad)

    def _busy(self, now: float | None = None) -> bool:
        # is_moving(t) counts a homing run still in progress at t
        return self.axis.is_moving(self.clock.now() if now is None else now)

    def top_flag(self) -> str:
        for f in Z.WARNING_FLAGS:
            if f in self.flags:
                return f
        return "--"

    def _send_reply(self, cmd: Z.ZaberCommand, flag: str, data: str, axis: int | None = None) -> None:
        # Status and warning flags describe one instant: a motion that ended since the
        # command arrived is retired (its flags updated, e.g. WR cleared by a finished
        # home) before the reply says IDLE, as the firmware's single state does. Taking
        # IDLE at a later instant than the flags let a reply say "IDLE, WR" at the end
        # of homing: a homed stage reported not homed.
        now = self.clock.now()
        self._retire_motion(now)
        status = "BUSY" if self._busy(now) else "IDLE"
        self._write(Z.format_reply(self.device, cmd.axis if axis is None else axis, flag, status,
                                   self.top_flag(), data, cmd.message_id,
                                   bool(self.settings["comm.checksum"])), reply=True)

    # ------------------------------------------------------------------ input
    def _serve(self, c: Z.ZaberCommand | ProtocolError) -> None:
        if isinstance(c, ProtocolError):
            # sim: a line that does not parse (bad checksum, garbage) is ignored; the lines
            # after it are served
            self.host_errors += 1
            log.debug("%s: bad line from the host: %s", self.name, c)
            return
        self.commands += 1
        if c.device not in (0, self.device):
            return
        try:
            self._handle(c)
        except _Reject as r:
            self._send_reply(c, "RJ", r.reason)

    def _handle(self, c: Z.ZaberCommand) -> None:
        w = c.words
        if c.axis not in (0, 1):
            raise _Reject("BADAXIS")
        if not w:
            self._send_reply(c, "OK", "0")
            return
        head = w[0]
        if head == "get" and len(w) == 2:
            self._send_reply(c, "OK", self._get(w[1], c.axis))
        elif head == "set" and len(w) == 3:
            self._set(w[1], w[2])
            self._send_reply(c, "OK", "0")
        elif head == "home" and len(w) == 1:
            self._motion(c, "home")
        elif head == "move" and len(w) == 3 and w[1] in ("abs", "rel", "vel"):
            self._motion(c, w[1], _int(w[2]))
        elif head in ("stop", "estop") and len(w) == 1:
            self._need_axis(c)
            self.axis.stop(immediate=head == "estop")
            if self.busy_kind:
                self.busy_kind = "stop"
            self._send_reply(c, "OK", "0")
        elif head == "driver" and len(w) == 2 and w[1] in ("enable", "disable"):
            self._need_axis(c)
            self.driver_enabled = w[1] == "enable"
            self.axis.enabled = self.driver_enabled
            if not self.driver_enabled and self._busy():
                self.axis.stop(immediate=True)
            self._send_reply(c, "OK", "0")
        elif head == "warnings" and len(w) in (1, 2):
            if len(w) == 2 and w[1] != "clear":
                raise _Reject("BADCOMMAND")
            flags = [f for f in Z.WARNING_FLAGS if f in self.flags]
            self._send_reply(c, "OK", " ".join([f"{len(flags):02d}", *flags]))
            if len(w) == 2:
                # clearable flags go; conditions that persist (no reference) stay
                self.flags &= {"WR", "FD", "WV", "WT"}
        elif head == "trigger" and len(w) >= 4 and w[1] == "dist":
            self._trigger(w[2:])
            self._send_reply(c, "OK", "0", axis=0)
        else:
            raise _Reject("BADCOMMAND")

    @staticmethod
    def _need_axis(c: Z.ZaberCommand) -> None:
        if c.axis == 0:
            raise _Reject("BADAXIS")  # sim: motion needs an axis on this controller

    def _get(self, name: str, axis: int) -> str:
        device_scope = {"deviceid": str(self.spec.device_id), "system.serial": str(self.serial_number),
                        "version": self.firmware, "system.axiscount": "1",
                        "comm.alert": str(self.settings["comm.alert"]),
                        "comm.checksum": str(self.settings["comm.checksum"])}
        if name in device_scope:
            if axis != 0:
                raise _Reject("DEVICEONLY")
            return device_scope[name]
        if name == "pos":
            return str(self.position_usteps())
        if name in ("maxspeed", "accel"):
            return str(self.settings[name])
        raise _Reject("BADCOMMAND")

    def _set(self, name: str, value: str) -> None:
        v = _int(value)
        if name in ("comm.alert", "comm.checksum"):
            if v not in (0, 1):
                raise _Reject("BADDATA")
        elif name == "maxspeed":
            if v <= 0:
                raise _Reject("BADDATA")
        elif name == "accel":
            if v < 0:
                raise _Reject("BADDATA")
        else:
            raise _Reject("BADCOMMAND")
        self.settings[name] = v
        self._apply_settings()

    def _motion(self, c: Z.ZaberCommand, kind: str, value: int = 0) -> None:
        self._need_axis(c)
        if not self.driver_enabled:
            raise _Reject("DRIVERDISABLED")
        if kind == "vel" and abs(value) > 2**31 - 1:
            raise _Reject("BADDATA")
        ax = self.axis
        if self._busy():
            self.flags.add("NI")  # the previous movement did not complete
        else:
            self.flags.discard("NI")
        if ax.stalled:
            self.flags.add("FS")
            self._send_reply(c, "OK", "0")
            return
        if kind == "home":
            ax.home()
        elif kind == "abs":
            ax.move_to(value / self.usteps_per_rad)
        elif kind == "rel":
            ax.move_to((self.position_usteps() + value) / self.usteps_per_rad)
        else:
            ax.move_velocity(value / Z.SPEED_UNITS / self.usteps_per_rad)
        self.busy_kind = kind
        self._send_reply(c, "OK", "0")

    def _on_stall(self) -> None:
        self.flags.add("FS")

    def _trigger(self, args: list[str]) -> None:
        n = _int(args[0])
        if n < 1 or n > 4:
            raise _Reject("BADDATA")
        if args[1] == "enable" and len(args) in (2, 3):
            t = self.triggers.get(n)
            if t is None:
                raise _Reject("BADDATA")
            t.update(enabled=True, remaining=_int(args[2]) if len(args) == 3 else None,
                     last=self.position_usteps(), t_last=self.clock.now(), travelled=0)
        elif args[1] == "disable" and len(args) == 2:
            if n in self.triggers:
                self.triggers[n]["enabled"] = False
        elif len(args) == 3:
            axis, dist = _int(args[1]), _int(args[2])
            if axis != 1 or dist < 1:
                raise _Reject("BADDATA")
            self.triggers[n] = {"dist": dist, "enabled": False, "remaining": None, "last": 0,
                                "travelled": 0, "level": 0}
        else:
            raise _Reject("BADCOMMAND")

    # ------------------------------------------------------------------ faults
    def _corrupt(self, data: bytes) -> bytes:
        if self.settings["comm.checksum"]:
            i = max(1, len(data) // 2)
            return data[:i] + bytes([data[i] ^ 0x01]) + data[i + 1:]
        return b"?" + data[1:]

    def _unexpected(self, data: bytes) -> bytes:
        try:
            r = Z.parse_reply(data)
        except ProtocolError:
            return data
        mid = ((r.message_id or 0) + 1) % 100
        return Z.format_reply(r.device, r.axis, r.flag, r.status, r.warning, r.data, mid,
                              bool(self.settings["comm.checksum"]))

    # ------------------------------------------------------------------ periodic
    def _event_times(self, now: float) -> list[float]:
        if self.busy_kind is None:
            return []
        end = self.axis.motion_end_time()
        return [end] if math.isfinite(end) else []

    def _periodic(self, now: float) -> None:
        self._run_triggers(now)
        self._retire_motion(now)

    def _retire_motion(self, now: float) -> None:
        """End-of-motion state at ``now``: limit flag, reference found, the alert."""
        ax = self.axis
        if ax.limit_hit:
            self.flags.add("WL")
        if self.busy_kind is not None and not self._busy(now):
            kind, self.busy_kind = self.busy_kind, None
            if kind == "home" and ax.homed:
                self.flags.discard("WR")
            if self.settings["comm.alert"]:
                self._write(Z.format_alert(self.device, 1, "IDLE", self.top_flag(),
                                           bool(self.settings["comm.checksum"])))

    def _run_triggers(self, now: float) -> None:
        if not self.triggers:
            return
        pos = self.position_usteps()
        for n, t in self.triggers.items():
            if not t["enabled"]:
                continue
            last, t_last = t["last"], t.get("t_last", now)
            seg = abs(pos - last)
            sign = 1 if pos >= last else -1
            # the firmware toggles at the exact count: find each crossing inside this
            # sample's segment of travel, and interpolate its time
            while t["enabled"] and t["travelled"] + seg >= t["dist"]:
                need = t["dist"] - t["travelled"]
                at = last + sign * need
                frac = need / seg if seg else 1.0
                t_at = t_last + frac * (now - t_last)
                seg -= need
                last, t_last = at, t_at
                t["travelled"] = 0
                t["level"] ^= 1
                self.trigger_log.append((n, t_at, at))
                if t["remaining"] is not None:
                    t["remaining"] -= 1
                    if t["remaining"] <= 0:
                        t["enabled"] = False
            t["travelled"] += seg
            t["last"], t["t_last"] = pos, now


class _Reject(Exception):
    def __init__(self, reason: str) -> None:
        self.reason = reason


def _int(s: str) -> int:
    try:
        return int(s)
    except ValueError:
        raise _Reject("BADDATA") from None


# =========================================================================== factory


def start_simulator(protocol: str, axis: Any, model: str | None = None, **kw: Any) -> PtyController:
    """Start the ``protocol`` ("apt" or "zaber") simulator driving ``axis``; returns it running."""
    if protocol == "apt":
        sim: PtyController = AptControllerSim(axis, model or "K10CR1", **kw)
    elif protocol == "zaber":
        sim = ZaberControllerSim(axis, model or "X-RSW60C", **kw)
    else:
        raise ValueError(f"unknown stage protocol {protocol!r}; use 'apt' or 'zaber'")
    return sim.start()


def standalone_axis(time_scale: float = 1.0, *, initial_deg: float = 0.0, homed: bool = False,
                    limits_deg: tuple[float, float] | None = None) -> Any:
    """A :class:`~drivers.world.StageAxis` on its own :class:`~drivers.world.SimClock`."""
    from drivers.world import SimClock, StageAxis

    lim = (math.radians(limits_deg[0]), math.radians(limits_deg[1])) if limits_deg else None
    return StageAxis(SimClock(time_scale), initial_rad=math.radians(initial_deg), homed=homed,
                     limits_rad=lim)


@contextlib.contextmanager
def running(protocol: str, axis: Any, model: str | None = None, **kw: Any) -> Iterator[PtyController]:
    """``with running("apt", axis) as sim:`` start a simulator and stop it afterwards."""
    sim = start_simulator(protocol, axis, model, **kw)
    try:
        yield sim
    finally:
        sim.stop()


def serve(protocol: str, model: str | None = None, *, time_scale: float = 1.0,
          status_rate_hz: float = 10.0, initial_deg: float = 0.0, homed: bool = False,
          on_ready: Any = None, stop: threading.Event | None = None,
          duration_s: float | None = None, faults: tuple[str, ...] = ()) -> PtyController:
    """Run one simulator standalone until ``stop`` is set (or ``duration_s`` real seconds pass).

    ``faults`` are injected at start (:class:`Fault` names). ``on_ready(sim)`` is
    called once the pty exists. Returns the stopped simulator (its counters tell
    what was served).
    """
    axis = standalone_axis(time_scale, initial_deg=initial_deg, homed=homed)
    sim = start_simulator(protocol, axis, model, status_rate_hz=status_rate_hz)
    for f in faults:
        sim.inject(f)
    stop = stop or threading.Event()
    try:
        if on_ready is not None:
            on_ready(sim)
        stop.wait(duration_s)
    finally:
        sim.stop()
    return sim
