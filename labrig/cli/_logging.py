"""Logging of the ``labrig`` command: ``-v`` / ``-vv`` on standard error, ``--log-file``.

Messages go to standard error at WARNING (default), INFO (``-v``) or DEBUG
(``-vv``: the devices' conversations, stage bytes in hex, NatNet packet
summaries, camera frame counters); ``--log-file PATH`` appends everything at
DEBUG to a file. The run logs in session folders (:mod:`labrig.runlog`) hold
INFO and up whatever the console shows, DEBUG after ``-vv``.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

#: the project's packages: their module loggers (``logging.getLogger(__name__)``) go to the
#: run log, and their warnings are logged under their own module's name
PACKAGES = ("labrig", "drivers", "sessions", "calibration", "poseinit", "rigcore")

CONSOLE_FORMAT = "%(levelname)s %(name)s: %(message)s"
_MARK = "_labrig_cli_handler"


def verbosity_level(verbose: int) -> int:
    """The console level of ``-v`` repeated ``verbose`` times."""
    return logging.WARNING if verbose <= 0 else logging.INFO if verbose == 1 else logging.DEBUG


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record (tests swap it)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self):  # noqa: ANN201 - the stream of logging.StreamHandler
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


_saved_level: list[int] = []


def configure(verbose: int = 0, log_file: Path | None = None) -> None:
    """Set up the root logger for one command; :func:`reset` undoes it (calling again replaces)."""
    # imported when run: sessions imports pandas (~0.6 s), and labrig.cli serves `labrig --help`
    from sessions.logs import formatter

    reset()
    root = logging.getLogger()
    _saved_level.append(root.level)
    console_level = verbosity_level(verbose)
    console = _StderrHandler()
    console.setLevel(console_level)
    console.setFormatter(logging.Formatter(CONSOLE_FORMAT))
    handlers: list[logging.Handler] = [console]
    levels = [console_level, logging.INFO]  # INFO at least: the session run logs hold it
    if log_file is not None:
        fh = logging.FileHandler(log_file, encoding="utf-8")
        fh.setLevel(logging.DEBUG)
        fh.setFormatter(formatter())
        handlers.append(fh)
        levels.append(logging.DEBUG)
    for h in handlers:
        setattr(h, _MARK, True)
        root.addHandler(h)
    root.setLevel(min(levels))


def reset() -> None:
    """Remove the handlers :func:`configure` added and restore the root logger's level."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, _MARK, False):
            root.removeHandler(h)
            h.close()
    if _saved_level:
        root.setLevel(_saved_level.pop())
        _saved_level.clear()
