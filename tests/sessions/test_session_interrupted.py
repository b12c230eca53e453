"""A writer stopped at any moment leaves a session that reads as interrupted; resume continues it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from sessionkit import image_for, write_frames

from rigcore.errors import SessionError
from sessions import SessionWriter, open_session, validate_session
from sessions.reader import NOT_CLOSED_REASON

REPO = Path(__file__).resolve().parents[2]


def _last_line_span(p: Path) -> tuple[int, int]:
    data = p.read_bytes()
    start = data.rstrip(b"\n").rfind(b"\n") + 1
    return start, len(data)


@pytest.mark.parametrize("fraction", [0.0, 0.01, 0.3, 0.5, 0.77, 0.999])
def test_frames_cut_mid_row_reads_as_interrupted(make_session, fraction):
    path = make_session(n=6, close=None)
    f = path / "frames.csv"
    start, end = _last_line_span(f)
    cut = start + int(fraction * (end - 1 - start))  # never keep the final newline
    os.truncate(f, cut)
    s = open_session(path)
    assert s.status == "interrupted" and s.meta.reason == NOT_CLOSED_REASON
    assert s.meta.status_on_disk == "running"
    assert list(s.frames["index"]) == [0, 1, 2, 3, 4]
    assert s.last_index == 4
    truncated = [p for p in s.problems if p.code == "truncated_row"]
    assert len(truncated) == (0 if cut == start else 1)
    if truncated:
        assert truncated[0].line == 7 and truncated[0].severity == "warning"
    r = validate_session(path)
    assert r.ok, str(r)
    # the last image was written before its row: an orphan, expected after a kill
    orphan = [p for p in r.problems if p.code == "extra_image"]
    assert [(p.file, p.severity) for p in orphan] == [("images/frame_000005.png", "warning")]
    assert "not_closed" in r.codes()


def test_stream_cut_mid_row_is_ignored_and_reported(make_session):
    path = make_session(n=4, close=None)
    f = path / "streams" / "mocap.csv"
    start, end = _last_line_span(f)
    os.truncate(f, start + 9)
    s = open_session(path)
    t = s.stream_table("mocap")
    assert len(t.df) == 7 and t.truncated_line == 9
    assert [(p.line, p.code) for p in t.problems] == [(9, "truncated_row")]
    assert validate_session(path).ok


def test_header_cut_mid_line_is_readable(tmp_path):
    w = SessionWriter.create(tmp_path / "s", {"kind": "sweep"})
    w._frames.close()
    os.truncate(tmp_path / "s" / "frames.csv", 10)
    s = open_session(tmp_path / "s")
    assert s.frames.empty and list(s.frames.columns)[0] == "index"
    assert [p.code for p in s.problems] == ["truncated_row"]


def test_leftover_temporary_files_are_warnings_only(make_session):
    path = make_session(n=3, close=None)
    (path / "images" / ".frame_000003.png.tmp").write_bytes(b"\x89PNG half")
    (path / ".session.yaml.tmp").write_text("schema_version: 1\nkind: sw")
    r = validate_session(path)
    assert r.ok
    assert {p.file for p in r.problems if p.code == "temp_file"} == {
        "images/.frame_000003.png.tmp", ".session.yaml.tmp"}
    assert open_session(path).status == "interrupted"


def test_stream_file_created_but_not_declared_is_still_read(make_session):
    path = make_session(n=2, close=None)
    (path / "streams" / "extra.csv").write_text("host_time_s,value\n1.0,2\n2.0,3\n")
    s = open_session(path)
    assert "extra" in s.stream_names()
    assert list(s.stream("extra")["value"]) == [2, 3]
    r = validate_session(path)
    assert r.ok and "undeclared_table" in r.codes()


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from sessionkit import CAMERA, frame_row, image_for
    from sessions import SessionWriter

    w = SessionWriter.create({path!r}, {{"kind": "sweep", "camera": CAMERA}})
    stage = w.stream("stage")
    mocap = w.stream("mocap")
    k = 0
    while True:
        rel = w.write_image(k, image_for(k))
        w.append_frame(frame_row(k, rel))
        for j in range(50):
            t = 100.0 + 0.56 * k + j * 1e-3
            stage.append({{"host_time_s": t, "position_deg": 0.84 * k, "moving": True}})
            mocap.append({{"host_time_s": t, "body": "cubesat", "x_m": 0.1, "y_m": 0.2, "z_m": 1.0,
                          "qx": 0.0, "qy": 0.0, "qz": 0.0, "qw": 1.0, "tracked": True}})
        print(k, flush=True)
        k += 1
    """
)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("extra_delay_s", [0.0, 0.004, 0.011])
def test_writer_killed_with_sigkill_leaves_a_readable_session(tmp_path, extra_delay_s):
    path = tmp_path / "killed"
    script = WRITER_SCRIPT.format(tests=str(Path(__file__).parent), path=str(path))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=env, text=True)
    try:
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                pytest.fail(f"writer exited early with status {proc.wait()}")
            if int(line) >= 8:
                break
        time.sleep(extra_delay_s)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(10)
        proc.stdout.close()
    s = open_session(path)
    assert s.status == "interrupted" and s.meta.status_on_disk == "running"
    n = len(s.frames)
    assert n >= 9 and list(s.frames["index"]) == list(range(n))
    for row, img in s.iter_frames():
        np.testing.assert_array_equal(img, image_for(int(row["index"])))
    stage = s.stream("stage")
    assert len(stage) >= 9 * 50 - 50 and np.all(np.diff(stage["host_time_s"]) >= 0)
    r = validate_session(path)
    assert r.ok, str(r)
    assert not r.errors and r.status == "interrupted"


