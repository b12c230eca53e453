"""Per-frame results of offline processing: ``results/<method>/`` inside a session folder.

Processing writes only here, never over recorded data::

    results/<method>/run.yaml        method, parameters, status, declared quality columns
    results/<method>/estimates.csv   one row per processed frame (appended and flushed)
    results/<method>/debug/          debug images (frame_000042_<name>.png)

``estimates.csv`` columns: :data:`sessions.schema.RESULT_COLUMNS` (index,
success, the estimated T_cam_model as x_m, y_m, z_m, qx, qy, qz, qw, time_s,
reason), then the method's quality signals as declared columns.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from numpy.typing import NDArray

from rigcore.errors import SessionError
from sessions._files import (
    ClosesOnExit,
    atomic_write_bytes,
    plain,
    safe_path,
    software_version,
    utc_now_iso,
    yaml_error_text,
)
from sessions._lock import WriterLock, check_no_writer
from sessions._table import Table, TableAppender, create_table, read_header, read_table, repair_tail
from sessions.images import write_image_file
from sessions.meta import load_meta
from sessions.problems import Problem
from sessions.schema import (
    RESULT_COLUMNS,
    RESULTS_DIR,
    STATUSES,
    Column,
    check_name,
    columns_from_yaml,
    columns_to_yaml,
    declare_columns,
    pose_column_names,
)

RUN_FILE = "run.yaml"
ESTIMATES_FILE = "estimates.csv"
DEBUG_DIR = "debug"
_STANDARD = {ESTIMATES_FILE: RESULT_COLUMNS}


def _results_dir(session_path: Path, method: str) -> tuple[Path, str]:
    check_name(method, "method")
    rel = f"{RESULTS_DIR}/{method}"
    return safe_path(session_path, rel, "the results folder"), rel


class ResultsWriter(ClosesOnExit):
    """Writes ``results/<method>/`` of one session. Make one with :meth:`create` or :meth:`resume`."""

    def __init__(self, session_path: Path, method: str, run: dict[str, Any], columns: tuple[Column, ...],
                 done: set[int], lock: WriterLock | None = None) -> None:
        self._lock = lock
        self.session_path = Path(session_path)
        self.method = method
        self.dir, self.rel = _results_dir(self.session_path, method)
        self.run = run
        self.columns = columns
        self.done_indices: set[int] = set(done)
        self._closed = False
        self._app = TableAppender(self.dir / ESTIMATES_FILE, columns, f"{self.rel}/{ESTIMATES_FILE}")

    @classmethod
    def create(cls, session_path: str | Path, method: str, *,
               quality_columns: Sequence[str] | Mapping[str, str] | Sequence[Column] | None = None,
               params: Mapping[str, Any] | None = None, overwrite: bool = False,
               lock: WriterLock | None = None) -> ResultsWriter:
        """Start the results of ``method`` (a name such as ``svd`` or ``silhouette-v2``).

        Parameters
        ----------
        quality_columns : the method's per-frame quality signals (names, kind ``auto``;
            or a mapping name -> kind), written after the fixed columns.
        params : the method's parameters, stored in ``run.yaml``.
        overwrite : replace earlier results of the same method (only that folder).
        lock : the results' lock, already taken with :func:`lock_results` (a caller that
            decides what to do from the results on disk takes it first, so that nobody
            writes them between its reading and its writing); taken here otherwise. The
            writer releases it on :meth:`close`, and on a failure here.

        Raises
        ------
        SessionError : not a session, or earlier results exist and ``overwrite`` is False.
        """
        root = Path(session_path)
        load_meta(root)  # a session folder, or SessionError
        d, rel = _results_dir(root, method)
        # one writer per method's results, taken before earlier results are replaced
        lock = lock if lock is not None else lock_results(root, method)
        try:
            return cls._create_locked(root, method, d, rel, lock, quality_columns, params,
                                      overwrite)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _create_locked(cls, root: Path, method: str, d: Path, rel: str, lock: WriterLock,
                       quality_columns: Sequence[str] | Mapping[str, str] | Sequence[Column] | None,
                       params: Mapping[str, Any] | None, overwrite: bool) -> ResultsWriter:
        state, where = results_state(root, method)
        if state == "file":
            raise SessionError(f"{root}/{where} is a file, not a folder: move it away")
        if state != "absent":
            if not overwrite:
                raise SessionError(
                    f"{root}/{rel} already holds results: pass overwrite=True to replace them, "
                    "or resume them with ResultsWriter.resume"
                )
            shutil.rmtree(d)
        cols = declare_columns(ESTIMATES_FILE, quality_columns or (), _STANDARD)
        (d / DEBUG_DIR).mkdir(parents=True, exist_ok=True)
        run = {
            "method": method, "labrig_version": software_version(), "status": "running", "reason": "",
            "created_utc": utc_now_iso(), "ended_utc": "", "params": plain(dict(params or {})),
            "columns": columns_to_yaml(cols),
        }
        _write_run(d, run)
        create_table(d / ESTIMATES_FILE, cols)
        return cls(root, method, run, cols, set(), lock)

    @classmethod
    def resume(cls, session_path: str | Path, method: str,
               lock: WriterLock | None = None) -> ResultsWriter:
        """Continue interrupted results; :attr:`done_indices` lists the frames already processed.

        Like :meth:`create`, it holds the lock of the method's results
        (``results/.<method>.writer.lock``) until :meth:`close`: a second writer of them,
        in this process or another, is refused. ``lock`` as in :meth:`create`."""
        root = Path(session_path)
        d, rel = _results_dir(root, method)
        if not d.is_dir():
            if lock is not None:
                lock.release()
            raise SessionError(f"cannot resume {rel}: there are no such results")
        lock = lock if lock is not None else lock_results(root, method)
        try:
            return cls._resume_locked(root, method, d, rel, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _resume_locked(cls, root: Path, method: str, d: Path, rel: str,
                       lock: WriterLock) -> ResultsWriter:
        run = _read_run(d, rel)
        cols = _declared_columns(run, rel)
        p = d / ESTIMATES_FILE
        if not p.is_file():
            raise SessionError(f"cannot resume {rel}: it has no {ESTIMATES_FILE}")
        # checked before the half-written last row is cut: a file that is refused is not changed
        if read_header(p) != [c.name for c in cols]:
            raise SessionError(f"cannot resume {rel}/{ESTIMATES_FILE}: its header is not run.yaml's "
                               "columns (nothing was changed)")
        t = read_table(p, f"{rel}/{ESTIMATES_FILE}", cols)
        bad = damage(t)
        if bad:
            raise SessionError(f"cannot resume {rel}/{ESTIMATES_FILE}: {bad} (nothing was changed)")
        repair_tail(p)
        run.update(status="running", reason="", ended_utc="")
        run.setdefault("resumed_utc", []).append(utc_now_iso())
        _write_run(d, run)
        (d / DEBUG_DIR).mkdir(exist_ok=True)
        return cls(root, method, run, cols, {int(i) for i in t.df["index"]}, lock)

    def append(self, row: Mapping[str, Any]) -> None:
        """Append one frame's result and flush it.

        ``row`` holds ``index``, ``success`` and any of the other columns; instead
        of the seven pose columns it may give ``T_cam_model`` (4x4).
        """
        if self._closed:
            raise SessionError(f"results {self.rel} are closed")
        row = dict(row)
        T = row.pop("T_cam_model", None)
        if T is not None:
            from rigcore.geometry import to_quat_xyzw

            t, q = to_quat_xyzw(T)
            row.update(zip(pose_column_names(), [*t.tolist(), *q.tolist()], strict=True))
        self._app.append(row)
        self.done_indices.add(int(row["index"]))

    def write_debug_image(self, index: int, image: NDArray, name: str = "debug") -> str:
        """Store a debug image (PNG) for frame ``index``; returns its session-relative path."""
        check_name(name, "debug image")
        rel = f"{self.rel}/{DEBUG_DIR}/frame_{int(index):06d}_{name}.png"
        write_image_file(self.session_path / rel, image, "png")
        return rel

    def close(self, status: str = "complete", reason: str = "") -> None:
        if status not in STATUSES or status == "running":
            raise ValueError(f"close status must be 'complete' or 'interrupted', got {status!r}")
        if self._closed:
            return
        self._closed = True
        try:
            self._app.close()
            self.run.update(status=status, reason="" if status == "complete" else reason or "interrupted",
                            ended_utc=utc_now_iso(), rows=len(self.done_indices))
            _write_run(self.dir, self.run)
        finally:
            if self._lock is not None:
                self._lock.release()


def results_lock_name(method: str) -> str:
    """The lock file of one method's results, in ``results/`` beside their folder (so that
    replacing the folder keeps it)."""
    return f".{method}.writer.lock"


def check_no_results_writer(session_path: str | Path, method: str) -> None:
    """SessionError (naming its PID) if a writer has ``method``'s results of the session
    open now: for ``labrig process`` to refuse before it computes anything. It keeps no
    lock; :meth:`ResultsWriter.create` and :meth:`~ResultsWriter.resume` are what
    guarantee one writer."""
    root = Path(session_path)
    check_name(method, "method")
    check_no_writer(root / RESULTS_DIR, name=results_lock_name(method), session=root,
                    results=method)


def lock_results(session_path: str | Path, method: str) -> WriterLock:
    """Take the lock of ``method``'s results of the session (``results/`` is made if
    absent), or SessionError naming the process that holds it; release it with its
    ``release()``, or hand it to :meth:`ResultsWriter.create` / :meth:`~ResultsWriter.resume`."""
    root = Path(session_path)
    check_name(method, "method")
    res = root / RESULTS_DIR
    if res.exists() and not res.is_dir():
        raise SessionError(f"{root}/{RESULTS_DIR} is a file, not a folder: move it away")
    res.mkdir(exist_ok=True)
    return WriterLock.acquire(res, root, name=results_lock_name(method), results=method)


def damage(t: Table) -> str:
    """What makes a results table unfit to append to (empty: nothing): any error the reader
    met (a header that is not the declared columns, a malformed or mistyped row); a
    half-written last row is no damage (it is cut before appending)."""
    errors = [p for p in t.problems if p.severity == "error"]
    if not errors:
        return ""
    more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
    return f"{errors[0].where}: {errors[0].message}{more}"


def _declared_columns(run: dict[str, Any], rel: str) -> tuple[Column, ...]:
    """The fixed columns, then the quality columns ``run.yaml`` declares after them."""
    decl = run.get("columns")
    try:
        if not isinstance(decl, dict):
            raise ValueError("'columns' is not a mapping")
        cols = columns_from_yaml(ESTIMATES_FILE, decl, _STANDARD)
        fixed = {c.name for c in RESULT_COLUMNS}
        return declare_columns(ESTIMATES_FILE, [c for c in cols if c.name not in fixed], _STANDARD)
    except (ValueError, TypeError) as e:
        raise SessionError(f"{rel}/{RUN_FILE}: bad columns declaration: {e}") from None


def _write_run(d: Path, run: dict[str, Any]) -> None:
    text = "# labrig processing results: see docs/session-format.md\n"
    text += yaml.safe_dump(plain(run), sort_keys=False, default_flow_style=None, width=100)
    atomic_write_bytes(d / RUN_FILE, text.encode())


def _read_run(d: Path, rel: str) -> dict[str, Any]:
    p = d / RUN_FILE
    try:
        run = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(f"{rel} has no {RUN_FILE}: these are not labrig results") from None
    except yaml.YAMLError as e:
        raise SessionError(f"{rel}/{RUN_FILE} is not valid YAML{yaml_error_text(e)}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SessionError(f"cannot read {rel}/{RUN_FILE}: {e}") from None
    if not isinstance(run, dict):
        raise SessionError(f"{rel}/{RUN_FILE} must hold a mapping")
    return run


@dataclass
class Results:
    """Results of one method as read: ``run`` (run.yaml), ``estimates`` (typed DataFrame)."""

    method: str
    run: dict[str, Any]
    estimates: pd.DataFrame
    lines: np.ndarray
    problems: list[Problem] = field(default_factory=list)

    @property
    def status(self) -> str:
        """``complete`` or ``interrupted`` (results never closed count as interrupted)."""
        s = self.run.get("status", "")
        return "interrupted" if s == "running" else str(s)

    def poses(self) -> tuple[NDArray, NDArray]:
        """Estimated T_cam_model (N, 4, 4) and the mask of rows with a usable pose."""
        return poses_from_table(self.estimates, "", "success")


def results_state(session_path: str | Path, method: str) -> tuple[str, str]:
    """What ``results/<method>`` of the session is, before results are written there.

    Returns ``(state, rel)``: ``state`` is ``absent`` (nothing there, or an empty folder),
    ``results`` (labrig results: a ``run.yaml``), ``foreign`` (a folder holding files but no
    ``run.yaml``) or ``file`` (``rel``, ``results`` or ``results/<method>``, is not a folder).
    """
    root = Path(session_path)
    d, rel = _results_dir(root, method)
    top = root / RESULTS_DIR
    if top.exists() and not top.is_dir():
        return "file", RESULTS_DIR
    if d.exists() and not d.is_dir():
        return "file", rel
    if not d.exists() or not any(d.iterdir()):
        return "absent", rel
    return ("results" if (d / RUN_FILE).is_file() else "foreign"), rel


def list_results(session_path: str | Path) -> list[str]:
    """Methods that have results in the session."""
    d = Path(session_path) / RESULTS_DIR
    if not d.is_dir():
        return []
    return sorted(p.name for p in d.iterdir() if p.is_dir() and (p / RUN_FILE).exists())


def read_results_table(session_path: str | Path, method: str) -> tuple[dict[str, Any], Table]:
    """``run.yaml`` and the raw :class:`Table` of ``estimates.csv`` (for the validator)."""
    root = Path(session_path)
    d, rel = _results_dir(root, method)
    run = _read_run(d, rel)
    cols = _declared_columns(run, rel)
    p = d / ESTIMATES_FILE
    if not p.is_file():
        raise SessionError(f"{rel} has no {ESTIMATES_FILE}")
    return run, read_table(p, f"{rel}/{ESTIMATES_FILE}", cols)


def read_results(session_path: str | Path, method: str) -> Results:
    """The results of ``method`` in the session (lenient, like :func:`sessions.open_session`).

    One row per frame: ``estimates.csv`` is only ever appended to, so a frame retried (its
    image could not be read, and a later run read it) has a row for each try; the last is
    the frame's result, and the earlier ones are left out here (the raw file keeps them,
    :func:`read_results_table`)."""
    run, t = read_results_table(session_path, method)
    df, lines = t.df, t.lines
    # (a header without `index` leaves the column filled with its default: not frames)
    if "index" in (t.header or ()) and df["index"].duplicated().any():
        last = ~df["index"].duplicated(keep="last").to_numpy()
        df, lines = df[last].reset_index(drop=True), np.asarray(lines)[last]
    return Results(method, run, df, lines, list(t.problems))


def poses_from_table(df: pd.DataFrame, prefix: str, valid_col: str | None = None) -> tuple[NDArray, NDArray]:
    """4x4 poses from the seven pose columns ``<prefix>_x_m .. <prefix>_qw`` of a table.

    Returns ``(T (N, 4, 4), ok (N,))``: ``ok`` is False where ``valid_col`` (if
    given) is false or a value is missing/non-finite or the quaternion is zero;
    those poses are identity. Quaternions are normalised.
    """
    from rigcore.geometry import from_quat_xyzw

    names = pose_column_names(prefix)
    n = len(df)
    T = np.tile(np.eye(4), (n, 1, 1))
    if n == 0:
        return T, np.zeros(0, dtype=bool)
    vals = df[names].to_numpy(dtype=float)
    q = vals[:, 3:]
    norm = np.linalg.norm(q, axis=1)
    ok = np.isfinite(vals).all(axis=1) & (norm > 1e-9)
    if valid_col is not None:
        ok &= df[valid_col].to_numpy(dtype=bool)
    if ok.any():
        T[ok] = from_quat_xyzw(q[ok] / norm[ok, None], vals[ok, :3])
    return T, ok
