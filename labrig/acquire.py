"""Position-triggered acquisition on the simulated or the real rig (``labrig acquire``).

The sweep (a plan over the three devices, in the bluesky manner: a start record
with all metadata, one event per frame, a stop record with the exit status):

1. pre-flight, before anything is written: open every device and check it (the
   stage says who it is and reports no fault, and is homed or homing is allowed;
   both mocap bodies are tracked; the camera gives a frame). A failure raises
   :class:`PreflightError` and leaves no session folder behind;
2. create the session (or reopen the interrupted one), home the stage if needed,
   and move to a run-up angle before the start angle, so the stage turns at the set
   speed when it reaches the first trigger angle;
3. turn continuously at ``speed_deg_s``; each time the stage passes the next
   multiple of ``step_deg`` (found by interpolating the controller's status
   stream, :class:`CrossingDetector`), take the first camera frame exposed after
   that crossing, and record the stage angle and both mocap poses at that
   frame's mid-exposure time (interpolated);
4. stop the stage and close the session ``complete`` — or, on Ctrl-C, SIGTERM
   or a device fault, stop the stage first and close it ``interrupted`` with
   the reason. Everything recorded before stays readable.

Calibration sessions (``plan="calibration"``) record ``images`` views of the
marker field, spread across the image, the depth and the viewing direction so that
the calibration can correct the camera model (:mod:`rigcore.viewplan`); on the
simulated rig the world moves the camera support between images, on the real rig the
operator is asked to, view by view (where the field should sit in the image, how far,
from which side, how rolled). Each view is static: its support pose is the robust mean
of the mocap samples over the view's dwell (``acquisition.calibration_dwell_s``), and
the samples' spread goes to the ``support_dwell`` stream (:meth:`Acquisition._dwell_pose`).

Units at this edge: degrees and seconds (``*_deg``, ``*_s``); poses in metres.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.camera import open_camera
from drivers.camera.base import Camera
from drivers.mocap import open_mocap
from drivers.mocap.base import Mocap
from drivers.opened import Opened
from drivers.stage import open_stage
from drivers.stage.base import MotionAborted, Stage
from drivers.world import SimClock, SimWorld
from labrig.live import LiveOptions, LiveWorker
from labrig.runlog import run_log
from rigcore import geometry as g
from rigcore.clock import MONOTONIC, Clock
from rigcore.config import RigConfig, to_dict
from rigcore.errors import ConfigError, DeviceError, DeviceTimeout, LabrigError, SessionError
from rigcore.streams import POSE_SUFFIXES
from rigcore.viewplan import calibration_views
from sessions import SessionWriter, open_session

log = logging.getLogger(__name__)

#: the ``support_dwell`` stream of a calibration session: one row per view, the statistics
#: of the support samples over its dwell (their robust mean is the frame's support pose)
DWELL_COLUMNS = {
    "index": "int", "start_host_time_s": "float", "end_host_time_s": "float", "samples": "int",
    "used": "int", "n_effective": "float", "position_std_m": "float", "rotation_std_rad": "float",
    "position_sem_m": "float", "rotation_sem_rad": "float",
}

# =========================================================================== trigger logic (pure)


@dataclass(frozen=True)
class Crossing:
    """The stage passed nominal angle ``nominal_deg`` (frame ``index``) at host time ``time_s``."""

    index: int
    nominal_deg: float
    time_s: float


def frame_count(sweep_deg: float, step_deg: float) -> int:
    """Frames of a sweep: one at each ``start + k * step`` in ``[start, start + sweep)``.

    360 / 0.84 is not whole: a full turn gives 429 frames (the last at 359.52 deg).
    A sweep that is a whole number of steps does not repeat its first view.
    """
    if not (sweep_deg > 0 and step_deg > 0):
        raise ValueError("sweep_deg and step_deg must be > 0")
    return int(math.ceil(sweep_deg / step_deg - 1e-9))


class CrossingDetector:
    """Finds when a turning stage passes ``start_deg + k * step_deg``, from its status samples.

    Feed it ``(host_time_s, position_deg)`` samples in time order; it returns the
    crossings between consecutive samples, with the crossing time interpolated
    linearly (the stage turns at constant speed between two status updates, a
    tenth of a second apart). Works in the positive direction of rotation.
    """

    def __init__(self, start_deg: float, step_deg: float, count: int, first_index: int = 0) -> None:
        if step_deg <= 0:
            raise ValueError("step_deg must be > 0")
        self.start_deg = float(start_deg)
        self.step_deg = float(step_deg)
        self.count = int(count)
        self.next_index = int(first_index)
        self.skipped = 0
        self._last: tuple[float, float] | None = None

    def nominal(self, index: int) -> float:
        return self.start_deg + index * self.step_deg

    @property
    def done(self) -> bool:
        return self.next_index >= self.count

    def feed(self, time_s: float, position_deg: float) -> list[Crossing]:
        out: list[Crossing] = []
        last = self._last
        self._last = (time_s, position_deg)
        if last is None:
            # angles already passed at the first sample cannot be timed: they are
            # skipped and counted (the runner starts from a run-up angle, so this
            # only happens when it is misused)
            while not self.done and self.nominal(self.next_index) <= position_deg:
                self.next_index += 1
                self.skipped += 1
            return out
        t0, p0 = last
        while not self.done:
            target = self.nominal(self.next_index)
            if not (p0 < target <= position_deg):
                break
            a = (target - p0) / (position_deg - p0)
            out.append(Crossing(self.next_index, target, t0 + a * (time_s - t0)))
            self.next_index += 1
        return out


class AngleTrack:
    """Recent stage samples, to give the stage angle at any recent host time.

    A status sample is stamped when it reaches the host, so each stamp carries
    a delay ``d_i >= 0`` (serial latency, thread scheduling). Without a known
    velocity the track interpolates linearly between samples. During the sweep
    the stage turns at a constant commanded velocity ``v``; then
    ``t_i - p_i / v = t0 + d_i`` and the sample with the smallest ``t_i - p_i / v``
    in a window around the query is the least delayed one, so
    ``p(t) = v (t - min_i (t_i - p_i / v))`` rejects late stamps however large
    (the "fastest sample" rule that NTP-style clock filters use). The window is
    short enough that a stage that runs slightly off its commanded speed adds
    no visible error.
    """

    def __init__(self, keep: int = 2000, velocity_deg_s: float | None = None,
                 window_s: float = 2.0) -> None:
        self._t: deque[float] = deque(maxlen=keep)
        self._p: deque[float] = deque(maxlen=keep)
        self.velocity_deg_s = velocity_deg_s
        self.window_s = float(window_s)

    def add(self, time_s: float, position_deg: float) -> None:
        if self._t and time_s <= self._t[-1]:
            return
        self._t.append(time_s)
        self._p.append(position_deg)

    @property
    def last_time_s(self) -> float:
        return self._t[-1] if self._t else -math.inf

    def _offset_s(self, time_s: float) -> float | None:
        t = np.array(self._t)
        p = np.array(self._p)
        near = np.abs(t - time_s) <= self.window_s
        if not near.any():
            return None
        return float(np.min(t[near] - p[near] / self.velocity_deg_s))

    def angle_at(self, time_s: float, max_extrapolation_s: float = 0.0) -> float | None:
        """Stage angle (deg) at host time ``time_s``; None outside the recorded span."""
        if not self._t:
            return None
        if not (self._t[0] - max_extrapolation_s <= time_s <= self._t[-1] + max_extrapolation_s):
            return None
        if self.velocity_deg_s:
            off = self._offset_s(time_s)
            if off is not None:
                return self.velocity_deg_s * (time_s - off)
        v, ok = g.interpolate_scalar(np.array(self._t), np.array(self._p), time_s, max_extrapolation_s)
        return float(v[0]) if ok[0] else None

    def time_at(self, angle_deg: float, near_s: float) -> float | None:
        """Host time (s) at which the stage passed ``angle_deg``, near host time ``near_s``.

        Only with a known velocity (the sweep); None otherwise.
        """
        if not self.velocity_deg_s:
            return None
        off = self._offset_s(near_s)
        return None if off is None else off + angle_deg / self.velocity_deg_s


# =========================================================================== the rig


@dataclass
class Rig:
    """Open devices of one rig, and the simulated world behind them (if any).

    ``clock`` is the host clock all three devices stamp with (the world's clock on a
    simulated rig). ``simulators`` holds, per device (``"stage"``, ``"camera"``,
    ``"mocap"``), the simulator the real driver talks to; empty on a real rig.
    """

    cfg: RigConfig
    stage: Stage
    camera: Camera
    mocap: Mocap
    world: SimWorld | None = None
    clock: Clock = MONOTONIC
    closers: list[Callable[[], None]] = field(default_factory=list)
    simulators: dict[str, Any] = field(default_factory=dict)

    def close(self) -> None:
        _close_all(self.closers)


def _close_all(closers: list[Callable[[], None]]) -> None:
    """Call every closer, newest first, whatever each raises; empties the list."""
    for close in reversed(closers):
        with contextlib.suppress(Exception):
            close()
    closers.clear()


#: NatNet packets per real second the simulated mocap may send on an accelerated clock:
#: beyond this a 2-core machine falls behind and poses at exposure time go missing
MAX_SIM_MOCAP_PACKETS_PER_S = 480.0


def _bounded_sim_mocap(cfg: RigConfig) -> RigConfig:
    """On an accelerated simulated clock, lower the simulated mocap rate to what the host keeps up with.

    ``rate_hz`` is in simulated seconds, so at time scale K the server sends
    ``K * rate_hz`` packets per real second. The rate is capped (never below 25 Hz) and
    ``max_gap_s`` widened to two frame periods if needed, so interpolation still works.
    """
    m, k = cfg.mocap, cfg.simulation.time_scale
    if m.driver != "simulated" or k * m.rate_hz <= MAX_SIM_MOCAP_PACKETS_PER_S:
        return cfg
    rate = max(25.0, MAX_SIM_MOCAP_PACKETS_PER_S / k)
    gap = max(m.max_gap_s, 2.0 / rate)
    return dataclasses.replace(cfg, mocap=dataclasses.replace(m, rate_hz=rate, max_gap_s=gap))


def uses_simulation(cfg: RigConfig) -> bool:
    return "simulated" in (cfg.stage.driver, cfg.camera.driver, cfg.mocap.driver)


def make_world(cfg: RigConfig):
    """The simulated lab of a rig configuration."""
    return SimWorld.from_config(cfg)


def open_rig(cfg: RigConfig, *, mocap_sink: Callable[[dict], object] | None = None,
             world: Any = None) -> Rig:
    """Open the three devices of ``cfg``; simulated ones share one world and its clock."""
    if world is None and uses_simulation(cfg):
        world = make_world(cfg)
    clock: Clock = world.clock if world is not None else MONOTONIC
    cfg = _bounded_sim_mocap(cfg)
    closers: list[Callable[[], None]] = []

    def opened(record: Opened) -> Opened:
        closers.append(record.close)
        return record

    opening = "stage"  # named on a failure, for the operator (PreflightError)
    try:
        stage = opened(open_stage(cfg.stage, world=world, clock=clock,
                                  trigger_step_deg=cfg.acquisition.step_deg))
        opening = "mocap"
        mocap = opened(open_mocap(cfg.mocap, world=world, clock=clock, on_sample=mocap_sink,
                                  simulation=cfg.simulation))
        opening = "camera"
        camera = opened(open_camera(cfg.camera, world=world, clock=clock,
                                    simulation=cfg.simulation))
    except BaseException as e:
        _close_all(closers)
        if isinstance(e, LabrigError):
            e.device = opening  # type: ignore[attr-defined]
        raise
    sims = {name: r.simulator for name, r in (("stage", stage), ("mocap", mocap),
                                              ("camera", camera)) if r.simulator is not None}
    return Rig(cfg, stage.device, camera.device, mocap.device, world, clock, closers, sims)


# =========================================================================== progress and stop


@dataclass
class Progress:
    """What the progress display shows; updated once per frame."""

    done: int = 0
    total: int = 0
    angle_deg: float = float("nan")
    rate_hz: float = 0.0
    dropped: int = 0
    target_tracked: bool = True
    support_tracked: bool = True
    message: str = ""
    #: the live worker's part of the line (``labrig acquire --live``), empty without one
    live: str = ""


class StopRequest:
    """Set by a signal handler (Ctrl-C, SIGTERM) or a test; the runner checks it between frames."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def set(self, reason: str) -> None:
        if not self._event.is_set():
            self.reason = reason
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()


