"""The rotary stage as the acquisition sees it: one interface, two wire protocols.

Unit at this interface: **degrees** (and deg/s, deg/s^2), in every name that
carries an angle (``position_deg``, ``move_to(angle_deg)``). The devices and the
configuration speak degrees, so this device edge does too; callers convert to
radians once, where they enter geometry. Positions are continuous (not wrapped
into [0, 360)): two turns forward read 720 deg.

Times: every ``*_time_s`` is on the driver's host clock, the
:class:`rigcore.clock.Clock` given to the driver (:data:`rigcore.clock.MONOTONIC`
on a real rig; the world clock in a simulated rig, so all timestamps are world time). Communication timeouts
(``timeout_s`` of a driver) are real, wall-clock seconds and bounded; motion
deadlines (``timeout_s`` of :meth:`Stage.wait_until_stopped` and the motion
commands) are host-clock seconds, because a motion takes host-clock time.

What the acquisition needs, and nothing more (ARCHITECTURE.md, "Drivers"):

* :meth:`Stage.identify` (model, serial number, firmware),
* :meth:`Stage.enable` / :meth:`Stage.disable` and :attr:`Stage.enable_may_move`,
* :meth:`Stage.home`, :meth:`Stage.move_to`, :meth:`Stage.move_by`,
  :meth:`Stage.move_velocity` (continuous rotation), :meth:`Stage.stop`
  (profiled or immediate), :meth:`Stage.wait_until_stopped`,
* :meth:`Stage.set_velocity`, :meth:`Stage.set_acceleration`,
  :meth:`Stage.motion_params`,
* :meth:`Stage.position` (a reading with the host time it was read),
  :meth:`Stage.status` and :attr:`Stage.latest_status` (moving, homed, limit,
  fault), and the stream of the controller's status updates with their host
  receive times: :meth:`Stage.subscribe` (callback) or
  :meth:`Stage.status_stream` (a queue),
* :meth:`Stage.check_trigger_step`: the frame step quantised to encoder counts,
  with a :class:`TriggerStepWarning` when it is not a whole number of counts.

Public methods check their input and the device state first, then call the
``_do_*`` hooks that a protocol driver implements (the python-microscope
pattern). A fault raises a typed :mod:`rigcore.errors` exception: ``ValueError``
for bad arguments, :class:`~rigcore.errors.DeviceStateError` for a command the
state does not allow, :class:`~rigcore.errors.DeviceTimeout` for silence,
:class:`~rigcore.errors.ProtocolError` for bad bytes, :class:`StageFaultError`
for a fault the controller reports (stall, motion error).
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
import warnings
import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

from drivers.checks import finite
from rigcore.clock import Clock, as_clock
from rigcore.errors import DeviceError, DeviceStateError, DeviceTimeout
from rigcore.streams import STAGE_COLUMNS

log = logging.getLogger(__name__)

#: real seconds between fresh status requests while waiting for a motion when
#: the controller's own stream has gone quiet
_STATUS_REFRESH_S = 0.1


class StageFaultError(DeviceError):
    """A fault that the controller reports: stall, motion (position) error, limit hit.

    ``fault`` is the controller's text for it (APT status bits, Zaber warning flags).
    """

    def __init__(self, message: str, fault: str | None = None) -> None:
        self.fault = fault
        super().__init__(message)


class MotionAborted(Exception):  # noqa: N818 (a request, not an error of the device)
    """A wait for the stage to come to rest was given up because the caller asked
    (``abort`` of :meth:`Stage.wait_until_stopped`, e.g. Ctrl-C): the stage may still be
    moving, and the caller stops it."""


class TriggerStepWarning(UserWarning):
    """The frame step is not a whole number of encoder counts on this stage."""


# =========================================================================== records


@dataclass(frozen=True)
class StageIdentity:
    """What the controller says it is.

    ``model`` is the controller's model as it reports it (APT ``HW_GET_INFO``)
    or the configured stage (Zaber reports a numeric device id, kept in
    ``details``); ``stage_model`` is the stage-table entry whose scaling is in use.
    """

    protocol: str
    vendor: str
    model: str
    serial_number: str
    firmware: str
    stage_model: str
    details: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StageStatus:
    """One status sample of the controller, stamped with its host receive time.

    ``velocity_deg_s`` is None when the controller's status does not carry one.
    ``limit`` is ``"forward"``, ``"reverse"``, ``"unknown"`` (a limit was hit,
    side not reported) or None. ``fault`` is None or the controller's fault text.
    ``source`` names the message it came from (``"update"``, ``"reply"``,
    ``"completed"``, ``"alert"``, ...); ``raw`` holds its raw status field.
    """

    host_time_s: float
    position_deg: float
    moving: bool
    homed: bool
    homing: bool
    enabled: bool
    velocity_deg_s: float | None = None
    limit: str | None = None
    fault: str | None = None
    source: str = ""
    raw: Any = None

    def stream_row(self) -> dict[str, Any]:
        """This sample as a row of the stage stream (:data:`rigcore.streams.STAGE_STREAM`)."""
        velocity = math.nan if self.velocity_deg_s is None else self.velocity_deg_s
        return dict(zip(STAGE_COLUMNS, (self.host_time_s, self.position_deg, velocity,
                                        bool(self.moving), bool(self.homed)), strict=True))


@dataclass(frozen=True)
class PositionReading:
    """A position read on request: the reply arrived at ``host_time_s``; it was asked at ``sent_time_s``."""

    position_deg: float
    host_time_s: float
    sent_time_s: float


@dataclass(frozen=True)
class MotionParams:
    """The controller's profile parameters, as it holds them (quantised to its units)."""

    velocity_deg_s: float
    acceleration_deg_s2: float


