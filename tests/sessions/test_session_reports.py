"""sessions.reports: a report folder's pictures written through the sessions layer."""

from __future__ import annotations

import numpy as np
import pytest

from sessions.images import read_image_file
from sessions.reports import ReportFolder


def test_a_report_replaces_only_its_own_earlier_files(tmp_path):
    d = tmp_path / "calibration_report"
    d.mkdir()
    for name in ("frame_000003.png", "residuals.png", "notes.txt", "frame_old.png"):
        (d / name).write_bytes(b"old")
    (d / "sub").mkdir()
    rep = ReportFolder(d, stale=("frame_[0-9]*.png", "residuals.png"))
    # the earlier report's pictures are gone; what the report does not write stays
    assert sorted(p.name for p in d.iterdir()) == ["frame_old.png", "notes.txt", "sub"]
    img = np.arange(40 * 30 * 3, dtype=np.uint8).reshape(40, 30, 3)
    p = rep.write_image("frame_000007.png", img)
    np.testing.assert_array_equal(read_image_file(p), img)
    assert rep.write_bytes("residuals.png", b"\x89PNG...").read_bytes() == b"\x89PNG..."
    # no temporary file is left beside them
    assert sorted(p.name for p in d.iterdir()) == [
        "frame_000007.png", "frame_old.png", "notes.txt", "residuals.png", "sub"]


def test_a_report_folder_is_made_and_names_are_file_names(tmp_path):
    rep = ReportFolder(tmp_path / "a" / "b")
    assert rep.path.is_dir()
    for bad in ("../x.png", "sub/x.png", "", ".."):
        with pytest.raises(ValueError, match="file name"):
            rep.write_bytes(bad, b"x")
    assert not (tmp_path / "a" / "x.png").exists()


def test_a_report_folder_that_is_a_file_is_refused_and_kept(tmp_path):
    f = tmp_path / "calibration_report"
    f.write_bytes(b"not a folder")
    with pytest.raises(FileExistsError, match="is a file"):
        ReportFolder(f)
    assert f.read_bytes() == b"not a folder"
