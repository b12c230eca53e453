"""Recording a session folder: the only code that writes one (with :mod:`sessions.results`).

Guarantees (see ``docs/session-format.md``):

* the folder appears complete or not at all: it is built under a temporary
  name next to its final one (``session.yaml``, header of ``frames.csv``,
  ``images/``, ``streams/``) and renamed into place;
* every CSV row is one line written and flushed at once;
* every image and every YAML file is written under a temporary name and renamed;
* so a process killed at any moment leaves a session that :func:`open_session`
  opens: its status is still ``running`` on disk, which the reader reports as
  ``interrupted``, and a half-written last row is reported and ignored;
* one writer at a time: an open writer holds an exclusive lock on the session's
  ``.writer.lock`` (:mod:`sessions._lock`), so a second :meth:`SessionWriter.resume`,
  in this process or another, is refused while it is open; the system drops the lock
  when the process dies, even by ``kill -9``, so a crashed session stays resumable.

Typical use::

    with SessionWriter.create(path, {"kind": "sweep", "rig": cfg, "camera": cam}) as w:
        stage = w.stream("stage")
        for k in range(n):
            rel = w.write_image(k, image)
            w.append_frame({"index": k, "angle_deg": a, "image": rel, ...})
            stage.append({"host_time_s": t, "position_deg": p})
    # closed as "complete", or as "interrupted" with the exception's text
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rigcore.errors import SessionError
from sessions._files import (
    ClosesOnExit,
    atomic_write_bytes,
    fsync_dir,
    path_escape_reason,
    plain,
    utc_now_iso,
)
from sessions._lock import WriterLock, check_no_writer
from sessions._table import (
    TableAppender,
    create_table,
    cut_rows_after,
    read_header,
    read_table,
    repair_tail,
)
from sessions.images import write_image_file
from sessions.meta import SessionMeta, load_meta
from sessions.schema import (
    FRAME_COLUMNS,
    FRAMES_FILE,
    IMAGE_FILE_RE,
    IMAGES_DIR,
    META_FILE,
    STATUSES,
    STREAM_COLUMNS,
    STREAMS_DIR,
    SUPPORTED_SCHEMA_VERSIONS,
    TMP_SUFFIX,
    TRUTH_COLUMNS,
    TRUTH_DIR,
    Column,
    check_name,
    columns_from_yaml,
    columns_to_yaml,
    declare_columns,
    image_name,
)

log = logging.getLogger(__name__)

ColumnsDecl = Sequence[str] | Mapping[str, str] | Sequence[Column] | None



class StreamWriter:
    """Rows of one declared table (``streams/<name>.csv`` or ``truth/<name>.csv``).

    ``append(row)`` writes one row (a mapping column -> value; omitted columns
    take their default: empty/NaN, -1, false) and flushes it. Safe to call from
    one device thread while other threads write other tables.
    """

    def __init__(self, name: str, rel: str, appender: TableAppender) -> None:
        self.name = name
        self.file = rel
        self._app = appender
        self._lock = threading.Lock()

    @property
    def columns(self) -> tuple[Column, ...]:
        return self._app.columns

    @property
    def rows_written(self) -> int:
        """Rows appended through this writer (since it was opened)."""
        return self._app.rows_written

    @property
    def closed(self) -> bool:
        return self._app.closed

    def append(self, row: Mapping[str, Any]) -> None:
        """Append one row; ValueError (nothing written) if a value does not fit its column."""
        with self._lock:
            self._app.append(row)

    def close(self) -> None:
        with self._lock:
            self._app.close()


class SessionWriter(ClosesOnExit):
    """Writes one session folder. Make one with :meth:`create` or :meth:`resume`.

    Attributes
    ----------
    path : the session folder.
    meta : the session's :class:`SessionMeta` (as it will be written).
    last_index : index of the last frame appended, or -1.
    """

    def __init__(self, path: Path, meta: SessionMeta, *, durable: bool, png_compression: int,
                 frames_before: int = 0, images_before: set[int] | None = None, last_index: int = -1,
                 rows_before: Mapping[tuple[str, str], int] | None = None,
                 writer_lock: WriterLock | None = None) -> None:
        # the one-writer lock, taken by create/resume before anything was written; released
        # by close(). A writer made directly (no lock given) takes it here.
        self._writer_lock = writer_lock if writer_lock is not None else WriterLock.acquire(Path(path))
        self.path = Path(path)
        self.meta = meta
        self.durable = durable
        self.png_compression = int(png_compression)
        self.last_index = last_index
        self._frames_before = frames_before
        self._images: set[int] = set(images_before or ())  # indices of the image files present
        self._lock = threading.RLock()
        self._closed = False
        self._tables: dict[tuple[str, str], StreamWriter] = {}
        # rows already in each (folder, name) table when this writer opened the session
        self._rows_before: dict[tuple[str, str], int] = dict(rows_before or {})
        try:
            self._frames = TableAppender(self.path / FRAMES_FILE, FRAME_COLUMNS, FRAMES_FILE, durable)
        except BaseException:
            self._writer_lock.release()
            raise

    # ------------------------------------------------------------------ making one
    @classmethod
    def create(cls, path: str | Path, meta: SessionMeta | Mapping[str, Any], *, durable: bool = False,
               png_compression: int = 3) -> SessionWriter:
        """Create a new session folder at ``path`` (absent, or an empty folder).

        Parameters
        ----------
        path : the session folder to create.
        meta : a :class:`SessionMeta` or a mapping of its caller fields (``kind``,
            ``rig``, ``camera``, ``target``, ``devices``, ``image_format``, ``metadata``);
            ``rig`` may be a ``RigConfig``, ``camera`` a ``CameraModel``.
        durable : fsync every row, image and YAML file (survive power loss, slower).
        png_compression : PNG level 0-9, lossless at every level: 0 stores, 1-3 is the fast
            encoder, 4-9 about 8 % smaller and slower (:func:`sessions.images.encode_image`).

        The new writer holds the session's one-writer lock (``.writer.lock``) from before
        the folder appears at ``path`` until it is closed.

        Raises
        ------
        SessionError : ``path`` exists and is not an empty folder (nothing is written).
        ValueError : bad meta.
        """
        path = Path(path)
        m = SessionMeta.from_user(meta)
        if path.exists() or path.is_symlink():
            if not path.is_dir() or path.is_symlink():
                raise SessionError(f"cannot create session {path}: it exists and is not a folder")
            if any(path.iterdir()):
                raise SessionError(
                    f"refusing to create session {path}: the folder is not empty. Choose a new "
                    "folder, or continue an interrupted session with SessionWriter.resume"
                )
        path.parent.mkdir(parents=True, exist_ok=True)
        m.status = "running"
        m.created_utc = utc_now_iso()
        tmp = path.parent / f".{path.name}.creating-{os.getpid()}-{secrets.token_hex(4)}"
        lock: WriterLock | None = None
        try:
            tmp.mkdir()
            # locked inside the folder still under its temporary name: when the rename makes it
            # a session at `path`, it is already locked (the open file follows the rename), so
            # no resume can get in between
            lock = WriterLock.acquire(tmp, path)
            (tmp / IMAGES_DIR).mkdir()
            (tmp / STREAMS_DIR).mkdir()
            atomic_write_bytes(tmp / META_FILE, m.to_yaml().encode(), durable)
            create_table(tmp / FRAMES_FILE, FRAME_COLUMNS, durable)
            os.replace(tmp, path)  # an empty folder at path is replaced atomically
            if durable:
                fsync_dir(path.parent)
        except BaseException as e:
            if lock is not None:
                lock.release()
            # the folder under its temporary name goes, whatever stopped the creation (the
            # rename is the last step: a session appears whole or not at all)
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(e, OSError):
                raise SessionError(f"cannot create session {path}: {e}") from None
            raise
        log.debug("created session %s (%s)", path, m.kind)
        return cls(path, m, durable=durable, png_compression=png_compression, writer_lock=lock)

    @classmethod
    def resume(cls, path: str | Path, *, durable: bool = False, png_compression: int = 3) -> SessionWriter:
        """Continue recording an interrupted (or never closed) session.

        A half-written last row of each table is cut off and leftover temporary
        files are removed; every complete row and image is kept. New frames must
        have an index after :attr:`last_index`. The resume time is recorded in
        ``resumed_utc``.

        Only one writer may write a session at a time: the session's lock
        (``.writer.lock``) is taken first, before anything is repaired or removed, and
        held until :meth:`close`. A session whose status is still ``running`` because its
        recorder was killed can be resumed (the system released that process's lock); one
        whose writer is still open, in this process or another, is refused.

        Raises
        ------
        SessionError : not a session, an unknown schema version, a complete session, or a
            session that another writer is recording (the message names its PID).
        """
        path = Path(path)
        _check_resumable(path, load_meta(path)[0])  # before a lock file is made in a non-session
        lock = WriterLock.acquire(path)
        try:
            return cls._resume_locked(path, lock, durable, png_compression)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _resume_locked(cls, path: Path, lock: WriterLock, durable: bool,
                       png_compression: int) -> SessionWriter:
        m, _ = load_meta(path)  # again, under the lock: the last writer may have just closed it
        _check_resumable(path, m)
        _check_frames_resumable(path)  # before anything is changed
        for d in (IMAGES_DIR, STREAMS_DIR, TRUTH_DIR):
            if (path / d).is_dir():
                for f in (path / d).iterdir():
                    if f.name.endswith(TMP_SUFFIX) and f.is_file():
                        f.unlink()
        (path / IMAGES_DIR).mkdir(exist_ok=True)
        (path / STREAMS_DIR).mkdir(exist_ok=True)
        frames_file = path / FRAMES_FILE
        if not frames_file.exists():
            create_table(frames_file, FRAME_COLUMNS, durable)
        repair_tail(frames_file)
        t = read_table(frames_file, FRAMES_FILE, FRAME_COLUMNS)
        if t.header is None:
            create_table(frames_file, FRAME_COLUMNS, durable)
        last = int(t.df["index"].max()) if len(t.df) else -1
        images = {int(hit.group(1)) for f in (path / IMAGES_DIR).iterdir()
                  if (hit := IMAGE_FILE_RE.match(f.name))}
        # a row may hold no image (a frame the camera did not deliver): only named ones count
        named = t.df["image"].fillna("").astype(str) if "image" in t.df else []
        missing = sorted(int(i) for i, rel in zip(t.df["index"], named, strict=True)
                         if rel and not (path / rel).is_file())
        if missing:
            # resuming cannot bring them back, nor make it worse: said, not refused
            log.warning("session %s: %d recorded frame(s) have no image file (first: frame %d); "
                        "the session will not pass labrig check until they are restored",
                        path, len(missing), missing[0])
        rows_before = {}
        for folder, declared in ((STREAMS_DIR, m.streams), (TRUTH_DIR, m.truth_tables)):
            for name in declared or {}:
                p = path / folder / f"{name}.csv"
                if p.is_file():
                    repair_tail(p)
                    if folder == TRUTH_DIR:
                        # truth rows of frames frames.csv does not hold: a kill cannot leave
                        # them (the truth row is written after the frames row), a power loss
                        # without durable=True or a hand-cut frames.csv can; the frame is
                        # recorded again with its own truth, so the old one goes
                        cut_rows_after(p, last, durable)
                    rows_before[(folder, name)] = max(0, p.read_bytes().count(b"\n") - 1)
        m.status = "running"
        m.reason = ""
        m.ended_utc = ""
        m.resumed_utc = [*list(m.resumed_utc or []), utc_now_iso()]
        w = cls(path, m, durable=durable, png_compression=png_compression,
                frames_before=len(t.df), images_before=images, last_index=last,
                rows_before=rows_before, writer_lock=lock)
        try:
            w._write_meta()
        except BaseException:
            w._release()
            raise
        log.debug("resumed session %s after frame %d (%d frames kept)", path, last, len(t.df))
        return w

    @staticmethod
    def check_no_writer(path: str | Path) -> None:
        """SessionError (naming the holder's PID) if a writer has the session open now.

        For a command that wants to refuse early, before it opens devices for instance;
        it writes nothing and keeps no lock, so only :meth:`resume` itself guarantees one
        writer (a writer may still open the session between this check and the resume).
        """
        check_no_writer(Path(path))

    # ------------------------------------------------------------------ recording
    def write_image(self, index: int, image: NDArray) -> str:
        """Store frame ``index``'s image (atomically) and return its relative path.

        Write the image first, then :meth:`append_frame` with ``image=`` this path,
        so a row never points at an image that is not there.
        """
        self._check_open()
        index = _check_index(index)
        if index <= self.last_index:
            raise ValueError(f"image index {index} is not after the last frame {self.last_index}")
        rel = image_name(index, self.meta.image_format)
        write_image_file(self.path / rel, image, self.meta.image_format, self.png_compression,
                         self.durable)
        with self._lock:
            self._images.add(index)
        return rel

    def append_frame(self, row: Mapping[str, Any]) -> None:
        """Append one row to ``frames.csv`` (columns in :data:`sessions.schema.FRAME_COLUMNS`).

        ``index`` is required and must increase; ``flags`` may be a list of names
        or a ``;``-joined string. Raises ValueError (and writes nothing) on a bad row.
        """
        self._check_open()
        if "index" not in row:
            raise ValueError("a frame row needs its 'index'")
        index = _check_index(row["index"])
        with self._lock:
            if index <= self.last_index:
                raise ValueError(f"frame index {index} is not after the last frame {self.last_index}")
            img = row.get("image")
            if img:
                why = path_escape_reason(self.path, img)
                if why:
                    raise ValueError(f"frame {index}: image {why}")
            self._frames.append(row)
            self.last_index = index

    def stream(self, name: str, columns: ColumnsDecl = None) -> StreamWriter:
        """The writer of raw device stream ``streams/<name>.csv``, declared on first use.

        ``stage`` and ``mocap`` are standard (their columns, see
        :data:`sessions.schema.STREAM_COLUMNS`, come first; declare extra ones
        after them). Any other name needs ``columns``: names (kind ``auto``), a
        mapping name -> kind, or :class:`Column` objects. Asking again for an open
        stream returns the same writer.
        """
        return self._table(STREAMS_DIR, "streams", STREAM_COLUMNS, name, columns)

    def truth_table(self, name: str = "frames", columns: ColumnsDecl = None) -> StreamWriter:
        """The writer of hidden-truth table ``truth/<name>.csv`` (simulator only).

        ``frames`` is standard (:data:`sessions.schema.TRUTH_COLUMNS`: exact
        T_cam_model and stage angle per frame). Read back with
        :func:`sessions.truth.read_truth`, never by processing.
        """
        return self._table(TRUTH_DIR, "truth_tables", TRUTH_COLUMNS, name, columns)

    def write_truth(self, name: str, data: Mapping[str, Any]) -> str:
        """Write hidden truths ``truth/<name>.yaml`` (e.g. ``world``: the true T_support_cam).

        ``data`` is plain data; numpy arrays become nested lists. Returns the relative path.
        """
        self._check_open()
        check_name(name, "truth")
        import yaml

        rel = f"{TRUTH_DIR}/{name}.yaml"
        (self.path / TRUTH_DIR).mkdir(exist_ok=True)
        text = "# hidden truths of the simulated lab: for tests and simulation reports only\n"
        text += yaml.safe_dump(plain(dict(data)), sort_keys=False, default_flow_style=None, width=100)
        atomic_write_bytes(self.path / rel, text.encode(), self.durable)
        return rel

    def update_meta(self, **kw: Any) -> None:
        """Change caller fields of ``session.yaml`` (``camera``, ``devices``, ``metadata``...) now.

        ``metadata`` and ``devices`` are merged into the present mappings; other
        keys replace. The file is rewritten atomically.
        """
        self._check_open()
        with self._lock:
            for k in ("metadata", "devices"):
                if k in kw and isinstance(kw[k], Mapping):
                    kw[k] = {**getattr(self.meta, k), **plain(dict(kw[k]))}
            self.meta.set_user(**kw)
            self._write_meta()

    def close(self, status: str = "complete", reason: str = "") -> None:
        """Close every table, write the final status (``complete`` or ``interrupted``) and
        release the session's one-writer lock (even when writing the status fails).

        Closing twice does nothing.
        """
        if status not in STATUSES or status == "running":
            raise ValueError(f"close status must be 'complete' or 'interrupted', got {status!r}")
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._frames.close()
                for t in self._tables.values():
                    t.close()
                self.meta.status = status
                self.meta.reason = "" if status == "complete" else (reason or "interrupted")
                self.meta.ended_utc = utc_now_iso()
                self._write_meta()
            finally:
                self._writer_lock.release()
            log.debug("closed session %s: %s %s", self.path, status, self.meta.reason)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def frames_written(self) -> int:
        """Frames in the session (including those before a resume)."""
        return self._frames_before + self._frames.rows_written

    # ------------------------------------------------------------------ internals
    def _release(self) -> None:
        """Close the files and release the lock without writing a status (as a killed process
        would leave the session: ``running`` on disk). For failures while opening, and tests."""
        with self._lock:
            self._closed = True
            try:
                self._frames.close()
                for t in self._tables.values():
                    t.close()
            finally:
                self._writer_lock.release()

    def _check_open(self) -> None:
        if self._closed:
            raise SessionError(f"session {self.path} is closed: nothing more can be written to it")

    def _table(self, folder: str, meta_key: str, standard: Mapping[str, tuple[Column, ...]],
               name: str, columns: ColumnsDecl) -> StreamWriter:
        self._check_open()
        check_name(name, "table")
        with self._lock:
            existing = self._tables.get((folder, name))
            declared: dict[str, dict[str, str]] = getattr(self.meta, meta_key)
            if existing is not None or name in declared:
                cols = (existing.columns if existing is not None
                        else columns_from_yaml(name, declared[name], standard))
                if columns is not None and declare_columns(name, columns, standard) != cols:
                    raise ValueError(
                        f"{folder}/{name}.csv is already declared with columns "
                        f"{[c.name for c in cols]}"
                    )
                if existing is not None:
                    return existing
            else:
                cols = declare_columns(name, columns, standard)
            rel = f"{folder}/{name}.csv"
            p = self.path / rel
            (self.path / folder).mkdir(exist_ok=True)
            if name in declared and p.exists():
                # resuming: resume() already cut any half-written last row
                header = read_header(p)
                if header != [c.name for c in cols]:
                    raise SessionError(
                        f"cannot resume {rel}: its header {header} is not the declared columns "
                        f"{[c.name for c in cols]}"
                    )
            else:
                create_table(p, cols, self.durable)
            w = StreamWriter(name, rel, TableAppender(p, cols, rel, self.durable))
            self._tables[(folder, name)] = w
            if name not in declared:
                declared[name] = columns_to_yaml(cols)
                self._write_meta()
            return w

    def _counts(self) -> dict[str, Any]:
        rows = dict(self._rows_before)
        for key, t in self._tables.items():
            rows[key] = rows.get(key, 0) + t.rows_written
        counts: dict[str, Any] = {"frames": self.frames_written, "images": len(self._images)}
        for key, folder in (("streams", STREAMS_DIR), ("truth_tables", TRUTH_DIR)):
            counts[key] = {n: r for (f, n), r in sorted(rows.items()) if f == folder}
        return counts

    def _write_meta(self) -> None:
        with self._lock:
            self.meta.counts = self._counts()
            atomic_write_bytes(self.path / META_FILE, self.meta.to_yaml().encode(), self.durable)


def remove_new_session(path: str | Path, *, keep_folder: bool = False) -> bool:
    """Remove a session a run has just made (:meth:`SessionWriter.create`) and closed but must
    not leave behind (an import that failed half-way): the folder, or only what is in it when
    ``keep_folder`` (the folder was there, empty, before ``create``). Best effort: what cannot
    be removed stays.

    Returns False, removing nothing, when ``path`` is no session folder (no ``session.yaml``:
    it may be someone's work) or a writer has it open; True otherwise.
    """
    path = Path(path)
    if path.is_symlink() or not (path / META_FILE).is_file():
        return False
    try:
        check_no_writer(path)
    except SessionError:
        return False
    if not keep_folder:
        shutil.rmtree(path, ignore_errors=True)
        return True
    for p in path.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return True


def _check_resumable(path: Path, m: SessionMeta) -> None:
    if m.schema_version not in SUPPORTED_SCHEMA_VERSIONS:
        raise SessionError(
            f"cannot resume {path}: schema version {m.schema_version!r} is not one this "
            f"labrig writes ({SUPPORTED_SCHEMA_VERSIONS})"
        )
    if m.status == "complete":
        raise SessionError(
            f"cannot resume {path}: the session is complete. Record a new session instead"
        )


def _check_frames_resumable(path: Path) -> None:
    """Refuse to resume a session whose frame table resuming would record over or make
    worse, before anything is changed: ``frames.csv`` missing while images are recorded,
    rows that are not valid (other than a half-written last one, which a kill leaves and
    resume cuts), indices out of order, or images of frames after the one a kill can leave
    in flight (its image is written before its row). The remedy is ``labrig check``."""
    images = sorted(int(hit.group(1)) for f in (path / IMAGES_DIR).iterdir()
                    if (hit := IMAGE_FILE_RE.match(f.name))) if (path / IMAGES_DIR).is_dir() else []
    fix = (f"run `labrig check {path}` to see what is damaged; restore it from a copy, or "
           "record a new session")
    frames_file = path / FRAMES_FILE
    if not frames_file.exists():
        if images:
            raise SessionError(
                f"cannot resume {path}: {FRAMES_FILE} is missing but {len(images)} images are "
                f"recorded (frames {images[0]}-{images[-1]}): resuming would record over them; "
                + fix)
        return
    t = read_table(frames_file, FRAMES_FILE, FRAME_COLUMNS)
    # the last line cut by a kill is a warning; any other problem is damage
    errors = [p for p in t.problems if p.severity == "error"]
    if errors:
        shown = "; ".join(f"line {p.line}: {p.message}" for p in errors[:3])
        more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
        raise SessionError(f"cannot resume {path}: {FRAMES_FILE} is damaged ({shown}{more}); "
                           + fix)
    idx = np.asarray(t.df["index"], dtype=float)
    if len(idx) > 1 and not np.all(np.diff(idx) > 0):
        k = int(np.flatnonzero(np.diff(idx) <= 0)[0])
        raise SessionError(
            f"cannot resume {path}: {FRAMES_FILE} has frame {int(idx[k + 1])} after frame "
            f"{int(idx[k])} (indices must increase); " + fix)
    last = int(idx[-1]) if len(idx) else -1
    beyond = [i for i in images if i > last + 1]
    if beyond:
        raise SessionError(
            f"cannot resume {path}: {len(beyond)} images are recorded after the last frame of "
            f"{FRAMES_FILE} ({last}; first: frame {beyond[0]}): resuming would record over them; "
            + fix)


def _check_index(index: Any) -> int:
    if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
        raise ValueError(f"frame index must be an integer, got {index!r}")
    i = int(index)
    if i < 0:
        raise ValueError(f"frame index must be >= 0, got {i}")
    return i
