"""NatNet client: connect, negotiate the version, receive and record rigid-body poses.

One background thread receives every datagram (the command socket, and in
multicast mode the data socket too), parses it with :mod:`drivers.mocap.natnet`,
accounts for lost, late, duplicated and malformed frames, feeds the clock model
with echo round trips and stores the selected bodies' poses; a second thread
hands each frame's rows to the sink (``on_sample``), so a slow writer never
stalls the socket. Nothing the caller does blocks on the network except
:meth:`NatNetClient.start`, which is bounded by ``timeout_s``.

Transport (as the NatNet SDK does it): requests go to the server's command port
(1510) from an ephemeral local port. In **unicast** the server streams frames
to that same local port, for as long as the client sends ``NAT_KEEPALIVE``; in
**multicast** frames go to the group (239.255.42.99) on the data port (1511).
A stream that falls silent for ``timeout_s`` (a restarted server forgets its
unicast clients) makes the client reconnect, repeatedly, until frames return.

Each frame yields one row per selected body (:data:`rigcore.streams.MOCAP_STREAM`,
whose names are ``MOCAP_COLUMNS``): the estimated
host time of its camera mid-exposure, the server time, the frame number, the
pose (metres, quaternion x, y, z, w), the mean marker error and the
tracking-valid flag. Gaps show as jumps in ``frame_number`` and are listed in
:meth:`NatNetClient.stats`.
"""

from __future__ import annotations

import logging
import math
import queue
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.mocap import natnet
from drivers.mocap.base import Gap, Mocap, MocapIdentity, MocapStats
from drivers.mocap.clock import ClockEstimate, ClockModel
from drivers.mocap.history import PoseHistory
from rigcore.clock import Clock
from rigcore.config import check_limits, limits
from rigcore.errors import DeviceNotFound, DeviceTimeout, ProtocolError
from rigcore.streams import MOCAP_COLUMNS

log = logging.getLogger(__name__)

DEFAULT_MULTICAST_GROUP = "239.255.42.99"
DEFAULT_COMMAND_PORT = 1510
DEFAULT_DATA_PORT = 1511
_RCVBUF = 4 << 20
_SEEN_WINDOW = 8192


__all__ = ["NatNetClient", "NatNetOptions", "MOCAP_COLUMNS", "Gap", "MocapStats"]


@dataclass(frozen=True)
class NatNetOptions:
    """How a :class:`NatNetClient` connects and records (plain values; checked when built).

    Times are seconds: host-clock seconds where they bound poses (``max_gap_s``,
    ``max_extrapolation_s``, ``history_s``), real seconds where they pace the network
    (``timeout_s``, ``reconnect_after_s``, ``clock_sync_interval_s``,
    ``keepalive_interval_s``).
    """

    server_address: str = "127.0.0.1"
    """The NatNet server (Motive) address."""
    local_address: str = "127.0.0.1"
    """This machine's address on the mocap network (the multicast interface, and
    where the command socket binds)."""
    multicast: bool = False
    """Frames to the multicast group on ``data_port`` (else unicast to the command socket)."""
    multicast_group: str = DEFAULT_MULTICAST_GROUP
    command_port: int = DEFAULT_COMMAND_PORT
    """The server's command port (UDP)."""
    data_port: int = DEFAULT_DATA_PORT
    """The multicast data port (UDP)."""
    version: str | tuple[int, int] | None = "4.1"
    """The NatNet version to stream (``"4.1"``...), or None for the server's own. A
    server that cannot switch keeps its version if labrig can parse it
    (:attr:`NatNetClient.version_note`)."""
    bodies: tuple[str | int, ...] = ()
    """Rigid bodies to record, by name (from the model definitions) or id; empty for
    every described body."""
    max_gap_s: float = field(default=0.05, metadata=limits(gt=0, unit="s"))
    """Host seconds: :meth:`NatNetClient.pose_at` does not interpolate across a longer gap."""
    max_extrapolation_s: float | None = None
    """Host seconds a query past the newest (or before the oldest) tracked sample holds
    it; None: ``max_gap_s`` (a query at "now" is a few ms past the newest sample); 0
    for interpolation only."""
    timeout_s: float = field(default=2.0, metadata=limits(gt=0, unit="s"))
    """Real seconds: bound of each request in :meth:`NatNetClient.start` (and of the wait
    for the first frame)."""
    history_s: float = 600.0
    """Server-clock seconds of poses kept for :meth:`NatNetClient.pose_at`."""
    clock_sync_interval_s: float = 0.5
    """Real seconds between clock-sync echoes."""
    clock_sync_burst: int = 16
    """Echoes sent at start."""
    keepalive_interval_s: float = 1.0
    """Real seconds between unicast keep-alives."""
    reconnect_after_s: float | None = None
    """Real seconds of stream silence after which the client reconnects, and again after
    each such period; None: ``timeout_s``."""
    app_name: str = "labrig"
    """The application name sent in ``NAT_CONNECT``."""
    sink_queue_frames: int = 100_000
    """Frames of rows the sink thread may lag behind before rows are dropped (counted)."""

    def __post_init__(self) -> None:
        check_limits(self)
        object.__setattr__(self, "bodies", tuple(self.bodies))

    @classmethod
    def from_config(cls, cfg, **overrides) -> NatNetOptions:
        """The options of a :class:`rigcore.config.MocapConfig` (``overrides`` win)."""
        base = cls(
            server_address=cfg.server_address, local_address=cfg.local_address,
            multicast=cfg.multicast, multicast_group=cfg.multicast_group,
            command_port=cfg.command_port, data_port=cfg.data_port, version=cfg.version,
            bodies=(cfg.target_body, cfg.support_body), max_gap_s=cfg.max_gap_s,
            timeout_s=cfg.timeout_s,
        )
        return replace(base, **overrides) if overrides else base


