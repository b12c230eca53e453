"""The problems of a session that processing, reports and calibration meet on their way.

The session reader is lenient (:mod:`sessions.reader`): it skips what it cannot read and
lists it in ``Session.problems``. The commands that use a session (``labrig process``,
``labrig report``, ``labrig calibrate``) say what was skipped, one warning a problem
(``file:line``, at most :data:`MAX_SHOWN`, then a count and ``run labrig check``), and
refuse the problems that lose or repeat frames (:func:`losing`) unless asked to go on with
the frames that can be read. A half-written last row of a session that was interrupted is
the format's normal trace of a kill (``docs/session-format.md``): a warning, never a refusal.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from rigcore.errors import LabrigError, SessionError
from sessions import Problem, Session
from sessions.schema import FRAMES_FILE, RESULTS_DIR
from sessions.validate import closed_table_problems, frame_table_problems

log = logging.getLogger(__name__)

#: problems shown one a line before the rest are counted
MAX_SHOWN = 10

#: the option of ``labrig process`` and ``labrig report`` that goes on despite lost frames
ACCEPT_FLAG = "--accept-problems"


def frame_problems(session: Session) -> list[Problem]:
    """What is wrong with the frames of an open session: what ``labrig check`` says of its
    ``frames.csv`` (:func:`sessions.validate.frame_table_problems`), and no frames at all."""
    out = frame_table_problems(session)
    if not len(session.frames) and not any(p.severity == "error" for p in out):
        out.append(Problem("error", FRAMES_FILE, None, "holds no frames", "empty_table"))
    return sorted(out, key=lambda p: (p.file, p.line or 0))


def results_problems(results: Any) -> list[Problem]:
    """What the reader skipped in one method's results (:class:`sessions.results.Results`)."""
    out = closed_table_problems(results.problems, results.run.get("status") == "complete")
    return sorted(out, key=lambda p: (p.file, p.line or 0))


def losing(problems: Iterable[Problem]) -> list[Problem]:
    """The problems that lose or repeat frames (a malformed, mistyped or cut row, a repeated
    index, a missing or empty table): every error."""
    return [p for p in problems if p.severity == "error"]


def say_problems(session_path: Any, problems: Sequence[Problem],
                 warn: Callable[[str], None] | None = None) -> None:
    """One warning a problem (at most :data:`MAX_SHOWN`), then how many more."""
    warn = warn or log.warning
    for p in list(problems)[:MAX_SHOWN]:
        warn(f"{p.where}: {p.severity}: {p.message}" + (f" [{p.code}]" if p.code else ""))
    if len(problems) > MAX_SHOWN:
        warn(f"and {len(problems) - MAX_SHOWN} more: run 'labrig check {session_path}'")


def check_problems(session_path: Any, problems: Sequence[Problem], *, accept: bool,
                   remedy: str, error: type[LabrigError] = SessionError,
                   warn: Callable[[str], None] | None = None) -> None:
    """Say ``problems`` (:func:`say_problems`), then refuse (``error``, exit status 1) those
    that lose or repeat frames unless ``accept``; ``remedy`` says how to go on anyway
    (``pass --accept-problems to process the frames that can be read``)."""
    say_problems(session_path, problems, warn)
    bad = losing(problems)
    if bad and not accept:
        p = bad[0]
        more = f"; and {len(bad) - 1} more" if len(bad) > 1 else ""
        parts = p.file.split("/")
        if parts[0] == RESULTS_DIR and len(parts) > 2:  # results/<method>/estimates.csv
            fix = f"redo them with 'labrig process {session_path} --force --method {parts[1]}'"
        else:
            fix = "repair the session"
        raise error(f"{session_path}: frames are lost or repeated ({p.where}: {p.message}{more}): "
                    f"run 'labrig check {session_path}' and {fix}, or {remedy}")