@dataclass(frozen=True)
class TriggerStep:
    """A frame step expressed in encoder counts.

    ``counts`` is the nearest whole number of counts, ``actual_step_deg`` the
    step it gives, ``exact`` whether ``step_deg`` is a whole number of counts.
    """

    step_deg: float
    counts_per_deg: float
    counts_exact: float
    counts: int
    actual_step_deg: float
    exact: bool


def quantize_step(step_deg: float, counts_per_deg: float, *, warn: bool = True,
                  what: str = "stage") -> TriggerStep:
    """Express ``step_deg`` in whole counts of a stage with ``counts_per_deg``; warn if inexact.

    A step is exact when it is within 1e-6 count of a whole number (float
    round-off of the table's counts per degree). 0.84 deg on a K10CR1
    (409600/3 counts/deg) is exactly 114688 counts; on a PRM1-Z8 (1919.64
    counts/deg) it is 1612.4992 counts: the frames would drift by half a count each.
    """
    if not (math.isfinite(step_deg) and step_deg > 0):
        raise ValueError(f"trigger step must be a positive finite angle, got {step_deg!r} deg")
    if not (math.isfinite(counts_per_deg) and counts_per_deg > 0):
        raise ValueError(f"counts_per_deg must be positive and finite, got {counts_per_deg!r}")
    exact_counts = step_deg * counts_per_deg
    counts = max(1, round(exact_counts))
    exact = abs(exact_counts - round(exact_counts)) < 1e-6 and round(exact_counts) >= 1
    step = TriggerStep(step_deg, counts_per_deg, exact_counts, counts, counts / counts_per_deg, exact)
    if warn and not exact:
        warnings.warn(
            f"trigger step {step_deg} deg is {exact_counts:.4f} encoder counts on the {what}, "
            f"not a whole number: the nearest, {counts} counts, is {step.actual_step_deg:.6f} deg "
            f"({(step.actual_step_deg - step_deg) * 3600:+.3f} arcsec per frame). Choose a step that "
            f"is a multiple of {1 / counts_per_deg:.8f} deg, or accept the drift.",
            TriggerStepWarning,
            stacklevel=3,
        )
    return step