@dataclass
class AcquisitionSummary:
    """What a run did."""

    path: Path
    status: str
    reason: str
    frames: int
    expected: int
    dropped_frames: int
    flagged_frames: int
    wall_time_s: float
    #: frames in the session, this run's and earlier runs' (``--resume`` makes sense only when > 0)
    recorded_frames: int = 0
    #: the run was stopped by the operator (Ctrl-C, SIGTERM), not by a device fault
    stopped_by_user: bool = False
    #: what the live worker did (``--live``; :class:`labrig.live.LiveSummary`), else None
    live: Any = None
    #: the run recorded the frames ``--frames`` asked for and the session's plan has more:
    #: interrupted as asked (resumable), not by a fault
    stopped_as_asked: bool = False


class PreflightError(DeviceError):
    """A device failed the pre-flight check: nothing was written.

    ``check`` names what failed (``stage``, ``mocap``, ``camera``, or ``open``
    for a device that could not be opened); the message says what to do.
    """

    def __init__(self, check: str, message: str) -> None:
        self.check = check
        super().__init__(
            f"pre-flight check failed ({check}): {message}\nnothing was recorded and no session "
            "folder was created; run 'labrig doctor' (with the same --config) to check every device"
        )


# =========================================================================== recording helpers


def _pose_columns(prefix: str, T: np.ndarray | None, valid: bool) -> dict[str, Any]:
    if T is None or not valid:
        row = {f"{prefix}_{k}": float("nan") for k in POSE_SUFFIXES}
    else:
        t, q = g.to_quat_xyzw(T)
        row = {f"{prefix}_{k}": float(v) for k, v in zip(POSE_SUFFIXES, [*t, *q], strict=True)}
    row[f"{prefix}_valid"] = bool(valid)
    return row


