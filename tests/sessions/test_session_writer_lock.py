"""One writer per session: an open SessionWriter holds ``.writer.lock``; a second one is refused.

Without the lock, two ``SessionWriter.resume`` of one interrupted session both succeeded and
appended the same next frame index (``labrig check``: INVALID), and the second one's tail
repair could cut the live writer's half-written last row. The lock is a flock, which the
kernel drops when its holder dies (``kill -9`` too), so a crashed session stays resumable.
"""

from __future__ import annotations

import errno
import logging
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from sessionkit import CAMERA, write_frames

import sessions._lock as lockmod
from rigcore.errors import SessionError
from sessions import SessionWriter, open_session, validate_session
from sessions.schema import WRITER_LOCK_FILE

REPO = Path(__file__).resolve().parents[2]
TESTS = Path(__file__).resolve().parent

pytestmark = pytest.mark.skipif(lockmod.fcntl is None, reason="no flock on this platform")


def _files(path: Path) -> dict[str, bytes]:
    """Every file of the session but the lock file, with its bytes."""
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file() and p.name != WRITER_LOCK_FILE}


# --------------------------------------------------------------------------- one process


def test_a_second_resume_in_one_process_is_refused_and_changes_nothing(make_session):
    path = make_session(n=3, close="interrupted")
    w = SessionWriter.resume(path)
    write_frames(w, [3])
    # the live writer is in the middle of a row: the refused resume must not "repair" it
    with open(path / "frames.csv", "a") as f:
        f.write("4,3.36,3.3")
    before = _files(path)
    with pytest.raises(SessionError) as e:
        SessionWriter.resume(path)
    msg = str(e.value)
    assert "already open for writing in this process" in msg and f"PID {os.getpid()}" in msg
    assert "close the other SessionWriter" in msg
    assert _files(path) == before
    with pytest.raises(SessionError, match="already open"):
        SessionWriter.check_no_writer(path)
    w.close("interrupted", "test")  # the first writer is unharmed and closes normally


def test_resume_while_the_creator_is_open_is_refused(tmp_path):
    path = tmp_path / "s"
    w = SessionWriter.create(path, {"kind": "sweep", "camera": CAMERA})
    assert (path / WRITER_LOCK_FILE).is_file()
    assert f"pid: {os.getpid()}" in (path / WRITER_LOCK_FILE).read_text()
    write_frames(w, range(2))
    with pytest.raises(SessionError, match="only one writer"):
        SessionWriter.resume(path)
    write_frames(w, [2])
    w.close("interrupted", "operator stop")
    # closed: the lock is released and the file emptied (it names no holder), not deleted
    assert (path / WRITER_LOCK_FILE).read_bytes() == b""
    SessionWriter.check_no_writer(path)
    w2 = SessionWriter.resume(path)
    assert w2.last_index == 2
    write_frames(w2, range(3, 5))
    w2.close()
    s = open_session(path)
    assert s.status == "complete" and list(s.frames["index"]) == list(range(5))
    r = validate_session(path)
    assert r.ok and not r.problems, str(r)


# the writer dropped without close warns that its files were closed by the garbage collector
@pytest.mark.filterwarnings("ignore::ResourceWarning",
                            "ignore::pytest.PytestUnraisableExceptionWarning")