# ---------------------------------------------------------------------------- resume


def test_resume_continues_after_a_cut_row_and_ends_complete(make_session):
    path = make_session(n=5, close=None)
    start, end = _last_line_span(path / "frames.csv")
    os.truncate(path / "frames.csv", start + 20)  # frame 4's row half-written
    start, _ = _last_line_span(path / "streams" / "stage.csv")
    os.truncate(path / "streams" / "stage.csv", start + 3)
    (path / "images" / ".frame_000005.png.tmp").write_bytes(b"junk")
    w = SessionWriter.resume(path)
    assert w.last_index == 3 and w.frames_written == 4
    assert not (path / "images" / ".frame_000005.png.tmp").exists()
    write_frames(w, range(4, 8))  # frame 4's image is written again, over the orphan
    w.close()
    s = open_session(path)
    assert s.status == "complete" and s.problems == []
    assert list(s.frames["index"]) == list(range(8))
    assert len(s.meta.resumed_utc) == 1
    assert s.meta.counts["frames"] == 8 and s.meta.counts["images"] == 8
    assert s.meta.counts["streams"] == {"stage": 4 + 4, "mocap": 10 + 8}
    assert len(s.stream("stage")) == 8 and len(s.stream("mocap")) == 18
    r = validate_session(path)
    assert r.ok and not r.problems, str(r)


def test_resume_refuses_a_complete_session_and_checks_declared_headers(make_session):
    with pytest.raises(SessionError, match="complete"):
        SessionWriter.resume(make_session("done"))
    path = make_session("bad", close="interrupted")
    (path / "streams" / "stage.csv").write_text("host_time_s,oops\n")
    w = SessionWriter.resume(path)
    with pytest.raises(SessionError, match="header"):
        w.stream("stage")
    with pytest.raises(ValueError, match="already declared"):
        w.stream("mocap", {"host_time_s": "float", "other": "int"})
    w.close("interrupted", "gave up")
    assert open_session(path).meta.reason == "gave up"
    with pytest.raises(SessionError, match="no session.yaml"):
        SessionWriter.resume(path / "images")


def test_resume_refuses_a_new_frame_index_before_the_last(make_session):
    w = SessionWriter.resume(make_session(n=3, close="interrupted"))
    with pytest.raises(ValueError, match="not after the last frame 2"):
        w.append_frame({"index": 1})
    w.write_image(3, image_for(3))
    w.close()