_WAKE = object()  # queued by :meth:`StatusStream.wake`: a fault, not a sample


class StatusStream:
    """A bounded queue of :class:`StageStatus` fed by the driver's receive thread.

    Iterate it (ends when closed) or :meth:`get` with a real-time timeout. When
    full, the oldest sample is dropped and counted in :attr:`dropped`, so a slow
    consumer never stalls the driver. The driver wakes a waiting :meth:`get` when it
    finds a fault off the caller's thread (a lost connection): the caller then learns
    of it from :meth:`Stage.raise_pending` at once, not after its timeout.
    """

    def __init__(self, unsubscribe: Callable[[], None] | None = None, maxsize: int = 100_000) -> None:
        self._q: queue.Queue[Any] = queue.Queue(maxsize=max(1, maxsize))
        self._unsubscribe = unsubscribe
        self.dropped = 0
        self.closed = False

    def put(self, status: StageStatus) -> None:
        while True:
            try:
                self._q.put_nowait(status)
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout_s: float | None = None) -> StageStatus | None:
        """Next sample, or None after ``timeout_s`` real seconds, once closed and drained, or
        when the driver found a fault (ask :meth:`Stage.raise_pending` before calling a None
        a silence)."""
        if self.closed and self._q.empty():
            return None
        try:
            s = self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None
        return None if s is _WAKE else s

    def wake(self) -> None:
        """Return a waiting :meth:`get` now (with None): the driver has a fault to raise."""
        with contextlib.suppress(queue.Full):
            self._q.put_nowait(_WAKE)

    def drain(self) -> list[StageStatus]:
        """All samples queued now."""
        out = []
        while True:
            try:
                s = self._q.get_nowait()
            except queue.Empty:
                return out
            if s is not None and s is not _WAKE:
                out.append(s)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self._unsubscribe:
                self._unsubscribe()
            try:
                self._q.put_nowait(None)
            except queue.Full:
                pass

    def __iter__(self) -> Iterator[StageStatus]:
        while True:
            s = self._q.get()
            if s is None:
                return
            if s is not _WAKE:
                yield s

    def __enter__(self) -> StatusStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# =========================================================================== interface


class StageSpec(Protocol):
    """What a driver's stage table says of a stage (:class:`~drivers.stage.apt.AptStageSpec`,
    :class:`~drivers.stage.zaber.ZaberStageSpec`): its name, encoder counts (or microsteps)
    per degree, top speed (deg/s) and whether enabling it may move it."""

    @property
    def name(self) -> str: ...
    @property
    def counts_per_deg(self) -> float: ...
    @property
    def max_velocity_deg_s(self) -> float: ...
    @property
    def enable_may_move(self) -> bool: ...


