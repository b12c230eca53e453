"""The serial link shared by the stage drivers: one receive thread, requests matched to replies.

A protocol driver gives the link a way to open its port, a decoder (bytes in,
messages out; :class:`~rigcore.errors.ProtocolError` raised on bad bytes after
which it cannot find the next message, or returned in its place among the
messages for one it dropped alone) and a handler for every message. The link stamps each chunk of bytes with the host
clock as it arrives, offers each decoded message first to the request waiting
for it, then to the handler. Every wait is bounded in real time; a port that
fails (unplugged, pty closed) fails the waiting request at once with a
:class:`~rigcore.errors.DeviceError`, and the next request reopens the port.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from rigcore.clock import Clock
from rigcore.errors import DeviceError, DeviceNotFound, DeviceTimeout, ProtocolError

log = logging.getLogger(__name__)


class Decoder(Protocol):
    def feed(self, data: bytes) -> list[Any]:
        """Messages decoded so far; a :class:`ProtocolError` item stands for one dropped alone."""

    def reset(self) -> None: ...

    @property
    def pending(self) -> int: ...


class BufferedDecoder:
    """Base of the stream decoders: a byte buffer that :meth:`feed` fills and parses."""

    def __init__(self) -> None:
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes of an incomplete message waiting for the rest."""
        return len(self._buf)

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[Any]:
        raise NotImplementedError


class _Waiter:
    def __init__(self, match: Callable[[Any], bool]) -> None:
        self.match = match
        self.event = threading.Event()
        self.result: tuple[Any, float] | None = None
        self.error: DeviceError | None = None
        self.extra: list[Any] = []


