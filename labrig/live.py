"""Live pose during acquisition (``labrig acquire --live``): a worker process beside the sweep.

The acquisition thread hands the worker frame INDICES: after it has written a frame's
image and row it does a non-blocking put on a bounded queue (:meth:`LiveWorker.offer`);
when the queue is full the frame is left for the backlog and counted, so triggering never
waits on the live work. The pixels it has just written go into a ring of shared-memory
slots (:mod:`labrig.frame_ring`, a put that never waits either), so that the worker need
not decode the frame's PNG again (about 40 ms of a core per 1080p frame; its idle helpers
read the files: at ``SCHED_IDLE`` one could be starved while holding the ring's lock). The worker
(:func:`live_main`, a spawned process at a lower CPU priority, one thread) reads each
frame from the session with the :mod:`sessions` reader (its pixels from the ring while it
holds them: the same pixels, the PNG is lossless) and runs the initializers through
exactly the code
``labrig process`` uses (:class:`labrig.process.Processing`,
:func:`labrig.process.run_frame`): the same ``results/<method>/`` format, the same
parameters (with a calibration, its corrected camera model, recorded in the session as
``labrig process --calibration`` records it: ``results/calibration.yaml``), the same
resumability, so that ``labrig process`` afterwards finds nothing to do. The worker writes
nothing else: never the recorded data.

A worker that has fallen behind runs the newest frame it has been handed and leaves the
older ones to the backlog (:func:`newest_first`): its results and the progress line are
about the view being recorded, and that frame's pixels are still in the ring.
While the queue is empty the worker takes frames it skipped (the backlog); after the
sweep every frame of the session still without results (the backlog, and on ``--resume``
whatever an earlier run left) is finished before ``acquire`` returns
(:meth:`LiveWorker.finish`, with a progress bar): by the worker itself when one frame is
left or ``backlog_workers`` is 1, else by ``labrig process``'s pool, which the ACQUISITION
process runs once the worker has closed its results (:func:`_pooled_backlog`), so that the
pool gets the acquisition's priority rather than the niceness the worker took for the
sweep. (Measured on a session of 20 frames with other work on the 2 cores, the pool's
processes, spawned by the worker at +10 as before, spent 2/3 of their time runnable but
waiting for a CPU and no more CPU per frame than ``labrig process``: its pace is set by
the CPU share it gets, and a process cannot take back niceness it gave up.)

During the sweep the worker hands frames to its idle helpers (``live.idle_helpers``,
:class:`_IdleHelpers`): processes at ``SCHED_IDLE`` that use only CPU no other process
wants, so they cannot delay triggering. A helper returns a frame's rows and the worker
writes them (one writer of ``results/``); helpers are killed, never waited for, at the
sweep's end and on a stop, and their unfinished frames stay in the backlog. A helper holds
up to :attr:`_IdleHelpers.DEPTH` frames (the next one queued in its pool), because the
worker collects a helper's rows only between its own frames: a helper with one frame sat
idle for up to a frame's time.

After each frame the worker (for the pool's frames, the acquisition process) judges it
(:class:`_Judge`), apart from the algorithm and after it has returned: with a calibration
file, the error against the mocap ground truth
(:func:`sessions.groundtruth.session_ground_truth`, :func:`rigcore.evaluate.frame_errors`,
the rule of ``labrig report``); with confidence models (``labrig report --train`` writes
``confidence_<method>.yaml``), whether the pose is confident. The parent sums these into
the progress line (:meth:`LiveWorker.status_text`).

Failures: a worker that dies (killed, out of memory) is reported as a warning and the
acquisition goes on; its results stay resumable (``labrig process`` or ``--resume``
finish them). Ctrl-C and SIGTERM stop the acquisition as before; the worker ignores
SIGINT (the terminal sends it to the whole process group) and is told to stop after the
frame it is on, closing its results ``interrupted``. A worker whose parent died (kill -9)
does the same.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import multiprocessing
import os
import queue
import resource
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rigcore.errors import CalibrationError, ConfigError, LabrigError

log = logging.getLogger(__name__)

_END = -1  # the queue's "the sweep has ended" message (frame indices are >= 0)


# =========================================================================== options


@dataclass(frozen=True)
class LiveOptions:
    """What to run live (the rig configuration's ``live:`` section, or the command line).

    ``methods`` as ``labrig process --method`` takes them (``all``, names); ``options`` per
    method, keyword options of its factory (as ``labrig process --options``: the same
    options give the same results parameters, so ``labrig process`` resumes them).
    """

    methods: tuple[str, ...] = ()
    calibration: str | None = None
    confidence: str | None = None
    queue_frames: int = 32
    nice: int = 10
    options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    backlog_workers: int = 2
    idle_helpers: int = 1

    @classmethod
    def from_config(cls, live: Any) -> LiveOptions:
        """From :class:`rigcore.config.LiveConfig`."""
        return cls(tuple(live.methods), live.calibration, live.confidence,
                   int(live.queue_frames), int(live.nice), backlog_workers=int(live.backlog_workers),
                   idle_helpers=int(live.idle_helpers))

    @property
    def enabled(self) -> bool:
        return bool(self.methods)

    def to_dict(self) -> dict[str, Any]:
        """Plain data, as recorded in the session (``session.yaml: metadata.live``)."""
        return {"methods": list(self.methods), "calibration": self.calibration,
                "confidence": self.confidence, "queue_frames": self.queue_frames,
                "nice": self.nice, "options": {m: dict(v) for m, v in self.options.items()},
                "backlog_workers": self.backlog_workers, "idle_helpers": self.idle_helpers}

    @classmethod
    def recorded(cls, session: str | Path) -> LiveOptions | None:
        """The live options an earlier run of this session recorded (None: none, or unreadable)."""
        from sessions import open_session

        try:
            d = (open_session(session).meta.metadata or {}).get("live")
            if not d:
                return None
            return cls(tuple(d["methods"]), d.get("calibration"), d.get("confidence"),
                       int(d.get("queue_frames", 32)), int(d.get("nice", 10)),
                       dict(d.get("options") or {}), int(d.get("backlog_workers", 2)),
                       int(d.get("idle_helpers", 1)))
        except (LabrigError, KeyError, TypeError, ValueError):
            return None

    def check(self) -> list[str]:
        """The method names; ConfigError (naming the ``live.`` key) for what cannot work."""
        from labrig.process import resolve_methods

        try:
            names = resolve_methods(list(self.methods))
        except LabrigError as e:
            raise ConfigError(str(e), "live.methods") from None
        if self.calibration is not None:
            from sessions.calibration_file import load_calibration

            try:
                load_calibration(self.calibration)
            except CalibrationError as e:
                raise ConfigError(f"{e}", "live.calibration") from None
        if self.confidence is not None and not Path(self.confidence).is_dir():
            raise ConfigError(f"{self.confidence} is not a folder: give the report folder of "
                              "'labrig report --train ...' (its confidence_<method>.yaml)",
                              "live.confidence")
        return names


@dataclass(frozen=True)
class _Spec:
    """What the worker process needs (small and picklable: it crosses a spawn)."""

    session: str
    methods: tuple[str, ...]
    factories: dict[str, str]
    options: dict[str, dict[str, Any]]
    calibration: str | None
    confidence: str | None
    nice: int
    parent_pid: int
    backlog_workers: int = 1
    idle_helpers: int = 0
    ring: Any = None  # labrig.frame_ring.RingHandle: the latest frames' pixels (None: files)


# =========================================================================== the worker process


class _Judge:
    """Judges a frame's result after the method returned it: errors and confidence.

    The ground truth (mocap poses + the calibration) and the confidence models are read
    here, in the worker (or the acquisition process, for the pool's frames), and never
    handed to the initializer.
    """

    def __init__(self, spec: _Spec, session: Any) -> None:
        from labrig.process import nominal_model, session_T_support_cam
        from rigcore.evaluate import SuccessRule

        self.rule = SuccessRule()
        self.T_support_cam = None
        if spec.calibration is not None:
            self.T_support_cam, _ = session_T_support_cam(session, spec.calibration)
        self.T_target_model = nominal_model(session).T_target_model
        self.models: dict[str, Any] = {}
        if spec.confidence is not None:
            import yaml

            from rigcore.confidence import ConfidenceModel

            for m in spec.methods:
                p = Path(spec.confidence) / f"confidence_{m}.yaml"
                if p.is_file():
                    self.models[m] = ConfidenceModel.from_dict(
                        yaml.safe_load(p.read_text(encoding="utf-8")))
        self._truth: tuple[int, Any, Any] | None = None

    def __call__(self, method: str, r: dict, session: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        returned = bool(r["success"])
        model = self.models.get(method)
        if model is not None:
            import pandas as pd

            q = pd.DataFrame([r.get("quality") or {}])
            out["confident"] = bool(model.confident(q, [returned])[0])
        if self.T_support_cam is not None:
            from rigcore.evaluate import frame_errors
            from sessions.groundtruth import session_ground_truth

            if self._truth is None or self._truth[0] != len(session.frames):
                T_true, valid = session_ground_truth(session, self.T_support_cam,
                                                     self.T_target_model)
                self._truth = (len(session.frames), T_true, valid)
            _, T_true, valid = self._truth
            hit = np.flatnonzero(session.frames["index"].to_numpy() == int(r["index"]))
            if len(hit):
                k = int(hit[0])
                T_est = np.asarray(r.get("T_cam_model", np.eye(4)), dtype=float)[None]
                fe = frame_errors([r["index"]], T_est, [returned], T_true[k:k + 1],
                                  valid[k:k + 1], self.rule)
                out["evaluated"] = bool(fe.evaluated[0])
                out["success"] = bool(fe.success[0])
                out["e_t_m"] = float(fe.position_error_m[0])
                out["e_r_deg"] = float(np.degrees(fe.rotation_error_rad[0]))
        return out


class _Frames:
    """The worker's view of the growing session (reopened when a newer frame is asked for)."""

    def __init__(self, path: str) -> None:
        from sessions import open_session

        self._open = open_session
        self.path = path
        self.session = open_session(path)

    def get(self, index: int) -> Any:
        if index > self.session.last_index:
            self.session = self._open(self.path)
        return self.session

    def refresh(self) -> Any:
        self.session = self._open(self.path)
        return self.session


class _IdleHelpers:
    """Processes at the idle CPU priority that run frames for the live worker.

    The acquisition (and on the simulated rig, its simulated devices) leaves part of the
    cores idle even while the live worker runs; a helper takes that part only: under
    ``SCHED_IDLE`` (Linux; elsewhere the lowest niceness) it runs when no other process
    of the machine wants the CPU, so it cannot delay triggering. A helper computes a
    frame's rows (:func:`labrig.process.run_frame_tasks`, reading the image from the
    session itself, read-only) and hands them back: the live worker stays the only writer
    of ``results/``. A helper that dies is a warning; its frames are done by the worker.
    """

    #: frames a helper holds at once: the one it works on and the next, queued in the pool
    #: so that it starts it at once (the worker collects results only between its own
    #: frames, up to a frame's time later: a helper with one frame sat idle that long)
    DEPTH = 2

    def __init__(self, n: int, factories: Mapping[str, str]) -> None:
        import concurrent.futures as cf

        self.n = max(0, int(n))
        self.inflight: dict[Any, tuple[int, list[str]]] = {}  # future -> (frame, methods)
        # frames done, of which with the frame ring's pixels: none, a helper reads the
        # session's files (at SCHED_IDLE it can be starved for seconds while it holds the
        # ring's lock, and the worker's reads would wait for it)
        self.images = [0, 0]
        self.pool = None
        if self.n:
            self.pool = cf.ProcessPoolExecutor(
                max_workers=self.n, mp_context=multiprocessing.get_context("spawn"),
                initializer=_helper_init, initargs=(dict(factories), os.getpid()))

    @property
    def free(self) -> bool:
        """A helper has no frame: it can start one now."""
        return self.pool is not None and len(self.inflight) < self.n

    @property
    def can_queue(self) -> bool:
        """A helper can take a frame to start after its current one (:attr:`DEPTH`)."""
        return self.pool is not None and len(self.inflight) < self.n * self.DEPTH

    @property
    def frames(self) -> set[int]:
        """The frames the helpers have now."""
        return {i for i, _ in self.inflight.values()}

    def submit(self, index: int, methods: list[str], tasks: list[Any]) -> bool:
        """Hand a frame to a free helper; False (the helpers closed) when the pool cannot
        take it: the caller does the frame itself."""
        from labrig.process import run_frame_tasks

        try:
            self.inflight[self.pool.submit(run_frame_tasks, tasks)] = (index, methods)
        except Exception as e:  # noqa: BLE001 - a broken pool: the worker goes on alone
            self._failed(e)
            return False
        return True

    def _failed(self, e: BaseException) -> None:
        if self.pool is not None:
            log.warning("a live helper failed (%s: %s): the live worker goes on without "
                        "helpers", type(e).__name__, e)
            self.close()

    def collect(self) -> list[tuple[int, list[str], list | None]]:
        """The frames done so far (never waits): ``(index, methods, rows)``, rows None when
        the helper failed (the frame is the worker's again)."""
        if not self.inflight:
            return []
        done = [(f, *self.inflight.pop(f)) for f in list(self.inflight) if f.done()]
        out = []
        for f, index, methods in done:
            try:
                rows = f.result()
                self.images[0] += 1
                out.append((index, methods, rows))
            except Exception as e:  # noqa: BLE001 - a helper died: the worker goes on alone
                out.append((index, methods, None))
                self._failed(e)  # the frames still in flight stay in the backlog
        return out

    def close(self) -> None:
        """Stop the helpers now: their frames in progress are dropped (they have no results
        yet, so they stay in the backlog). Killed, not waited for: under SCHED_IDLE a
        helper gets no CPU at all while other work fills the cores, and it writes nothing."""
        if self.pool is None:
            return
        pool, self.pool = self.pool, None
        procs = list(getattr(pool, "_processes", {}).values())  # no public kill before 3.14
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(Exception):
                p.kill()
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(timeout=5)
        self.inflight.clear()


def _open_ring(handle: Any) -> Any:
    """The frame ring of ``handle`` (None: no ring, or it cannot be opened: the frames'
    files are read instead)."""
    if handle is None:
        return None
    from labrig.frame_ring import FrameRing

    try:
        return FrameRing.attach(handle)
    except (OSError, ValueError) as e:
        log.warning("the live frames' shared memory cannot be opened (%s): their images "
                    "are read from the session", e)
        return None


def _frame_image(ring: Any, index: int) -> Any:
    """Frame ``index``'s pixels from the ring, or None (read the session's file)."""
    return None if ring is None else ring.get(index)


def _helper_init(factories: Mapping[str, str], parent_pid: int) -> None:
    """A helper process's start: idle priority, one thread, the parent's methods, and an
    exit of its own when the live worker is gone (kill -9 leaves no one to stop it)."""
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the acquisition's
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux: the lowest niceness instead
        with contextlib.suppress(OSError):
            os.nice(19)
    from labrig.process import METHODS, limit_threads

    limit_threads(1)
    METHODS.update(factories)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, name="live-helper-watch", daemon=True).start()


def newest_first(index: int, queued: Sequence[int], keep: int) -> tuple[int, list[int]]:
    """The frame the worker runs next and the ones it keeps queued behind it.

    ``index`` is the frame just taken, ``queued`` the ones received after it (they may hold
    :data:`_END`, the sweep's end). The newest of them is run; the ``keep`` next newest
    stay queued, newest first (an idle helper's next, :class:`_IdleHelpers`), with
    ``_END`` after them if it came; the older ones are left to the backlog (done when the
    queue is empty, or after the sweep). A worker that keeps up sees one frame at a time:
    nothing changes for it. One that has fallen behind works on the frames being recorded
    now, so the progress line tells the operator about the current view, and their pixels
    are still in the frame ring (an older frame's are gone, and its PNG is decoded)."""
    frames = sorted({int(index), *(int(i) for i in queued if i != _END)}, reverse=True)
    rest = frames[1:1 + max(0, int(keep))]
    if _END in queued:
        rest.append(_END)
    return frames[0], rest


def live_main(spec: _Spec, inbox: Any, outbox: Any, stop: Any, swept: Any = None) -> None:
    """The worker process: frame indices in, ``results/<method>/`` written, messages out.

    ``swept`` (an Event) set: the sweep is over and the session closed. The frames still
    queued are then not done here one by one: they join the backlog (the pool's, when
    ``backlog_workers`` > 1) after the frame in progress."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the acquisition's: it stops us
    with contextlib.suppress(OSError):
        os.nice(int(spec.nice))
    from labrig.process import (
        METHODS,
        Processing,
        limit_threads,
        no_image_row,
        run_frame_tasks,
    )
    from labrig.process.worker import failed_rows
    from labrig.runlog import run_log

    limit_threads(1)  # one core: the acquisition (and a simulated rig) need the other
    METHODS.update(spec.factories)  # methods registered in the parent (spawn starts afresh)
    logs = contextlib.ExitStack()
    with contextlib.suppress(OSError):
        logs.enter_context(run_log(spec.session, "live"))
    try:
        job = Processing(spec.session, list(spec.methods), options=spec.options,
                         calibration=spec.calibration)
        frames = _Frames(spec.session)
        judge = _Judge(spec, frames.session)
        job.prepare()
        if spec.calibration is not None:
            # the session remembers it, as `labrig process --calibration` does: its corrected
            # camera model is the processing's (labrig.process.processing_camera), and a
            # later `labrig process SESSION` resumes with the same parameters; recorded only
            # once the processing accepted it (a resume whose results were made with other
            # intrinsics refuses, and the session is left as it was)
            from sessions.calibration_file import record_session_calibration

            record_session_calibration(spec.session, spec.calibration)
    except Exception as e:  # noqa: BLE001 - reported to the parent, which goes on without us
        log.exception("the live worker could not start")
        outbox.put({"kind": "error", "text": f"{type(e).__name__}: {e}"})
        logs.close()
        return
    outbox.put({"kind": "started", "done": {m: sorted(job.done[m]) for m in job.names}})
    tried: dict[str, set[int]] = {m: set() for m in job.names}  # frames whose method raised
    seen = -1  # the newest frame index received

    ring = _open_ring(spec.ring)
    helpers = _IdleHelpers(spec.idle_helpers, spec.factories)

    def plan(index: int) -> tuple[Any, list[str], dict | None]:
        """The session that has the frame, the methods still to do on it, and the failed
        row of a frame recorded without an image (None: it has one)."""
        session = frames.get(index)
        rows = session.frames.index[session.frames["index"] == index]
        if len(rows) == 0:
            return session, [], None
        todo = [m for m in job.names if index not in job.done[m] and index not in tried[m]]
        failed = None if bool(session.frames.loc[rows[0], "image"]) else no_image_row(index)
        return session, todo, failed

    def record(index: int, todo: list[str], rows: list[dict], session: Any,
               helper: bool) -> None:
        """Write a frame's rows (this process is the only writer) and report them."""
        for m, r in zip(todo, rows, strict=True):
            msg: dict[str, Any] = {"kind": "frame", "method": m, "index": index,
                                   "cpu_s": float(r.get("cpu_s", math.nan)), "helper": helper}
            if "error" in r:
                job.error(r, m)
                tried[m].add(index)
                msg["error"] = r["error"]
            else:
                job.write(r, m)
                msg["pose"] = bool(r["success"])
                msg.update(judge(m, r, session))
            outbox.put(msg)

    images = [0, 0]  # frames run here (with an image), of which with the ring's pixels

    def run_here(index: int, todo: list[str], failed: dict | None, session: Any) -> None:
        if failed is not None:
            rows = [failed_rows(failed) for _ in todo]
        else:
            image = _frame_image(ring, index)
            images[0] += 1
            images[1] += int(image is not None)
            rows = run_frame_tasks([job.task(m, index) for m in todo], session=session,
                                   image=image)
        record(index, todo, rows, session, helper=False)

    def to_helper(index: int) -> bool:
        """Hand frame ``index`` to the helpers (False: it has nothing to do, or no image, or
        the helpers cannot take it; the caller decides)."""
        session, todo, failed = plan(index)
        return bool(todo) and failed is None and helpers.submit(
            index, todo, [job.task(m, index) for m in todo])

    def do_frame(index: int, ahead: list[int] | None = None) -> None:
        """Frame ``index``: to an idle helper, else here (the image read once for all).

        Before a frame done here, the frames in ``ahead`` (queued after it) are offered
        to the helpers up to :attr:`_IdleHelpers.DEPTH`, so that a helper that finishes
        while this frame runs starts its next at once; a frame a helper takes leaves
        ``ahead``."""
        if index in helpers.frames:
            return
        session, todo, failed = plan(index)
        if not todo:
            return
        if failed is None and helpers.free and helpers.submit(
                index, todo, [job.task(m, index) for m in todo]):
            return
        while ahead and helpers.can_queue:
            nxt = ahead[0]
            if nxt in helpers.frames or not to_helper(nxt):
                break
            ahead.pop(0)
        run_here(index, todo, failed, session)

    def collect() -> None:
        """Record the frames the helpers finished (redone here when a helper failed)."""
        for index, todo, rows in helpers.collect():
            session = frames.get(index)
            if rows is None:
                _, todo, failed = plan(index)
                if todo:
                    run_here(index, todo, failed, session)
            else:
                record(index, todo, rows, session, helper=True)

    def backlog(upto: int | None) -> list[int]:
        """Frames of the session (up to ``upto``) some method has not done yet, oldest first."""
        session = frames.refresh()
        busy = helpers.frames
        out = []
        for i in session.frames["index"]:
            i = int(i)
            if upto is not None and i > upto:
                break
            if i not in busy and any(i not in job.done[m] and i not in tried[m]
                                     for m in job.names):
                out.append(i)
        return out

    def parent_gone() -> bool:
        return os.getppid() != spec.parent_pid

    status, reason = "complete", ""
    try:
        ended = False
        idle_backlog: list[int] = []
        queued: list[int] = []  # taken from the inbox ahead of their turn (helpers' next)
        while not ended:
            collect()
            if stop.is_set() or parent_gone():
                status, reason = "interrupted", "the acquisition stopped" if stop.is_set() \
                    else "the acquisition process died"
                break
            if swept is not None and swept.is_set():
                ended = True
                break
            if queued:
                index = queued.pop(0)
            else:
                try:
                    index = inbox.get(timeout=0.2)
                except queue.Empty:
                    # idle: a skipped frame (older than the newest received: no race with
                    # a put)
                    if not idle_backlog and seen >= 0:
                        idle_backlog = backlog(seen - 1)
                    while idle_backlog and helpers.free:  # the helpers' share first
                        do_frame(idle_backlog.pop(0))
                    if idle_backlog:
                        index = idle_backlog.pop(0)
                        do_frame(index, idle_backlog)
                    continue
            if index == _END:
                ended = True
                break
            seen = max(seen, int(index))
            # behind the sweep, the newest frame first (see newest_first); the frames
            # queued behind it are a helper's next (see do_frame)
            fresh: list[int] = []
            with contextlib.suppress(queue.Empty):
                while True:
                    nxt = inbox.get_nowait()
                    fresh.append(int(nxt))
                    if nxt == _END:
                        break
            index, queued = newest_first(int(index), queued + fresh,
                                         helpers.n * helpers.DEPTH if helpers.pool is not None
                                         else 0)
            seen = max([seen] + [i for i in queued if i != _END] + [index])
            ahead = [i for i in queued if i != _END]
            do_frame(int(index), ahead)
            queued = [i for i in queued if i == _END or i in ahead]  # the helpers took the rest
            idle_backlog = []  # recomputed at the next idle moment
        if ended:
            # the helpers' frames done are written; those in progress join the backlog (a
            # helper may get no CPU now: waiting for it could take forever)
            collect()
            helpers.close()
            rest = backlog(None)
            outbox.put({"kind": "backlog", "frames": len(rest)})
            if len(rest) > 1 and spec.backlog_workers > 1:
                # the parent runs labrig process's pool on them, at ITS priority: a pool
                # started here would inherit this process's niceness for no reason now that
                # triggering is over (other work on the machine then starves it)
                status, reason = "pooled", POOLED_REASON
            else:
                for index in rest:
                    if stop.is_set() or parent_gone():
                        status, reason = "interrupted", "stopped while finishing the backlog"
                        break
                    do_frame(index)
    except BaseException as e:
        status, reason = "interrupted", f"{type(e).__name__}: {e}"
        log.exception("the live worker stopped")
        raise
    finally:
        helpers.close()
        images = [images[0] + helpers.images[0], images[1] + helpers.images[1]]
        if ring is not None:
            ring.close()
        with contextlib.suppress(Exception):  # the session grew while we worked
            n = len(frames.refresh().frames)
            for run in job.runs.values():
                run.frames = n
        # handed to the pool: closed interrupted (resumable) for process_session to resume
        job.close("interrupted" if status == "pooled" else status, reason)
        peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        with contextlib.suppress(Exception):
            outbox.put({"kind": "closed", "status": status, "reason": reason,
                        "peak_rss_mb": peak_kb / 1024.0,
                        # the helpers, killed and joined by now: the largest of them
                        "helper_peak_rss_mb": (resource.getrusage(resource.RUSAGE_CHILDREN)
                                               .ru_maxrss / 1024.0 if spec.idle_helpers
                                               else float("nan")),
                        "image_frames": images[0], "ring_frames": images[1],
                        "runs": {m: r.describe() for m, r in job.runs.items()},
                        "method_runs": dict(job.runs)})
        logs.close()


POOLED_REASON = "the backlog is finished by labrig process's pool"


class _Stopped(KeyboardInterrupt):
    """The acquisition asked the pool to stop (SIGTERM, a timeout): not the user's Ctrl-C."""


def _pooled_backlog(spec: _Spec, before: Mapping[str, set[int]], judge: _Judge, session: Any,
                    put: Callable[[Mapping[str, Any]], None],
                    stopped: Callable[[], bool]) -> tuple[dict[str, Any], str, str]:
    """Finish the backlog with :func:`labrig.process.process_session` on ``backlog_workers``
    processes (it resumes the live results: same parameters), then report each new frame.

    Runs in the ACQUISITION process, after the live worker has closed its results: the
    pool's processes get the acquisition's priority, not the live worker's niceness.
    ``before``: per method, the frames already reported; ``put`` takes each message as the
    worker's would be; ``stopped()`` True stops the pool (results closed interrupted).
    Returns ``(runs, status, reason)``, ``runs`` the pool's :class:`MethodRun` per method.
    A Ctrl-C (KeyboardInterrupt) propagates, after the frames done are reported.
    """
    from labrig.process import process_session
    from sessions.results import read_results
    from sessions.schema import RESULT_COLUMNS

    fixed = {c.name for c in RESULT_COLUMNS}
    before = {m: set(d) for m, d in before.items()}

    def progress(method: str, done: int, total: int) -> None:
        if stopped():
            raise _Stopped("stopped while finishing the backlog")
        put({"kind": "backlog_progress", "done": done, "total": total})

    status, reason, runs, interrupt = "complete", "", {}, None
    try:
        # the frames recorded so far, as they can be read (the live worker refuses none)
        runs = process_session(spec.session, list(spec.methods), workers=spec.backlog_workers,
                               options=spec.options, progress=progress, accept_problems=True)
    except _Stopped as e:
        status, reason = "interrupted", str(e)
    except KeyboardInterrupt as e:
        status, reason, interrupt = "interrupted", "interrupted by the user (Ctrl-C)", e
    for m in spec.methods:  # judge the frames the pool did, from their written results
        with contextlib.suppress(Exception):
            res = read_results(spec.session, m)
            est = res.estimates
            T, ok = res.poses()
            quality = [c for c in est.columns if c not in fixed]
            for k, row in enumerate(est.itertuples(index=False)):
                i = int(row.index)
                if i in before[m]:
                    continue
                before[m].add(i)
                r = {"index": i, "success": bool(ok[k]),
                     "quality": {c: float(getattr(row, c)) for c in quality}}
                if ok[k]:
                    r["T_cam_model"] = T[k]
                put({"kind": "frame", "method": m, "index": i, "pose": bool(ok[k]),
                     "cpu_s": float("nan"), **judge(m, r, session)})
    for r in runs.values():
        if r.status != "complete" and status == "complete":
            status, reason = r.status, r.reason
    if interrupt is not None:
        raise interrupt
    return runs, status, reason


# =========================================================================== the parent side


@dataclass
class LiveMethodStats:
    """Running figures of one method, from the worker's messages.

    ``confident`` counts only when confidence models were given (``confidence_known``);
    ``evaluated`` / ``successes`` / ``last_e_*`` only with a calibration.
    """

    method: str
    processed: int = 0
    poses: int = 0
    last_e_t_m: float = float("nan")  # the last frame's errors (m, deg)
    last_e_r_deg: float = float("nan")
    confident: int = 0
    confidence_known: int = 0
    last_index: int = -1  # the last frame reported
    cpu_s: float = 0.0  # CPU time of the frames the live processes ran (worker, helpers; s)
    evaluated: int = 0
    successes: int = 0
    errors: int = 0  # frames whose method raised (a later run retries them)
    cpu_frames: int = 0
    helper_frames: int = 0  # of the processed, those an idle helper ran

    def add(self, msg: Mapping[str, Any]) -> None:
        self.last_index = int(msg["index"])
        if "error" in msg:
            self.errors += 1
            return
        self.processed += 1
        self.poses += int(bool(msg.get("pose")))
        self.helper_frames += int(bool(msg.get("helper")))
        if math.isfinite(msg.get("cpu_s", math.nan)):
            self.cpu_s += float(msg["cpu_s"])
            self.cpu_frames += 1
        if "confident" in msg:
            self.confidence_known += 1
            self.confident += int(bool(msg["confident"]))
        if msg.get("evaluated"):
            self.evaluated += 1
            self.successes += int(bool(msg.get("success")))
        if "e_t_m" in msg:
            self.last_e_t_m = float(msg["e_t_m"])
            self.last_e_r_deg = float(msg["e_r_deg"])

    def text(self) -> str:
        """``svd pose 92% conf 40% ok 71% E_T 2.1cm E_R 0.8deg`` (shares of processed frames)."""
        def pct(a: int, b: int) -> str:
            return f"{100.0 * a / b:.0f}%" if b else "-"

        s = f"{self.method} pose {pct(self.poses, self.processed)}"
        if self.confidence_known:
            s += f" conf {pct(self.confident, self.confidence_known)}"
        if self.evaluated:
            s += f" ok {pct(self.successes, self.evaluated)}"
        if self.last_index >= 0 and math.isfinite(self.last_e_t_m):
            s += f" E_T {100 * self.last_e_t_m:.1f}cm E_R {self.last_e_r_deg:.1f}deg"
        if self.errors:
            s += f" ERR {self.errors}"
        return s


@dataclass
class LiveSummary:
    """What the live worker did in one acquisition.

    Attributes
    ----------
    methods : per method, its running figures at the end.
    skipped : frames the queue was full for (left for the backlog).
    backlog_after_sweep : frames without results when the sweep ended (all methods).
    finish_s : wall time from the sweep's end until the worker had finished (s).
    history : ``(t_s, recorded, done, skipped)`` per recorded frame: seconds since the
        worker started, frames recorded, frames with results of every method, frames
        skipped so far; the backlog is ``recorded - done``.
    status : ``complete``, ``interrupted``, ``crashed`` (the worker died) or
        ``failed`` (it could not start).
    reason : why, when not complete.
    peak_rss_mb : the worker's peak resident memory (MB).
    helper_peak_rss_mb : the largest peak resident memory of its idle helpers (MB; NaN
        without helpers).
    image_frames : frames the worker and its helpers ran, and of those
        ``ring_frames`` whose pixels came from the frame ring (:mod:`labrig.frame_ring`),
        not from the session's file (only the worker's can: helpers read the files).
    runs : per method, the worker's :meth:`labrig.process.MethodRun.describe`.
    """

    methods: dict[str, LiveMethodStats]
    skipped: int = 0
    backlog_after_sweep: int = 0
    finish_s: float = float("nan")
    history: list[tuple[float, int, int, int]] = field(default_factory=list)
    status: str = "complete"
    reason: str = ""
    peak_rss_mb: float = float("nan")
    helper_peak_rss_mb: float = float("nan")
    image_frames: int = 0
    ring_frames: int = 0
    runs: dict[str, str] = field(default_factory=dict)


class LiveWorker:
    """The parent's handle on the live worker process (see the module docstring).

    :meth:`offer` is called by the acquisition thread after each frame is written and
    never blocks; :meth:`status_text` gives the progress line; :meth:`finish`, after the
    session is closed, waits for the worker to finish the backlog.
    """

    def __init__(self, session: str | Path, methods: Sequence[str], options: LiveOptions) -> None:
        from labrig.process import METHODS

        ctx = multiprocessing.get_context("spawn")  # no fork of a process with device threads
        self.methods = list(methods)
        self._inbox = ctx.Queue(maxsize=int(options.queue_frames))
        self._outbox = ctx.Queue()
        self._stop = ctx.Event()
        self._swept = ctx.Event()  # the sweep is over: the queued frames join the backlog
        self._spec = spec = _Spec(str(Path(session).resolve()), tuple(self.methods),
                     {m: METHODS[m] for m in self.methods},
                     {m: dict(v) for m, v in (options.options or {}).items()},
                     options.calibration, options.confidence, int(options.nice), os.getpid(),
                     int(options.backlog_workers), int(options.idle_helpers))
        self.stats = {m: LiveMethodStats(m) for m in self.methods}
        self.summary = LiveSummary(self.stats)
        self._done: dict[str, set[int]] = {m: set() for m in self.methods}
        self._all_done: set[int] = set()  # frames with results of every method
        self._recorded: set[int] = set()  # frames this acquisition recorded
        self._queue_frames = int(options.queue_frames)
        self._backlog_total = 0  # frames the worker still had to do when the sweep ended
        self._backlog_done = 0
        self._pooled = False  # the backlog is with labrig process's pool
        self._warned_behind = False
        self._ended = False
        self._closed = False
        self._pool_pending = False  # the worker handed the backlog to us (labrig process's pool)
        self._worker_runs: dict[str, Any] = {}  # its MethodRun per method, when it hands over
        self._t0 = time.perf_counter()
        self.ring = _make_ring(session, options, ctx)
        self._spec = spec = dataclasses.replace(
            spec, ring=None if self.ring is None else self.ring.handle)
        self.proc = ctx.Process(target=live_main, args=(spec, self._inbox, self._outbox, self._stop,
                                                         self._swept),
                                name="labrig-live")  # not daemonic: joined at exit, never killed mid-write
        try:
            self.proc.start()
        except BaseException:
            if self.ring is not None:
                self.ring.close()
            raise
        log.info("live worker started (pid %d): %s, queue of %d frames", self.proc.pid,
                 ", ".join(self.methods), options.queue_frames)

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    @property
    def alive(self) -> bool:
        return self.summary.status not in ("crashed", "failed") and not self._closed

    # ------------------------------------------------------------------ messages
    def poll(self) -> None:
        """Read the worker's messages (never blocks); notice a worker that died."""
        while True:
            try:
                msg = self._outbox.get_nowait()
            except (queue.Empty, OSError, EOFError, ValueError):
                break
            self._message(msg)
        if not self._closed and self.summary.status not in ("crashed", "failed") \
                and self.proc.exitcode is not None:
            # one more look: the worker may have closed just now
            with contextlib.suppress(queue.Empty, OSError, EOFError, ValueError):
                while True:
                    self._message(self._outbox.get(timeout=0.05))
            if not self._closed:
                self.summary.status = "crashed"
                self.summary.reason = f"the live worker died (exit code {self.proc.exitcode})"
                log.warning("%s: the acquisition goes on without live results; the frames "
                            "it did are kept, run 'labrig process SESSION' afterwards for "
                            "the rest", self.summary.reason)

    def _message(self, msg: Mapping[str, Any]) -> None:
        kind = msg.get("kind")
        if kind == "frame":
            m, i = msg["method"], int(msg["index"])
            self.stats[m].add(msg)
            if "error" not in msg:
                # a frame the worker failed on has no results: the backlog pool retries it,
                # and judges and counts it then
                self._note_done(m, i)
        elif kind == "started":
            for m, done in msg["done"].items():
                for i in done:
                    self._note_done(m, int(i))
        elif kind == "backlog":
            self._backlog_total = int(msg["frames"])
            self._backlog_done = 0
        elif kind == "backlog_progress":  # the pool's tasks: frames x methods
            self._pooled = True
            k = max(1, len(self.methods))
            self._backlog_total = int(msg["total"]) // k
            self._backlog_done = int(msg["done"]) // k
        elif kind == "error":
            self.summary.status, self.summary.reason = "failed", msg["text"]
            log.warning("the live worker could not start (%s): the acquisition goes on "
                        "without live results", msg["text"])
        elif kind == "closed":
            self._closed = True
            if msg["status"] == "pooled":  # the backlog is ours to finish (finish())
                self._pool_pending = True
                self._worker_runs = dict(msg.get("method_runs") or {})
            elif self.summary.status == "complete":
                self.summary.status = msg["status"]
                self.summary.reason = msg["reason"]
            self.summary.peak_rss_mb = float(msg["peak_rss_mb"])
            self.summary.helper_peak_rss_mb = float(msg.get("helper_peak_rss_mb", math.nan))
            self.summary.image_frames = int(msg.get("image_frames", 0))
            self.summary.ring_frames = int(msg.get("ring_frames", 0))
            self.summary.runs = dict(msg["runs"])

    def _note_done(self, method: str, index: int) -> None:
        d = self._done[method]
        if index in d:
            return
        d.add(index)
        if all(index in self._done[m] for m in self.methods):
            self._all_done.add(index)
            if self._backlog_total and not self._pooled:
                self._backlog_done += 1

    # ------------------------------------------------------------------ the acquisition side
    def offer(self, index: int, image: Any = None) -> None:
        """Frame ``index`` is written: queue it for the worker, or leave it for the backlog.

        ``image``: the pixels just written, shared with the worker through the frame ring
        (:mod:`labrig.frame_ring`) so that it need not decode the file. Never blocks (a
        put_nowait on the bounded queue; the ring's put does not wait either).
        """
        self.poll()
        self._recorded.add(int(index))
        if self.alive:
            if image is not None and self.ring is not None:
                self.ring.put(index, image)
            try:
                self._inbox.put_nowait(int(index))
            except queue.Full:
                self.summary.skipped += 1
                self._warn_behind(f"queue of {self._queue_frames} frames full at frame {index}")
            # the worker drains its queue and runs the newest frame (newest_first): a
            # worker that has fallen behind shows as a backlog longer than the queue
            if self.backlog > self._queue_frames:
                self._warn_behind(f"{self.backlog} recorded frames without results of every "
                                  f"method at frame {index}, more than the queue's "
                                  f"{self._queue_frames}")
        self.summary.history.append((time.perf_counter() - self._t0, len(self._recorded),
                                     self.done_frames, self.summary.skipped))

    def _warn_behind(self, why: str) -> None:
        """Say once that the worker has fallen behind the sweep (``why``: how it shows)."""
        if not self._warned_behind:
            self._warned_behind = True
            log.warning("the live worker falls behind (%s): it runs the newest frames and "
                        "leaves the older ones for the backlog, done when it is idle and "
                        "after the sweep", why)

    @property
    def done_frames(self) -> int:
        """Frames this acquisition recorded that have results of every method."""
        return len(self._recorded & self._all_done)

    @property
    def backlog(self) -> int:
        """Frames this acquisition recorded that do not have results of every method yet."""
        return len(self._recorded) - self.done_frames

    def status_text(self) -> str:
        """The live part of the progress line: per method, then the backlog."""
        if self.summary.status == "crashed":
            return "live: worker DIED (see the log)"
        if self.summary.status == "failed":
            return "live: could not start (see the log)"
        parts = [s.text() for s in self.stats.values()]
        parts.append(f"backlog {self.backlog}" + (f" (skipped {self.summary.skipped})"
                                                  if self.summary.skipped else ""))
        return "live: " + " | ".join(parts)

    # ------------------------------------------------------------------ the end
    def finish(self, stop: Callable[[], bool] = lambda: False, interrupted: bool = False,
               bar: bool = False, timeout_s: float | None = None) -> LiveSummary:
        """After the sweep: let the worker finish the backlog (or stop it), wait for it.

        ``interrupted``: the acquisition was stopped (Ctrl-C, SIGTERM, a fault): the worker
        stops after its current frame and closes its results ``interrupted`` (``--resume``
        or ``labrig process`` finish them). ``stop()`` returning True while waiting does
        the same. ``bar``: a tqdm bar of the backlog on stderr.
        """
        t0 = time.perf_counter()
        self.poll()
        self.summary.backlog_after_sweep = self.backlog
        if interrupted:
            self._stop.set()
        elif self.alive:
            # the frames still queued are not left to the worker alone (up to queue_frames
            # of them, one core, while the pool could take both): they join the backlog
            self._swept.set()
            with contextlib.suppress(queue.Full):  # wakes a worker waiting for a frame
                self._inbox.put_nowait(_END)
        progress = None
        if bar and self.alive and not self._stop.is_set():
            from tqdm import tqdm

            progress = tqdm(total=0, unit="frame", desc="live backlog", dynamic_ncols=True,
                            file=sys.stderr)
        try:
            while self.proc.exitcode is None:
                self.poll()
                if stop() and not self._stop.is_set():
                    self._stop.set()
                if progress is not None:
                    progress.total = self._backlog_total
                    progress.n = min(self._backlog_done, self._backlog_total)
                    progress.set_postfix_str(" | ".join(s.text() for s in self.stats.values()),
                                             refresh=True)
                if timeout_s is not None and time.perf_counter() - t0 > timeout_s:
                    self._stop.set()
                self.proc.join(timeout=0.2)
            self.poll()
            if self._pool_pending:
                self._pool_pending = False
                self._run_pool(stop, progress, t0, timeout_s)
        except KeyboardInterrupt:
            self._stop.set()
            self.proc.join(timeout=30)
            if self.summary.status == "complete":
                self.summary.status, self.summary.reason = "interrupted", "interrupted by the user (Ctrl-C)"
            raise
        finally:
            if progress is not None:
                progress.n = min(self._backlog_done, self._backlog_total)
                progress.close()
            if self.proc.exitcode is None:
                self.proc.terminate()
                self.proc.join(timeout=5)
            self._inbox.cancel_join_thread()  # indices left in a dead worker's queue
            if self.ring is not None:  # the worker is gone
                self.ring.close()
        self.summary.finish_s = time.perf_counter() - t0
        log.info("live worker %s%s: %d frames with results of every method, %d skipped by a "
                 "full queue, %.1f s after the sweep", self.summary.status,
                 f" ({self.summary.reason})" if self.summary.reason else "", self.done_frames,
                 self.summary.skipped, self.summary.finish_s)
        return self.summary


    def _run_pool(self, stop: Callable[[], bool], progress: Any, t0: float,
                  timeout_s: float | None) -> None:
        """The backlog the worker handed over, on labrig process's pool from this process
        (:func:`_pooled_backlog`), judged here as the worker would have; the summary's
        runs are the worker's and the pool's together."""
        from sessions import open_session

        def stopped() -> bool:
            return bool(stop()) or self._stop.is_set() or (
                timeout_s is not None and time.perf_counter() - t0 > timeout_s)

        def put(msg: Mapping[str, Any]) -> None:
            self._message(msg)
            if progress is not None:
                progress.total = self._backlog_total
                progress.n = min(self._backlog_done, self._backlog_total)
                progress.set_postfix_str(" | ".join(s.text() for s in self.stats.values()),
                                         refresh=True)

        session = open_session(self._spec.session)
        judge = _Judge(self._spec, session)  # the ground truth, never handed to the pool
        runs: dict[str, Any] = {}
        status, reason = "interrupted", "interrupted by the user (Ctrl-C)"
        try:
            runs, status, reason = _pooled_backlog(self._spec, self._done, judge, session,
                                                   put, stopped)
        except KeyboardInterrupt:
            raise
        except Exception as e:  # noqa: BLE001 - the recording is complete: say it, keep it
            log.exception("the live backlog pool failed")
            status, reason = "interrupted", (f"the live backlog failed ({type(e).__name__}: {e}); "
                                             "the recording is complete: finish it with "
                                             "labrig process SESSION")
        finally:
            if self.summary.status == "complete":
                self.summary.status, self.summary.reason = status, reason
            for m, r in self._worker_runs.items():
                if m in runs:
                    r.processed += runs[m].processed
                    r.poses += runs[m].poses
                    r.errors += runs[m].errors
                    r.first_error = r.first_error or runs[m].first_error
                    r.status, r.reason = runs[m].status, runs[m].reason
                self.summary.runs[m] = r.describe()


def _make_ring(session: str | Path, options: LiveOptions, ctx: Any) -> Any:
    """The frame ring of a live run (:mod:`labrig.frame_ring`): 8 slots, each the size of
    the camera's 8-bit colour image (the session records the camera by now; 50 MB for a
    1080p ZED eye), for the newest frames: those the worker runs, also when it has fallen
    behind (:func:`newest_first`; the older frames it leaves to the backlog are read from
    their files). None (the worker reads every file) when it cannot be made."""
    from labrig.frame_ring import FrameRing
    from sessions import open_session

    try:
        W, H = open_session(session).camera_model().size
        return FrameRing.create(RING_SLOTS, int(W) * int(H) * 3, ctx)
    except Exception as e:  # noqa: BLE001 - an optimisation: the files serve as well
        log.warning("no shared memory for the live frames (%s): the live worker reads "
                    "their images from the session", e)
        return None


RING_SLOTS = 8  # the frame ring's slots (see _make_ring)


def live_table(session: str | Path, calibration: str | Path, methods: Sequence[str]) -> str:
    """The comparison with the reference of ``labrig demo`` / ``labrig report`` for the
    live results (:func:`labrig.process.evaluate_session`, :func:`rigcore.evaluate.comparison_table`)."""
    from labrig.process import evaluate_session
    from rigcore.evaluate import comparison_table

    ev = evaluate_session(session, calibration, list(methods))
    return comparison_table([me.summary for me in ev.methods.values()])
