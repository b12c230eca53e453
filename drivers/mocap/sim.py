"""A NatNet server on loopback that streams a simulated world's rigid bodies.

The simulator speaks the bytes of :mod:`drivers.mocap.natnet`: it answers the
command channel (``NAT_CONNECT`` with ``NAT_SERVERINFO``, model definitions, the
``Bitstream`` command, echo, keepalive, disconnect, frame requests) and streams
``NAT_FRAMEOFDATA`` at ``rate_hz`` in the stream's protocol version, to its
unicast clients (the address each one connected from) or to a multicast group.

What it sends is what a camera system would measure: each body's pose at the
frame's mid-exposure time, with two errors. The jitter is white, drawn anew for every
frame: Gaussian position noise (``position_noise_m``, per axis) and a Gaussian
rotation-vector perturbation (``rotation_noise_rad``, per axis, applied in the body
frame), the centroid noise of the markers' images in the mocap's cameras. The
systematic error (``systematic_position_m``, ``systematic_rotation_rad``, 1 sigma per
axis; 0 by default here, :func:`drivers.mocap.open_mocap` passes the simulation
settings) does not average out over frames: it is a smooth random function of the body's
pose (:class:`SystematicField`, correlation lengths ``systematic_length_m`` and
``systematic_length_rad``), the same for as long as the body stays put and a different
one after it moved by more than those lengths, as the residual of a real volume
calibration and the marker-visibility pattern of a placement are. Calibration markers
and the bodies' markers are labeled markers (with the jitter). Frames leave ``latency_s`` after their
mid-exposure. The server's high-resolution clock runs at ``tick_hz`` and reads
``clock_offset_s + (1 + clock_drift_ppm * 1e-6) * t`` seconds at world time
``t``: the client must recover that mapping from echo round trips.

Faults on demand (:meth:`NatNetSimulator.set_faults`, :meth:`restart`,
:meth:`lose_tracking`): packet loss, reordering (a frame sent after the next
one), duplicates, truncated and garbage datagrams, a server restart (silence,
unicast clients forgotten, frame numbers start over) and a body that loses
tracking for an interval.

Sources of poses: :meth:`NatNetSimulator.from_world` reads a
:class:`drivers.world.SimWorld` (the target on the stage and the camera
support, with the world's clock); for unit tests, pass :class:`SimBody` items
with any pose function of time.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from drivers.mocap import natnet
from rigcore.clock import Clock, as_clock
from rigcore.config import check_limits, limits
from rigcore.errors import DeviceNotFound, ProtocolError

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
CALIBRATION_MODEL_ID = 1000  # model id of the calibration markers' labeled-marker ids
DEFAULT_MULTICAST_GROUP = "239.255.42.99"


@dataclass
class SimBody:
    """A rigid body of the simulated scene.

    ``pose(t)`` is ``T_world_body`` (4x4, metres) at world time ``t``;
    ``markers_body`` (K, 3) are its markers in the body frame (metres).
    """

    id: int
    name: str
    pose: Callable[[float], Array]
    markers_body: Array = field(default_factory=lambda: np.zeros((0, 3)))


class SystematicField:
    """A smooth, seeded random error of a tracked body's pose as a function of that pose.

    ``error(T)`` is ``(dp (3,) m, dw (3,) rad)``: a Gaussian random field (random Fourier
    features of a squared-exponential kernel, ``n_features`` of them) over the body's
    position (over ``length_m``) and orientation (its first two axes, over
    ``length_rad``), with the given 1-sigma per axis. It models what a static body's mean
    pose keeps however long it is averaged: the mocap's volume-calibration residual (smooth
    over the volume) and the pattern of which cameras see which markers at one placement.

    References
    ----------
    Rahimi and Recht, "Random features for large-scale kernel machines", NIPS 2007.
    """

    def __init__(self, rng: np.random.Generator, position_sigma_m: float, rotation_sigma_rad: float,
                 length_m: float = 0.2, length_rad: float = math.radians(10.0),
                 n_features: int = 256) -> None:
        if position_sigma_m < 0 or rotation_sigma_rad < 0 or length_m <= 0 or length_rad <= 0:
            raise ValueError("systematic sigmas must be >= 0 and correlation lengths > 0")
        self._scale = np.r_[1.0 / length_m * np.ones(3), 1.0 / length_rad * np.ones(6)]
        self._W = rng.standard_normal((n_features, 9))
        self._b = rng.uniform(0.0, 2.0 * math.pi, n_features)
        amp = np.r_[np.full(3, position_sigma_m), np.full(3, rotation_sigma_rad)]
        self._A = rng.standard_normal((n_features, 6)) * amp * math.sqrt(2.0 / n_features)

    def error(self, T_world_body: Array) -> tuple[Array, Array]:
        T = np.asarray(T_world_body, dtype=float)
        x = np.concatenate((T[:3, 3], T[:3, 0], T[:3, 1])) * self._scale  # np.r_ costs 30 us
        e = np.cos(self._W @ x + self._b) @ self._A
        return e[:3], e[3:]


@dataclass(frozen=True)
class Faults:
    """Probabilities (per frame datagram, 0 to 1) of each injected fault."""

    loss: float = field(default=0.0, metadata=limits(ge=0, le=1))
    reorder: float = field(default=0.0, metadata=limits(ge=0, le=1))
    duplicate: float = field(default=0.0, metadata=limits(ge=0, le=1))
    truncate: float = field(default=0.0, metadata=limits(ge=0, le=1))
    garbage: float = field(default=0.0, metadata=limits(ge=0, le=1))

    def __post_init__(self) -> None:
        check_limits(self)


@dataclass
class SimStats:
    frames_built: int = 0
    datagrams_sent: int = 0
    dropped: int = 0
    reordered: int = 0
    duplicated: int = 0
    truncated: int = 0
    garbage: int = 0
    restarts: int = 0
    commands: int = 0
    echoes: int = 0
    bad_commands: int = 0
    last_frame_number: int | None = None


class NatNetSimulator:
    """NatNet server on loopback (see the module docstring).

    Parameters
    ----------
    bodies : the rigid bodies streamed.
    fixed_markers : (M, 3) world-frame markers (the calibration field), streamed
        as labeled markers of model ``CALIBRATION_MODEL_ID``.
    clock : the world's clock (a :class:`rigcore.clock.Clock`: world seconds, and how many
        real seconds they take; default :data:`rigcore.clock.MONOTONIC`).
    version : the NatNet version streamed at start (the server's own); a 4.x
        server switches to any supported version on a ``Bitstream`` command.
    rate_hz : frame rate. host, command_port, data_port : where to serve (0: an
        ephemeral port; in multicast, ``data_port`` is the group's port).
    position_noise_m, rotation_noise_rad : per-axis standard deviations of the white
        per-frame jitter.
    systematic_position_m, systematic_rotation_rad, systematic_length_m,
    systematic_length_rad : the pose-dependent systematic error (:class:`SystematicField`,
        one per body): 1 sigma per axis and correlation lengths.
    latency_s : mid-exposure to transmission. clock_offset_s, clock_drift_ppm,
        tick_hz : the server clock. rng : noise and fault draws (seeded).
    answer_echo : False simulates a server that does not answer echo requests.
    """

    def __init__(
        self,
        bodies: Sequence[SimBody],
        *,
        fixed_markers: Array | None = None,
        clock: Clock | None = None,
        version: str | natnet.Version = "4.1",
        rate_hz: float = 120.0,
        host: str = "127.0.0.1",
        command_port: int = 0,
        data_port: int = 0,
        multicast: bool = False,
        multicast_group: str = DEFAULT_MULTICAST_GROUP,
        position_noise_m: float = 1e-4,
        rotation_noise_rad: float = math.radians(0.03),
        systematic_position_m: float = 0.0,
        systematic_rotation_rad: float = 0.0,
        systematic_length_m: float = 0.2,
        systematic_length_rad: float = math.radians(10.0),
        latency_s: float = 0.004,
        clock_offset_s: float = 1234.5,
        clock_drift_ppm: float = 20.0,
        tick_hz: int = 10_000_000,
        marker_size_m: float = 0.014,
        rng: np.random.Generator | int | None = None,
        app_name: str = "Motive",
        app_version: tuple[int, int, int, int] = (3, 1, 0, 0),
        client_timeout_s: float = 10.0,
        answer_echo: bool = True,
    ) -> None:
        if not rate_hz > 0 or latency_s < 0 or tick_hz <= 0:
            raise ValueError("rate_hz and tick_hz must be > 0 and latency_s >= 0")
        ids = [b.id for b in bodies]
        if len(set(ids)) != len(ids) or len({b.name for b in bodies}) != len(ids):
            raise ValueError("simulated bodies need distinct ids and names")
        self.bodies = list(bodies)
        self.fixed_markers = (np.zeros((0, 3)) if fixed_markers is None
                              else np.asarray(fixed_markers, dtype=float).reshape(-1, 3))
        self.clock: Clock = as_clock(clock)
        self.native_version = natnet.parse_version(version)
        self.stream_version = self.native_version
        self.rate_hz = float(rate_hz)
        self.host = host
        self.multicast = bool(multicast)
        self.multicast_group = multicast_group
        self.position_noise_m = float(position_noise_m)
        self.rotation_noise_rad = float(rotation_noise_rad)
        self.latency_s = float(latency_s)
        self.clock_offset_s = float(clock_offset_s)
        self.clock_drift_ppm = float(clock_drift_ppm)
        self.tick_hz = int(tick_hz)
        self.marker_size_m = float(marker_size_m)
        self.app_name = app_name
        self.app_version = tuple(app_version)
        self.client_timeout_s = float(client_timeout_s)
        self.answer_echo = bool(answer_echo)  # False: an older server without echo
        self.rng = np.random.default_rng(rng)
        self._fault_rng = np.random.default_rng(self.rng.integers(2**63))
        self.systematic_position_m = float(systematic_position_m)
        self.systematic_rotation_rad = float(systematic_rotation_rad)
        field_rng = np.random.default_rng(self.rng.integers(2**63))
        self._systematic = {
            b.id: SystematicField(field_rng, self.systematic_position_m, self.systematic_rotation_rad,
                                  systematic_length_m, systematic_length_rad)
            for b in self.bodies} if (self.systematic_position_m or self.systematic_rotation_rad) else {}
        self.faults = Faults()
        self._stats = SimStats()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._clients: dict[tuple[str, int], float] = {}
        self._lost: list[tuple[int, float, float]] = []  # (body id, start, end) world times
        self._lost_when: list[tuple[int, Callable[[float], bool]]] = []  # (body id, condition)
        self._down_until: float | None = None
        self._truth: OrderedDict[int, float] = OrderedDict()
        self._last_frame_datagram: bytes | None = None
        self._held: list[bytes] | None = None
        self._threads: list[threading.Thread] = []
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._requested_command_port = int(command_port)
        self._requested_data_port = int(data_port)
        self.command_port = int(command_port)
        self.data_port = int(data_port)
        self._server_start_s = 0.0

    # ================================================================ construction
    @classmethod
    def from_world(cls, world, *, target_body: str = "cubesat",
                   support_body: str = "camera_support", **kw) -> NatNetSimulator:
        """A simulator of ``world`` (:class:`drivers.world.SimWorld`): target (id 1) and support (id 2).

        The target's markers come from the world's target model
        (``markers_target``, as built) once one is present; the calibration
        markers are the world's marker field.
        """
        model = getattr(world, "target_as_built", None) or getattr(world, "target_nominal", None)
        markers = getattr(model, "markers_target", None)
        markers = np.zeros((0, 3)) if markers is None else np.asarray(markers, float).reshape(-1, 3)
        bodies = [
            SimBody(1, target_body, world.T_world_target, markers),
            SimBody(2, support_body, world.T_world_support),
        ]
        kw.setdefault("fixed_markers", world.geometry.marker_field_world)
        kw.setdefault("clock", world.clock)
        kw.setdefault("rng", getattr(world, "seed", 0) + 404)
        return cls(bodies, **kw)

    # ================================================================ clock
    def server_seconds(self, t: float) -> float:
        """The server clock (seconds) at world time ``t``."""
        return self.clock_offset_s + (1.0 + self.clock_drift_ppm * 1e-6) * t

    def ticks(self, t: float) -> int:
        """The server clock (ticks) at world time ``t``."""
        return int(round(self.server_seconds(t) * self.tick_hz))

    def true_offset_at(self, t: float) -> float:
        """``server - world`` clock at world time ``t`` (s)."""
        return self.server_seconds(t) - t

    def frame_time(self, frame_number: int) -> float | None:
        """The true world mid-exposure time of a recently sent frame (None if forgotten)."""
        with self._lock:
            return self._truth.get(frame_number)

    # ================================================================ control
    def set_faults(self, **probabilities: float) -> None:
        """Set fault probabilities (``loss``, ``reorder``, ``duplicate``, ``truncate``, ``garbage``,
        each 0 to 1: :class:`Faults` checks them)."""
        faults = replace(self.faults, **probabilities)
        with self._lock:
            self.faults = faults

    def restart(self, downtime_s: float = 0.5) -> None:
        """Simulate a server restart: ``downtime_s`` (world s) of silence, clients forgotten,
        frame numbers and the software timestamp start over, the stream version resets."""
        with self._lock:
            self._down_until = self.clock.now() + float(downtime_s)
            self._clients.clear()
            self.stream_version = self.native_version
            self._stats.restarts += 1

    def lose_tracking(self, body: str | int, duration_s: float, start_s: float | None = None) -> tuple[float, float]:
        """Body ``body`` is untracked from ``start_s`` (default now) for ``duration_s`` world seconds."""
        b = self._body(body)
        t0 = self.clock.now() if start_s is None else float(start_s)
        with self._lock:
            self._lost.append((b.id, t0, t0 + float(duration_s)))
        return t0, t0 + float(duration_s)

    def lose_tracking_when(self, body: str | int, condition: Callable[[float], bool]) -> None:
        """Body ``body`` is untracked in every frame whose mid-exposure world time ``t`` gives
        ``condition(t)`` true (asked when the frame is built, at or after ``t``): an outage
        placed on the world's timeline (while the stage turns through given angles, say),
        however late the host reads the frames."""
        b = self._body(body)
        with self._lock:
            self._lost_when.append((b.id, condition))

    def _body(self, body: str | int) -> SimBody:
        for b in self.bodies:
            if b.id == body or b.name == body:
                return b
        raise KeyError(f"no simulated body {body!r}; bodies: {[b.name for b in self.bodies]}")

    def stats(self) -> SimStats:
        with self._lock:
            return replace(self._stats)

    @property
    def clients(self) -> list[tuple[str, int]]:
        with self._lock:
            return list(self._clients)

    @property
    def address(self) -> tuple[str, int]:
        return self.host, self.command_port

    # ================================================================ lifecycle
    def __enter__(self) -> NatNetSimulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Open the sockets and start serving (returns at once)."""
        try:
            cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            cmd.bind((self.host, self._requested_command_port))
            cmd.settimeout(0.05)
            data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            data.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            if self.multicast:
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF,
                                socket.inet_aton(self.host))
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
                data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            data.bind((self.host, 0))
        except OSError as e:
            raise DeviceNotFound(
                f"NatNet simulator cannot serve on {self.host}:{self._requested_command_port}: "
                f"{e}; choose another --port (0 picks a free one)"
            ) from None
        self._cmd, self._data = cmd, data
        self.command_port = cmd.getsockname()[1]
        if self.multicast and self._requested_data_port == 0:
            self.data_port = _free_udp_port(self.host)
        elif self._requested_data_port:
            self.data_port = self._requested_data_port
        else:
            self.data_port = data.getsockname()[1]
        self._stop.clear()
        self._server_start_s = self.clock.now()
        for target, name in ((self._command_loop, "natnet-sim-cmd"),
                             (self._stream_loop, "natnet-sim-stream")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def close(self) -> None:
        """Stop serving and close the sockets. Idempotent."""
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads.clear()
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        self._cmd = self._data = None

    # ================================================================ model
    def model_definitions(self) -> natnet.ModelDefinitions:
        """What the server describes: one marker set and one rigid body per body, the
        calibration markers as a marker set."""
        ds: list[natnet.Description] = []
        for b in self.bodies:
            names = tuple(f"{b.name}_{i + 1}" for i in range(len(b.markers_body)))
            ds.append(natnet.MarkerSetDescription(b.name, names))
        if len(self.fixed_markers):
            ds.append(natnet.MarkerSetDescription(
                "calibration_markers",
                tuple(f"cal_{i + 1:02d}" for i in range(len(self.fixed_markers)))))
        for b in self.bodies:
            k = len(b.markers_body)
            ds.append(natnet.RigidBodyDescription(
                b.name, b.id, -1, (0.0, 0.0, 0.0),
                tuple(map(tuple, b.markers_body.tolist())), (0,) * k,
                tuple(f"{b.name}_{i + 1}" for i in range(k))))
        return natnet.ModelDefinitions(tuple(ds))

    def server_info(self) -> natnet.ServerInfo:
        return natnet.ServerInfo(
            self.app_name, self.app_version, (*self.stream_version, 0, 0), self.tick_hz,
            self.data_port, self.multicast, self.multicast_group,
        )

    def build_frame(self, frame_number: int, t_mid: float, t_send: float) -> natnet.FrameOfData:
        """The frame the server would send for mid-exposure at world time ``t_mid``."""
        sp, sr = self.position_noise_m, self.rotation_noise_rad
        rbs, msets, lms = [], [], []
        with self._lock:
            lost = list(self._lost)
            lost_when = list(self._lost_when)
        n_mk = sum(len(b.markers_body) for b in self.bodies)
        m = len(self.fixed_markers)
        # one draw per frame: the simulator keeps up with an accelerated world clock
        z = self.rng.standard_normal(7 * len(self.bodies) + 3 * (n_mk + m)).tolist()
        zi = 0
        for b in self.bodies:
            tracked = not any(i == b.id and t0 <= t_mid < t1 for i, t0, t1 in lost) \
                and not any(i == b.id and when(t_mid) for i, when in lost_when)
            T = np.asarray(b.pose(t_mid), dtype=float)
            R = T[:3, :3].tolist()
            px, py, pz = T[:3, 3].tolist()
            nz = z[zi:zi + 7]
            zi += 7
            if tracked:
                q = _quat_from_matrix(R)
                field = self._systematic.get(b.id)
                if field is not None:  # the error this placement keeps, frame after frame
                    dp, dw = field.error(T)
                    px, py, pz = px + dp[0], py + dp[1], pz + dp[2]
                    q = _quat_mul(q, _quat_from_rotvec(*dw.tolist()))
                q = _quat_mul(q, _quat_from_rotvec(sr * nz[3], sr * nz[4], sr * nz[5]))
                if q[3] < 0:
                    q = (-q[0], -q[1], -q[2], -q[3])
                err = abs(sp * (1.0 + 0.2 * nz[6]))
                rbs.append(natnet.RigidBody(b.id, px + sp * nz[0], py + sp * nz[1],
                                            pz + sp * nz[2], *q, err,
                                            natnet.RIGID_BODY_TRACKING_VALID))
            else:
                rbs.append(natnet.RigidBody(b.id, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0))
            k = len(b.markers_body)
            if k:
                noise = np.asarray(z[zi:zi + 3 * k]).reshape(k, 3) * sp
                zi += 3 * k
                pts = b.markers_body @ T[:3, :3].T + T[:3, 3] + noise
                pl = [tuple(x) for x in pts.tolist()]
                msets.append(natnet.MarkerSet(b.name, tuple(pl) if tracked else ()))
                flags = natnet.MARKER_HAS_MODEL | (0 if tracked else natnet.MARKER_OCCLUDED)
                lms += [natnet.LabeledMarker(natnet.marker_id(b.id, i + 1), *pl[i],
                                             self.marker_size_m, flags, sp) for i in range(k)]
        if m:
            pts = self.fixed_markers + np.asarray(z[zi:zi + 3 * m]).reshape(m, 3) * sp
            pl = [tuple(x) for x in pts.tolist()]
            msets.append(natnet.MarkerSet("calibration_markers", tuple(pl)))
            lms += [natnet.LabeledMarker(natnet.marker_id(CALIBRATION_MODEL_ID, i + 1), *pl[i],
                                         self.marker_size_m, natnet.MARKER_HAS_MODEL, sp)
                    for i in range(m)]
        sw = max(0.0, t_mid - self._server_start_s)
        hmsf = int(sw // 3600) % 24 << 24 | int(sw // 60) % 60 << 16 | int(sw) % 60 << 8 \
            | int((sw % 1.0) * self.rate_hz) % 256
        return natnet.FrameOfData(
            frame_number=frame_number, marker_sets=tuple(msets), rigid_bodies=tuple(rbs),
            labeled_markers=tuple(lms), timecode=hmsf, timecode_sub=0, timestamp_s=sw,
            stamp_camera_mid_exposure=self.ticks(t_mid),
            stamp_data_received=self.ticks(t_mid + 0.5 * self.latency_s),
            stamp_transmit=self.ticks(t_send),
            precision_timestamp_s=int(self.server_seconds(t_mid)),
            precision_timestamp_frac=int((self.server_seconds(t_mid) % 1.0) * 2**32) & 0xFFFFFFFF,
        )

    # ================================================================ streaming
    def _sleep_until(self, t: float) -> bool:
        """Wait until world time ``t``; False if stopped meanwhile."""
        while not self._stop.is_set():
            dt = t - self.clock.now()
            if dt <= 0:
                return True
            # a clock that does not run by itself (a manual test clock) is waited on in real time
            self._stop.wait(min(self.clock.real_seconds(dt) or dt, 0.05))
        return False

    def _stream_loop(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = self.clock.now()
        k = 0
        k_base = 0
        while not self._stop.is_set():
            t_mid = t0 + k * period
            if not self._sleep_until(t_mid + self.latency_s):
                break
            with self._lock:
                down = self._down_until
            if down is not None:
                if not self._sleep_until(down):
                    break
                with self._lock:
                    self._down_until = None
                    self._flush_held()
                # cameras kept running: skip to the next exposure after the restart
                k = int(math.ceil((down - t0) / period))
                k_base = k
                self._server_start_s = t0 + k * period
                continue
            n = k - k_base
            try:
                frame = self.build_frame(n, t_mid, self.clock.now())
                data = natnet.encode(frame, self.stream_version)
            except Exception:  # a pose source that fails must not kill the server
                log.exception("NatNet simulator: cannot build frame %d", n)
                k += 1
                continue
            with self._lock:
                self._truth[n] = t_mid
                if len(self._truth) > 65536:
                    self._truth.popitem(last=False)
                self._stats.frames_built += 1
                self._stats.last_frame_number = n
                self._last_frame_datagram = data
            self._emit(data)
            k += 1
        with self._lock:
            self._flush_held()

    def _destinations(self) -> list[tuple[str, int]]:
        if self.multicast:
            return [(self.multicast_group, self.data_port)]
        now = time.monotonic()
        for addr, seen in list(self._clients.items()):
            if now - seen > self.client_timeout_s:
                del self._clients[addr]
        return list(self._clients)

    def _sendto(self, datagrams: list[bytes], dests: list[tuple[str, int]]) -> None:
        for d in datagrams:
            for addr in dests:
                try:
                    self._data.sendto(d, addr)
                    self._stats.datagrams_sent += 1
                except OSError as e:
                    log.debug("NatNet simulator: send to %s failed: %s", addr, e)

    def _flush_held(self) -> None:
        if self._held is not None:
            self._sendto(self._held, self._destinations())
            self._held = None

    def _emit(self, data: bytes) -> None:
        with self._lock:
            f = self.faults
            dests = self._destinations()
            if not dests:
                return
            r = self._fault_rng.random(5)
            st = self._stats
            if r[0] < f.loss:
                st.dropped += 1
                return
            if r[1] < f.truncate:
                data = data[: int(self._fault_rng.integers(0, len(data)))]
                st.truncated += 1
            elif r[2] < f.garbage:
                data = self._garbage(len(data))
                st.garbage += 1
            out = [data]
            if r[3] < f.duplicate:
                out.append(data)
                st.duplicated += 1
            if r[4] < f.reorder and self._held is None:
                self._held = out
                st.reordered += 1
                return
            self._sendto(out, dests)
            self._flush_held()

    def _garbage(self, n: int) -> bytes:
        g = self._fault_rng
        body = g.integers(0, 256, int(g.integers(0, max(1, n)))).astype(np.uint8).tobytes()
        if g.random() < 0.5:
            # a plausible header, so the garbage reaches the frame parser
            return natnet._HDR.pack(natnet.NAT_FRAMEOFDATA, len(body)) + body
        return body

    # ================================================================ command channel
    def _command_loop(self) -> None:
        while not self._stop.is_set():
            try:
                d, addr = self._cmd.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                continue
            with self._lock:
                if self._down_until is not None and self.clock.now() < self._down_until:
                    continue  # the server is down
            try:
                reply = self._answer(d, addr)
            except Exception:
                log.exception("NatNet simulator: command handling failed")
                continue
            if reply is not None:
                try:
                    self._cmd.sendto(reply, addr)
                except OSError:
                    pass

    def _answer(self, d: bytes, addr: tuple[str, int]) -> bytes | None:
        """The reply datagram to one command datagram (None: no reply)."""
        t_rx = self.clock.now()
        v = self.stream_version
        with self._lock:
            self._stats.commands += 1
        try:
            msg = natnet.decode(d, v)
        except ProtocolError:
            with self._lock:
                self._stats.bad_commands += 1
            return natnet.encode(natnet.UnrecognizedRequest())
        with self._lock:
            if addr in self._clients:
                self._clients[addr] = time.monotonic()
        if isinstance(msg, natnet.EchoRequest):
            if not self.answer_echo:
                return natnet.encode(natnet.UnrecognizedRequest())
            with self._lock:
                self._stats.echoes += 1
            return natnet.encode(natnet.EchoResponse(msg.token, self.ticks(t_rx)))
        if isinstance(msg, natnet.Connect):
            with self._lock:
                self._clients[addr] = time.monotonic()
            return natnet.encode(self.server_info())
        if isinstance(msg, natnet.KeepAlive):
            return None
        if isinstance(msg, natnet.Disconnect):
            with self._lock:
                self._clients.pop(addr, None)
            return None
        if isinstance(msg, natnet.RequestModelDef):
            return natnet.encode(self.model_definitions(), v)
        if isinstance(msg, natnet.RequestFrameOfData):
            with self._lock:
                return self._last_frame_datagram
        if isinstance(msg, natnet.Request):
            return natnet.encode(self._command(msg.command.strip()))
        return natnet.encode(natnet.UnrecognizedRequest())

    def _command(self, cmd: str) -> natnet.Message:
        if cmd == "Bitstream":
            a, b = self.stream_version
            return natnet.Response(f"Bitstream,{a}.{b}")
        if cmd.startswith("Bitstream,"):
            if self.native_version < (4, 0):
                return natnet.UnrecognizedRequest()
            try:
                want = natnet.parse_version(cmd.split(",", 1)[1])
            except ProtocolError:
                return natnet.Response(-1)
            if want > self.native_version:
                return natnet.Response(-1)
            with self._lock:
                self.stream_version = want
            return natnet.Response(0)
        if cmd in ("TimelinePlay", "TimelineStop", "LiveMode") or cmd.startswith(
                "SetPlaybackCurrentFrame"):
            return natnet.Response(0)
        if cmd == "FrameRate":
            return natnet.Response(f"{self.rate_hz:g}")
        return natnet.UnrecognizedRequest()


def _quat_from_matrix(R: list) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a 3x3 rotation (nested lists); Shepperd's method."""
    (a, b, c), (d, e, f), (g_, h, i) = R
    tr = a + e + i
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((h - f) / s, (c - g_) / s, (d - b) / s, 0.25 * s)
    elif a > e and a > i:
        s = 2.0 * math.sqrt(1.0 + a - e - i)
        q = (0.25 * s, (b + d) / s, (c + g_) / s, (h - f) / s)
    elif e > i:
        s = 2.0 * math.sqrt(1.0 + e - a - i)
        q = ((b + d) / s, 0.25 * s, (f + h) / s, (c - g_) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + i - a - e)
        q = ((c + g_) / s, (f + h) / s, 0.25 * s, (d - b) / s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _quat_from_rotvec(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-12:
        return (0.5 * x, 0.5 * y, 0.5 * z, 1.0)
    k = math.sin(0.5 * a) / a
    return (k * x, k * y, k * z, math.cos(0.5 * a))


def _quat_mul(p: tuple, q: tuple) -> tuple[float, float, float, float]:
    """Hamilton product p * q of (x, y, z, w) quaternions (q applied first)."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    return (pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz)


def _free_udp_port(host: str) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, 0))
        return s.getsockname()[1]
    finally:
        s.close()


# =========================================================================== standalone


def make_world(seed: int = 0, time_scale: float = 1.0):
    """A :class:`drivers.world.SimWorld` in the reference geometry.

    Uses ``SimWorld.create`` (which loads the target model); while
    ``rigcore.target`` is not available, a world without a target model (the
    target body is still tracked, it just has no markers).
    """
    from drivers import world as w

    try:
        return w.SimWorld.create(time_scale=time_scale, seed=seed, stage_homed=True)
    except (ImportError, AttributeError) as e:
        log.info("no target model (%s): simulating the world without one", e)
        rng = np.random.default_rng(seed)
        clock = w.SimClock(time_scale)
        stage = w.StageAxis(clock, homed=True)
        geom = w.reference_geometry(rng=rng)
        from rigcore.optics import zed_hd1080_nominal

        return w.SimWorld(clock, stage, zed_hd1080_nominal(), geom, seed=seed)


def run_standalone(
    *,
    version: str = "4.1",
    rate_hz: float = 120.0,
    command_port: int = 1510,
    data_port: int = 1511,
    host: str = "127.0.0.1",
    multicast: bool = False,
    multicast_group: str = DEFAULT_MULTICAST_GROUP,
    seed: int = 0,
    spin_deg_s: float = 1.5,
    stop: threading.Event | None = None,
    duration_s: float | None = None,
    on_ready: Callable[[NatNetSimulator], None] | None = None,
) -> SimStats:
    """Serve a simulated world until ``stop`` is set, ``duration_s`` passes or Ctrl-C.

    The stage turns at ``spin_deg_s`` so that the target moves. Returns the
    simulator's statistics.
    """
    world = make_world(seed)
    if spin_deg_s:
        world.stage.move_velocity(math.radians(spin_deg_s))
    sim = NatNetSimulator.from_world(
        world, version=version, rate_hz=rate_hz, command_port=command_port,
        data_port=data_port, host=host, multicast=multicast, multicast_group=multicast_group,
    )
    stop = stop or threading.Event()
    sim.start()
    try:
        if on_ready is not None:
            on_ready(sim)
        t_end = None if duration_s is None else time.monotonic() + duration_s
        while not stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            stop.wait(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    return sim.stats()