class _Recorder:
    """Serialises writes from the device threads and the runner into one session writer."""

    def __init__(self, writer: Any = None) -> None:
        # None during the pre-flight: device samples are dropped until the session exists
        self.writer = writer
        self.lock = threading.Lock()
        self.mocap_stream = None
        self.stage_stream = None
        self.truth = None
        self.sink_errors = 0

    def mocap_sink(self, row: dict) -> None:
        with self.lock:
            if self.mocap_stream is not None and not self.writer.closed:
                try:
                    self.mocap_stream.append(row)
                except (SessionError, ValueError, OSError):
                    self.sink_errors += 1

    def stage_sample(self, s: Any) -> None:
        with self.lock:
            if self.stage_stream is not None and not self.writer.closed:
                try:
                    self.stage_stream.append(s.stream_row())
                except (SessionError, ValueError, OSError):
                    self.sink_errors += 1

    def frame(self, index: int, image: np.ndarray, row: dict[str, Any],
              truth_row: dict[str, Any] | None) -> None:
        with self.lock:
            rel = self.writer.write_image(index, image)
            self.writer.append_frame({**row, "index": index, "image": rel})
            if truth_row is not None and self.truth is not None:
                self.truth.append({**truth_row, "index": index})


def _truth_row(world: Any, frame: Any) -> dict[str, Any] | None:
    """The exact state behind a simulated frame (hidden truth, recorded apart)."""
    if world is None:
        return None
    rec = world.render_record(frame.counter)
    if rec is None:
        return None
    t, q = g.to_quat_xyzw(rec.T_cam_model)
    row = {"camera_frame_counter": int(frame.counter), "exposure_time_s": rec.exposure_mid_s,
           "angle_deg": math.degrees(rec.stage_angle_rad)}
    row.update({k: float(v) for k, v in zip(POSE_SUFFIXES, [*t, *q], strict=True)})
    return row


# =========================================================================== the sweep


