"""Offline processing: run the pose initializers on every frame of a session (``labrig process``).

For each method, every frame's image goes through the method's initializer and one row per
frame is written to ``results/<method>/estimates.csv`` through
:class:`sessions.results.ResultsWriter` (the estimated ``T_cam_model``, success, time,
reason, the quality signals): recorded data is never touched. A second run resumes: frames
already in the results are skipped (``force=True`` redoes them all). Results made with other
parameters are not mixed with new ones: such a run asks for ``force``.

Work is spread over

* ``executor="local"`` (default): a :class:`concurrent.futures.ProcessPoolExecutor` of
  ``workers`` processes;
* ``executor="dask"``: a Dask cluster (``scheduler``: its address, or a
  ``distributed.Client``); the workers must see the session folder at the same path;
* ``executor="serial"``: this process, one frame after the other (debugging, tests).

Each task is one frame: the worker reads that one image (never a whole session), runs the
initializer it built once (per worker process and thread, from the session's recorded camera
model and the NOMINAL target model) and returns a small result; the parent writes rows in
frame order. Algorithms get the image, the intrinsics, the target model and the coarse range
prior of the rig configuration (``acquisition.range_prior_mm``), never the ground truth.

Methods are registered in :data:`METHODS` as ``name -> "module:attribute"`` of a factory
``factory(model, camera, **options)`` returning an object with
``estimate(image, range_prior_m=None, debug=False) -> poseinit.result.PoseInitResult``;
modules are imported lazily, in the workers. A factory may carry a ``prepare(model,
camera, **options)`` attribute, run once in the parent before the workers start (the
silhouette method builds its cached view database there).

Evaluation (:func:`evaluate_session`) joins the results with the ground truth: the mocap
poses of the session and ``T_support_cam`` from a calibration file (``labrig calibrate``) or
a calibration recorded in the session (``session.yaml: metadata.calibration``). Never the
simulator's hidden truth.
"""

from __future__ import annotations

import concurrent.futures as cf
import importlib
import json
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rigcore.errors import CalibrationError, LabrigError, SessionError

METHODS: dict[str, str] = {
    "svd": "labrig.process:svd_initializer",
    "silhouette": "labrig.process:silhouette_initializer",
}
"""Method name -> ``"module:attribute"`` of its initializer factory (imported lazily)."""

DEFAULT_METHODS = ("svd", "silhouette")
"""What ``--method all`` runs."""

EXECUTORS = ("local", "dask", "serial")


def register_method(name: str, factory: str) -> None:
    """Add (or replace) a method: ``factory`` is ``"module:attribute"`` of its factory.

    The factory is imported by name in each worker, so it must be importable there.
    """
    from sessions.schema import check_name

    check_name(name, "method")
    if not isinstance(factory, str) or factory.count(":") != 1:
        raise ValueError(f"factory must be 'module:attribute', got {factory!r}")
    METHODS[name] = factory


def resolve_methods(methods: str | Sequence[str]) -> list[str]:
    """Method names from ``"all"``, one name, a comma-separated list or a sequence."""
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    out: list[str] = []
    for m in methods:
        for name in (DEFAULT_METHODS if m == "all" else (m,)):
            if name not in METHODS:
                raise LabrigError(
                    f"unknown method {name!r}: known methods are {', '.join(sorted(METHODS))} "
                    "(or 'all')")
            if name not in out:
                out.append(name)
    if not out:
        raise LabrigError("no method given: use --method svd, silhouette or all")
    return out