def test_every_way_a_writer_ends_releases_the_lock(make_session, tmp_path, monkeypatch):
    # the context manager, on an error
    path = tmp_path / "ctx"
    with pytest.raises(RuntimeError), SessionWriter.create(path, {"kind": "sweep"}) as w:
        write_frames(w, range(2), streams=False)
        raise RuntimeError("stage stalled")
    assert open_session(path).meta.reason == "RuntimeError: stage stalled"
    SessionWriter.resume(path).close()
    # a writer dropped without close (as a thread that died with it): its file closes with it
    w = SessionWriter.resume(make_session("dropped", n=2, close="interrupted"))
    del w
    SessionWriter.resume(tmp_path / "dropped").close()
    # a create that fails after the lock was taken, before the rename: nothing is left locked
    import sessions.writer as wmod

    real = wmod.create_table

    def full_disk(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(wmod, "create_table", full_disk)
    with pytest.raises(SessionError, match="No space left"):
        SessionWriter.create(tmp_path / "full", {"kind": "sweep"})
    monkeypatch.setattr(wmod, "create_table", real)
    assert not (tmp_path / "full").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    # a resume refused for another reason (complete) leaves no lock behind
    done = make_session("done")
    with pytest.raises(SessionError, match="complete"):
        SessionWriter.resume(done)
    SessionWriter.check_no_writer(done)
    # a non-session gets no lock file
    with pytest.raises(SessionError, match="no session.yaml"):
        SessionWriter.resume(done / "images")
    assert not (done / "images" / WRITER_LOCK_FILE).exists()


# --------------------------------------------------------------------------- two processes

HOLDER = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    from sessionkit import CAMERA, write_frames
    from sessions import SessionWriter

    if {resume!r}:
        w = SessionWriter.resume({path!r})
    else:
        w = SessionWriter.create({path!r}, {{"kind": "sweep", "camera": CAMERA}})
    write_frames(w, range(w.last_index + 1, w.last_index + 4))
    print("ready", flush=True)
    if sys.stdin.readline().strip() == "close":
        w.close("interrupted", "holder closed")
    print("done", flush=True)
    """
)


def _holder(path: Path, resume: bool = False) -> subprocess.Popen:
    script = HOLDER.format(tests=str(TESTS), path=str(path), resume=resume)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, env=env, text=True)
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        pytest.fail(f"the holder did not start (status {proc.wait(10)})")
    return proc


def _end(proc: subprocess.Popen) -> None:
    proc.kill()
    proc.wait(10)
    proc.stdin.close()
    proc.stdout.close()


@pytest.mark.timeout(120)
def test_another_process_cannot_resume_until_the_holder_closes(tmp_path):
    path = tmp_path / "s"
    proc = _holder(path)
    try:
        with pytest.raises(SessionError) as e:
            SessionWriter.resume(path)
        msg = str(e.value)
        assert f"being recorded by another process (PID {proc.pid}" in msg, msg
        assert f"kill {proc.pid}" in msg and "no stale lock" in msg
        with pytest.raises(SessionError, match=f"PID {proc.pid}"):
            SessionWriter.check_no_writer(path)
        proc.stdin.write("close\n")
        proc.stdin.flush()
        assert proc.stdout.readline().strip() == "done"
        assert proc.wait(30) == 0
    finally:
        _end(proc)
    assert open_session(path).meta.reason == "holder closed"
    w = SessionWriter.resume(path)
    write_frames(w, [3])
    w.close()
    r = validate_session(path)
    assert r.ok and not r.problems, str(r)
    assert list(open_session(path).frames["index"]) == [0, 1, 2, 3]


@pytest.mark.timeout(120)
def test_a_process_cannot_resume_what_this_process_writes(make_session):
    path = make_session(n=3, close="interrupted")
    w = SessionWriter.resume(path)
    script = textwrap.dedent(f"""
        from sessions import SessionWriter
        SessionWriter.resume({str(path)!r})
    """)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode != 0
    assert f"being recorded by another process (PID {os.getpid()}" in r.stderr, r.stderr
    write_frames(w, [3])
    w.close()
    assert validate_session(path).ok


@pytest.mark.timeout(120)
def test_a_holder_killed_with_sigkill_leaves_a_resumable_session(make_session):
    path = make_session(n=2, close="interrupted")
    proc = _holder(path, resume=True)  # resumed by the child, which writes frames 2, 3, 4
    try:
        with pytest.raises(SessionError, match=f"PID {proc.pid}"):
            SessionWriter.resume(path)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL
    finally:
        _end(proc)
    s = open_session(path)
    assert s.meta.status_on_disk == "running" and s.last_index == 4
    # the lock file still names the dead holder: it does not matter, the lock went with it
    assert f"pid: {proc.pid}" in (path / WRITER_LOCK_FILE).read_text()
    w = SessionWriter.resume(path)
    assert w.last_index == 4 and f"pid: {os.getpid()}" in (path / WRITER_LOCK_FILE).read_text()
    write_frames(w, [5])
    w.close()
    s = open_session(path)
    assert s.status == "complete" and list(s.frames["index"]) == list(range(6))
    assert len(s.meta.resumed_utc) == 2
    r = validate_session(path)
    assert r.ok and not r.problems, str(r)


# --------------------------------------------------------------------------- the format


def test_the_lock_file_is_part_of_the_format(make_session, tmp_path, capsys):
    from labrig.cli import main

    done = make_session("done", n=3)
    assert (done / WRITER_LOCK_FILE).is_file()
    r = validate_session(done)
    assert r.ok and not r.problems, str(r)
    assert open_session(done, strict=True).problems == []
    assert main(["check", str(done)]) == 0
    out = capsys.readouterr()
    assert WRITER_LOCK_FILE not in out.out + out.err
    # while a writer holds it, and after a kill (the fixture leaves it running)
    w = SessionWriter.resume(make_session("live", n=2, close="interrupted"))
    for p in (tmp_path / "live", make_session("killed", n=2, close=None)):
        r = validate_session(p)
        assert r.ok and not [q for q in r.problems if WRITER_LOCK_FILE in q.file], str(r)
    w.close()
    # a session from before the lock file (none): resumed as ever, the file made then
    old = make_session("old", n=2, close="interrupted")
    (old / WRITER_LOCK_FILE).unlink()
    assert validate_session(old).ok
    SessionWriter.resume(old).close()
    assert (old / WRITER_LOCK_FILE).is_file()


def test_a_symlinked_lock_file_is_refused(make_session, tmp_path):
    path = make_session(n=2, close="interrupted")
    (path / WRITER_LOCK_FILE).unlink()
    (path / WRITER_LOCK_FILE).symlink_to(tmp_path / "elsewhere")
    with pytest.raises(SessionError, match="cannot lock session"):
        SessionWriter.resume(path)
    assert not (tmp_path / "elsewhere").exists()


# --------------------------------------------------------------------------- no flock


def test_without_fcntl_the_writer_works_unlocked(make_session, monkeypatch):
    monkeypatch.setattr(lockmod, "fcntl", None)  # as on Windows
    path = make_session(n=2, close="interrupted")
    a = SessionWriter.resume(path)
    SessionWriter.check_no_writer(path)
    # no lock at all: a second writer is not refused (the rule is not enforced there)
    b = SessionWriter.resume(path)
    a._release()
    b.close()
    assert open_session(path).status == "complete"


def test_a_filesystem_without_flock_records_unlocked_with_a_warning(make_session, monkeypatch,
                                                                       caplog):
    real = lockmod.fcntl

    class NoLocks:
        LOCK_EX, LOCK_NB, LOCK_UN = real.LOCK_EX, real.LOCK_NB, real.LOCK_UN

        @staticmethod
        def flock(fd, op):
            raise OSError(errno.ENOLCK, "No locks available")

    path = make_session(n=2, close="interrupted")
    monkeypatch.setattr(lockmod, "fcntl", NoLocks)
    with caplog.at_level(logging.WARNING, logger="sessions._lock"):
        w = SessionWriter.resume(path)
    assert "does not support file locks" in caplog.text
    write_frames(w, [2])
    w.close()
    assert validate_session(path).ok
