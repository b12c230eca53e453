"""The parent side of :mod:`labrig.process`: :func:`process_session`.

Tasks are submitted to an executor (:mod:`labrig.process.executors`) a bounded window ahead;
results come back in any order and are written in frame order, one
:class:`sessions.results.ResultsWriter` per method.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import logging
import math
import os
import re
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from labrig.problems import ACCEPT_FLAG, check_problems, frame_problems
from labrig.process.executors import _make_pool
from labrig.process.methods import (
    METHODS,
    _import,
    nominal_model,
    processing_camera,
    resolve_methods,
)
from labrig.process.worker import _STATES, FrameTask, is_image_failure, run_frame_tasks
from labrig.runlog import run_log
from rigcore.errors import LabrigError, SessionError
from sessions import open_session
from sessions.results import (
    ResultsWriter,
    damage,
    list_results,
    lock_results,
    read_results_table,
    results_state,
)

log = logging.getLogger(__name__)


@dataclass
class MethodRun:
    """What processing did for one method.

    Attributes
    ----------
    method : the method.
    frames : frames of the session.
    skipped : frames already in the results (not redone).
    processed : frames processed by this run (rows written).
    poses : of those, frames where the method returned a pose.
    errors : frames whose initializer raised (not written; a later run retries them).
    image_failures : of the processed frames, those whose image could not be read (written
        as failed, reason ``image: ...``; not done: a later run retries them).
    first_error : the first such error, for the message.
    status : ``complete``, ``interrupted`` or ``up to date`` (nothing to do).
    wall_time_s : wall time of this method's frames (overlapping with other methods').
    frame_time_s : summed per-frame processing time in the workers.
    """

    method: str
    frames: int = 0
    skipped: int = 0
    processed: int = 0
    poses: int = 0
    errors: int = 0
    image_failures: int = 0
    first_image_failure: str = ""
    first_error: str = ""
    dropped_quality: set[str] = field(default_factory=set)
    status: str = "up to date"
    reason: str = ""
    wall_time_s: float = 0.0
    frame_time_s: float = 0.0

    def describe(self) -> str:
        s = (f"{self.method}: {self.processed} frames processed ({self.poses} with a pose), "
             f"{self.skipped} already done, {self.frames} in the session")
        if self.image_failures:
            s += (f"; {self.image_failures} of them with an image that could not be read (left "
                  f"for a later run: restore the image and rerun), first: "
                  f"{self.first_image_failure}")
        if self.errors:
            s += f"; {self.errors} raised errors (left for a later run), first: {self.first_error}"
        if self.status == "interrupted":
            s += f"; interrupted: {self.reason}"
        return s


class _MethodWriter:
    """The results writer of one method, opened when the first rows are ready to write.

    New results are created once their quality columns are known: from the first
    successful frame, or the union over the first :attr:`DECLARE_AFTER` frames (a failed
    frame may report fewer signals). Existing results are resumed with their columns.
    """

    DECLARE_AFTER = 16

    def __init__(self, session_path: Path, method: str, params: dict, force: bool,
                 run: MethodRun) -> None:
        self.session_path = session_path
        self.method = method
        self.params = params
        self.run = run
        self.force = force
        self.writer: Any = None
        self.pending: list[dict] = []
        self.done: set[int] = set()
        self._failed = False
        # the results' lock, held from here (before their state on disk is read and the done
        # frames decided) until the writer closes: another labrig process, or the live
        # worker, writing them now is refused before anything is computed, and nobody can
        # write them between this reading and this writing
        self.lock = lock_results(session_path, method)
        try:
            self._check_existing(session_path, method, params, force)
        except BaseException:
            self.lock.release()
            raise

    def _check_existing(self, session_path: Path, method: str, params: dict,
                        force: bool) -> None:
        """Whether to resume, and the frames done; SessionError for results that cannot be
        resumed or replaced."""
        state, rel = results_state(session_path, method)
        if state == "file":
            raise SessionError(
                f"{session_path}/{rel} is a file, not a folder, so the results of {method} "
                "cannot be written there: move it away (labrig never deletes it)")
        if state == "foreign" and not force:
            raise SessionError(
                f"{session_path}/{rel} holds files but no run.yaml, so they are not labrig "
                "results that can be resumed: move them away, or replace them with "
                f"'labrig process {session_path} --force --method {method}' (force=True)")
        self.resume = method in list_results(session_path) and not force
        if self.resume:
            old, table = read_results_table(session_path, method)
            if _plain_json(old.get("params") or {}) != _plain_json(params):
                raise SessionError(
                    f"the results of {method} in {session_path} were made with other parameters "
                    f"({json.dumps(old.get('params'), sort_keys=True, default=str)}; now "
                    f"{json.dumps(params, sort_keys=True, default=str)}): rerun with the same "
                    "options (--options, --range-prior-mm, and --calibration when the "
                    "parameters name a camera) to resume them, or with --force to redo them")
            bad = damage(table)
            if bad:
                # refused before anything is written or repaired
                raise SessionError(
                    f"the results of {method} in {session_path} are damaged ({bad}), so they "
                    f"cannot be resumed; nothing was changed: see 'labrig check {session_path}', "
                    f"then redo them with 'labrig process {session_path} --force --method "
                    f"{method}' (force=True)")
            # a frame whose image could not be read is not done: retried once it is restored
            self.done = {int(i) for i, why in zip(table.df["index"], table.df["reason"], strict=True)
                         if not is_image_failure(why)}

    def add(self, row: dict) -> None:
        if self.writer is None:
            self.pending.append(row)
            if self.resume or len(self.pending) >= self.DECLARE_AFTER or \
                    any(r["success"] for r in self.pending):
                self._open()
            return
        self._write(row)

    def _open(self) -> None:
        # the writer takes over the lock (and releases it on close, or on its own failure)
        lock, self.lock = self.lock, None
        try:
            if self.resume:
                self.writer = ResultsWriter.resume(self.session_path, self.method, lock=lock)
            else:
                names = sorted({k for r in self.pending for k in r.get("quality", {})})
                self.writer = ResultsWriter.create(
                    self.session_path, self.method, quality_columns={n: "float" for n in names},
                    params=self.params, overwrite=self.force, lock=lock)
        except BaseException:
            self._failed = True
            raise
        rows, self.pending = self.pending, []
        for r in rows:
            self._write(r)

    def _write(self, r: dict) -> None:
        declared = {c.name for c in self.writer.columns}
        quality = {}
        for k, v in r.get("quality", {}).items():
            if k in declared:
                quality[k] = v
            else:
                self.run.dropped_quality.add(k)
        row = {"index": r["index"], "success": r["success"], "time_s": r.get("time_s", float("nan")),
               "reason": r.get("reason", ""), **quality}
        if r.get("T_cam_model") is not None:
            row["T_cam_model"] = r["T_cam_model"]
        self.writer.append(row)
        for name, img in (r.get("debug") or {}).items():
            self.writer.write_debug_image(r["index"], np.asarray(img), _debug_name(name))

    @property
    def opened(self) -> bool:
        return self.writer is not None or bool(self.pending)

    def close(self, status: str, reason: str = "") -> None:
        try:
            if self.writer is None and self.pending and not self._failed:
                self._open()
            if self.writer is not None:
                self.writer.close(status, reason)
        finally:
            if self.lock is not None:  # never handed to a writer
                self.lock.release()
                self.lock = None


def _debug_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]", "_", str(name))[:60]
    return s if s and s[0].isalnum() else f"d{s}"


def _plain_json(d: Any) -> str:
    return json.dumps(d, sort_keys=True, default=str)


def range_prior_m(session: Any, range_prior_mm: float | None = None,
                  no_prior: bool = False) -> float | None:
    """The coarse range prior (m) handed to the initializers, a hint within their tolerance
    (+-25 % by default): ``range_prior_mm`` if given, else the rig's
    ``acquisition.range_prior_mm`` (None: ``null``, the initializers estimate the range from
    the image); ``no_prior`` gives None whatever the rig says."""
    if no_prior:
        if range_prior_mm is not None:
            raise LabrigError("give either a range prior or no_prior, not both")
        return None
    if range_prior_mm is not None:
        if not (math.isfinite(range_prior_mm) and range_prior_mm > 0):
            raise LabrigError(f"the range prior must be a positive distance in mm, got {range_prior_mm}")
        return range_prior_mm / 1000.0
    try:
        mm = session.rig_config().acquisition.range_prior_mm
    except LabrigError:
        mm = None
    return None if mm is None else float(mm) / 1000.0


class _Reorder:
    """Releases results in frame order (rows are written in the session's frame order)."""

    def __init__(self, order: Iterable[int]) -> None:
        self.order = list(order)
        self.pos = 0
        self.held: dict[int, dict | None] = {}

    def put(self, index: int, row: dict | None) -> list[dict]:
        """Hold ``row`` of frame ``index`` (None: it gives no row); return the rows now in order."""
        self.held[index] = row
        out = []
        while self.pos < len(self.order) and self.order[self.pos] in self.held:
            r = self.held.pop(self.order[self.pos])
            self.pos += 1
            if r is not None:
                out.append(r)
        return out

    def rest(self) -> list[dict]:
        """Rows still held (an interrupted run writes them out of order rather than lose them)."""
        out = [r for _, r in sorted(self.held.items()) if r is not None]
        self.held.clear()
        return out


def process_session(
    session_path: str | Path,
    methods: str | Sequence[str] = "all",
    *,
    workers: int | None = None,
    force: bool = False,
    executor: str = "local",
    scheduler: Any = None,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    range_prior_mm: float | None = None,
    no_range_prior: bool = False,
    debug: bool = False,
    progress: bool | Callable[[str, int, int], None] = True,
    max_in_flight: int | None = None,
    calibration: str | Path | np.ndarray | None = None,
    accept_problems: bool = False,
) -> dict[str, MethodRun]:
    """Run ``methods`` on every frame of the session and write their results.

    Parameters
    ----------
    session_path : the session folder.
    methods : ``"all"``, a name, ``"svd,silhouette"`` or a list (:data:`METHODS`).
    workers : processes of the local executor (default: the CPU count).
    force : redo every frame (earlier results of these methods are replaced).
    executor : ``local``, ``dask`` or ``serial`` (see the module docstring).
    scheduler : the Dask scheduler's address (``tcp://host:8786``) or a ``distributed.Client``.
    options : per method, keyword options of its factory (stored in ``run.yaml: params``).
    range_prior_mm : override the rig configuration's coarse range prior (mm), a hint the
        initializers take within +-25 %.
    no_range_prior : give the initializers no prior whatever the rig configuration says
        (they estimate the range from the image).
    debug : ask the initializers for debug images and store them (``results/<m>/debug/``).
    progress : show a tqdm bar (True), nothing (False), or call ``progress(method, done, total)``.
    max_in_flight : tasks (frames, each with every method still to do on it) submitted
        ahead (default: 2 per worker, or per Dask thread, + 2); bounds memory.
    calibration : a calibration file (``labrig calibrate``) whose corrected camera model the
        initializers run with (:func:`labrig.process.methods.processing_camera`); None: the
        one recorded in the session, if it has corrections, else the session's intrinsics.
    accept_problems : process the frames that can be read even when ``frames.csv`` loses or
        repeats frames (malformed or cut rows, a repeated index: :mod:`labrig.problems`); the
        session's problems are logged as warnings either way.

    Returns
    -------
    ``{method: MethodRun}``.

    Raises
    ------
    SessionError : not a session, no camera intrinsics, frames lost or repeated (and not
        ``accept_problems``; checked before anything is written), or results made with other
        parameters (and not ``force``).
    LabrigError : unknown method, unloadable initializer, unreachable Dask scheduler.
    """
    check_problems(session_path, frame_problems(open_session(session_path)),
                   accept=accept_problems,
                   remedy=f"pass {ACCEPT_FLAG} to process the frames that can be read")
    job = Processing(session_path, methods, force=force, options=options,
                     range_prior_mm=range_prior_mm, no_range_prior=no_range_prior, debug=debug,
                     calibration=calibration)
    root, names, prior = job.root, job.names, job.prior
    workers = max(1, int(workers or os.cpu_count() or 1))
    frames = job.session.frames
    # a repeated index (a damaged frames.csv) is processed once, from its first row, the one
    # Session.image reads
    indices = list(dict.fromkeys(int(i) for i in frames["index"]))
    has_image: dict[int, bool] = {}
    for i, img in zip(frames["index"], frames["image"], strict=True):
        has_image.setdefault(int(i), bool(img))

    # one task per frame with every method still to do on it: the image is read once
    by_frame: dict[int, list[FrameTask]] = {}
    reorder: dict[str, _Reorder] = {}
    no_image_rows: dict[str, list[dict]] = {}
    for m in names:
        pending = [i for i in indices if i not in job.done[m]]
        job.runs[m].skipped = len(indices) - len(pending)
        reorder[m] = _Reorder(pending)
        no_image_rows[m] = []
        for i in pending:
            if has_image[i]:
                by_frame.setdefault(i, []).append(job.task(m, i))
            else:
                no_image_rows[m].append(no_image_row(i))
    todo = [by_frame[i] for i in indices if i in by_frame]
    total = sum(len(g) for g in todo) + sum(len(v) for v in no_image_rows.values())
    logs = contextlib.ExitStack()
    with contextlib.suppress(OSError):  # a log that cannot be written stops nothing
        logs.enter_context(run_log(root, "process"))
    log.info("processing %s: %s, %d frames to do of %d, executor %s (%d workers), range prior %s, "
             "camera model: %s", root, ", ".join(names), total, len(indices) * len(names), executor,
             workers, "none" if prior is None else f"{prior:.3f} m", job.camera_source)
    bar, report = _progress(progress, total)
    status, reason = "complete", ""
    pool = None
    try:
        for m in names:
            for r in no_image_rows[m]:
                _accept(r, m, job, reorder)
                report(m, 1)
        if todo:
            job.prepare({t.method for g in todo for t in g})
            pool = _make_pool(executor, workers, scheduler)
            slots = pool.capacity(workers) if hasattr(pool, "capacity") else workers
            window = max_in_flight or (2 * slots + 2)
            it = iter(todo)
            inflight: dict[Any, list[FrameTask]] = {}
            exhausted = False
            while inflight or not exhausted:
                while not exhausted and len(inflight) < window:
                    group = next(it, None)
                    if group is None:
                        exhausted = True
                        break
                    inflight[pool.submit(run_frame_tasks, group)] = group
                if not inflight:
                    break
                done, _ = pool.wait_any(set(inflight))
                for f in done:
                    group = inflight.pop(f)
                    try:
                        rows = f.result()  # a failure to build the initializer propagates
                    except cf.BrokenExecutor:
                        raise LabrigError(
                            "a worker process died while processing (killed, or out of "
                            "memory?): the frames done so far are kept; rerun to resume, with "
                            "fewer --workers if memory is short") from None
                    for task, r in zip(group, rows, strict=True):
                        _accept(r, task.method, job, reorder)
                        report(task.method, 1)
    except KeyboardInterrupt as e:
        # a stop asked by the caller (the live backlog's SIGTERM or timeout) says which
        status, reason = "interrupted", str(e) or "interrupted by the user (Ctrl-C)"
        raise
    except LabrigError as e:
        # an expected error (bad options, a damaged session...): the caller says it in one
        # line (labrig: error: ...); the traceback goes to DEBUG only (the run log with -vv)
        status, reason = "interrupted", f"{type(e).__name__}: {e}"
        log.info("processing stopped: %s", e)
        log.debug("processing stopped", exc_info=True)
        raise
    except BaseException as e:
        status, reason = "interrupted", f"{type(e).__name__}: {e}"
        log.exception("processing stopped")
        raise
    finally:
        if pool is not None:
            pool.shutdown(cancel=status != "complete")
        for m in names:
            for r in reorder[m].rest():
                job.write(r, m)
        job.close(status, reason)
        if bar is not None:
            bar.close()
        logs.close()
        if executor == "serial":
            _STATES.clear()  # the next call may see a resumed, longer session
    return job.runs


class Processing:
    """The results writers and bookkeeping of one processing run over one session.

    Shared by :func:`process_session` (frames from the session, over a pool) and the live
    worker of ``labrig acquire --live`` (:mod:`labrig.live`: frames as they are recorded,
    in one process), so that both write the same results in the same format, with the
    same parameters, and either resumes the other's.

    Opening checks the session (camera intrinsics, nominal model), the methods and,
    for results already there, that they were made with the same parameters
    (SessionError otherwise, unless ``force``).

    The camera model is :func:`labrig.process.methods.processing_camera`'s: a calibration's
    corrected intrinsics when it has them (``calibration``, else the one recorded in the
    session), else the session's (``camera`` and ``camera_source``). Corrected intrinsics
    are part of the results' parameters (``run.yaml: params.camera``), so results made with
    other intrinsics are not mixed with them.
    """

    def __init__(self, session_path: str | Path, methods: str | Sequence[str] = "all", *,
                 force: bool = False, options: Mapping[str, Mapping[str, Any]] | None = None,
                 range_prior_mm: float | None = None, no_range_prior: bool = False,
                 debug: bool = False, calibration: str | Path | np.ndarray | None = None) -> None:
        self.root = Path(session_path).resolve()
        self.session = open_session(self.root)
        self.names = resolve_methods(methods)
        # SessionError now (no intrinsics), not in every worker
        self.camera, self.camera_source = processing_camera(self.session, calibration)
        own = self.camera == self.session.camera_model()
        self._camera_json = "" if own else json.dumps(self.camera.to_dict(), sort_keys=True)
        nominal_model(self.session)
        self.prior = range_prior_m(self.session, range_prior_mm, no_range_prior)
        self.opts = {m: dict((options or {}).get(m, {})) for m in self.names}
        self._opts_json = {m: json.dumps(self.opts[m], sort_keys=True) for m in self.names}
        self.debug = debug
        n = int(self.session.frames["index"].nunique())
        self.runs = {m: MethodRun(m, frames=n) for m in self.names}
        self.writers: dict[str, _MethodWriter] = {}
        try:
            for m in self.names:
                params = {"factory": METHODS[m], "options": self.opts[m],
                          "range_prior_m": self.prior}
                if not own:  # the session's own intrinsics are implied (earlier results stay valid)
                    params["camera"] = self.camera.to_dict()
                self.writers[m] = _MethodWriter(self.root, m, params, force, self.runs[m])
        except BaseException:
            for w in self.writers.values():  # the locks of the methods before the refused one
                w.close("interrupted", "not processed")
            raise
        #: per method, the frames in its results (earlier runs' and this run's)
        self.done: dict[str, set[int]] = {m: set(w.done) for m, w in self.writers.items()}
        self._t0 = {m: time.perf_counter() for m in self.names}

    def task(self, method: str, index: int) -> FrameTask:
        """The worker's task for frame ``index`` of ``method``."""
        return FrameTask(str(self.root), method, METHODS[method], self._opts_json[method],
                         int(index), self.prior, self.debug, self._camera_json)

    def prepare(self, methods: Iterable[str] | None = None) -> None:
        """Run the factories' ``prepare`` hooks (e.g. build the silhouette view database)."""
        _prepare(set(self.names if methods is None else methods), self.session, self.opts,
                 self.camera)

    def write(self, r: dict, method: str) -> None:
        """Write a worker's result row (:func:`labrig.process.worker.run_frame`) of ``method``."""
        run = self.runs[method]
        self.writers[method].add(r)
        self.done[method].add(int(r["index"]))
        run.processed += 1
        run.poses += int(bool(r["success"]))
        if is_image_failure(r.get("reason")):
            run.image_failures += 1
            run.first_image_failure = run.first_image_failure or \
                f"frame {r['index']}: {r['reason']}"
        run.frame_time_s += float(r.get("time_s") or 0.0)

    def error(self, r: dict, method: str) -> None:
        """Count a frame whose initializer raised (not written: a later run retries it)."""
        run = self.runs[method]
        run.errors += 1
        run.first_error = run.first_error or f"frame {r['index']}: {r['error']}"

    def close(self, status: str, reason: str = "") -> None:
        """Close every method's results ``status`` (``interrupted`` too if frames raised);
        a method whose results fail to close does not keep the others open (the first such
        error is raised once all are closed)."""
        first_error: Exception | None = None
        for m in self.names:
            run = self.runs[m]
            st = status if status != "complete" else ("interrupted" if run.errors else "complete")
            rs = reason or (f"{run.errors} frames raised errors, first: {run.first_error}"
                            if run.errors else "")
            opened = self.writers[m].opened
            try:
                self.writers[m].close(st, rs)  # unopened: only its lock is released
            except Exception as e:  # the other methods are closed all the same
                log.error("closing the results of %s failed: %s: %s", m, type(e).__name__, e)
                first_error = first_error or e
                st, rs = "interrupted", f"{type(e).__name__}: {e}"
            if opened:
                run.status, run.reason = st, rs
            elif run.errors:
                run.status, run.reason = "interrupted", rs
            run.wall_time_s = time.perf_counter() - self._t0[m]
            log.info("%s (%s, %.1f s)", run.describe(), run.status, run.wall_time_s)
        if first_error is not None:
            raise first_error


def no_image_row(index: int) -> dict:
    """The result row of a frame recorded without an image."""
    return {"index": int(index), "success": False, "quality": {},
            "reason": "no image (see the frame's flags)", "time_s": 0.0}


def _prepare(methods: set[str], session: Any, opts: Mapping[str, Mapping[str, Any]],
             camera: Any) -> None:
    """Run the ``prepare`` hook of each factory that has one (e.g. build a shared cache)."""
    model = None
    for m in sorted(methods):
        prep = getattr(_import(METHODS[m]), "prepare", None)
        if prep is None:
            continue
        if model is None:
            model = nominal_model(session)
        prep(model, camera, **opts.get(m, {}))


def _accept(r: dict, method: str, job: Processing, reorder: dict[str, _Reorder]) -> None:
    if "error" in r:
        job.error(r, method)
        ready = reorder[method].put(r["index"], None)
    else:
        ready = reorder[method].put(r["index"], r)
    for row in ready:
        job.write(row, method)


def _progress(progress: bool | Callable[[str, int, int], None], total: int):
    """A tqdm bar (or a callback) and the function that advances it."""
    counts: dict[str, int] = {}
    if callable(progress):
        def report(method: str, n: int) -> None:
            counts[method] = counts.get(method, 0) + n
            progress(method, sum(counts.values()), total)
        return None, report
    if not progress or total == 0:
        return None, lambda method, n: None
    bar = tqdm(total=total, unit="frame", desc="processing", dynamic_ncols=True)

    def report(method: str, n: int) -> None:
        counts[method] = counts.get(method, 0) + n
        bar.set_postfix_str(" ".join(f"{k} {v}" for k, v in counts.items()), refresh=False)
        bar.update(n)
    return bar, report

