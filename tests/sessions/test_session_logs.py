"""Run logs in a session folder: written through sessions.logs, tolerated by the validator."""

from __future__ import annotations

import logging

from sessions import validate_session
from sessions.logs import session_log


def test_a_run_log_holds_the_records_and_the_session_stays_valid(make_session):
    path = make_session()
    lg = logging.getLogger("labrig.test_run")
    before = lg.level
    with session_log(path, "process", loggers=["labrig"]) as log_path:
        lg.info("milestone %d", 7)
        lg.debug("not at INFO")
        try:
            raise ValueError("boom")
        except ValueError:
            lg.exception("failed")
    assert lg.level == before and not logging.getLogger("labrig").handlers
    text = log_path.read_text(encoding="utf-8")
    assert log_path.parent == path / "logs" and log_path.name.startswith("process-")
    assert "INFO labrig.test_run: milestone 7" in text and "not at INFO" not in text
    assert "ValueError: boom" in text and text.split(" ", 1)[0].endswith("Z")
    # a second run within the same second gets its own file
    with session_log(path, "process", loggers=["labrig"]) as second:
        lg.info("again")
    assert second != log_path and "again" not in log_path.read_text()
    rep = validate_session(path)
    assert rep.ok and not [p for p in rep.problems if "logs" in p.file], str(rep)


def test_anything_else_in_logs_is_a_warning(make_session):
    path = make_session()
    (path / "logs").mkdir()
    (path / "logs" / "notes.txt").write_text("hand-written")
    rep = validate_session(path)
    assert rep.ok
    assert [p.code for p in rep.problems if p.file == "logs/notes.txt"] == ["unexpected_file"]


def test_a_record_appended_to_a_run_log_keeps_its_traceback(make_session, tmp_path):
    import pytest

    from sessions.logs import append_record

    path = make_session()
    with session_log(path, "calibrate", loggers=["labrig"]) as log_path:
        logging.getLogger("labrig.test_run").info("milestone")
    try:
        raise KeyError("lost")
    except KeyError as e:
        record = logging.LogRecord("labrig", logging.ERROR, __file__, 0, "unexpected: %s",
                                   (e,), (type(e), e, e.__traceback__))
    assert append_record(log_path, record)
    lines = log_path.read_text(encoding="utf-8").splitlines()
    assert "milestone" in lines[0] and lines[1].endswith("ERROR labrig: unexpected: 'lost'")
    assert lines[2] == "Traceback (most recent call last):" and lines[-1] == "KeyError: 'lost'"
    assert validate_session(path).ok
    with pytest.raises(ValueError, match="not a run log"):
        append_record(path / "frames.csv", record)
    assert not append_record(tmp_path / "nowhere" / "logs" / "x.log", record)  # cannot be written
