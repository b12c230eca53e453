"""One writer per method's results (``results/.<method>.writer.lock``): a second
``labrig process`` of the same session and method, or a ``--force`` while the live worker
writes them, is refused instead of writing duplicate rows or deleting what is being written."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from rigcore.errors import SessionError
from sessions import validate_session
from sessions.results import ResultsWriter, check_no_results_writer, read_results

REPO = Path(__file__).resolve().parents[2]


def _rows(rw: ResultsWriter, indices) -> None:
    for k in indices:
        rw.append({"index": k, "success": False, "reason": "test"})


def test_a_second_writer_in_this_process_is_refused_and_changes_nothing(make_session):
    path = make_session(n=4)
    rw = ResultsWriter.create(path, "svd")
    _rows(rw, [0, 1])
    before = (path / "results" / "svd" / "estimates.csv").read_bytes()
    for second in (lambda: ResultsWriter.resume(path, "svd"),
                   lambda: ResultsWriter.create(path, "svd", overwrite=True)):
        with pytest.raises(SessionError, match="already open for writing in this process"):
            second()
    # the refused --force did not delete what is being written
    assert (path / "results" / "svd" / "estimates.csv").read_bytes() == before
    # another method's results are another lock
    with ResultsWriter.create(path, "silhouette") as other:
        _rows(other, [0])
    rw.close("interrupted", "test")
    again = ResultsWriter.resume(path, "svd")
    assert again.done_indices == {0, 1}
    _rows(again, [2, 3])
    again.close()
    assert sorted(read_results(path, "svd").estimates["index"]) == [0, 1, 2, 3]
    r = validate_session(path)
    assert r.ok and not r.problems, str(r)


@pytest.mark.timeout(120)
def test_another_process_cannot_write_them_until_the_holder_ends(make_session):
    path = make_session(n=3)
    script = textwrap.dedent(f"""
        import sys
        from sessions.results import ResultsWriter
        rw = ResultsWriter.create({str(path)!r}, "svd")
        rw.append({{"index": 0, "success": False, "reason": "holder"}})
        print("ready", flush=True)
        sys.stdin.readline()
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert proc.stdout.readline().strip() == "ready"
        with pytest.raises(SessionError) as e:
            ResultsWriter.resume(path, "svd")
        assert f"being written by another process (PID {proc.pid}, since " in str(e.value)
        assert "labrig process" in str(e.value)
        # the early check that labrig process makes before computing anything
        with pytest.raises(SessionError, match=f"PID {proc.pid}"):
            check_no_results_writer(path, "svd")
        check_no_results_writer(path, "silhouette")  # not held: nothing to say
    finally:
        proc.kill()  # killed: the system releases its lock
        proc.wait(10)
        proc.stdin.close()
        proc.stdout.close()
    rw = ResultsWriter.resume(path, "svd")
    assert rw.done_indices == {0}
    rw.close()


def test_one_busy_message_serves_the_session_lock_and_the_results_lock(tmp_path):
    """The two locks are refused in one way: the holder named (PID, host, since when), how to
    stop it and that no stale lock is left; only what is held and who writes it differ."""
    from sessions._lock import _busy_message

    holder = {"pid": "4242", "host": "rig-pc-2", "since_utc": "2026-01-02T03:04:05Z"}
    session = _busy_message(tmp_path, holder)
    results = _busy_message(tmp_path, holder, "svd")
    for msg in (session, results):
        assert "by another process (PID 4242 on host rig-pc-2, since 2026-01-02T03:04:05Z)" in msg
        assert "or stop it (Ctrl-C in its terminal, or kill 4242)" in msg
        assert msg.endswith("so there is no stale lock to remove")
    assert session.startswith(f"session {tmp_path} is being recorded by")
    assert "Wait for that recording to end, or stop it" in session and "then resume it." in session
    assert results.startswith(f"the svd results of session {tmp_path} are being written by")
    assert "then process again: it resumes where that one stopped" in results
    mine = {"pid": str(os.getpid())}
    assert _busy_message(tmp_path, mine).endswith(
        "only one writer at a time may write a session; close the other SessionWriter first")
    assert _busy_message(tmp_path, mine, "svd").endswith(
        "only one writer at a time may write them; close the other ResultsWriter first")
