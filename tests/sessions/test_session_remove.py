"""sessions.writer.remove_new_session: a session a failed run made goes, nothing else does."""

from __future__ import annotations

from sessions import SessionWriter
from sessions.writer import remove_new_session


def test_a_closed_new_session_is_removed_with_or_without_its_folder(make_session):
    path = make_session(n=2, close="interrupted")
    (path / "logs").mkdir()
    (path / "logs" / "import-x.log").write_text("a run log\n")
    assert remove_new_session(path, keep_folder=True)
    assert path.is_dir() and not any(path.iterdir())  # an empty folder given stays, empty
    path = make_session("t", n=2, close="interrupted")
    assert remove_new_session(path)
    assert not path.exists()


def test_a_folder_that_is_no_session_or_is_open_is_left_as_it_is(make_session, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    (work / "notes.txt").write_text("precious")
    assert not remove_new_session(work) and not remove_new_session(work, keep_folder=True)
    assert (work / "notes.txt").read_text() == "precious"
    path = make_session(n=2, close="interrupted")
    w = SessionWriter.resume(path)  # a writer has it open
    try:
        assert not remove_new_session(path)
        assert (path / "session.yaml").is_file() and len(list((path / "images").iterdir())) == 2
    finally:
        w.close("interrupted", "test")
    assert remove_new_session(path) and not path.exists()
