"""One writer per session folder: the exclusive advisory lock its :class:`SessionWriter` holds.

An open :class:`sessions.writer.SessionWriter` holds ``flock(LOCK_EX | LOCK_NB)`` on
``<session>/.writer.lock`` (:data:`sessions.schema.WRITER_LOCK_FILE`) from the moment it
is made until it is closed, so a second writer, in this process or another, is refused
instead of appending the same frame indices (duplicate rows) or cutting the live writer's
half-written last row while "repairing" the tail.

* The kernel drops a flock when the last descriptor of its open file is closed, which
  includes the death of the process in any way (``kill -9``, a crash): there is no stale
  lock, and a crashed session can be resumed at once.
* A flock belongs to an open file description, not to a process: two writers opened in
  one process conflict too. The descriptor is not inherited by exec'd programs (PEP 446).
  (On NFS, Linux emulates flock with POSIX record locks, which belong to the process: there
  the rule holds between processes, the case of two terminals, not between two writers of
  one process, and :func:`check_no_writer` in the holder's own process would drop its lock.)
* The file's text (the holder's PID, host and start time) is written after the lock is
  taken and is read for messages only, best effort.
* The file is left in place when the lock is released: deleting a locked file races with a
  process that has just opened it (it would lock the deleted inode while a third process
  locks a new file of the same name). It is emptied first, so that it names no holder.
* Windows (no ``fcntl``): no lock is taken and the one-writer rule is not enforced there.
  A filesystem that does not support flock (``ENOLCK``, ``EOPNOTSUPP``): a warning is
  logged and the writer goes on without the lock, as labrig did before it had one.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import socket
from pathlib import Path
from typing import BinaryIO

from rigcore.errors import SessionError
from sessions._files import utc_now_iso
from sessions.schema import WRITER_LOCK_FILE

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no flock; the rule is not enforced there
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

_UNSUPPORTED = {errno.ENOLCK, errno.EOPNOTSUPP, getattr(errno, "ENOTSUP", errno.EOPNOTSUPP),
                errno.ENOSYS}
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)


class WriterLock:
    """The held lock of one writer (or a placeholder where locking is not available)."""

    def __init__(self, f: BinaryIO | None) -> None:
        self._f = f

    @property
    def held(self) -> bool:
        return self._f is not None

    @classmethod
    def acquire(cls, folder: Path, session: Path | None = None, *,
                name: str = WRITER_LOCK_FILE, results: str | None = None) -> WriterLock:
        """Lock ``folder/name`` (``.writer.lock`` by default; created if absent) or raise
        :class:`SessionError`.

        ``session`` is the folder named in messages (the final path while :meth:`create`
        builds the session under a temporary name). ``results``: the lock is that of one
        method's results (:class:`sessions.results.ResultsWriter`), named in messages.
        """
        session = Path(session if session is not None else folder)
        if fcntl is None:  # pragma: no cover - Windows
            return cls(None)
        p = Path(folder) / name
        try:
            fd = os.open(p, os.O_RDWR | os.O_CREAT | _NOFOLLOW, 0o666)
        except OSError as e:
            raise SessionError(f"cannot lock session {session} for writing: {p.name}: "
                               f"{e.strerror or e}") from None
        f = os.fdopen(fd, "r+b", buffering=0)
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(f)
            f.close()
            raise SessionError(_busy_message(session, holder, results)) from None
        except OSError as e:
            f.close()
            if e.errno in _UNSUPPORTED:
                log.warning("session %s: the filesystem does not support file locks (%s): "
                            "recording without the one-writer lock; make sure no other "
                            "process writes this session", session, e.strerror or e)
                return cls(None)
            raise SessionError(f"cannot lock session {session} for writing: {e.strerror or e}") \
                from None
        with contextlib.suppress(OSError):  # the text is for messages only
            f.truncate(0)
            f.write(f"pid: {os.getpid()}\nhost: {socket.gethostname()}\n"
                    f"since_utc: {utc_now_iso()}\n".encode())
        return cls(f)

    def release(self) -> None:
        """Empty the file, unlock it and close it (the file stays). Releasing twice does nothing."""
        f, self._f = self._f, None
        if f is None:
            return
        try:
            with contextlib.suppress(OSError):
                f.truncate(0)
            with contextlib.suppress(OSError):
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)
        finally:
            f.close()


def check_no_writer(folder: str | Path, *, name: str = WRITER_LOCK_FILE,
                    session: Path | None = None, results: str | None = None) -> None:
    """SessionError if a writer holds ``folder/name`` (the session's lock by default) now;
    does nothing otherwise. ``session`` and ``results`` as in :meth:`WriterLock.acquire`.

    For a command to refuse early (before it opens devices, say): it does not keep the
    lock, so only :meth:`WriterLock.acquire` (which :meth:`SessionWriter.resume` calls)
    guarantees one writer. It creates no file and writes nothing.
    """
    if fcntl is None:  # pragma: no cover - Windows
        return
    try:
        fd = os.open(Path(folder) / name, os.O_RDWR | _NOFOLLOW)
    except OSError:
        return  # no lock file: no writer holds it (or resume will say what is wrong)
    where = Path(session if session is not None else folder)
    with os.fdopen(fd, "r+b", buffering=0) as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(f)
            raise SessionError(_busy_message(where, holder, results)) from None
        except OSError:
            return
        with contextlib.suppress(OSError):
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _read_holder(f: BinaryIO) -> dict[str, str]:
    """The holder's ``pid``, ``host`` and ``since_utc`` as its lock file says (best effort)."""
    try:
        f.seek(0)
        text = f.read(4096).decode("utf-8", "replace")
    except OSError:
        return {}
    out = {}
    for line in text.splitlines():
        k, sep, v = line.partition(":")
        if sep and k.strip() in ("pid", "host", "since_utc"):
            out[k.strip()] = v.strip()
    return out


def _busy_message(session: Path, holder: dict[str, str], results: str | None = None) -> str:
    """Why a lock is refused: another writer holds it, the session's own (a SessionWriter
    recording it) or, with ``results`` (a method's name), that of the method's results (a
    ResultsWriter, of ``labrig process`` or the live worker). Names the holder as its lock
    file says (``holder``: PID, host, since when) and what to do."""
    pid, host, since = holder.get("pid", ""), holder.get("host", ""), holder.get("since_utc", "")
    here = not host or host == socket.gethostname()
    if results is None:
        what, writer, them = f"session {session} is", "SessionWriter", "a session"
        doing = "being recorded"
        rule = "only one process may write a session at a time"
        after = "Wait for that recording to end, or {stop}, then resume it"
    else:
        what, writer, them = (f"the {results} results of session {session} are",
                              "ResultsWriter", "them")
        doing = "being written"
        rule = ("a `labrig process` or the live worker of `labrig acquire --live`; only one at "
                "a time may write them")
        after = "Wait for it to end, or {stop}, then process again: it resumes where that one stopped"
    if pid and here and pid == str(os.getpid()):
        return (f"{what} already open for writing in this process (PID {pid}): only one writer "
                f"at a time may write {them}; close the other {writer} first")
    who = "another process"
    if pid:
        who += f" (PID {pid}{'' if here else f' on host {host}'}"
        who += f", since {since})" if since else ")"
    stop = f"stop it (Ctrl-C in its terminal, or kill {pid})" if pid else "stop it"
    return (f"{what} {doing} by {who}: {rule}. {after.format(stop=stop)}. The lock is "
            "released by the system as soon as that process ends, even when it is killed, so "
            "there is no stale lock to remove")
