"""Run logs inside a session folder: ``logs/<run>-<UTC time>.log``.

Every acquisition and processing run appends what it logged to a file of its own
in the session it works on, so that a run that failed can be diagnosed later from
the folder alone (``docs/session-format.md``, "logs/"). The file is plain text, one
record a line: ``2026-12-18T23:30:01.123Z INFO labrig.acquire: message``, with a
traceback (indented) after a record that carries one.

This module writes only under ``logs/``; it never touches the recorded data.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

from sessions.schema import LOGS_DIR, NAME_RE

log = logging.getLogger(__name__)

#: one record a line, UTC time to the millisecond
LOG_FORMAT = "%(asctime)s.%(msecs)03dZ %(levelname)s %(name)s: %(message)s"
LOG_DATEFMT = "%Y-%m-%dT%H:%M:%S"


def formatter() -> logging.Formatter:
    """The formatter of session logs (UTC times)."""
    f = logging.Formatter(LOG_FORMAT, LOG_DATEFMT)
    f.converter = time.gmtime
    return f


def new_log_path(session: str | Path, run: str) -> Path:
    """A new log file name for run ``run`` (``acquire``, ``process``...) in ``session/logs/``."""
    if not NAME_RE.match(run):
        raise ValueError(f"run name {run!r} is not allowed (letters, digits, '_', '-', '.')")
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    d = Path(session) / LOGS_DIR
    p = d / f"{run}-{stamp}.log"
    k = 1
    while p.exists():  # two runs within one second
        k += 1
        p = d / f"{run}-{stamp}-{k}.log"
    return p


@contextlib.contextmanager
def session_log(session: str | Path, run: str, *, loggers: Sequence[str] = ("",),
                level: int = logging.INFO) -> Iterator[Path]:
    """Write the records of ``loggers`` at ``level`` and above to a new file in ``session/logs/``.

    The loggers (names; ``""`` is the root) whose effective level is above ``level``
    are lowered to it for the duration of the block, so the file holds the run's
    milestones even when nothing else configured logging; they are restored after.
    Yields the file's path. The folder ``session`` must exist (a session).
    """
    path = new_log_path(session, run)
    path.parent.mkdir(exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8", delay=False)
    handler.setLevel(level)
    handler.setFormatter(formatter())
    lowered: list[tuple[logging.Logger, int]] = []
    attached: list[logging.Logger] = []
    for name in loggers:
        lg = logging.getLogger(name)
        if lg.getEffectiveLevel() > level:
            lowered.append((lg, lg.level))
            lg.setLevel(level)
        lg.addHandler(handler)
        attached.append(lg)
    log.debug("logging run %s to %s", run, path)
    try:
        yield path
    finally:
        for lg in attached:
            lg.removeHandler(handler)
        for lg, old in lowered:
            lg.setLevel(old)
        handler.close()


def append_record(path: str | Path, record: logging.LogRecord) -> bool:
    """Append one ``record`` to the run log ``path`` (a ``session/logs/*.log`` file,
    :func:`session_log`), formatted as the log's own records are (:func:`formatter`), with its
    traceback when it carries one; for a record no logger may see (a traceback meant for the
    file only while the console says one line).

    Returns False when the file cannot be written (a log stops nothing); ValueError for a
    path that is not a run log in a ``logs/`` folder.
    """
    path = Path(path)
    if path.parent.name != LOGS_DIR or path.suffix != ".log":
        raise ValueError(f"{path} is not a run log (<session>/{LOGS_DIR}/<run>.log)")
    try:
        with path.open("a", encoding="utf-8") as f:
            f.write(formatter().format(record) + "\n")
    except OSError:
        return False
    return True