class SerialLink:
    """Owns an open serial-like port and its receive thread.

    Parameters
    ----------
    open_port : opens and returns the port (``read``, ``write``, ``in_waiting``,
        ``timeout``, ``reset_input_buffer``, ``close``), already configured.
    new_decoder : a fresh stream decoder.
    on_message : ``on_message(msg, host_time_s, consumed)`` for every decoded
        message (``consumed``: a waiting request took it).
    on_error : a fault found with no request waiting (bad bytes, lost port).
    clock : host clock for receive timestamps.
    on_tick : called about every ``tick_s`` real seconds from the receive thread
        (keepalives).
    truncated_after_s : real seconds a partial frame may wait for its remaining
        bytes before it counts as truncated.
    """

    def __init__(self, open_port: Callable[[], Any], new_decoder: Callable[[], Decoder],
                 on_message: Callable[[Any, float, bool], None], on_error: Callable[[DeviceError], None],
                 *, clock: Clock, name: str, on_tick: Callable[[], None] | None = None,
                 tick_s: float = 0.1, truncated_after_s: float = 0.5) -> None:
        self._open_port = open_port
        self._new_decoder = new_decoder
        self._on_message = on_message
        self._on_error = on_error
        self._clock = clock
        self.name = name
        self._on_tick = on_tick
        self._tick_s = tick_s
        self._truncated_after_s = truncated_after_s
        self._port: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._write_lock = threading.Lock()
        self._wlock = threading.Lock()
        self._waiters: list[_Waiter] = []
        self.connected = False
        self.bytes_in = 0
        self.bytes_out = 0

    # ------------------------------------------------------------------ lifetime
    def open(self) -> None:
        """Open the port and start receiving."""
        self.close_port()
        try:
            port = self._open_port()
        except DeviceError:
            raise
        except FileNotFoundError as e:
            raise DeviceNotFound(f"{self.name}: no such port ({e}); check the cable and the port "
                                 "name (labrig devices lists what is connected)") from None
        except Exception as e:  # SerialException, OSError
            raise DeviceNotFound(f"{self.name}: cannot open the port: {e}; check that no other "
                                 "program holds it and that you may access it") from None
        self._port = port
        self._stop = threading.Event()
        self.connected = True
        self._thread = threading.Thread(target=self._run, args=(port, self._stop),
                                        name=f"{self.name}-rx", daemon=True)
        self._thread.start()

    def close_port(self) -> None:
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)
        port, self._port = self._port, None
        self.connected = False
        if port is not None:
            try:
                port.close()
            except Exception:
                pass

    def close(self) -> None:
        self.close_port()
        self._fail_waiters(DeviceError(f"{self.name}: the driver was closed"))

    # ------------------------------------------------------------------ receive thread
    def _run(self, port: Any, stop: threading.Event) -> None:
        decoder = self._new_decoder()
        partial_since: float | None = None
        next_tick = time.monotonic() + self._tick_s
        while not stop.is_set():
            try:
                n = port.in_waiting
                data = port.read(n if n > 0 else 1)
            except Exception as e:  # the port went away
                if stop.is_set():
                    return
                self.connected = False
                err = DeviceError(f"{self.name}: the connection was lost ({e}); reconnect the "
                                  "controller: the next command reopens the port")
                self._deliver_error(err)
                return
            now_host = self._clock.now()
            now = time.monotonic()
            if data:
                self.bytes_in += len(data)  # (logged per message by the decoder)
                try:
                    msgs = decoder.feed(data)
                except ProtocolError as e:
                    log.debug("%s < garbage (%d bytes pending dropped): %s", self.name,
                              decoder.pending, e)
                    decoder.reset()
                    self._purge(port)
                    self._deliver_error(ProtocolError(f"{self.name}: {e}"))
                    msgs = []
                for msg in msgs:
                    if isinstance(msg, ProtocolError):
                        # one bad message, dropped by the decoder; the bytes after it are kept
                        self._deliver_error(ProtocolError(f"{self.name}: {msg}"))
                    else:
                        self._dispatch(msg, now_host)
                partial_since = (partial_since or now) if decoder.pending else None
            elif partial_since is not None and now - partial_since > self._truncated_after_s:
                n = decoder.pending
                decoder.reset()
                partial_since = None
                self._deliver_error(ProtocolError(
                    f"{self.name}: truncated message: {n} byte(s) then silence; the line is noisy "
                    "or the controller reset"))
            if self._on_tick is not None and now >= next_tick:
                next_tick = now + self._tick_s
                try:
                    self._on_tick()
                except DeviceError as e:
                    log.debug("%s tick failed: %s", self.name, e)

    @staticmethod
    def _purge(port: Any) -> None:
        try:
            port.reset_input_buffer()
        except Exception:
            pass

    def _dispatch(self, msg: Any, t: float) -> None:
        waiter = None
        with self._wlock:
            for w in self._waiters:
                if w.result is None and w.error is None and w.match(msg):
                    waiter = w
                    break
        # the handler runs before the waiter wakes, so whatever it records (the
        # latest status) is in place when the request returns
        try:
            self._on_message(msg, t, waiter is not None)
        except DeviceError as e:
            if waiter is not None:
                waiter.error = e
                waiter.event.set()
                return
            self._deliver_error(e)
        if waiter is not None:
            waiter.result = (msg, t)
            waiter.event.set()

    def _deliver_error(self, err: DeviceError) -> None:
        """Fail the waiting request with ``err``, or report it when none waits."""
        with self._wlock:
            waiting = [w for w in self._waiters if w.result is None and w.error is None]
            for w in waiting:
                w.error = err
                w.event.set()
        if not waiting:
            self._on_error(err)

    def _fail_waiters(self, err: DeviceError) -> None:
        with self._wlock:
            for w in self._waiters:
                if w.result is None and w.error is None:
                    w.error = err
                    w.event.set()

    # ------------------------------------------------------------------ sending
    def ensure_open(self) -> bool:
        """Reopen a lost port; True when it was reopened (the driver must re-initialise)."""
        if self.connected and self._port is not None:
            return False
        self.open()
        return True

    def send(self, data: bytes) -> float:
        """Write ``data``; returns the host time just before writing."""
        port = self._port
        if port is not None and not self.connected:
            # the receive thread has just met the lost port: the same fault, the same words
            raise DeviceError(f"{self.name}: the connection was lost; reconnect the controller: "
                              "the next command reopens the port")
        if port is None:
            raise DeviceError(f"{self.name}: not connected; the controller is unplugged or off")
        t = self._clock.now()
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s > %s", self.name, data.hex(" "))
        with self._write_lock:
            try:
                port.write(data)
                self.bytes_out += len(data)
            except Exception as e:
                self.connected = False
                # the same fault as the receive thread's lost port (whichever thread meets
                # it first), in the same words
                raise DeviceError(f"{self.name}: the connection was lost (write failed: {e}); "
                                  "reconnect the controller: the next command reopens the "
                                  "port") from None
        return t

    def request(self, data: bytes | None, match: Callable[[Any], bool], timeout_s: float,
                what: str) -> tuple[Any, float, float]:
        """Send ``data`` and wait for the first message that ``match`` accepts.

        Returns ``(message, host receive time, host send time)``. Raises
        :class:`~rigcore.errors.DeviceTimeout` after ``timeout_s`` real seconds,
        or the error the receive thread met meanwhile.
        """
        w = _Waiter(match)
        with self._wlock:
            self._waiters.append(w)
        try:
            t_sent = self.send(data) if data is not None else self._clock.now()
            if not w.event.wait(timeout_s):
                raise DeviceTimeout(f"{self.name}: no reply to {what} within {timeout_s:g} s; check "
                                    "that the controller is powered and connected")
            if w.error is not None:
                raise w.error
            assert w.result is not None
            msg, t = w.result
            return msg, t, t_sent
        finally:
            with self._wlock:
                self._waiters.remove(w)
