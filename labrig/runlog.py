"""The log of one run (acquisition, processing, calibration, report) inside its session folder.

A thin layer over :func:`sessions.logs.session_log` that names the loggers of
labrig's packages, so the file holds the runners' milestones (INFO), and the
devices' conversations when the command line asked for them (``labrig -vv``).

An unexpected exception (not a :class:`~rigcore.errors.LabrigError`) that ends a run
is written with its traceback into the run's log file only, and the exception is
marked with that file (:func:`failed_run_log`), so that the command line can print
one line and say where the details are.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path

from labrig.cli._logging import PACKAGES as CLI_PACKAGES
from rigcore.errors import LabrigError
from sessions.logs import append_record, session_log

#: every package whose module loggers go to the run log (one list with the CLI's)
PACKAGES = CLI_PACKAGES

# attribute set on an unexpected exception: the run log that holds its traceback
_RUN_LOG_ATTR = "labrig_run_log"


@contextlib.contextmanager
def run_log(session: str | Path, run: str) -> Iterator[Path]:
    """Log this block to ``session/logs/<run>-<UTC time>.log``: INFO and up, DEBUG after ``-vv``."""
    level = min(logging.INFO, logging.getLogger().getEffectiveLevel())
    path: Path | None = None
    try:
        with session_log(session, run, loggers=PACKAGES, level=level) as path:
            yield path
    except Exception as e:
        if path is not None and not isinstance(e, LabrigError):
            _record_unexpected(path, e)
        raise


def _record_unexpected(path: Path, e: Exception) -> None:
    """Append ``e`` with its traceback to the run log ``path`` and mark ``e`` with it.

    Appended to the file alone (:func:`sessions.logs.append_record`), not through a logger:
    the traceback is for the log, while the console shows one line (:func:`labrig.cli.main`).
    """
    record = logging.LogRecord("labrig", logging.ERROR, __file__, 0, "unexpected error: %s: %s",
                               (type(e).__name__, e), (type(e), e, e.__traceback__))
    if not append_record(path, record):  # a log that cannot be written stops nothing
        return
    with contextlib.suppress(AttributeError, TypeError):  # an exception type without __dict__
        setattr(e, _RUN_LOG_ATTR, path)


def failed_run_log(e: BaseException) -> Path | None:
    """The run log holding the traceback of the unexpected exception ``e``, if one does."""
    p = getattr(e, _RUN_LOG_ATTR, None)
    return p if isinstance(p, Path) else None
