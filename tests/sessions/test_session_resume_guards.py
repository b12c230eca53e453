"""Resuming a damaged session: refused, before anything changes, when resuming would record
over frames or make the damage worse; the state a kill leaves (a half-written last row, the
image of the frame in flight, its truth row) is repaired as the format promises."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import pytest
from sessionkit import image_for, write_frames

from rigcore.errors import SessionError
from sessions import SessionWriter, open_session, validate_session
from sessions.schema import FRAMES_FILE


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.md5(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != ".writer.lock"}


def _with_truth(path: Path, n: int) -> Path:
    """A killed session of ``n`` frames whose truth table holds a row per frame."""
    w = SessionWriter.resume(path)
    tt = w.truth_table("frames")
    for k in range(n):
        tt.append({"index": k, "camera_frame_counter": k, "exposure_time_s": 0.1 * k,
                   "angle_deg": 0.84 * k, "x_m": 0.0, "y_m": 0.0, "z_m": 1.63,
                   "qx": 0.0, "qy": 0.0, "qz": 0.0, "qw": 1.0})
    w._release()  # killed: status still running, lock gone
    return path


def test_missing_frame_table_with_images_is_refused_and_nothing_changes(make_session):
    path = make_session(n=4, close="interrupted")
    (path / FRAMES_FILE).unlink()
    before = _digest(path)
    with pytest.raises(SessionError, match="frames.csv is missing but 4 images") as e:
        SessionWriter.resume(path)
    assert "labrig check" in str(e.value)
    assert _digest(path) == before


def test_a_damaged_row_inside_the_frame_table_is_refused(make_session):
    path = make_session(n=5, close="interrupted")
    lines = (path / FRAMES_FILE).read_bytes().split(b"\n")
    lines[2] = b"garbage,that,is,not,a,row"
    (path / FRAMES_FILE).write_bytes(b"\n".join(lines))
    before = _digest(path)
    with pytest.raises(SessionError, match="frames.csv is damaged"):
        SessionWriter.resume(path)
    assert _digest(path) == before


def test_images_after_the_frame_in_flight_are_refused(make_session):
    path = make_session(n=3, close="interrupted")
    w = SessionWriter.resume(path)
    w.write_image(3, image_for(3))  # in flight when killed: allowed
    w.write_image(4, image_for(4))  # no: a frame table that lost rows
    w._release()
    with pytest.raises(SessionError, match="1 images are recorded after the last frame"):
        SessionWriter.resume(path)


def test_a_lost_last_row_takes_its_truth_row_with_it_and_the_frame_is_recorded_again(make_session):
    # a frames row lost after its truth row was written: a power loss without durable=True,
    # or a hand-cut frames.csv (a kill cannot: the truth row is written after the frames row)
    path = _with_truth(make_session(n=4, close=None), 4)
    data = (path / FRAMES_FILE).read_bytes()
    (path / FRAMES_FILE).write_bytes(data[: len(data) - 25])  # frame 3's row half-written
    w = SessionWriter.resume(path)
    assert w.last_index == 2
    # the truth row of frame 3 went with its frames row: recording frame 3 again is clean
    write_frames(w, [3], streams=False)
    w.truth_table("frames").append({"index": 3, "camera_frame_counter": 3, "exposure_time_s": 0.3,
                                    "angle_deg": 2.52, "x_m": 0.0, "y_m": 0.0, "z_m": 1.63,
                                    "qx": 0.0, "qy": 0.0, "qz": 0.0, "qw": 1.0})
    w.close("complete")
    assert validate_session(path).ok, validate_session(path).problems
    assert list(open_session(path).frames["index"]) == [0, 1, 2, 3]


def test_a_missing_image_is_said_but_does_not_stop_the_resume(make_session, caplog):
    path = make_session(n=3, close="interrupted")
    (path / "images" / next(p.name for p in sorted((path / "images").iterdir()))).unlink()
    with caplog.at_level(logging.WARNING, logger="sessions.writer"):
        w = SessionWriter.resume(path)
    w.close("interrupted", "test")
    assert "have no image file (first: frame 0)" in caplog.text
