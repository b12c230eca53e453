"""The worker side of :mod:`labrig.process`: a :class:`FrameTask` is one frame of one
method, and a pool's unit of work is one frame with every method still to do on it
(:func:`run_frame_tasks`).

The worker reads that one image (never a whole session), runs the initializer it built once
(per worker process and thread, from the task's camera model, by default the session's
recorded one (:func:`labrig.process.methods.processing_camera`), and the NOMINAL target
model) and returns a small result. :func:`run_frame_tasks` runs several methods on
one frame with the image read once (its PNG decode is about 0.07 s of CPU for a 1080p
side-by-side frame, as much as a tenth of a method's time); each method gets the same array
and none may write into it (the initializers only read their input).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from labrig.process.methods import _import, nominal_model
from rigcore.errors import LabrigError, SessionError
from rigcore.optics import CameraModel
from sessions import open_session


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
    #: the camera model as JSON (``CameraModel.to_dict``); "" for the session's recorded one
    camera_json: str = ""


@dataclass
class _WorkerState:
    session: Any
    initializer: Any


_STATES: dict[tuple, _WorkerState] = {}
_STATES_LOCK = threading.Lock()


def _state_for(task: FrameTask, refresh: bool = True) -> _WorkerState:
    """The worker's session and initializer for this task, built on first use.

    Keyed by thread too: an initializer may keep per-call buffers, and a Dask worker runs
    several threads in one process. ``refresh``: reread a session that has grown past the
    frames it was read with (False when the caller already holds the frame's image).
    """
    key = (task.session, task.method, task.factory, task.options_json, task.camera_json,
           threading.get_ident())
    st = _STATES.get(key)
    if st is not None:
        if refresh and task.index > st.session.last_index:
            # a session still being recorded (labrig acquire --live): read its new rows
            st.session = open_session(task.session)
        return st
    with _STATES_LOCK:
        st = _STATES.get(key)
        if st is None:
            st = _build_state(task)
            _STATES[key] = st
    return st


def _build_state(task: FrameTask) -> _WorkerState:
    session = open_session(task.session)
    model = nominal_model(session)
    camera = (CameraModel.from_dict(json.loads(task.camera_json)) if task.camera_json
              else session.camera_model())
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


#: the reason of a frame whose image could not be read starts with it: such a frame is not
#: done (a later run retries it, once the image is restored)
IMAGE_FAILURE = "image: "


def is_image_failure(reason: Any) -> bool:
    """Whether a result row's reason says its image could not be read."""
    return isinstance(reason, str) and reason.startswith(IMAGE_FAILURE)


def read_frame_image(session: Any, index: int) -> tuple[Any, dict[str, Any] | None]:
    """``(image, None)``, or ``(None, failed row)`` for a frame whose image cannot be read
    (a failed frame, reason ``image: ...``, as :func:`run_frame` records it)."""
    try:
        return session.image(index), None
    except SessionError as e:
        return None, {"index": int(index), "success": False, "reason": f"{IMAGE_FAILURE}{e}",
                      "quality": {}, "time_s": 0.0}


def run_frame_tasks(tasks: Sequence[FrameTask], session: Any = None,
                    image: Any = None) -> list[dict[str, Any]]:
    """Several methods on ONE frame (runs in a worker): the image is read once.

    ``tasks`` are the same frame of the same session (ValueError otherwise); returns one
    row per task, in order, each as :func:`run_frame` returns it. ``session``: an open
    :class:`sessions.Session` that has the frame, to read its image from (the caller's,
    e.g. the live worker's); None: this worker's own. ``image``: the frame's pixels, as
    the session's file holds them, when the caller has them already (the live worker's
    frame ring, :mod:`labrig.frame_ring`): nothing is read.
    """
    if not tasks:
        return []
    first = tasks[0]
    if any(t.session != first.session or t.index != first.index for t in tasks):
        raise ValueError("run_frame_tasks takes the tasks of one frame of one session")
    if image is not None:
        return [run_frame(t, image) for t in tasks]
    if session is None:
        session = _state_for(first).session
    image, failed = read_frame_image(session, first.index)
    if failed is not None:
        return [failed_rows(failed) for _ in tasks]
    return [run_frame(t, image) for t in tasks]


def failed_rows(failed: dict[str, Any]) -> dict[str, Any]:
    """A copy of a failed frame's row for one more method (its own quality dict: rows are
    not to share mutable parts)."""
    return {**failed, "quality": dict(failed.get("quality") or {})}


def run_frame(task: FrameTask, image: Any = None) -> dict[str, Any]:
    """Process one frame (runs in a worker): returns its result row and debug images.

    ``image``: the frame's image when the caller has read it already (the session is then
    not reread); None reads it. A frame whose image cannot be read is a failed frame
    (reason ``image: ...``); an exception inside the initializer is returned as ``error``
    so the parent can report it without writing the frame (a later run retries it).
    """
    st = _state_for(task, refresh=image is None)
    if image is None:
        image, failed = read_frame_image(st.session, task.index)
        if failed is not None:
            return failed
    t0, c0 = time.perf_counter(), time.thread_time()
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
        # this thread's CPU time (s): the method's own cost, whatever else shares the cores,
        # where the method runs on one thread as in the live processes (an OpenCV or BLAS
        # pool's other threads are not counted); not written to the results
        "cpu_s": time.thread_time() - c0,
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