def _import(spec: str) -> Any:
    module, attr = spec.split(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise LabrigError(
            f"cannot load the initializer {spec!r}: {e}. Is that method installed in this "
            "environment (and on every Dask worker)?") from None


def dataclass_options(cls: type, data: Mapping[str, Any] | None, what: str) -> Any:
    """``cls()`` with the values of ``data`` (plain YAML data) put in, nested dataclasses too.

    Raises ConfigError naming the option path on an unknown name or a rejected value.
    """
    import dataclasses

    from rigcore.errors import ConfigError

    def put(obj: Any, d: Any, path: str) -> Any:
        if not isinstance(d, Mapping):
            raise ConfigError(f"expected a mapping of options, got {d!r}", path)
        names = [f.name for f in dataclasses.fields(obj) if f.init]
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k not in names:
                raise ConfigError(f"unknown option {k!r}; options: {', '.join(names)}",
                                  f"{path}.{k}")
            cur = getattr(obj, k)
            if dataclasses.is_dataclass(cur) and isinstance(v, Mapping):
                kw[k] = put(cur, v, f"{path}.{k}")
            elif isinstance(cur, tuple) and isinstance(v, list):
                kw[k] = tuple(v)
            else:
                kw[k] = v
        try:
            return dataclasses.replace(obj, **kw)
        except (TypeError, ValueError) as e:
            raise ConfigError(str(e), path) from None

    return put(cls(), data or {}, what)


def svd_initializer(model: Any, camera: Any, **options: Any) -> Any:
    """The SVD initializer; ``options`` set fields of :class:`poseinit.svd.initializer.SvdOptions`."""
    from poseinit.svd.initializer import SvdInitializer, SvdOptions

    return SvdInitializer(model, camera, dataclass_options(SvdOptions, options, "svd"))


def silhouette_initializer(model: Any, camera: Any, *, grid: Mapping[str, Any] | None = None,
                           database: Mapping[str, Any] | None = None, cache_dir: str | None = None,
                           **options: Any) -> Any:
    """The silhouette-matching initializer with its view database.

    Parameters
    ----------
    grid : the view grid in people's units, the arguments of
        :meth:`poseinit.silhouette.database.ViewGrid.from_deg` (``ranges_mm``,
        ``elevations_deg``, ``azimuth_step_deg``); default the reference's 756 views.
    database : fields of :class:`poseinit.silhouette.database.DatabaseOptions`.
    cache_dir : where :mod:`labrig.dbcache` keeps built databases.
    options : fields of :class:`poseinit.silhouette.initializer.SilhouetteOptions`.

    The database (hundreds of renders) is built once per model, camera, grid and options
    and kept by :mod:`labrig.dbcache`, so the workers of a run, and later runs, load it.
    """
    from poseinit.silhouette.database import DatabaseOptions, ViewGrid
    from poseinit.silhouette.initializer import SilhouetteInitializer, SilhouetteOptions

    g_ = ViewGrid.from_deg(**{k: tuple(v) if isinstance(v, list) else v
                              for k, v in (grid or {}).items()}) if grid else ViewGrid()
    db_opts = dataclass_options(DatabaseOptions, database, "silhouette.database")
    db = _view_database(model, camera, g_, db_opts, cache_dir)
    return SilhouetteInitializer(model, camera, db,
                                 dataclass_options(SilhouetteOptions, options, "silhouette"))


def _silhouette_prepare(model: Any, camera: Any, *, grid: Mapping[str, Any] | None = None,
                        database: Mapping[str, Any] | None = None, cache_dir: str | None = None,
                        **options: Any) -> None:
    """Build the view database once, before the workers start, so that they all load it."""
    try:
        from labrig import dbcache  # noqa: F401 - without the cache there is nothing to share
    except ImportError:
        return
    from poseinit.silhouette.database import DatabaseOptions, ViewGrid

    g_ = ViewGrid.from_deg(**{k: tuple(v) if isinstance(v, list) else v
                              for k, v in (grid or {}).items()}) if grid else ViewGrid()
    _view_database(model, camera, g_, dataclass_options(DatabaseOptions, database,
                                                        "silhouette.database"), cache_dir)


silhouette_initializer.prepare = _silhouette_prepare  # type: ignore[attr-defined]


def _view_database(model: Any, camera: Any, grid: Any, options: Any, cache_dir: str | None) -> Any:
    """The view database from :mod:`labrig.dbcache` (built and stored on a miss)."""
    from poseinit.silhouette.database import ViewDatabase, build_database, database_key

    try:
        from labrig import dbcache
    except ImportError:
        # without the on-disk cache each worker builds its own copy (slower, same result)
        return build_database(model, camera, grid, options)
    data = dbcache.load_or_build(
        database_key(model, camera, grid, options),
        lambda: build_database(model, camera, grid, options).to_bytes(),
        cache_dir if cache_dir is not None else dbcache.default_cache_dir(),
        prefix="silhouette-db", validate=ViewDatabase.from_bytes)
    return ViewDatabase.from_bytes(data)


# =========================================================================== worker side


@dataclass(frozen=True)
class FrameTask:
    """One frame of one method, as sent to a worker (small and picklable)."""

    session: str
    method: str
    factory: str
    options_json: str
    index: int
    range_prior_m: float | None
    debug: bool = False


@dataclass
class _WorkerState:
    session: Any
    initializer: Any


_STATES: dict[tuple, _WorkerState] = {}
_STATES_LOCK = threading.Lock()


def _state_for(task: FrameTask) -> _WorkerState:
    """The worker's session and initializer for this task, built on first use.

    Keyed by thread too: an initializer may keep per-call buffers, and a Dask worker runs
    several threads in one process.
    """
    key = (task.session, task.method, task.factory, task.options_json, threading.get_ident())
    st = _STATES.get(key)
    if st is not None:
        return st
    with _STATES_LOCK:
        st = _STATES.get(key)
        if st is None:
            st = _build_state(task)
            _STATES[key] = st
    return st


def _build_state(task: FrameTask) -> _WorkerState:
    from sessions import open_session

    session = open_session(task.session)
    model = nominal_model(session)
    camera = session.camera_model()
    factory = _import(task.factory)
    try:
        init = factory(model, camera, **json.loads(task.options_json))
    except LabrigError:
        raise
    except (TypeError, ValueError) as e:
        raise LabrigError(f"cannot build the {task.method} initializer with options "
                          f"{task.options_json}: {type(e).__name__}: {e}") from None
    if not callable(getattr(init, "estimate", None)):
        raise LabrigError(f"the factory {task.factory!r} of method {task.method!r} returned "
                          f"{type(init).__name__}, which has no estimate(image, ...) method")
    return _WorkerState(session, init)


def nominal_model(session: Any) -> Any:
    """The NOMINAL target model named by the session (what the algorithms may know)."""
    from rigcore.target import load_target

    name = session.meta.target or session.rig_config().target
    return load_target(name)


def run_frame(task: FrameTask) -> dict[str, Any]:
    """Process one frame (runs in a worker): returns its result row and debug images.

    A frame whose image cannot be read is a failed frame (reason ``image: ...``); an
    exception inside the initializer is returned as ``error`` so the parent can report it
    without writing the frame (a later run retries it).
    """
    st = _state_for(task)
    try:
        image = st.session.image(task.index)
    except SessionError as e:
        return {"index": task.index, "success": False, "reason": f"image: {e}", "quality": {},
                "time_s": 0.0}
    t0 = time.perf_counter()
    try:
        res = st.initializer.estimate(image, range_prior_m=task.range_prior_m, debug=task.debug)
    except Exception as e:  # a bug or misuse in the method: reported, frame left undone
        return {"index": task.index, "error": f"{type(e).__name__}: {e}"}
    dt = time.perf_counter() - t0
    out: dict[str, Any] = {
        "index": task.index,
        "success": bool(res.success and res.T_cam_model is not None),
        "reason": str(res.reason or ""),
        "quality": {str(k): _as_float(v) for k, v in (res.quality or {}).items()},
        "time_s": dt,
    }
    if out["success"]:
        T = np.asarray(res.T_cam_model, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            out.update(success=False, reason=f"the method returned a bad pose (shape {T.shape})")
        else:
            out["T_cam_model"] = T
    if task.debug and res.debug:
        out["debug"] = dict(res.debug)
    return out


def _as_float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


# =========================================================================== executors


class _SerialPool:
    """Runs each task when submitted, in this process (futures already done)."""

    def submit(self, fn: Callable, *args: Any) -> cf.Future:
        f: cf.Future = cf.Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
            f.set_exception(e)
        return f

    @staticmethod
    def wait_any(futures: set) -> tuple[set, set]:
        return set(futures), set()

    def shutdown(self, cancel: bool = False) -> None:
        pass


_THREAD_LIMITS: list[Any] = []


def limit_threads(threads: int) -> None:
    """Cap OpenCV's and the BLAS libraries' threads in this process (a pool worker).

    A single worker's OpenCV and numpy already spread over the cores; ``workers``
    processes each doing so would fight over them, so each gets its share.
    """
    import cv2

    cv2.setNumThreads(int(threads))
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency, but the cap is only an optimisation
        return
    _THREAD_LIMITS.append(threadpool_limits(limits=int(threads)))  # kept: the cap stays


class _LocalPool:
    def __init__(self, workers: int) -> None:
        import multiprocessing

        # spawn, not fork: the parent may run threads (progress bar, Dask) that a fork
        # would copy mid-lock; every task and factory is importable by name anyway
        share = max(1, (os.cpu_count() or 1) // workers)
        self._ex = cf.ProcessPoolExecutor(max_workers=workers,
                                          mp_context=multiprocessing.get_context("spawn"),
                                          initializer=limit_threads, initargs=(share,))

    def submit(self, fn: Callable, *args: Any) -> cf.Future:
        return self._ex.submit(fn, *args)

    @staticmethod
    def wait_any(futures: set) -> tuple[set, set]:
        done, rest = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
        return set(done), set(rest)

    def shutdown(self, cancel: bool = False) -> None:
        self._ex.shutdown(wait=True, cancel_futures=cancel)


class _DaskPool:
    def __init__(self, scheduler: Any) -> None:
        try:
            import distributed
        except ImportError:
            raise LabrigError(
                "the dask executor needs dask.distributed: pip install 'labrig[dask]'") from None
        self._distributed = distributed
        if isinstance(scheduler, distributed.Client):
            self.client, self._own = scheduler, False
        elif scheduler is None:
            raise LabrigError("--executor dask needs --scheduler ADDRESS (tcp://host:8786)")
        else:
            try:
                self.client, self._own = distributed.Client(scheduler, timeout="10s"), True
            except (OSError, TimeoutError) as e:
                raise LabrigError(f"cannot reach the Dask scheduler at {scheduler}: {e}. Start "
                                  "it (dask scheduler) or check the address") from None

    def submit(self, fn: Callable, *args: Any) -> Any:
        return self.client.submit(fn, *args, pure=False)

    def capacity(self, workers: int) -> int:
        """Tasks the cluster runs at once (its threads), whatever ``--workers`` says."""
        try:
            return max(1, sum(self.client.nthreads().values()))
        except Exception:  # an old or odd scheduler: fall back to the local figure
            return workers

    def wait_any(self, futures: set) -> tuple[set, set]:
        res = self._distributed.wait(list(futures), return_when="FIRST_COMPLETED")
        return set(res.done), set(res.not_done)

    def shutdown(self, cancel: bool = False) -> None:
        if self._own:
            self.client.close()


def _make_pool(executor: str, workers: int, scheduler: Any) -> Any:
    if executor == "serial":
        return _SerialPool()
    if executor == "local":
        return _LocalPool(workers)
    if executor == "dask":
        return _DaskPool(scheduler)
    raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")


# =========================================================================== the parent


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
    first_error: str = ""
    dropped_quality: set[str] = field(default_factory=set)
    status: str = "up to date"
    reason: str = ""
    wall_time_s: float = 0.0
    frame_time_s: float = 0.0

    def describe(self) -> str:
        s = (f"{self.method}: {self.processed} frames processed ({self.poses} with a pose), "
             f"{self.skipped} already done, {self.frames} in the session")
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
        from sessions.results import list_results, read_results_table

        self.session_path = session_path
        self.method = method
        self.params = params
        self.run = run
        self.force = force
        self.writer: Any = None
        self.pending: list[dict] = []
        self.done: set[int] = set()
        self.resume = method in list_results(session_path) and not force
        if self.resume:
            old, table = read_results_table(session_path, method)
            if _plain_json(old.get("params") or {}) != _plain_json(params):
                raise SessionError(
                    f"the results of {method} in {session_path} were made with other parameters "
                    f"({json.dumps(old.get('params'), sort_keys=True, default=str)}; now "
                    f"{json.dumps(params, sort_keys=True, default=str)}): rerun with --force to "
                    "redo them")
            self.done = {int(i) for i in table.df["index"]}

    def add(self, row: dict) -> None:
        if self.writer is None:
            self.pending.append(row)
            if self.resume or len(self.pending) >= self.DECLARE_AFTER or \
                    any(r["success"] for r in self.pending):
                self._open()
            return
        self._write(row)

    def _open(self) -> None:
        from sessions.results import ResultsWriter

        if self.resume:
            self.writer = ResultsWriter.resume(self.session_path, self.method)
        else:
            names = sorted({k for r in self.pending for k in r.get("quality", {})})
            self.writer = ResultsWriter.create(
                self.session_path, self.method, quality_columns={n: "float" for n in names},
                params=self.params, overwrite=self.force)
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
        if self.writer is None and self.pending:
            self._open()
        if self.writer is not None:
            self.writer.close(status, reason)


def _debug_name(name: str) -> str:
    import re

    s = re.sub(r"[^A-Za-z0-9_.-]", "_", str(name))[:60]
    return s if s and s[0].isalnum() else f"d{s}"


def _plain_json(d: Any) -> str:
    return json.dumps(d, sort_keys=True, default=str)


def range_prior_m(session: Any, range_prior_mm: float | None = None) -> float | None:
    """The coarse range prior: ``range_prior_mm`` if given, else the rig's ``acquisition.range_prior_mm``."""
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
    debug: bool = False,
    progress: bool | Callable[[str, int, int], None] = True,
    max_in_flight: int | None = None,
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
    range_prior_mm : override the rig configuration's coarse range prior (mm).
    debug : ask the initializers for debug images and store them (``results/<m>/debug/``).
    progress : show a tqdm bar (True), nothing (False), or call ``progress(method, done, total)``.
    max_in_flight : tasks submitted ahead (default: 2 per worker, or per Dask thread, + 2);
        bounds memory.

    Returns
    -------
    ``{method: MethodRun}``.

    Raises
    ------
    SessionError : not a session, no camera intrinsics, or results made with other
        parameters (and not ``force``).
    LabrigError : unknown method, unloadable initializer, unreachable Dask scheduler.
    """
    from sessions import open_session

    root = Path(session_path).resolve()
    session = open_session(root)
    names = resolve_methods(methods)
    session.camera_model()  # SessionError now, not in every worker
    nominal_model(session)
    prior = range_prior_m(session, range_prior_mm)
    opts = {m: dict((options or {}).get(m, {})) for m in names}
    workers = max(1, int(workers or os.cpu_count() or 1))
    frames = session.frames
    indices = [int(i) for i in frames["index"]]
    has_image = {int(i): bool(img) for i, img in zip(frames["index"], frames["image"], strict=True)}

    runs = {m: MethodRun(m, frames=len(indices)) for m in names}
    writers: dict[str, _MethodWriter] = {}
    todo: list[FrameTask] = []
    reorder: dict[str, _Reorder] = {}
    no_image_rows: dict[str, list[dict]] = {}
    for m in names:
        params = {"factory": METHODS[m], "options": opts[m], "range_prior_m": prior}
        w = _MethodWriter(root, m, params, force, runs[m])
        writers[m] = w
        pending = [i for i in indices if i not in w.done]
        runs[m].skipped = len(indices) - len(pending)
        reorder[m] = _Reorder(pending)
        no_image_rows[m] = []
        oj = json.dumps(opts[m], sort_keys=True)
        for i in pending:
            if has_image[i]:
                todo.append(FrameTask(str(root), m, METHODS[m], oj, i, prior, debug))
            else:
                no_image_rows[m].append({"index": i, "success": False, "quality": {},
                                         "reason": "no image (see the frame's flags)",
                                         "time_s": 0.0})
    total = len(todo) + sum(len(v) for v in no_image_rows.values())
    bar, report = _progress(progress, total)
    status, reason = "complete", ""
    pool = None
    t0 = {m: time.perf_counter() for m in names}
    try:
        for m in names:
            for r in no_image_rows[m]:
                _accept(r, m, runs, writers, reorder)
                report(m, 1)
        if todo:
            _prepare({t.method for t in todo}, session, opts)
            pool = _make_pool(executor, workers, scheduler)
            slots = pool.capacity(workers) if hasattr(pool, "capacity") else workers
            window = max_in_flight or (2 * slots + 2)
            it = iter(todo)
            inflight: dict[Any, FrameTask] = {}
            exhausted = False
            while inflight or not exhausted:
                while not exhausted and len(inflight) < window:
                    task = next(it, None)
                    if task is None:
                        exhausted = True
                        break
                    inflight[pool.submit(run_frame, task)] = task
                if not inflight:
                    break
                done, _ = pool.wait_any(set(inflight))
                for f in done:
                    task = inflight.pop(f)
                    try:
                        r = f.result()  # a failure to build the initializer propagates
                    except cf.BrokenExecutor:
                        raise LabrigError(
                            "a worker process died while processing (killed, or out of "
                            "memory?): the frames done so far are kept; rerun to resume, with "
                            "fewer --workers if memory is short") from None
                    _accept(r, task.method, runs, writers, reorder)
                    report(task.method, 1)
    except KeyboardInterrupt:
        status, reason = "interrupted", "interrupted by the user (Ctrl-C)"
        raise
    except BaseException as e:
        status, reason = "interrupted", f"{type(e).__name__}: {e}"
        raise
    finally:
        if pool is not None:
            pool.shutdown(cancel=status != "complete")
        for m in names:
            for r in reorder[m].rest():
                _write_result(r, m, runs, writers)
            run = runs[m]
            st = status if status != "complete" else ("interrupted" if run.errors else "complete")
            rs = reason or (f"{run.errors} frames raised errors, first: {run.first_error}"
                            if run.errors else "")
            if writers[m].opened:
                writers[m].close(st, rs)
                run.status, run.reason = st, rs
            elif run.errors:
                run.status, run.reason = "interrupted", rs
            run.wall_time_s = time.perf_counter() - t0[m]
        if bar is not None:
            bar.close()
        if executor == "serial":
            _STATES.clear()  # the next call may see a resumed, longer session
    return runs


def _prepare(methods: set[str], session: Any, opts: Mapping[str, Mapping[str, Any]]) -> None:
    """Run the ``prepare`` hook of each factory that has one (e.g. build a shared cache)."""
    model = camera = None
    for m in sorted(methods):
        prep = getattr(_import(METHODS[m]), "prepare", None)
        if prep is None:
            continue
        if model is None:
            model, camera = nominal_model(session), session.camera_model()
        prep(model, camera, **opts.get(m, {}))


def _accept(r: dict, method: str, runs: dict[str, MethodRun], writers: dict[str, _MethodWriter],
            reorder: dict[str, _Reorder]) -> None:
    run = runs[method]
    if "error" in r:
        run.errors += 1
        run.first_error = run.first_error or f"frame {r['index']}: {r['error']}"
        ready = reorder[method].put(r["index"], None)
    else:
        ready = reorder[method].put(r["index"], r)
    for row in ready:
        _write_result(row, method, runs, writers)


def _write_result(r: dict, method: str, runs: dict[str, MethodRun],
                  writers: dict[str, _MethodWriter]) -> None:
    run = runs[method]
    writers[method].add(r)
    run.processed += 1
    run.poses += int(bool(r["success"]))
    run.frame_time_s += float(r.get("time_s") or 0.0)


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
    from tqdm import tqdm

    bar = tqdm(total=total, unit="frame", desc="processing", dynamic_ncols=True)

    def report(method: str, n: int) -> None:
        counts[method] = counts.get(method, 0) + n
        bar.set_postfix_str(" ".join(f"{k} {v}" for k, v in counts.items()), refresh=False)
        bar.update(n)
    return bar, report


# =========================================================================== evaluation (reads)


@dataclass
class MethodEvaluation:
    """One method's results joined with the ground truth (see :func:`evaluate_session`).

    Attributes
    ----------
    method : the method.
    errors : per-frame errors and success (:class:`rigcore.evaluate.FrameErrors`).
    summary : Table I figures (:class:`rigcore.evaluate.MethodSummary`).
    T_est : (N, 4, 4) estimates (identity where none), one per frame of ``errors``.
    quality : (N rows) the method's quality columns, aligned with ``errors``.
    reasons : (N,) the reason column.
    time_s : (N,) processing time per frame.
    missing : frames of the session not (yet) in the results.
    run : ``run.yaml`` of the results.
    """

    method: str
    errors: Any
    summary: Any
    T_est: np.ndarray
    quality: Any
    reasons: list[str]
    time_s: np.ndarray
    missing: int
    run: dict[str, Any]


@dataclass
class SessionEvaluation:
    """All methods of one session against the ground truth.

    ``T_true`` (N, 4, 4) and ``truth_valid`` (N,) follow ``session.frames``;
    ``calibration_source`` says where ``T_support_cam`` came from.
    """

    session: Any
    T_support_cam: np.ndarray
    calibration_source: str
    T_true: np.ndarray
    truth_valid: np.ndarray
    methods: dict[str, MethodEvaluation]
    rule: Any


def _T_from_calibration_mapping(d: Any, where: str) -> np.ndarray:
    try:
        block = d["T_support_cam"]
        T = np.asarray(block["matrix"] if isinstance(block, Mapping) else block, dtype=float)
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{where}: no T_support_cam matrix (a 4x4 list) in it") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise CalibrationError(f"{where}: T_support_cam is not a finite 4x4 matrix")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6:
        raise CalibrationError(f"{where}: T_support_cam is not a rigid transform")
    return T


def session_T_support_cam(session: Any, calibration: str | Path | np.ndarray | None = None
                          ) -> tuple[np.ndarray, str]:
    """``T_support_cam`` for evaluating a session, and where it came from.

    ``calibration`` may be a calibration file (``labrig calibrate``) or a 4x4 array; without
    it, the calibration recorded in the session (``session.yaml: metadata.calibration``,
    the calibration file's mapping, as ``labrig import`` writes it).

    Raises
    ------
    CalibrationError : none given and none recorded. The simulator's hidden
        ``T_support_cam`` is never used: evaluation with it would not be a measurement.
    """
    if isinstance(calibration, np.ndarray):
        return _T_from_calibration_mapping({"T_support_cam": calibration}, "the given calibration"), \
            "given as a matrix"
    if calibration is not None:
        from sessions.calibration_file import load_calibration

        cal = load_calibration(calibration)
        return np.asarray(cal.T_support_cam, dtype=float), f"calibration file {calibration}"
    rec = (session.meta.metadata or {}).get("calibration")
    if rec is not None:
        return _T_from_calibration_mapping(rec, f"{session.path}/session.yaml: metadata.calibration"), \
            "recorded in the session"
    raise CalibrationError(
        f"session {session.path} records no calibration, so its ground truth cannot be formed: "
        "give the camera-to-support calibration with --calibration calibration.yaml (made by "
        "'labrig calibrate CALIBRATION_SESSION --out calibration.yaml'). The simulator's hidden "
        "truth is never used for evaluation.")


def evaluate_session(
    session_path: str | Path,
    calibration: str | Path | np.ndarray | None = None,
    methods: Sequence[str] | None = None,
    rule: Any = None,
) -> SessionEvaluation:
    """Join each method's results with the session's ground truth and evaluate them.

    Ground truth: ``T_cam_model = inv(T_support_cam) inv(T_world_support) T_world_target
    T_target_model`` (:func:`sessions.groundtruth.session_ground_truth`), with the
    session's mocap poses, the calibration (:func:`session_T_support_cam`) and the NOMINAL
    model's ``T_target_model``. Frames not yet processed are left out of the figures (and
    counted in ``missing``).

    Raises
    ------
    CalibrationError : no calibration given or recorded.
    SessionError : no results of a requested method.
    """
    from rigcore.evaluate import SuccessRule, frame_errors, summarize
    from sessions import open_session
    from sessions.groundtruth import session_ground_truth
    from sessions.results import list_results, read_results
    from sessions.schema import RESULT_COLUMNS

    session = open_session(session_path)
    rule = rule or SuccessRule()
    T_sc, source = session_T_support_cam(session, calibration)
    model = nominal_model(session)
    T_true, valid = session_ground_truth(session, T_sc, model.T_target_model)
    have = list_results(session.path)
    # the reference's order first (SVD, silhouette), then any other method by name
    names = list(methods) if methods is not None else \
        [m for m in DEFAULT_METHODS if m in have] + [m for m in have if m not in DEFAULT_METHODS]
    frames = session.frames
    pos = {int(i): k for k, i in enumerate(frames["index"])}
    angles = frames["angle_deg"].to_numpy(dtype=float)
    fixed = {c.name for c in RESULT_COLUMNS}
    out: dict[str, MethodEvaluation] = {}
    for m in names:
        if m not in have:
            raise SessionError(f"session {session.path} has no results of {m!r}: run "
                               f"'labrig process {session.path} --method {m}' first")
        res = read_results(session.path, m)
        est = res.estimates.drop_duplicates("index", keep="last")
        est = est[est["index"].isin(list(pos))].sort_values("index").reset_index(drop=True)
        k = np.array([pos[int(i)] for i in est["index"]], dtype=int)
        T_est, ok = _poses(est)
        errs = frame_errors(est["index"].to_numpy(), T_est, ok, T_true[k], valid[k], rule,
                            angles[k])
        quality = est[[c for c in est.columns if c not in fixed]].reset_index(drop=True)
        out[m] = MethodEvaluation(
            m, errs, summarize(errs, m), T_est, quality, [str(r) for r in est["reason"]],
            est["time_s"].to_numpy(dtype=float), len(frames) - len(est), res.run)
    return SessionEvaluation(session, T_sc, source, T_true, valid, out, rule)


def _poses(est: Any) -> tuple[np.ndarray, np.ndarray]:
    from sessions.results import poses_from_table

    return poses_from_table(est, "", "success")
