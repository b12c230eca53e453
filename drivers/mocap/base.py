"""What the acquisition runner needs from a motion-capture system, and nothing more.

A mocap stream runs in the background once started: it records every sample of
the selected rigid bodies through its sink (rows of
:data:`rigcore.streams.MOCAP_STREAM`) and answers "pose of body B at host time t"
by interpolation, invalid across gaps and where tracking was lost. Times are on
the driver's host clock (a :class:`rigcore.clock.Clock`: the world clock in a
simulated rig); positions in metres, in the mocap's world frame.

Public methods check their arguments and the state first, then call the
``_do_*`` hooks an implementation provides (the pattern of
:class:`drivers.stage.base.Stage` and :class:`drivers.camera.base.Camera`; the
python-microscope pattern). :class:`drivers.mocap.client.NatNetClient` (OptiTrack
Motive) is the implementation.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.checks import finite
from drivers.mocap.history import BodyPose
from rigcore.clock import Clock, as_clock
from rigcore.errors import DeviceError, DeviceStateError


@dataclass(frozen=True)
class MocapIdentity:
    """What :meth:`Mocap.identify` reports (recorded in the session's ``devices``)."""

    protocol: str  # e.g. "natnet"
    server: str  # the server's address
    version: str  # the protocol version streamed, e.g. "4.1"
    server_app: str  # the server application, e.g. "Motive" ("" if it did not say)
    bodies: Mapping[str, int] = field(default_factory=dict)  # recorded bodies: name -> id


@dataclass(frozen=True)
class Gap:
    """Frames ``after_frame + 1 .. next_frame - 1`` did not arrive (when ``next_frame`` did)."""

    after_frame: int
    next_frame: int
    missing: int
    host_time_s: float


@dataclass(frozen=True)
class MocapStats:
    """What the stream received and lost (counts since :meth:`Mocap.start`)."""

    frames: int  # frames accepted (in order or late)
    missing: int  # frame numbers skipped that have not arrived (yet)
    late: int  # frames that arrived after a later one (accepted)
    duplicates: int  # repeated frames (dropped)
    malformed: int  # datagrams that failed to parse (truncated, garbage, wrong version)
    restarts: int  # server restarts seen (frame numbers starting over)
    reconnects: int  # reconnection attempts after a silent stream
    gap_count: int
    gaps: tuple[Gap, ...]  # the most recent gaps
    samples: dict[str, int] = field(default_factory=dict)  # rows per body
    untracked: dict[str, int] = field(default_factory=dict)  # rows with tracking lost per body
    sink_errors: int = 0
    sink_dropped: int = 0
    echo_samples: int = 0
    last_frame_number: int | None = None  # of the last frame fully handled (rows queued)
    last_protocol_error: str = ""


class Mocap(abc.ABC):
    """A motion-capture stream of selected rigid bodies (see the module docstring).

    ``bodies`` maps the recorded bodies' names to their ids once started.
    """

    def __init__(self, clock: Clock | None = None) -> None:
        #: the host clock samples are stamped with (:mod:`rigcore.clock`)
        self.clock: Clock = as_clock(clock)
        self.bodies: dict[str, int] = {}
        self._started = False
        self._closed = False

    # ---------------------------------------------------------------- public API
    @property
    def started(self) -> bool:
        return self._started

    def start(self) -> None:
        """Connect, select the bodies and start recording; bounded by the driver's timeouts.

        Raises :class:`~rigcore.errors.DeviceNotFound`, :class:`~rigcore.errors.DeviceTimeout`
        or :class:`~rigcore.errors.ProtocolError` when the system cannot be reached or
        understood (the stream is then closed).
        """
        if self._closed:
            raise DeviceStateError("the mocap stream is closed: open a new one")
        if self._started:
            raise DeviceError("the mocap stream is already started; create a new one to reconnect")
        self._do_start()
        self._started = True

    def close(self) -> None:
        """Stop recording, hand the remaining rows to the sink, release the network. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._do_close()

    def identify(self) -> MocapIdentity:
        """Protocol, server, version and the recorded bodies."""
        return self._do_identify()

    def pose_at(self, body: str | int, host_time_s: float) -> BodyPose:
        """Pose of ``body`` (name or id) at host time ``host_time_s``, interpolated.

        Invalid (with a reason) across a gap, where tracking was lost, or outside
        the recorded samples beyond the driver's extrapolation bound.
        """
        self._check_started("pose_at")
        t = finite(host_time_s, "host_time_s")
        T, valid, reasons, ext = self._do_poses_at(body, np.array([t]))
        return BodyPose(bool(valid[0]), T[0], reasons[0], t, float(ext[0]))

    def poses_at(self, body: str | int,
                 host_times_s: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Poses of ``body`` at host times (M,): ``(T_world_body (M, 4, 4), valid (M,))``."""
        self._check_started("poses_at")
        h = np.atleast_1d(np.asarray(host_times_s, dtype=float))
        if h.ndim != 1:
            raise ValueError(f"host_times_s must be one-dimensional, got shape {h.shape}")
        T, valid, _, _ = self._do_poses_at(body, h)
        return T, valid

    def samples_between(self, body: str | int, start_s: float, end_s: float
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The tracked samples of ``body`` with host times in ``[start_s, end_s]``, as
        recorded (not interpolated): ``(host_time_s (K,), T_world_body (K, 4, 4))`` in time
        order; empty arrays when there are none (a calibration view's dwell, for its mean)."""
        self._check_started("samples_between")
        t0, t1 = finite(start_s, "start_s"), finite(end_s, "end_s")
        if t1 < t0:
            raise ValueError(f"end_s ({t1}) is before start_s ({t0})")
        return self._do_samples_between(body, t0, t1)

    def stats(self) -> MocapStats:
        """A snapshot of the stream counters."""
        return self._do_stats()

    def labeled_markers(self, model_id: int | None = None, frames: int = 32,
                        with_ids: bool = False) -> Any:
        """Positions (N, 3), metres, world frame, of the labeled markers, averaged over the
        last ``frames`` frames in which each was seen, sorted by marker id.

        ``model_id`` selects one model's markers; by default the markers that belong to
        no rigid body (the fixed calibration field). With ``with_ids``, returns
        ``(ids (N,), positions (N, 3))``.
        """
        if int(frames) < 1:
            raise ValueError(f"frames must be >= 1, got {frames!r}")
        return self._do_labeled_markers(model_id, int(frames), bool(with_ids))

    def __enter__(self) -> Mocap:
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_started(self, what: str) -> None:
        # a closed stream still answers from the poses it recorded
        if not self._started:
            raise DeviceStateError(f"the mocap stream is not started: call start() before {what}()")

    # ---------------------------------------------------------------- hooks
    @abc.abstractmethod
    def _do_start(self) -> None: ...

    @abc.abstractmethod
    def _do_close(self) -> None: ...

    @abc.abstractmethod
    def _do_identify(self) -> MocapIdentity: ...

    @abc.abstractmethod
    def _do_poses_at(self, body: str | int, host_times_s: NDArray[np.float64],
                     ) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[str],
                                NDArray[np.float64]]:
        """``(T_world_body (M, 4, 4), valid (M,), reasons (M,), extrapolated_s (M,))``;
        a KeyError that lists the recorded bodies for an unknown ``body``."""

    @abc.abstractmethod
    def _do_samples_between(self, body: str | int, start_s: float, end_s: float
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...

    @abc.abstractmethod
    def _do_stats(self) -> MocapStats: ...

    @abc.abstractmethod
    def _do_labeled_markers(self, model_id: int | None, frames: int, with_ids: bool) -> Any: ...