class Acquisition:
    """One acquisition run: a sweep or a calibration set, into one session folder.

    The class holds the run's state; :meth:`run` does the work. Tests call it
    directly; ``labrig acquire`` is a thin shell over it.
    """

    def __init__(self, cfg: RigConfig, out: str | Path, *, plan: str = "sweep", images: int = 30,
                 resume: bool = False, stop: StopRequest | None = None,
                 on_progress: Callable[[Progress], None] | None = None,
                 prompt: Callable[[str], None] | None = None, world: Any = None,
                 max_frames: int | None = None, live: LiveOptions | None = None,
                 live_bar: bool = False) -> None:
        if plan not in ("sweep", "calibration"):
            raise ValueError(f"plan must be 'sweep' or 'calibration', got {plan!r}")
        # the session records the mocap rate actually simulated (see _bounded_sim_mocap)
        self.cfg = _bounded_sim_mocap(cfg)
        self.out = Path(out)
        self.plan = plan
        self.images = int(images)
        self.resume = resume
        self.stop = stop or StopRequest()
        self.on_progress = on_progress or (lambda p: None)
        self.prompt = prompt
        self.world = world
        self.max_frames = max_frames
        # live pose (a sweep only): the options given, else the rig configuration's live:
        self.live_options = live if live is not None else LiveOptions.from_config(cfg.live)
        if live is None and resume and not self.live_options.enabled:
            # --resume goes on with the live methods the interrupted run had
            self.live_options = LiveOptions.recorded(Path(out)) or self.live_options
        self.live_bar = live_bar
        self.live: LiveWorker | None = None
        self.progress = Progress()
        self.rig: Rig | None = None
        self.writer: Any = None
        self._flagged = 0
        # a frame taken for a crossing whose exposure the stage track does not reach yet
        self._pending_frame: tuple[int, Any] | None = None
        #: the camera frame whose dropped_before is counted in progress.dropped: triggers that
        #: fall in one gap share the frame after it, and its drops are counted once
        self._drops_counted_at: int | None = None
        self._preflight_notes: list[str] = []
        self._dwell_stream: Any = None  # the support_dwell stream (calibration plans)

    # ------------------------------------------------------------------ session
    def _open_session(self) -> tuple[Any, int]:
        if self.resume:
            if self.world is None and uses_simulation(self.cfg):
                self.world = _resumed_world(self.cfg, self.out)
            w = SessionWriter.resume(self.out)
            return w, w.last_index + 1
        meta = {
            "kind": self.plan,
            "rig": to_dict(self.cfg),
            "target": self.cfg.target,
            "image_format": self.cfg.camera.image_format,
            "metadata": {"plan": self.plan, "simulated": uses_simulation(self.cfg)},
        }
        return SessionWriter.create(self.out, meta), 0

    # ------------------------------------------------------------------ run
    def run(self) -> AcquisitionSummary:
        """Record the session; never raises for a device fault once the session exists.

        Raises :class:`PreflightError` (a :class:`DeviceError`) when a device fails its
        pre-flight check, and :class:`ConfigError` for a configuration the devices
        refuse: in both cases nothing was written. A resume of a session that another
        writer has open raises :class:`SessionError` before any device is opened.
        """
        t_wall = time.perf_counter()
        if self.resume:
            # refused before the pre-flight opens the devices, which the process that is
            # recording the session may be using (SessionWriter.resume refuses it again)
            SessionWriter.check_no_writer(self.out)
        live_methods = self.live_options.check() \
            if self.plan == "sweep" and self.live_options.enabled else []
        rec = _Recorder()
        self.rig = self.preflight(rec)
        if self.stop.is_set():  # Ctrl-C during the pre-flight: nothing to record
            self.rig.close()
            raise KeyboardInterrupt(self.stop.reason)
        try:
            self.writer, first = self._open_session()
        except BaseException:
            self.rig.close()
            raise
        rec.writer = self.writer
        logs = contextlib.ExitStack()
        with contextlib.suppress(OSError):  # a log that cannot be written loses no frame
            logs.enter_context(run_log(self.out, "acquire"))
        # after the log file exists, so that the session's log says what was checked
        log.info("pre-flight passed: %s", "; ".join(self._preflight_notes))
        log.info("session %s %s at frame %d (plan %s, config %s)", self.out,
                 "resumed" if self.resume else "created", first, self.plan, self.cfg.name)
        full = frame_count(self.cfg.acquisition.sweep_deg, self.cfg.acquisition.step_deg) \
            if self.plan == "sweep" else self.images
        planned = self._planned_frames(full)
        # --frames bounds this run; the session is complete only when its plan is recorded
        total = planned if self.max_frames is None else min(planned, first + self.max_frames)
        self.progress.total = total
        self.progress.done = first
        status, reason = "complete", ""
        frames_before = first
        by_user = False
        cut_by_frames = False  # --frames ended the run as asked: the live backlog is finished
        try:
            with rec.lock:
                rec.mocap_stream = self.writer.stream("mocap")
                rec.stage_stream = self.writer.stream("stage")
            rig = self.rig
            if rig.world is not None:
                rec.truth = self.writer.truth_table("frames")
                self.writer.write_truth("world", rig.world.truths())
            self._record_identities(rig)
            if live_methods:
                self._start_live(live_methods)
            if first < total:
                if self.plan == "sweep":
                    self._sweep(rig, rec, first, total)
                else:
                    self._calibration(rig, rec, first, total)
            if self.stop.is_set():
                status, reason, by_user = "interrupted", self.stop.reason, True
            elif self.progress.done < total:
                status, reason = "interrupted", self.progress.message or "stopped early"
            elif self.progress.done < planned:
                cut_by_frames = True
                status, reason = "interrupted", (
                    f"stopped after the {self.max_frames} frames --frames asked for: "
                    f"{planned - self.progress.done} of the session's {planned} remain; "
                    "record them with --resume")
        except KeyboardInterrupt:
            status, reason, by_user = "interrupted", "interrupted by the user (Ctrl-C)", True
        except (LabrigError, OSError) as e:
            log.exception("the acquisition stopped on a fault")
            status, reason = "interrupted", f"{type(e).__name__}: {e}"
        finally:
            stop_note = self._safe_stop_stage()
            if stop_note:
                reason = f"{reason}; {stop_note}" if reason else stop_note
            if self.rig is not None:
                dropped = self._camera_dropped()
                with contextlib.suppress(Exception):
                    self.writer.update_meta(metadata={
                        "plan": self.plan, "simulated": uses_simulation(self.cfg),
                        "mocap_stats": _mocap_stats(self.rig.mocap),
                        "camera_dropped_frames": dropped,
                        "sink_errors": rec.sink_errors,
                    })
                self.rig.close()
            with rec.lock:
                self.writer.close(status, reason)
            log.info("session %s closed %s%s: %d frames of %d", self.out, status,
                     f" ({reason})" if reason else "", self.progress.done, total)
            live = self._finish_live(status != "complete" and not cut_by_frames)
            logs.close()
        return AcquisitionSummary(
            self.out, status, reason, self.progress.done - frames_before, total - frames_before,
            self.progress.dropped, self._flagged, time.perf_counter() - t_wall,
            recorded_frames=self.progress.done, stopped_by_user=by_user, live=live,
            stopped_as_asked=cut_by_frames,
        )

    def _planned_frames(self, full: int) -> int:
        """The frames the session plans: a new session records its plan (the plan's frames,
        or fewer with ``--frames``) in ``metadata.planned_frames``; a resumed one reads it
        back (the full plan for a session recorded before it was kept)."""
        if not self.resume:
            planned = full if self.max_frames is None else min(full, int(self.max_frames))
            self.writer.update_meta(metadata={"planned_frames": planned})
            return planned
        recorded = (self.writer.meta.metadata or {}).get("planned_frames")
        try:
            planned = int(recorded)
        except (TypeError, ValueError):
            return full
        return planned if 0 < planned <= full else full

    # ------------------------------------------------------------------ live pose
    def _start_live(self, methods: list[str]) -> None:
        """Start the live worker (after the session records the camera): a failure is a warning."""
        try:
            self.live = LiveWorker(self.out, methods, self.live_options)
        except (OSError, RuntimeError) as e:
            log.warning("the live worker could not be started (%s): recording without it", e)
            return
        self.writer.update_meta(metadata={"live": self.live_options.to_dict()})

    def _finish_live(self, interrupted: bool) -> Any:
        """After the session is closed: the worker finishes the backlog (or stops, if the run did)."""
        if self.live is None:
            return None
        summary = self.live.finish(stop=self.stop.is_set, interrupted=interrupted,
                                   bar=self.live_bar)
        self.progress.live = self.live.status_text()
        return summary

    # ------------------------------------------------------------------ pre-flight
    def preflight(self, rec: _Recorder | None = None) -> Rig:
        """Open every device and check it, writing nothing; the open rig on success.

        Checks, in order: the stage identifies itself, reports no fault, and is homed
        or may be homed (a sweep); the mocap tracks the target and the support (a
        calibration set: the support); the camera delivers a frame. On a failure
        every device is closed again and :class:`PreflightError` says which check
        failed and why (a :class:`ConfigError` is passed on as it is).
        """
        if self.resume and self.world is None and uses_simulation(self.cfg):
            self.world = _resumed_world(self.cfg, self.out)
        log.info("pre-flight: opening the devices (stage %s, camera %s, mocap %s)",
                 self.cfg.stage.driver, self.cfg.camera.driver, self.cfg.mocap.driver)
        self.progress.message = "pre-flight: opening the devices"
        self.on_progress(self.progress)
        sink = rec.mocap_sink if rec is not None else None
        try:
            rig = open_rig(self.cfg, mocap_sink=sink, world=self.world)
        except ConfigError:
            raise
        except (LabrigError, OSError) as e:
            raise PreflightError(getattr(e, "device", "opening the devices"),
                                 f"{type(e).__name__}: {e}") from e
        check = "stage"
        try:
            self._check_stage(rig)
            check = "mocap"
            self._check_mocap(rig)
            check = "camera"
            self._check_camera(rig)
        except BaseException as e:
            rig.close()
            if isinstance(e, ConfigError) or not isinstance(e, (LabrigError, OSError)):
                raise
            raise PreflightError(check, f"{type(e).__name__}: {e}") from e
        return rig

    def _camera_dropped(self) -> int:
        try:
            return int(self.rig.camera.dropped)
        except Exception:
            return -1

    def _safe_stop_stage(self) -> str:
        """Stop the stage first, whatever happened; a stage that does not answer is stopped
        hard. Returns "" when it stopped, else what to tell the operator (it is logged and
        goes into the session's reason: the stage may still be turning)."""
        if self.rig is None or self.rig.stage is None:
            return ""
        try:
            self.rig.stage.stop(immediate=False)
            return ""
        except Exception as e:
            log.warning("the profiled stop of the stage failed (%s: %s); stopping it hard",
                        type(e).__name__, e)
            first = e
        try:
            self.rig.stage.stop(immediate=True)
            return ""
        except Exception as e:
            note = (f"the stage could not be stopped ({type(first).__name__}: {first}; then "
                    f"{type(e).__name__}: {e}): it may still be turning, stop it by hand or "
                    "switch off its controller")
            log.error(note)
            return note

    def _record_identities(self, rig: Rig) -> None:
        devices: dict[str, Any] = {}
        for name, dev in (("stage", rig.stage), ("camera", rig.camera)):
            try:
                ident = dev.identify()
                devices[name] = {k: v for k, v in vars(ident).items()
                                 if isinstance(v, (str, int, float, bool))}
            except Exception as e:  # identity is metadata: a failure is recorded, not fatal
                devices[name] = {"error": str(e)}
        m = rig.mocap.identify()
        devices["mocap"] = {"server": m.server, "version": m.version,
                            "server_app": m.server_app, "bodies": dict(m.bodies)}
        camera_model = rig.camera.camera_model
        self.writer.update_meta(devices=devices, camera=camera_model.to_dict())

    # ------------------------------------------------------------------ checks
    def _check_stage(self, rig: Rig) -> None:
        """The stage answers who it is, reports no fault, and is homed or may be homed (sweeps)."""
        ident = rig.stage.identify()
        st = rig.stage.status()
        self._note(f"stage {ident.model} serial {ident.serial_number}, "
                   f"{'homed' if st.homed else 'not homed'} at {st.position_deg:.3f} deg")
        if st.fault:
            raise DeviceError(
                f"the stage reports a fault ({st.fault}): check that nothing blocks the platter "
                "and the cable to the stage, then power-cycle the controller")
        if self.plan == "sweep" and not st.homed and not self.cfg.stage.allow_homing:
            raise DeviceError(
                "the stage is not homed and stage.allow_homing is false: home it by hand (or "
                "set allow_homing: true), then run again")

    def _check_mocap(self, rig: Rig) -> None:
        """Both bodies are tracked (a calibration set needs the support only), within mocap.timeout_s."""
        bodies = [("target", self.cfg.mocap.target_body), ("support", self.cfg.mocap.support_body)]
        if self.plan == "calibration":
            bodies = bodies[1:]
        for role, body in bodies:
            deadline = time.monotonic() + self.cfg.mocap.timeout_s
            while True:
                p = rig.mocap.pose_at(body, rig.clock.now())
                if p.valid:
                    break
                if time.monotonic() > deadline:
                    raise DeviceError(
                        f"mocap: the {role} body {body!r} is not tracked ({p.reason}). Check that "
                        "its markers are visible and that the rigid body is defined in Motive "
                        f"under the name set in mocap.{role}_body"
                    )
                time.sleep(0.02)
            self._note(f"mocap {role} body {body!r} tracked")

    def _check_camera(self, rig: Rig) -> None:
        """The camera's intrinsics read (its factory file), and it streams: one frame in time."""
        model = rig.camera.camera_model
        sim = rig.simulators.get("camera")
        if sim is not None:  # the simulated ZED: the calibration plan shows the marker field
            sim.set_scene("calibration" if self.plan == "calibration" else "target")
        rig.camera.start()
        f = rig.camera.frame_after(rig.clock.now(), timeout_s=self.cfg.camera.frame_timeout_s)
        self._note(f"camera {model.width}x{model.height} (fx {model.fx:.1f} px), frame "
                   f"{f.counter} received")

    def _note(self, text: str) -> None:
        log.info("pre-flight: %s", text)
        self._preflight_notes.append(text)

    def _home_if_needed(self, rig: Rig) -> None:
        st = rig.stage.status()
        if st.homed:
            return
        if not self.cfg.stage.allow_homing:
            raise DeviceError(
                "the stage is not homed and stage.allow_homing is false: home it by hand (or "
                "set allow_homing: true), then run again"
            )
        log.info("homing the stage")
        self.progress.message = "homing the stage"
        self.on_progress(self.progress)
        # Ctrl-C ends the wait (MotionAborted) and the sweep's cleanup stops the stage
        rig.stage.home(abort=self.stop.is_set)

    # ------------------------------------------------------------------ sweep
    def _sweep(self, rig: Rig, rec: _Recorder, first: int, total: int) -> None:
        """Home if needed, move to the start, then turn at constant speed and take a frame
        at every crossing (the stage's status stream drives it). Ctrl-C / SIGTERM end the
        homing and the move to the start too (not only the sweep); whatever ends it, the
        stage is stopped, and a stop that fails is logged."""
        a = self.cfg.acquisition
        stage = rig.stage
        stage.enable()
        stream = None
        try:
            self._home_if_needed(rig)
            if self.stop.is_set():
                return
            with contextlib.suppress(Exception):
                stage.check_trigger_step(a.step_deg)
            det = CrossingDetector(a.start_deg, a.step_deg, total, first_index=first)
            # run-up: reach full speed before the first trigger angle
            runup_deg = a.speed_deg_s ** 2 / (2 * a.acceleration_deg_s2) + max(0.5 * a.speed_deg_s, 0.5)
            start_pos = det.nominal(first) - runup_deg
            self.progress.message = f"moving to the start angle {start_pos:.2f} deg"
            self.on_progress(self.progress)
            stage.set_velocity(max(a.speed_deg_s, min(10.0, stage.max_velocity_deg_s)))
            stage.set_acceleration(a.acceleration_deg_s2)
            stage.move_to(start_pos, timeout_s=_motion_timeout_s(abs(start_pos) + 360.0, 5.0),
                          abort=self.stop.is_set)
            if a.settle_s > 0:
                _sleep_host(rig, a.settle_s)
            if self.stop.is_set():
                return
            stream = stage.status_stream()
            self._turn(rig, rec, stream, det, first, total)
        except MotionAborted:
            return  # Ctrl-C while homing or moving to the start: run() records why
        finally:
            if stream is not None:
                stream.close()
            try:
                stage.stop(immediate=False)
            except Exception as e:  # run() stops it hard and says so when that fails too
                log.warning("stopping the stage after the sweep failed: %s: %s",
                            type(e).__name__, e)

    def _turn(self, rig: Rig, rec: _Recorder, stream: Any, det: CrossingDetector, first: int,
              total: int) -> None:
        """The sweep proper: turn at constant speed, a frame at every crossing.

        It watches the stage as well as the frames (a controller may stop the motion
        without a fault bit: its front panel, another program, a stall its driver sees):
        it ends with a :class:`DeviceError` when the stage reports no motion after the
        run-up, when the position stops advancing for ``stage.timeout_s``, when the
        driver reports a fault found off this thread, or when the sweep outlasts twice
        its planned duration plus 30 s (host clock)."""
        a = self.cfg.acquisition
        stage = rig.stage
        pending: deque[Crossing] = deque()
        timeout_s = self.cfg.stage.timeout_s
        t_rate0, n_rate0 = time.perf_counter(), self.progress.done
        stage.set_velocity(a.speed_deg_s)
        stage.move_velocity(a.speed_deg_s)
        try:
            v_deg_s = float(stage.motion_params().velocity_deg_s) or a.speed_deg_s
        except Exception:
            v_deg_s = a.speed_deg_s
        # run-up samples are not at constant speed: the track starts at full speed
        track = AngleTrack(velocity_deg_s=v_deg_s)
        t_go = rig.clock.now()
        accel_end_s = t_go + a.speed_deg_s / a.acceleration_deg_s2
        # the motion is judged from a little after the run-up (status stamps lag)
        watch_from_s = accel_end_s + 0.5
        sweep_s = (a.step_deg * (total - first) + 2.0 * a.speed_deg_s) / a.speed_deg_s
        deadline_s = t_go + 2.0 * sweep_s + 30.0
        # the position must advance by a quarter of what the speed gives in timeout_s
        min_advance_deg = 0.25 * a.speed_deg_s * timeout_s
        last_pos, last_pos_t = None, t_go
        self.progress.message = "sweeping"
        last_sample_s = time.monotonic()
        last_asked_s = -math.inf
        while not det.done or pending:
            if self.stop.is_set():
                return
            # what is left of timeout_s since the last sample (a wake-up without a fault
            # must not start the wait over)
            s = stream.get(timeout_s=max(0.05, timeout_s - (time.monotonic() - last_sample_s)))
            if s is None:
                # the driver wakes the stream when it finds a fault (a lost connection):
                # that fault, in the driver's words, comes before any silence
                stage.raise_pending()
                if time.monotonic() - last_sample_s < timeout_s:
                    continue
                # a silent stream is asked once before it is called a silence: a host that
                # held this process back can leave a live stage's samples unread (once in a
                # while only: a stage that answers but streams nothing is still a fault)
                silence = f"the stage sent no status for {timeout_s} s during the sweep"
                keeps = "; the session keeps every frame recorded so far"
                if time.monotonic() - last_asked_s < 10.0 * timeout_s:
                    raise DeviceTimeout(
                        f"{silence}, again: it answers requests but its status stream "
                        f"stopped; check its controller's settings and cable{keeps}")
                last_asked_s = time.monotonic()
                try:
                    stage.status()
                except DeviceError as e:
                    raise DeviceTimeout(
                        f"{silence} and did not answer a status request ({type(e).__name__}: "
                        f"{e}): check its cable and power{keeps}") from e
                last_sample_s = time.monotonic()  # it answered: its reply is in the stream
                continue
            last_sample_s = time.monotonic()
            rec.stage_sample(s)
            # a fault the driver found off this thread (lost connection, garbled
            # message, a stall its watchdog saw) ends the sweep now, in its own words
            stage.raise_pending()
            if s.fault:
                raise DeviceError(f"the stage reports a fault: {s.fault}")
            if s.host_time_s >= watch_from_s:
                if not s.moving:
                    raise DeviceError(
                        f"the stage stopped turning at {s.position_deg:.2f} deg during the "
                        "sweep without reporting a fault (stopped from its front panel or "
                        "by another program, or stalled): check it, then resume the "
                        "session with --resume; every frame recorded so far is kept")
                if last_pos is None or abs(s.position_deg - last_pos) >= min_advance_deg:
                    last_pos, last_pos_t = s.position_deg, s.host_time_s
                elif s.host_time_s - last_pos_t > timeout_s:
                    raise DeviceError(
                        f"the stage reports motion but its position stayed at "
                        f"{s.position_deg:.3f} deg for {s.host_time_s - last_pos_t:.1f} s "
                        "during the sweep (stalled, or its encoder is not counting): check "
                        "it, then resume the session with --resume")
            if s.host_time_s > deadline_s:
                raise DeviceTimeout(
                    f"the sweep has taken {s.host_time_s - t_go:.0f} s, twice its planned "
                    f"{sweep_s:.0f} s and more: the stage turns too slowly or the frames do "
                    "not come; every frame recorded so far is kept")
            if s.host_time_s >= accel_end_s:
                track.add(s.host_time_s, s.position_deg)
            pending.extend(det.feed(s.host_time_s, s.position_deg))
            while pending:
                c = pending[0]
                done = self._take_sweep_frame(rig, rec, c, track)
                if not done:
                    break  # the stage track does not yet reach the exposure time
                pending.popleft()
                self.progress.done = c.index + 1
                dt = time.perf_counter() - t_rate0
                self.progress.rate_hz = (self.progress.done - n_rate0) / dt if dt > 0 else 0.0
                self.on_progress(self.progress)
                if self.stop.is_set():
                    return

    def _take_sweep_frame(self, rig: Rig, rec: _Recorder, c: Crossing, track: AngleTrack) -> bool:
        """Take (once) and record the frame of crossing ``c``; False while the angle is not known yet."""
        # the crossing time from the least-delayed samples around it (not the raw stamps)
        t_cross = track.time_at(c.nominal_deg, c.time_s)
        t_cross = c.time_s if t_cross is None else min(t_cross, c.time_s)
        if self._pending_frame is not None and self._pending_frame[0] == c.index:
            frame = self._pending_frame[1]
        else:
            frame = rig.camera.frame_after(t_cross, timeout_s=self.cfg.camera.frame_timeout_s)
            self._pending_frame = (c.index, frame)
        if track.last_time_s < frame.host_time_s + min(track.window_s, 0.5):
            return False  # wait for samples after the exposure: they bound its angle
        angle = track.angle_at(frame.host_time_s)
        self._write_frame(rig, rec, c.index, frame, c.nominal_deg, angle, t_cross)
        self._pending_frame = None
        return True

    def _write_frame(self, rig: Rig, rec: _Recorder, index: int, frame: Any,
                     nominal_deg: float | None, angle_deg: float | None, trigger_s: float,
                     support_dwell: tuple[float, float] | None = None) -> None:
        t_exp = frame.host_time_s
        flags = []
        if frame.dropped_before:
            flags.append("dropped_frames")
            if frame.counter != self._drops_counted_at:
                self._drops_counted_at = frame.counter
                self.progress.dropped += int(frame.dropped_before)
        row: dict[str, Any] = {
            "nominal_angle_deg": float("nan") if nominal_deg is None else nominal_deg,
            "angle_deg": float("nan") if angle_deg is None else angle_deg,
            "trigger_host_time_s": trigger_s,
            "exposure_host_time_s": t_exp,
            "camera_frame_counter": int(frame.counter),
        }
        if angle_deg is None and nominal_deg is not None:
            flags.append("angle_unknown")
        for role, body in (("target", self.cfg.mocap.target_body),
                           ("support", self.cfg.mocap.support_body)):
            mean = None
            if role == "support" and support_dwell is not None:
                mean = self._dwell_pose(rig, rec, index, *support_dwell)
            if mean is not None:  # a calibration view: the mean over its dwell
                row.update(_pose_columns(role, mean.T, True))
                self.progress.support_tracked = True
                continue
            p = self._pose_at_exposure(rig, body, t_exp)
            row.update(_pose_columns(role, p.T_world_body, p.valid))
            setattr(self.progress, f"{role}_tracked", bool(p.valid))
            if not p.valid:
                flags.append(f"{role}_untracked")
        row["flags"] = flags
        if flags:
            self._flagged += 1
        rec.frame(index, frame.image, row, _truth_row(rig.world, frame))
        if self.live is not None:
            # never blocks: a full queue leaves it for the backlog
            self.live.offer(index, frame.image)
            self.progress.live = self.live.status_text()
        if np.isfinite(row["angle_deg"]):
            self.progress.angle_deg = row["angle_deg"]

    def _pose_at_exposure(self, rig: Rig, body: str, t_exp: float) -> Any:
        """The mocap pose at the exposure time; waits (bounded) for samples after it to arrive."""
        now = time.monotonic()
        deadline = now + min(1.0, self.cfg.mocap.timeout_s)
        # a stream that stopped (server or network down) delivers nothing new: its frames are
        # flagged after this long without a new sample, not after the whole bound (two bodies
        # a frame, and the camera's ring buffer holds a quarter of a second)
        stalled_s = max(0.1, 10.0 / self.cfg.mocap.rate_hz)
        last_ext, progress_t, checked_t = None, now, now
        while True:
            p = rig.mocap.pose_at(body, t_exp)
            now = time.monotonic()
            if p.valid or now > deadline:
                return p
            if now - checked_t > 0.5 * stalled_s:
                # this thread was not scheduled for a while (a loaded host): the stream's
                # silence is measured from now, not charged to the mocap
                progress_t = now
            checked_t = now
            # the exposure is after the last tracked sample and no sample says tracking was
            # lost: the samples after it have not arrived yet (the clock being past it says
            # nothing of the samples: a host that holds the receiving thread back delays them)
            waiting = p.extrapolated_s > 0 and p.reason != "tracking lost"
            if rig.clock.now() >= t_exp + self.cfg.mocap.max_gap_s and not waiting:
                return p  # samples past the exposure give no pose: a real gap
            if last_ext is None or p.extrapolated_s < last_ext:
                last_ext, progress_t = p.extrapolated_s, now  # a newer sample came
            elif now - progress_t > stalled_s:
                return p  # no new sample for a while: the stream stopped, not late
            time.sleep(0.002)

    # ------------------------------------------------------------------ calibration set
    def _calibration(self, rig: Rig, rec: _Recorder, first: int, total: int) -> None:
        world = rig.world
        poses = world.calibration_support_poses(total) if world is not None else None
        views = calibration_views(total)  # what the operator of a real rig is asked for
        markers = _marker_positions(rig)
        if markers is not None:
            self.writer.update_meta(metadata={"plan": "calibration", "markers_world_m": markers})
        for i in range(first, total):
            if self.stop.is_set():
                return
            self.progress.message = f"calibration view {i + 1} of {total}"
            if poses is not None:
                world.move_support(poses[i])
            elif self.prompt is not None:
                self.prompt(f"Move the camera to view {i + 1} of {total} ({views[i].instruction()}), "
                            "keep it still, then press Enter")
            # let the mocap see the new placement for a few frames before the dwell starts
            _sleep_host(rig, max(0.1, 5.0 / self.cfg.mocap.rate_hz))
            t = rig.clock.now()
            frame = rig.camera.frame_after(t, timeout_s=self.cfg.camera.frame_timeout_s)
            # the view's dwell: from t on, calibration_dwell_s long and past the exposure
            t_end = max(t + self.cfg.acquisition.calibration_dwell_s,
                        frame.host_time_s + 3.0 / self.cfg.mocap.rate_hz)
            _sleep_host(rig, t_end - rig.clock.now() + self.cfg.mocap.max_gap_s)
            self._write_frame(rig, rec, i, frame, None, None, t, support_dwell=(t, t_end))
            self.progress.done = i + 1
            self.on_progress(self.progress)

    def _dwell_pose(self, rig: Rig, rec: _Recorder, index: int, t0: float, t1: float) -> Any:
        """The support pose of a calibration view: the robust mean of its dwell's samples.

        The camera is held still over the dwell, and the mocap's white jitter (0.03 deg per
        sample on the simulated rig) averages down as one over the square root of the
        samples; what the samples share (the systematic error of that placement) stays, and
        the calibration states it apart (``SolveOptions.mocap_*_systematic_*``). The mean's
        standard error, from the samples' spread and serial correlation
        (:func:`rigcore.geometry.robust_mean_pose`), is recorded in the ``support_dwell``
        stream, one row per view, for ``labrig calibrate`` to propagate. None (and the pose
        at the exposure is taken instead) when fewer than 3 samples were tracked.
        """
        body = self.cfg.mocap.support_body
        try:
            times, T = rig.mocap.samples_between(body, t0, t1)
        except (KeyError, ValueError, LabrigError):
            return None
        if len(times) < 3:
            return None
        pm = g.robust_mean_pose(T)
        with rec.lock:
            if self._dwell_stream is None:
                self._dwell_stream = self.writer.stream("support_dwell", DWELL_COLUMNS)
            self._dwell_stream.append({
                "index": index, "start_host_time_s": t0, "end_host_time_s": t1,
                "samples": pm.n_samples, "used": pm.n_used, "n_effective": pm.n_effective,
                "position_std_m": float(np.sqrt(np.mean(pm.position_std_m ** 2))),
                "rotation_std_rad": float(np.sqrt(np.mean(pm.rotation_std_rad ** 2))),
                "position_sem_m": pm.position_sem_m, "rotation_sem_rad": pm.rotation_sem_rad})
        return pm


