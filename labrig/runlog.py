"""The log of one run (acquisition, processing, calibration, report) inside its session folder.

A thin layer over :func:`sessions.logs.session_log` that names the loggers of
labrig's packages, so the file holds the runners' milestones (INFO), and the
devices' conversations when the command line asked for them (``labrig -vv``).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path

from sessions.logs import session_log

#: every package whose module loggers (``logging.getLogger(__name__)``) go to the run log
PACKAGES = ("labrig", "drivers", "sessions", "calibration", "poseinit", "rigcore")


@contextlib.contextmanager
def run_log(session: str | Path, run: str) -> Iterator[Path]:
    """Log this block to ``session/logs/<run>-<UTC time>.log``: INFO and up, DEBUG after ``-vv``."""
    level = min(logging.INFO, logging.getLogger().getEffectiveLevel())
    with session_log(session, run, loggers=PACKAGES, level=level) as path:
        yield path
