"""The worker side of :mod:`labrig.process`: one task is one frame of one method.

The worker reads that one image (never a whole session), runs the initializer it built once
(per worker process and thread, from the session's recorded camera model and the NOMINAL
target model) and returns a small result.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from labrig.process.methods import _import, nominal_model
from rigcore.errors import LabrigError, SessionError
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
        if task.index > st.session.last_index:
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