class Stage(ABC):
    """A motorized rotary stage (see the module docstring for units and times).

    Subclasses implement the ``_do_*`` hooks and call :meth:`_publish` for every
    status sample they receive and :meth:`_post_error` for a fault found by
    their receive thread (raised by the next public call).
    """

    protocol: ClassVar[str] = ""

    def __init__(self, spec: StageSpec, *, clock: Clock | None = None,
                 allow_homing: bool = True) -> None:
        self.spec = spec
        self.clock: Clock = as_clock(clock)
        self.counts_per_deg = float(spec.counts_per_deg)
        self.max_velocity_deg_s = float(spec.max_velocity_deg_s)
        self.allow_homing = bool(allow_homing)
        self.stage_model = spec.name
        self._enable_may_move = bool(spec.enable_may_move)
        self._cond = threading.Condition()
        self._latest: StageStatus | None = None
        self._status_seq = 0
        self._subscribers: dict[int, Callable[[StageStatus], None]] = {}
        self._streams: weakref.WeakSet[StatusStream] = weakref.WeakSet()
        self._next_sub = 0
        self._pending_error: DeviceError | None = None
        self._velocity_deg_s: float | None = None
        self._acceleration_deg_s2: float | None = None
        self._closed = False

    # ------------------------------------------------------------------ hooks
    @abstractmethod
    def _do_identify(self) -> StageIdentity: ...

    @abstractmethod
    def _do_enable(self, enabled: bool) -> None: ...

    @abstractmethod
    def _do_home(self) -> None: ...

    @abstractmethod
    def _do_move_to(self, angle_deg: float) -> None: ...

    @abstractmethod
    def _do_move_by(self, delta_deg: float) -> None: ...

    @abstractmethod
    def _do_move_velocity(self, velocity_deg_s: float) -> None: ...

    @abstractmethod
    def _do_stop(self, immediate: bool) -> None: ...

    @abstractmethod
    def _do_set_motion(self, velocity_deg_s: float | None, acceleration_deg_s2: float | None) -> None: ...

    @abstractmethod
    def _do_motion_params(self) -> MotionParams: ...

    @abstractmethod
    def _do_read_position(self) -> PositionReading: ...

    @abstractmethod
    def _do_request_status(self) -> StageStatus:
        """Ask the controller for its status now; the reply must also be :meth:`_publish`-ed."""

    @abstractmethod
    def _do_clear_fault(self) -> None: ...

    @abstractmethod
    def _do_close(self) -> None: ...

    # ------------------------------------------------------------------ receive side
    def _publish(self, status: StageStatus) -> None:
        """Record a status sample and hand it to the subscribers (called by the receive thread)."""
        with self._cond:
            if self._latest is not None and status.host_time_s < self._latest.host_time_s:
                # a reply that lost the race to a newer sample: the stream stays in time order
                return
            self._latest = status
            self._status_seq += 1
            subs = list(self._subscribers.values())
            self._cond.notify_all()
        for cb in subs:
            try:
                cb(status)
            except Exception:  # a subscriber's bug must not kill the receive thread
                log.exception("stage status subscriber failed")

    def _post_error(self, exc: DeviceError) -> None:
        """A fault found off the caller's thread: raised by the next public call."""
        with self._cond:
            if self._pending_error is None:
                self._pending_error = exc
            self._cond.notify_all()
            streams = list(self._streams)
        for stream in streams:
            stream.wake()

    def _raise_pending(self) -> None:
        with self._cond:
            exc, self._pending_error = self._pending_error, None
        if exc is not None:
            raise exc

    def _check_open(self) -> None:
        self._check_not_closed()
        self._raise_pending()

    def _check_not_closed(self) -> None:
        if self._closed:
            raise DeviceStateError("the stage driver is closed; open a new one")

    def raise_pending(self) -> None:
        """Raise the fault the driver found off the caller's thread (a lost connection, a
        garbled message, a stall its watchdog saw), if any: a caller that only reads the
        status stream (:meth:`status_stream`) calls this to learn of it at once, rather
        than at its next command."""
        self._check_open()

    # ------------------------------------------------------------------ identity and state
    def identify(self) -> StageIdentity:
        """Model, serial number and firmware of the controller."""
        self._check_open()
        return self._do_identify()

    @property
    def enable_may_move(self) -> bool:
        """True when enabling the motor may move the stage (e.g. a brushless drive's phase search)."""
        return self._enable_may_move

    @property
    def resolution_deg(self) -> float:
        """One encoder count (or microstep), deg."""
        return 1.0 / self.counts_per_deg

    @property
    def latest_status(self) -> StageStatus | None:
        """The last status sample received (no request sent)."""
        with self._cond:
            return self._latest

    def status(self) -> StageStatus:
        """A fresh status, requested from the controller now."""
        self._check_open()
        return self._do_request_status()

    def position(self) -> PositionReading:
        """The position, read now, with the host times of the request and the reply."""
        self._check_open()
        return self._do_read_position()

    def is_moving(self) -> bool:
        return self.status().moving

    def is_homed(self) -> bool:
        return self.status().homed

    def limit(self) -> str | None:
        return self.status().limit

    # ------------------------------------------------------------------ status stream
    def subscribe(self, callback: Callable[[StageStatus], None]) -> Callable[[], None]:
        """Call ``callback(status)`` for every status sample (on the receive thread); returns an unsubscribe."""
        with self._cond:
            key = self._next_sub
            self._next_sub += 1
            self._subscribers[key] = callback

        def unsubscribe() -> None:
            with self._cond:
                self._subscribers.pop(key, None)

        return unsubscribe

    def status_stream(self, maxsize: int = 100_000) -> StatusStream:
        """A queue of every status sample from now on; close it when done."""
        stream = StatusStream(maxsize=maxsize)
        stream._unsubscribe = self.subscribe(stream.put)
        with self._cond:
            self._streams.add(stream)
        return stream

    # ------------------------------------------------------------------ commands
    def enable(self) -> None:
        """Energise the motor (see :attr:`enable_may_move`)."""
        self._check_open()
        self._do_enable(True)
        st = self._do_request_status()
        if not st.enabled:
            raise DeviceStateError("the controller did not enable the motor; check its power and "
                                   "interlock, then call enable() again")

    def disable(self) -> None:
        """De-energise the motor (the stage may then be turned by hand)."""
        self._check_open()
        self._do_enable(False)
        self._do_request_status()

    def _require_ready(self, what: str) -> StageStatus:
        st = self._latest_or_fresh()
        if st.fault:
            raise StageFaultError(
                f"cannot {what}: the controller reports a fault ({st.fault}); remove its cause, "
                "then call clear_fault()", st.fault)
        if not st.enabled:
            raise DeviceStateError(f"cannot {what}: the motor is not enabled; call enable() first")
        return st

    def _latest_or_fresh(self) -> StageStatus:
        st = self.latest_status
        return st if st is not None else self._do_request_status()

    def home(self, *, wait: bool = True, timeout_s: float | None = None,
             abort: Callable[[], bool] | None = None) -> None:
        """Find the home switch; the position reads 0 afterwards.

        ``timeout_s`` (host clock) defaults to a full turn at the homing speed plus margin;
        ``abort`` as in :meth:`wait_until_stopped`.
        """
        self._check_open()
        if not self.allow_homing:
            raise DeviceStateError("homing is disabled in the configuration (stage.allow_homing: "
                                   "false); home the stage by hand or allow homing")
        self._require_ready("home")
        self._do_home()
        barrier = self._do_request_status()
        if wait:
            self.wait_until_stopped(timeout_s or self._homing_timeout_s(), _barrier=barrier,
                                    _homing=True, abort=abort)

    def move_to(self, angle_deg: float, *, wait: bool = True, timeout_s: float | None = None,
                abort: Callable[[], bool] | None = None) -> None:
        """Move to the absolute angle ``angle_deg`` (continuous, not wrapped); ``abort`` as
        in :meth:`wait_until_stopped`."""
        angle_deg = self._finite(angle_deg, "angle_deg")
        self._check_open()
        st = self._require_ready("move")
        self._do_move_to(angle_deg)
        barrier = self._do_request_status()
        if wait:
            self.wait_until_stopped(timeout_s or self._move_timeout_s(angle_deg - st.position_deg),
                                    _barrier=barrier, _target_deg=angle_deg, abort=abort)

    def move_by(self, delta_deg: float, *, wait: bool = True, timeout_s: float | None = None) -> None:
        """Move by ``delta_deg`` from the present position."""
        delta_deg = self._finite(delta_deg, "delta_deg")
        self._check_open()
        st = self._require_ready("move")
        start = self._do_request_status().position_deg if st.moving else st.position_deg
        self._do_move_by(delta_deg)
        barrier = self._do_request_status()
        if wait:
            self.wait_until_stopped(timeout_s or self._move_timeout_s(delta_deg), _barrier=barrier,
                                    _target_deg=start + delta_deg)

    def move_velocity(self, velocity_deg_s: float) -> None:
        """Turn continuously at the signed ``velocity_deg_s`` until :meth:`stop` (0 stops, profiled)."""
        velocity_deg_s = self._finite(velocity_deg_s, "velocity_deg_s")
        if abs(velocity_deg_s) > self.max_velocity_deg_s:
            raise ValueError(f"|velocity| {abs(velocity_deg_s)} deg/s exceeds the stage's maximum "
                             f"{self.max_velocity_deg_s} deg/s")
        self._check_open()
        self._require_ready("move")
        if velocity_deg_s == 0:
            self.stop()
            return
        self._do_move_velocity(velocity_deg_s)
        self._do_request_status()

    def stop(self, immediate: bool = False, *, wait: bool = True, timeout_s: float | None = None) -> None:
        """Stop: a profiled deceleration, or ``immediate`` (abrupt).

        The stop is sent even when the driver holds a fault found off the caller's thread
        (a garbled message, a stall): that fault is raised after it, so that a caller
        stopping the stage because something went wrong does stop it."""
        self._check_not_closed()
        try:
            self._do_stop(bool(immediate))
        except DeviceError as e:
            # a stop that fails because of the fault already found (a lost port that cannot
            # be reopened) says that fault, not only what the reopening met
            with self._cond:
                pending, self._pending_error = self._pending_error, None
            if pending is not None:
                raise DeviceError(f"{pending}; the stop then failed: {e}") from e
            raise
        self._raise_pending()
        barrier = self._do_request_status()
        if wait:
            self.wait_until_stopped(timeout_s or self._stop_timeout_s(), _barrier=barrier)

    def clear_fault(self) -> None:
        """Acknowledge a latched controller fault once its cause is gone."""
        self._check_open()
        self._do_clear_fault()
        self._do_request_status()

    def set_velocity(self, velocity_deg_s: float) -> None:
        """Profile (maximum) velocity for moves, deg/s."""
        v = self._finite(velocity_deg_s, "velocity_deg_s")
        if not 0 < v <= self.max_velocity_deg_s:
            raise ValueError(f"velocity must be in (0, {self.max_velocity_deg_s}] deg/s, got {v}")
        self._check_open()
        self._do_set_motion(v, None)
        self._velocity_deg_s = v

    def set_acceleration(self, acceleration_deg_s2: float) -> None:
        """Profile acceleration (and deceleration) for moves, deg/s^2."""
        a = self._finite(acceleration_deg_s2, "acceleration_deg_s2")
        if not a > 0:
            raise ValueError(f"acceleration must be > 0 deg/s^2, got {a}")
        self._check_open()
        self._do_set_motion(None, a)
        self._acceleration_deg_s2 = a

    def motion_params(self) -> MotionParams:
        """Velocity and acceleration as the controller holds them now."""
        self._check_open()
        p = self._do_motion_params()
        self._velocity_deg_s, self._acceleration_deg_s2 = p.velocity_deg_s, p.acceleration_deg_s2
        return p

    def check_trigger_step(self, step_deg: float) -> TriggerStep:
        """``step_deg`` in whole encoder counts of this stage; warns when it is not exact."""
        return quantize_step(step_deg, self.counts_per_deg, what=self.stage_model or self.protocol)

    # ------------------------------------------------------------------ waiting
    def wait_until_stopped(self, timeout_s: float | None = None, *, _barrier: StageStatus | None = None,
                           _target_deg: float | None = None, _homing: bool = False,
                           abort: Callable[[], bool] | None = None) -> StageStatus:
        """Block until the stage is at rest; returns the status that showed it.

        ``timeout_s`` is in host-clock seconds (default: a stop from full speed).
        ``abort`` is polled while waiting (every status sample, at least every 20 ms):
        when it returns True the wait ends with :class:`MotionAborted` and the stage is
        left as it is (the caller stops it), so that Ctrl-C does not wait out a homing.
        Raises :class:`StageFaultError` when the controller reports a fault or the
        stage came to rest away from the target, :class:`~rigcore.errors.DeviceTimeout`
        when the motion outlasts ``timeout_s`` or the controller falls silent.
        """
        self._check_open()
        timeout_s = self._stop_timeout_s() if timeout_s is None else float(timeout_s)
        barrier = _barrier or self._do_request_status()
        deadline = self.clock.now() + timeout_s
        last_seq = -1
        last_fresh = time.monotonic()
        asked_at_deadline = False
        while True:
            self._raise_pending()
            if abort is not None and abort():
                raise MotionAborted("the wait for the stage to come to rest was given up on "
                                    "request; the stage may still be moving")
            with self._cond:
                st, seq = self._latest, self._status_seq
            if seq != last_seq:
                last_seq, last_fresh = seq, time.monotonic()
            if st is not None and st.host_time_s >= barrier.host_time_s:
                if st.fault:
                    raise StageFaultError(f"the controller reports a fault while moving: {st.fault}; "
                                          "remove its cause, then call clear_fault()", st.fault)
                if not st.moving and not st.homing:
                    self._check_arrival(st, _target_deg, _homing)
                    return st
            if self.clock.now() > deadline and not asked_at_deadline:
                # the status in hand may be old (this process was not scheduled for a
                # while): the controller's answer now decides, not a sample from before
                asked_at_deadline = True
                self._do_request_status()
                continue
            if self.clock.now() > deadline:
                where = f" at {st.position_deg:.4f} deg" if st else ""
                raise DeviceTimeout(f"the stage was still moving{where} after {timeout_s:.3g} s "
                                    "(host clock); check for an obstruction or raise the timeout")
            if time.monotonic() - last_fresh > _STATUS_REFRESH_S:
                self._do_request_status()  # raises DeviceTimeout if the controller is silent
                last_fresh = time.monotonic()
            with self._cond:
                if self._status_seq == last_seq and self._pending_error is None:
                    self._cond.wait(0.02)

    def _check_arrival(self, st: StageStatus, target_deg: float | None, homing: bool) -> None:
        if homing and not st.homed:
            raise StageFaultError("homing ended but the controller does not report the stage homed; "
                                  "check the home switch and home again", "not homed")
        if target_deg is not None:
            tol = 2.0 / self.counts_per_deg
            if abs(st.position_deg - target_deg) > tol:
                raise StageFaultError(
                    f"the stage came to rest at {st.position_deg:.5f} deg, not at the target "
                    f"{target_deg:.5f} deg: it stalled or was stopped; clear the obstruction and move "
                    "again", "stopped short")

    # ------------------------------------------------------------------ deadlines (host clock)
    def _profile(self) -> tuple[float, float]:
        v = self._velocity_deg_s or self.max_velocity_deg_s
        a = self._acceleration_deg_s2 or v
        return max(v, 1e-6), max(a, 1e-6)

    def _move_timeout_s(self, distance_deg: float) -> float:
        v, a = self._profile()
        return 2.0 * (abs(distance_deg) / v + 2.0 * v / a) + 2.0

    def _stop_timeout_s(self) -> float:
        _, a = self._profile()
        return 2.0 * self.max_velocity_deg_s / a + 2.0

    def _homing_timeout_s(self) -> float:
        return self._move_timeout_s(360.0) + 10.0

    _finite = staticmethod(finite)

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Stop the receive thread and release the port (does not stop the motor)."""
        if not self._closed:
            self._closed = True
            self._do_close()
            with self._cond:
                self._cond.notify_all()

    def __enter__(self) -> Stage:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
