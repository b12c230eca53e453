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
        assert f"being written by another process (PID {proc.pid})" in str(e.value)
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