_OPTION_NAMES = frozenset(f.name for f in fields(NatNetOptions))


class NatNetClient(Mocap):
    """A NatNet client (protocol 3.0 to 4.1) that records selected rigid bodies.

    Parameters
    ----------
    options : how to connect and what to record (:class:`NatNetOptions`).
    clock : the host clock that stamps arrivals and echoes (:class:`rigcore.clock.Clock`;
        default :data:`rigcore.clock.MONOTONIC`; in a simulated rig, the world clock).
    on_sample : sink called with one row dict per selected body per frame
        (:data:`rigcore.streams.MOCAP_STREAM`), from the client's sink thread.
    clock_model : the server-to-host clock model (default a new
        :class:`~drivers.mocap.clock.ClockModel`).
    """

    def __init__(
        self,
        options: NatNetOptions | None = None,
        *,
        clock: Clock | None = None,
        on_sample: Callable[[dict], object] | None = None,
        clock_model: ClockModel | None = None,
    ) -> None:
        super().__init__(clock)
        o = options if options is not None else NatNetOptions()
        if not isinstance(o, NatNetOptions):
            raise TypeError(f"options must be a NatNetOptions, got {o!r}; build one with "
                            "NatNetOptions(server_address=..., ...) or NatNetClient.from_config")
        self.options = o
        self.server_address = o.server_address
        self.local_address = o.local_address
        self.multicast = bool(o.multicast)
        self.multicast_group = o.multicast_group
        self.command_port = int(o.command_port)
        self.data_port = int(o.data_port)
        self.requested_version = None if o.version is None else natnet.parse_version(o.version)
        self.body_selectors = tuple(o.bodies)
        self.on_sample = on_sample
        self.max_gap_s = float(o.max_gap_s)
        self.max_extrapolation_s = float(o.max_gap_s if o.max_extrapolation_s is None
                                         else o.max_extrapolation_s)
        self.timeout_s = float(o.timeout_s)
        self.history_s = float(o.history_s)
        self.clock_sync_interval_s = float(o.clock_sync_interval_s)
        self.clock_sync_burst = int(o.clock_sync_burst)
        self.keepalive_interval_s = float(o.keepalive_interval_s)
        self.reconnect_after_s = float(o.reconnect_after_s or o.timeout_s)
        self.clock_model = clock_model or ClockModel()
        self.app_name = o.app_name
        sink_queue_frames = o.sink_queue_frames

        self.server_info: natnet.ServerInfo | None = None
        self.model_definitions: natnet.ModelDefinitions | None = None
        self.version: natnet.Version = self.requested_version or (4, 1)
        self.version_note = ""
        # frames still in flight in the version before a switch parse with it
        self._prev_version: natnet.Version | None = None
        self._selected: list[tuple[str, int]] = []
        self._histories: dict[str, PoseHistory] = {}
        self._freq: float | None = None

        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._rx: threading.Thread | None = None
        self._sink_thread: threading.Thread | None = None
        self._sink_q: queue.Queue | None = (
            queue.Queue(maxsize=sink_queue_frames) if on_sample is not None else None
        )
        self._stop = threading.Event()
        self._streaming = False  # the start-up exchange is done: echoes, keep-alives, reconnects
        self._recording = False
        self._replies: dict[type, natnet.Message] = {}
        self._reply_cv = threading.Condition()
        self._request_lock = threading.Lock()
        self._frame_cv = threading.Condition()
        self._echo_token = 0
        self._echo_supported = True
        self._echo_pending: dict[int, float] = {}

        # sequence accounting (receiver thread only)
        self._last_n: int | None = None  # highest frame number accepted
        self._last_done: int | None = None
        self._last_mid = -1
        self._period: float | None = None  # server ticks per frame number
        self._seen: dict[int, int] = {}
        self._missing_set: dict[int, None] = {}
        self._frames = 0
        self._missing = 0
        self._late = 0
        self._dups = 0
        self._malformed = 0
        self._restarts = 0
        self._reconnects = 0
        self._gap_count = 0
        self._gaps: list[Gap] = []
        self._samples: dict[str, int] = {}
        self._untracked: dict[str, int] = {}
        self._sink_errors = 0
        self._sink_dropped = 0
        self.sink_error: BaseException | None = None
        self._last_protocol_error = ""
        self._last_frame_real = 0.0
        self._last_reconnect_real = 0.0
        self._modeldef_wanted = False
        self._recent_markers: deque[tuple[natnet.LabeledMarker, ...]] = deque(maxlen=256)

    # ================================================================ construction
    @classmethod
    def from_config(cls, cfg, *, clock: Clock | None = None,
                    on_sample: Callable[[dict], object] | None = None,
                    clock_model: ClockModel | None = None, **overrides) -> NatNetClient:
        """A client from a :class:`rigcore.config.MocapConfig`; ``overrides`` are
        :class:`NatNetOptions` fields and win over the configuration."""
        unknown = sorted(set(overrides) - _OPTION_NAMES)
        if unknown:
            raise TypeError(f"unknown NatNet options {unknown}: the options are "
                            f"{sorted(_OPTION_NAMES)}")
        return cls(NatNetOptions.from_config(cfg, **overrides), clock=clock,
                   on_sample=on_sample, clock_model=clock_model)

    # ================================================================ lifecycle
    def _do_start(self) -> None:
        """Connect, negotiate the version, resolve the bodies, synchronise the clock, and
        wait for the first frame. Bounded by a few ``timeout_s``.

        Raises
        ------
        DeviceNotFound : a socket cannot be opened, or a selected body is not streamed.
        DeviceTimeout : the server does not answer, or sends no frames.
        ProtocolError : the server streams a version labrig cannot parse and will not switch.
        """
        self._open_sockets()
        self._rx = threading.Thread(target=self._rx_loop, name="natnet-rx", daemon=True)
        self._rx.start()
        if self._sink_q is not None:
            self._sink_thread = threading.Thread(target=self._sink_loop, name="natnet-sink",
                                                 daemon=True)
            self._sink_thread.start()
        try:
            self._negotiate()
            self._resolve_bodies(self._request_model_defs())
            self._recording = True  # frames that arrived before the bodies were known are not ours
            self._initial_sync()
            self._streaming = True
            self._last_frame_real = time.monotonic()
            self._wait_first_frame()
        except BaseException:
            self.close()
            raise

    def _do_close(self) -> None:
        """Stop receiving, hand the remaining rows to the sink, close the sockets."""
        if self._cmd is not None and self._streaming and not self.multicast:
            try:
                self._send(natnet.Disconnect())
            except OSError:
                pass
        self._stop.set()
        if self._rx is not None:
            self._rx.join(timeout=2.0)
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        if self._sink_thread is not None:
            self._sink_q.put(None)
            self._sink_thread.join(timeout=30.0)

    # ================================================================ queries
    def _do_identify(self) -> MocapIdentity:
        info = self.server_info
        return MocapIdentity(
            protocol="natnet", server=self.server_address,
            version=".".join(str(v) for v in self.version),
            server_app=info.app_name if info else "", bodies=dict(self.bodies),
        )

    def _do_stats(self) -> MocapStats:
        return MocapStats(
            frames=self._frames, missing=self._missing, late=self._late,
            duplicates=self._dups, malformed=self._malformed, restarts=self._restarts,
            reconnects=self._reconnects, gap_count=self._gap_count, gaps=tuple(self._gaps),
            samples=dict(self._samples), untracked=dict(self._untracked),
            sink_errors=self._sink_errors, sink_dropped=self._sink_dropped,
            echo_samples=self.clock_model.echo_samples, last_frame_number=self._last_done,
            last_protocol_error=self._last_protocol_error,
        )

    @property
    def clock_estimate(self) -> ClockEstimate | None:
        return self.clock_model.estimate

    def _history(self, body: str | int) -> tuple[str, PoseHistory]:
        if isinstance(body, str) and body in self._histories:
            return body, self._histories[body]
        for name, bid in self._selected:
            if bid == body or str(bid) == str(body):
                return name, self._histories[name]
        raise KeyError(
            f"body {body!r} is not recorded; recorded bodies: {sorted(self._histories)}"
        )

    def _do_poses_at(self, body, h):
        """Interpolated poses (invalid across a gap longer than ``max_gap_s``, where tracking
        was lost, or further than ``max_extrapolation_s`` outside the tracked samples;
        within it, the nearest sample is held: ``extrapolated_s``)."""
        _, hist = self._history(body)
        est = self.clock_model.estimate
        if est is None:
            return (np.tile(np.eye(4), (len(h), 1, 1)), np.zeros(len(h), dtype=bool),
                    ["no clock estimate yet"] * len(h), np.zeros(len(h)))
        return hist.query(est.to_server(h), self.max_gap_s, self.max_extrapolation_s)

    def samples(self, body: str | int) -> dict[str, np.ndarray]:
        """The stored samples of ``body``: host_time_s (present estimate), positions, quats, tracked."""
        _, hist = self._history(body)
        t, p, q, ok = hist.snapshot()
        est = self.clock_model.estimate
        host = est.to_host(t) if est is not None else np.full(len(t), np.nan)
        return {"host_time_s": np.asarray(host), "server_time_s": t, "position_m": p,
                "quat_xyzw": q, "tracked": ok}

    def _do_samples_between(self, body, start_s, end_s):
        """The tracked samples whose host time (present clock estimate) is in the window."""
        _, hist = self._history(body)
        est = self.clock_model.estimate
        if est is None:
            return np.zeros(0), np.zeros((0, 4, 4))
        t, p, q, ok = hist.snapshot()
        host = np.asarray(est.to_host(t), dtype=float) if len(t) else np.zeros(0)
        sel = ok & (host >= start_s) & (host <= end_s)
        T = np.tile(np.eye(4), (int(sel.sum()), 1, 1))
        if sel.any():
            T[:, :3, :3] = Rotation.from_quat(q[sel]).as_matrix()
            T[:, :3, 3] = p[sel]
        return host[sel], T

    def _do_labeled_markers(self, model_id: int | None, frames: int, with_ids: bool):
        """Markers not occluded, averaged per id; ``model_id`` is ``id >> 16``."""
        recent = list(self._recent_markers)[-frames:]
        rb_ids = set((self.model_definitions.rigid_body_ids() if self.model_definitions
                      else {}).values())
        acc: dict[int, list] = {}
        for lms in recent:
            for m in lms:
                mid = m.model_id
                if (mid != model_id) if model_id is not None else (mid in rb_ids):
                    continue
                if m.occluded:
                    continue
                acc.setdefault(m.id, []).append((m.x, m.y, m.z))
        ids = np.array(sorted(acc), dtype=np.int64)
        pos = (np.array([np.mean(acc[i], axis=0) for i in ids]) if len(ids)
               else np.zeros((0, 3)))
        return (ids, pos) if with_ids else pos

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until the sink has been handed every row received so far (True), or timeout."""
        if self._sink_q is None:
            return True
        deadline = time.monotonic() + timeout_s
        while self._sink_q.unfinished_tasks:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.001)
        return True

    def wait_for_frames(self, n: int, timeout_s: float) -> bool:
        """Block until ``n`` frames have been accepted since start (True) or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        with self._frame_cv:
            while self._frames < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._frame_cv.wait(left)
        return True

    # ================================================================ sockets
    def _open_sockets(self) -> None:
        try:
            cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            cmd.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
            cmd.bind((self.local_address, 0))
            cmd.setblocking(False)
        except OSError as e:
            raise DeviceNotFound(
                f"cannot open the NatNet command socket on {self.local_address}: {e}; "
                "set mocap.local_address to an address of this machine"
            ) from None
        self._cmd = cmd
        if not self.multicast:
            return
        try:
            data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
            try:
                # binding to the group keeps other groups' traffic on this port out (Linux)
                data.bind((self.multicast_group, self.data_port))
            except OSError:
                data.bind(("", self.data_port))
            mreq = socket.inet_aton(self.multicast_group) + socket.inet_aton(self.local_address)
            data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            data.setblocking(False)
        except OSError as e:
            cmd.close()
            self._cmd = None
            raise DeviceNotFound(
                f"cannot join multicast group {self.multicast_group} port {self.data_port} on "
                f"{self.local_address}: {e}; check mocap.multicast_group, data_port and "
                "local_address (or use unicast)"
            ) from None
        self._data = data

    def _send(self, msg: natnet.Message) -> None:
        data = natnet.encode(msg, self.version)
        if log.isEnabledFor(logging.DEBUG):
            log.debug("NatNet > %s:%d %s (%d bytes)", self.server_address, self.command_port,
                      type(msg).__name__, len(data))
        self._cmd.sendto(data, (self.server_address, self.command_port))

    def _request(self, msg: natnet.Message, reply_types: tuple[type, ...], what: str,
                 tries: int = 3) -> natnet.Message:
        """Send ``msg`` and wait for a reply of one of ``reply_types`` (bounded by timeout_s)."""
        with self._request_lock:
            per_try = self.timeout_s / tries
            for _ in range(tries):
                with self._reply_cv:
                    for t in reply_types:
                        self._replies.pop(t, None)
                try:
                    self._send(msg)
                except OSError as e:
                    raise DeviceNotFound(
                        f"cannot send {what} to NatNet server {self.server_address}:"
                        f"{self.command_port}: {e}; check mocap.server_address"
                    ) from None
                deadline = time.monotonic() + per_try
                with self._reply_cv:
                    while True:
                        for t in reply_types:
                            if t in self._replies:
                                return self._replies.pop(t)
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        self._reply_cv.wait(left)
        raise DeviceTimeout(
            f"NatNet server {self.server_address}:{self.command_port} did not answer {what} "
            f"within {self.timeout_s:g} s ({tries} tries): check that Motive (or "
            "`labrig sim mocap`) is running with streaming enabled, the address and command "
            "port, and the firewall"
        )

    # ================================================================ start-up steps
    def _negotiate(self) -> None:
        want4 = None
        if self.requested_version is not None:
            want4 = (*self.requested_version, 0, 0)
        info = self._request(
            natnet.Connect(self.app_name, natnet_version=(4, 1, 0, 0), requested_version=want4),
            (natnet.ServerInfo,), "NAT_CONNECT",
        )
        self.server_info = info
        self._freq = float(info.clock_frequency_hz) if info.clock_frequency_hz else None
        server_v = info.version
        want = self.requested_version
        if want is None:
            want = server_v if server_v in natnet.SUPPORTED_VERSIONS else natnet.SUPPORTED_VERSIONS[-1]
        if server_v in natnet.SUPPORTED_VERSIONS:
            self.version = server_v  # what the server streams until it switches
        if want == server_v:
            return
        if self._switch_version(server_v, want):
            self._set_version(want)
            return
        if server_v in natnet.SUPPORTED_VERSIONS:
            self.version = server_v
            self.version_note = (
                f"asked for NatNet {want[0]}.{want[1]}, the server streams {server_v[0]}."
                f"{server_v[1]} and cannot switch: using {server_v[0]}.{server_v[1]}"
            )
            log.warning(self.version_note)
            return
        raise ProtocolError(
            f"the NatNet server streams version {server_v[0]}.{server_v[1]} and refused to "
            f"switch to {want[0]}.{want[1]}; labrig parses {natnet.format_versions()}: set "
            "Motive's streaming to one of them (or mocap.version to the server's)"
        )

    def _set_version(self, v: natnet.Version) -> None:
        if v != self.version:
            self._prev_version = self.version
            self.version = v

    def _switch_version(self, server_v: natnet.Version, want: natnet.Version) -> bool:
        # as the SDK: only a 4.x server switches, and only for a unicast client
        if server_v < (4, 0) or self.multicast:
            return False
        before = self._prev_version
        self._prev_version = want  # frames of either version parse while the server switches
        r = self._request(natnet.Request(f"Bitstream,{want[0]}.{want[1]}"),
                          (natnet.Response, natnet.UnrecognizedRequest), "the Bitstream command")
        if not isinstance(r, natnet.Response) or r.value not in (0, "0", "OK", "Ok"):
            self._prev_version = before  # the fallback _set_version kept stays
            return False
        r = self._request(natnet.Request("Bitstream"),
                          (natnet.Response, natnet.UnrecognizedRequest), "the Bitstream query")
        if isinstance(r, natnet.Response) and isinstance(r.value, str):
            parts = r.value.split(",")
            if len(parts) > 1:
                try:
                    return natnet.parse_version(parts[1]) == want
                except ProtocolError:
                    return False
        return True  # a server that switched but does not report: trust the 0 answer

    def _request_model_defs(self) -> natnet.ModelDefinitions | None:
        try:
            defs = self._request(natnet.RequestModelDef(), (natnet.ModelDefinitions,),
                                 "NAT_REQUEST_MODELDEF")
        except DeviceTimeout:
            if self.body_selectors and all(isinstance(b, int) for b in self.body_selectors):
                log.warning("no model definitions from the server; recording bodies by id")
                return None
            raise
        return defs

    def _resolve_bodies(self, defs: natnet.ModelDefinitions | None, strict: bool = True) -> None:
        self.model_definitions = defs if defs is not None else self.model_definitions
        by_name = defs.rigid_body_ids() if defs is not None else {}
        by_id = {i: n for n, i in by_name.items()}
        selected: list[tuple[str, int]] = []
        missing: list[str | int] = []
        for b in self.body_selectors or tuple(by_name):
            if isinstance(b, int):
                selected.append((by_id.get(b, str(b)), b))
            elif b in by_name:
                selected.append((b, by_name[b]))
            elif b.isdigit() and int(b) in by_id:
                selected.append((by_id[int(b)], int(b)))
            else:
                missing.append(b)
        if missing:
            if strict:
                raise DeviceNotFound(
                    f"rigid bod{'y' if len(missing) == 1 else 'ies'} {missing} not described by "
                    f"the NatNet server, which streams {sorted(by_name) or 'no rigid bodies'}: "
                    "check the asset names in Motive or mocap.target_body / support_body"
                )
            log.warning("rigid bodies %s no longer described by the server", missing)
            selected += [(n, i) for n, i in self._selected if n in missing]  # keep their ids
        for name, _ in selected:
            self._histories.setdefault(name, PoseHistory(self.history_s))
            self._samples.setdefault(name, 0)
            self._untracked.setdefault(name, 0)
        self._selected = selected
        self.bodies = dict(selected)

    def _initial_sync(self) -> None:
        with self._reply_cv:
            self._replies.pop(natnet.UnrecognizedRequest, None)
        for _ in range(self.clock_sync_burst):
            self._send_echo()
            time.sleep(0.002)
        want = max(1, self.clock_sync_burst // 2)
        deadline = time.monotonic() + min(self.timeout_s, 1.0)
        while self.clock_model.echo_samples < want and time.monotonic() < deadline:
            if (self.clock_model.echo_samples == 0
                    and natnet.UnrecognizedRequest in self._replies):
                self._echo_supported = False  # an older server that does not know echo
                break
            time.sleep(0.005)
        if self.clock_model.echo_samples == 0:
            log.warning("the NatNet server answers no echo requests: mapping its clock from "
                        "frame arrival times (less accurate)")

    def _wait_first_frame(self) -> None:
        if not self.wait_for_frames(1, self.timeout_s):
            self.close()
            where = (f"multicast {self.multicast_group}:{self.data_port}" if self.multicast
                     else f"unicast to {self.local_address}")
            raise DeviceTimeout(
                f"connected to NatNet server {self.server_address} but received no frame "
                f"within {self.timeout_s:g} s ({where}): enable streaming in Motive and check "
                "the transport (unicast/multicast), group and data port"
            )

    # ================================================================ receiver thread
    def _send_echo(self) -> None:
        self._echo_token = (self._echo_token + 1) & 0xFFFFFFFFFFFFFFFF
        tok = self._echo_token
        if len(self._echo_pending) > 256:
            self._echo_pending.clear()
        self._echo_pending[tok] = self.clock.now()
        try:
            self._send(natnet.EchoRequest(tok))
        except OSError:
            self._echo_pending.pop(tok, None)

    def _rx_loop(self) -> None:
        socks = [s for s in (self._cmd, self._data) if s is not None]
        next_echo = next_keepalive = time.monotonic()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(socks, [], [], 0.02)
            except (OSError, ValueError):
                break  # sockets closed under us
            for s in ready:
                for _ in range(512):  # drain, but let the periodic work run
                    try:
                        d = s.recv(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    self._handle(d, self.clock.now())
            now = time.monotonic()
            if not self._streaming:
                continue
            try:
                if now >= next_echo and self._echo_supported:
                    next_echo = now + self.clock_sync_interval_s
                    self._send_echo()
                if not self.multicast and now >= next_keepalive:
                    next_keepalive = now + self.keepalive_interval_s
                    self._send(natnet.KeepAlive())
                if (now - self._last_frame_real > self.reconnect_after_s
                        and now - self._last_reconnect_real > self.reconnect_after_s):
                    self._reconnect(now)
                if self._modeldef_wanted:
                    self._modeldef_wanted = False
                    self._send(natnet.RequestModelDef())
            except OSError as e:
                log.debug("NatNet send failed: %s", e)

    def _reconnect(self, now: float) -> None:
        self._last_reconnect_real = now
        self._reconnects += 1
        log.warning("no NatNet frame for %.1f s: reconnecting to %s", now - self._last_frame_real,
                    self.server_address)
        want4 = (*self.version, 0, 0)
        self._send(natnet.Connect(self.app_name, natnet_version=(4, 1, 0, 0),
                                  requested_version=want4))
        self._modeldef_wanted = True

    def _handle(self, d: bytes, t_rx: float) -> None:
        try:
            is_frame = d[:2] == b"\x07\x00"
            if is_frame and not self._recording:
                return  # streamed before the version and bodies were settled: not ours
            decode = natnet.decode_frame if is_frame else natnet.decode
            try:
                msg = decode(d, self.version)
            except ProtocolError:
                if self._prev_version is None:
                    raise
                msg = decode(d, self._prev_version)
            if log.isEnabledFor(logging.DEBUG):
                log.debug("NatNet < %s", _summary(msg, len(d)))
            if is_frame:
                self._on_frame(msg, t_rx)
            else:
                self._on_message(msg, t_rx)
        except ProtocolError as e:
            self._malformed += 1
            self._last_protocol_error = str(e)
            log.debug("NatNet < malformed datagram of %d bytes: %s", len(d), e)
        except Exception:  # a bug must not kill the receiver: count it, log it
            self._malformed += 1
            log.exception("unexpected error handling a NatNet datagram")

    def _on_message(self, msg: natnet.Message, t_rx: float) -> None:
        if isinstance(msg, natnet.EchoResponse):
            t0 = self._echo_pending.pop(msg.token, None)
            if t0 is not None and self._freq:
                self.clock_model.add_echo(t0, t_rx, msg.server_ticks / self._freq)
            return
        if isinstance(msg, natnet.ServerInfo):
            if self._streaming:
                self._on_server_info(msg)
        elif isinstance(msg, natnet.ModelDefinitions):
            if self._streaming:
                self._resolve_bodies(msg, strict=False)
        elif isinstance(msg, natnet.MessageString):
            log.info("NatNet server: %s", msg.text)
        with self._reply_cv:
            self._replies[type(msg)] = msg
            self._reply_cv.notify_all()

    def _on_server_info(self, info: natnet.ServerInfo) -> None:
        self.server_info = info
        if info.clock_frequency_hz:
            self._freq = float(info.clock_frequency_hz)
        if info.version != self.version:
            # a restarted server streams its default version again: ask once more, and
            # parse what it sends meanwhile
            if info.version in natnet.SUPPORTED_VERSIONS:
                self._prev_version = info.version
            if info.version >= (4, 0) and not self.multicast:
                self._send(natnet.Request(f"Bitstream,{self.version[0]}.{self.version[1]}"))
            elif info.version in natnet.SUPPORTED_VERSIONS:
                log.warning("NatNet server now streams %d.%d", *info.version)
                self._set_version(info.version)

    def _sequence(self, n: int, mid: int, t_rx: float) -> int:
        """0 accept in order, 1 accept late, -1 drop (duplicate)."""
        last = self._last_n
        seen = self._seen
        if last is not None and n > last:
            dn = n - last
            dt = mid - self._last_mid
            per = self._period
            if dn <= 4 and dt > 0:
                # ticks per frame number (a server may stream every k-th frame)
                self._period = dt / dn if per is None else 0.9 * per + 0.1 * dt / dn
            elif per is not None and abs(dt - dn * per) > 0.02 * dn * per + 2 * per:
                # (camera frames are evenly spaced on the server clock: 2 % covers the
                # error of the period estimate)
                # time and numbering disagree: the counter restarted while we were away
                return self._restart(n, mid)
        if last is None or n > last:
            if last is not None and n > last + 1:
                gap = n - last - 1
                self._missing += gap
                self._gap_count += 1
                self._gaps.append(Gap(last, n, gap, t_rx))
                if len(self._gaps) > 1000:
                    del self._gaps[:500]
                for k in range(max(last + 1, n - _SEEN_WINDOW), n):
                    self._missing_set[k] = None
                while len(self._missing_set) > _SEEN_WINDOW:
                    self._missing_set.pop(next(iter(self._missing_set)))
            self._last_n = n
            self._last_mid = max(self._last_mid, mid)
            self._remember(n, mid)
            return 0
        prev = seen.get(n)
        if prev == mid:
            self._dups += 1
            return -1
        if n in self._missing_set and mid <= self._last_mid:
            del self._missing_set[n]
            self._missing -= 1
            self._late += 1
            self._remember(n, mid)
            return 1
        if mid > self._last_mid or prev is not None:
            # numbering went back while time went on: the server restarted
            return self._restart(n, mid)
        self._late += 1  # older than the window we remember
        return 1

    def _restart(self, n: int, mid: int) -> int:
        self._restarts += 1
        self._seen.clear()
        self._missing_set.clear()
        self._last_n = n
        self._last_mid = mid
        self._remember(n, mid)
        log.warning("NatNet server restarted (frame numbers start again at %d)", n)
        return 0

    def _remember(self, n: int, mid: int) -> None:
        self._seen[n] = mid
        if len(self._seen) > _SEEN_WINDOW:
            self._seen.pop(next(iter(self._seen)))

    def _on_frame(self, f: natnet.FrameOfData, t_rx: float) -> None:
        if not self._recording:
            return
        if self._sequence(f.frame_number, f.stamp_camera_mid_exposure, t_rx) < 0:
            return
        self._last_frame_real = time.monotonic()
        freq = self._freq
        cm = self.clock_model
        if freq:
            s_mid = f.stamp_camera_mid_exposure / freq
            if cm.echo_samples == 0:
                cm.add_one_way(f.stamp_transmit / freq, t_rx)
        else:
            s_mid = f.timestamp_s
            if cm.echo_samples == 0:
                cm.add_one_way(s_mid, t_rx)
        est = cm.estimate
        host_mid = est.host_ref_s + (s_mid - est.a) / est.rate if est is not None else t_rx
        rbs = {rb.id: rb for rb in f.rigid_bodies}
        rows = []
        for name, bid in self._selected:
            rb = rbs.get(bid)
            if rb is None:
                tracked = False
                pos = (math.nan, math.nan, math.nan)
                quat = (math.nan, math.nan, math.nan, math.nan)
                err = math.nan
            else:
                pos = (rb.x, rb.y, rb.z)
                quat = (rb.qx, rb.qy, rb.qz, rb.qw)
                err = rb.mean_error
                tracked = rb.tracking_valid
                if tracked:
                    nq = rb.qx * rb.qx + rb.qy * rb.qy + rb.qz * rb.qz + rb.qw * rb.qw
                    # a "tracked" pose that is not a rigid motion is not a pose
                    tracked = abs(nq - 1.0) < 1e-3 and all(map(math.isfinite, pos))
            self._histories[name].append(s_mid, pos if tracked else (0.0, 0.0, 0.0),
                                         quat if tracked else (0.0, 0.0, 0.0, 1.0), tracked)
            self._samples[name] += 1
            if not tracked:
                self._untracked[name] += 1
            if self._sink_q is not None:
                rows.append(dict(zip(MOCAP_COLUMNS, (
                    host_mid, s_mid, f.frame_number, name, *pos, *quat, err, tracked,
                ), strict=True)))
        if rows:
            try:
                self._sink_q.put_nowait(rows)
            except queue.Full:
                self._sink_dropped += len(rows)
        if f.labeled_markers:
            self._recent_markers.append(f.labeled_markers)
        if f.params & natnet.FRAME_MODELS_CHANGED:
            self._modeldef_wanted = True
        with self._frame_cv:
            self._frames += 1
            self._last_done = f.frame_number
            self._frame_cv.notify_all()

    def _sink_loop(self) -> None:
        q = self._sink_q
        sink = self.on_sample
        while True:
            rows = q.get()
            if rows is None:
                q.task_done()
                return
            for row in rows:
                try:
                    sink(row)
                except Exception as e:  # the writer's fault must not stop the recording
                    self._sink_errors += 1
                    if self.sink_error is None:
                        self.sink_error = e
                        log.error("mocap sample sink failed: %s", e)
            q.task_done()


def _summary(msg: natnet.Message, n_bytes: int) -> str:
    """One line for the DEBUG log: a frame's number, bodies and stamps, or a message's kind."""
    if isinstance(msg, natnet.FrameOfData):
        tracked = sum(1 for rb in msg.rigid_bodies if rb.tracking_valid)
        return (f"frame {msg.frame_number} ({n_bytes} bytes): {len(msg.rigid_bodies)} rigid bodies "
                f"({tracked} tracked), {len(msg.labeled_markers)} labeled markers, mid-exposure "
                f"{msg.stamp_camera_mid_exposure} ticks, transmit {msg.stamp_transmit} ticks")
    return f"{type(msg).__name__} ({n_bytes} bytes)"