def _resumed_world(cfg: RigConfig, session_path: Path) -> Any:
    """A simulated world whose clock continues after everything a session recorded.

    A new world's clock would start at zero, and the resumed session's host times
    would go backwards; a real rig's monotonic clock does not (within one boot).
    """
    s = open_session(session_path)
    t_last = 0.0
    for col in ("trigger_host_time_s", "exposure_host_time_s"):
        if col in s.frames and len(s.frames):
            t_last = max(t_last, float(np.nanmax(s.frames[col].to_numpy(dtype=float))))
    for name in s.stream_names():
        df = s.stream(name)
        if "host_time_s" in df and len(df):
            t_last = max(t_last, float(np.nanmax(df["host_time_s"].to_numpy(dtype=float))))
    clock = SimClock(cfg.simulation.time_scale, start_s=t_last + 1.0)
    return SimWorld.from_config(cfg, clock=clock)


def _marker_positions(rig: Rig) -> list[list[float]] | None:
    """Marker-field positions measured by the mocap (labeled markers), world frame, metres."""
    try:
        pts = rig.mocap.labeled_markers()
    except Exception:
        return None
    if pts is None or len(pts) == 0:
        return None
    return [[float(v) for v in p] for p in np.asarray(pts, dtype=float).reshape(-1, 3)]


def _mocap_stats(m: Any) -> dict[str, Any]:
    try:
        st = m.stats()
        return {k: v for k, v in vars(st).items() if isinstance(v, (int, float, str, bool))}
    except Exception:
        return {}


def _sleep_host(rig: Rig, dt_s: float) -> None:
    """Sleep ``dt_s`` seconds of the rig's host clock (simulated seconds on the simulated rig)."""
    rig.clock.sleep(dt_s)


def _motion_timeout_s(distance_deg: float, speed_deg_s: float) -> float:
    return 10.0 + 2.0 * distance_deg / max(speed_deg_s, 1e-6)
