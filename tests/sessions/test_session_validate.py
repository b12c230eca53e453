"""Every validation rule, each on a session broken on purpose, reported with file and line."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from sessionkit import image_for

from rigcore.errors import SessionError, SessionValidationError
from sessions import SessionWriter, open_session, validate_session
from sessions.results import ResultsWriter
from sessions.validate import frame_table_problems


def set_cell(path: Path, line: int, column: str, value: str) -> None:
    """Change one cell of a CSV file (line 1 is the header)."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    row = next(csv.reader([lines[line - 1]]))
    row[header.index(column)] = value
    buf = io.StringIO()
    csv.writer(buf, lineterminator="").writerow(row)
    lines[line - 1] = buf.getvalue()
    path.write_text("\n".join(lines) + "\n")


def set_line(path: Path, line: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[line - 1] = text
    path.write_text("\n".join(lines) + "\n")


def edit_meta(path: Path, **kw) -> None:
    p = path / "session.yaml"
    d = yaml.safe_load(p.read_text())
    d.update(kw)
    p.write_text(yaml.safe_dump(d, sort_keys=False))


def where(report, code: str) -> list[tuple[str, int | None, str]]:
    return [(p.file, p.line, p.severity) for p in report.problems if p.code == code]


def test_a_recorded_session_is_valid_with_no_problem(make_session):
    r = validate_session(make_session())
    assert r.ok and r.problems == [] and r.n_frames == 5 and r.n_images == 5
    assert r.status == "complete"


def test_missing_image_names_the_row(make_session):
    path = make_session()
    (path / "images" / "frame_000003.png").unlink()
    r = validate_session(path)
    assert not r.ok
    assert where(r, "missing_image") == [("frames.csv", 5, "error")]
    mismatch = [p for p in r.problems if p.code == "count_mismatch"]
    assert [p.message for p in mismatch] == ["counts: images is 5 but the session holds 4"]


def test_extra_image_in_a_complete_session_is_an_error(make_session):
    path = make_session()
    (path / "images" / "frame_000009.png").write_bytes((path / "images" / "frame_000001.png").read_bytes())
    r = validate_session(path)
    assert where(r, "extra_image") == [("images/frame_000009.png", None, "error")]
    path2 = make_session("i", close="interrupted")
    (path2 / "images" / "frame_000009.png").write_bytes(b"")
    assert where(validate_session(path2), "extra_image") == [("images/frame_000009.png", None, "warning")]


def test_truncated_row_in_a_complete_session_is_an_error(make_session):
    path = make_session()
    data = (path / "frames.csv").read_bytes()
    (path / "frames.csv").write_bytes(data[:-30])
    r = validate_session(path)
    assert where(r, "truncated_row") == [("frames.csv", 6, "error")]
    assert not r.ok


def test_malformed_rows_and_bad_values_each_with_their_line(make_session):
    path = make_session()
    f = path / "frames.csv"
    set_line(f, 3, "1,2,3")
    set_cell(f, 4, "angle_deg", "twelve")
    set_cell(f, 5, "target_valid", "maybe")
    set_cell(f, 6, "camera_frame_counter", "1.5")
    r = validate_session(path)
    assert where(r, "malformed_row") == [("frames.csv", 3, "error")]
    assert sorted(where(r, "bad_value")) == [("frames.csv", 4, "error"), ("frames.csv", 5, "error"),
                                             ("frames.csv", 6, "error")]
    msgs = [p.message for p in r.problems if p.code == "bad_value"]
    assert any("'angle_deg'" in m and "'twelve'" in m for m in msgs)
    # the reader skips those rows and keeps the others
    s = open_session(path)
    assert list(s.frames["index"]) == [0]
    # images of the skipped rows are now unreferenced
    assert "extra_image" in r.codes()


def test_wrong_column_sets(make_session):
    path = make_session()
    f = path / "frames.csv"
    text = f.read_text().replace("angle_deg,trigger", "angle_degrees,trigger", 1)
    f.write_text(text)
    s = path / "streams" / "stage.csv"
    s.write_text(s.read_text().replace("moving,homed", "homed,moving", 1))
    r = validate_session(path)
    probs = {(p.file, p.line): p.message for p in r.problems if p.code == "wrong_columns"}
    assert set(probs) == {("frames.csv", 1), ("streams/stage.csv", 1)}
    assert "missing column(s) ['angle_deg']" in probs[("frames.csv", 1)]
    assert "unexpected column(s) ['angle_degrees']" in probs[("frames.csv", 1)]
    assert "out of order" in probs[("streams/stage.csv", 1)]


def test_standard_stream_declared_without_its_columns(make_session):
    path = make_session()
    d = yaml.safe_load((path / "session.yaml").read_text())
    edit_meta(path, streams={**d["streams"], "stage": {"host_time_s": "float", "x": "float"}})
    r = validate_session(path)
    assert ("session.yaml", None, "error") in where(r, "wrong_columns")


def test_non_monotonic_timestamps_in_frames_and_streams(make_session):
    path = make_session()
    set_cell(path / "frames.csv", 4, "trigger_host_time_s", "50.0")
    set_cell(path / "frames.csv", 5, "exposure_host_time_s", "")
    set_cell(path / "streams" / "mocap.csv", 6, "host_time_s", "1.0")
    set_cell(path / "streams" / "stage.csv", 3, "host_time_s", "1.0")
    r = validate_session(path)
    assert ("frames.csv", 4, "error") in where(r, "time_order")
    assert ("streams/stage.csv", 3, "error") in where(r, "time_order")
    # mocap host times are the clock model's estimates of mid-exposure: a step back is a warning
    assert ("streams/mocap.csv", 6, "warning") in where(r, "time_order")
    assert ("frames.csv", 5, "error") in where(r, "non_finite")  # exposure time of a frame with an image


def test_index_must_increase(make_session):
    path = make_session()
    set_cell(path / "frames.csv", 4, "index", "1")
    r = validate_session(path)
    assert where(r, "index_order") == [("frames.csv", 4, "error")]
    [p] = [p for p in r.problems if p.code == "index_order"]
    assert p.message == "index 1 repeats line 3: this row is not used"


def test_an_index_that_goes_back_and_one_that_repeats_are_each_said_once(make_session):
    path = make_session()
    set_cell(path / "frames.csv", 3, "index", "3")  # 0, 3, 2, 3, 4
    r = validate_session(path)
    assert sorted((p.line, p.message) for p in r.problems if p.code == "index_order") == [
        (4, "index must be strictly increasing: 2 after 3 (line 3)"),
        (5, "index 3 repeats line 3: this row is not used")]


def test_check_says_every_frame_table_problem_the_commands_refuse(make_session):
    # one list of what loses or repeats frames serves labrig check and labrig process
    path = make_session()
    f = path / "frames.csv"
    set_line(f, 3, "1,2,3")
    set_cell(f, 5, "index", "2")
    f.write_bytes(f.read_bytes()[:-30])
    found = frame_table_problems(open_session(path))
    assert {p.code for p in found} == {"malformed_row", "index_order", "truncated_row",
                                       "count_mismatch"}
    assert all(p.severity == "error" for p in found)
    assert set(found) <= set(validate_session(path).problems)


def test_unknown_schema_version_stops_with_one_clear_error(make_session):
    path = make_session()
    edit_meta(path, schema_version=99)
    r = validate_session(path)
    assert [p.code for p in r.problems] == ["unknown_schema"]
    assert r.problems[0].line == 1 and "99" in r.problems[0].message
    with pytest.raises(SessionError, match="schema_version 99"):
        open_session(path)
    with pytest.raises(SessionError, match="schema version"):
        SessionWriter.resume(path)


def test_quaternions_must_be_finite_and_unit_where_valid(make_session):
    path = make_session()
    f = path / "frames.csv"
    set_cell(f, 2, "target_qw", "nan")
    set_cell(f, 3, "support_qx", "0.5")
    set_cell(f, 4, "support_valid", "false")
    set_cell(f, 4, "support_qw", "7.0")  # garbage, but not marked valid: fine
    set_cell(f, 5, "target_x_m", "inf")
    set_cell(path / "streams" / "mocap.csv", 3, "qz", "0.3")
    r = validate_session(path)
    assert sorted(where(r, "non_finite")) == [("frames.csv", 2, "error"), ("frames.csv", 5, "error")]
    assert sorted(where(r, "bad_quaternion")) == [("frames.csv", 3, "error"),
                                                  ("streams/mocap.csv", 3, "error")]


@pytest.mark.parametrize("image", ["/etc/passwd", "../other/images/frame_000000.png",
                                   "images/../../x.png", "C:\\images\\f.png"])
def test_image_paths_may_not_escape(make_session, image):
    path = make_session()
    set_cell(path / "frames.csv", 2, "image", image)
    r = validate_session(path)
    assert where(r, "path_escape") == [("frames.csv", 2, "error")]
    with pytest.raises(SessionError, match="refusing"):
        open_session(path).image(0)


def test_symlinks_out_of_the_session_are_refused(make_session, tmp_path):
    path = make_session()
    outside = tmp_path / "secret.png"
    outside.write_bytes((path / "images" / "frame_000001.png").read_bytes())
    img = path / "images" / "frame_000001.png"
    img.unlink()
    img.symlink_to(outside)
    (path / "streams" / "link").symlink_to(tmp_path)
    r = validate_session(path)
    assert ("frames.csv", 3, "error") in where(r, "path_escape")
    assert ("images/frame_000001.png", None, "error") in where(r, "path_escape")
    assert ("streams/link", None, "error") in where(r, "path_escape")
    with pytest.raises(SessionError, match="outside the session folder"):
        open_session(path).image(1)
    assert open_session(path).image(2).shape == image_for(2).shape  # the others still read


def test_writer_refuses_escaping_image_paths(tmp_path):
    w = SessionWriter.create(tmp_path / "s", {"kind": "sweep"})
    for bad in ("/tmp/x.png", "../x.png"):
        with pytest.raises(ValueError, match="image"):
            w.append_frame({"index": 0, "image": bad})
    w.close()


def test_corrupt_and_wrong_size_images(make_session):
    path = make_session()
    (path / "images" / "frame_000001.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    from sessions.images import write_image_file

    write_image_file(path / "images" / "frame_000002.png", np.zeros((5, 7), np.uint8))
    r = validate_session(path)
    assert where(r, "bad_image") == [("images/frame_000001.png", None, "error")]
    assert where(r, "image_size") == [("images/frame_000002.png", None, "error")]
    assert "7x5" in next(p.message for p in r.problems if p.code == "image_size")
    assert validate_session(path, decode_images=False).ok  # existence only


def test_duplicate_and_misplaced_images(make_session):
    path = make_session()
    f = path / "frames.csv"
    set_cell(f, 3, "image", "images/frame_000000.png")
    (path / "streams" / "frame_000004.png").write_bytes((path / "images" / "frame_000004.png").read_bytes())
    set_cell(f, 6, "image", "streams/frame_000004.png")
    r = validate_session(path)
    assert where(r, "duplicate_image") == [("frames.csv", 3, "error")]
    assert where(r, "image_outside_images") == [("frames.csv", 6, "error")]


def test_counts_must_match_a_complete_session(make_session):
    path = make_session()
    d = yaml.safe_load((path / "session.yaml").read_text())
    edit_meta(path, counts={**d["counts"], "frames": 7, "streams": {"stage": 1, "mocap": 10}})
    r = validate_session(path)
    found = {(p.file, p.line): p.message for p in r.problems if p.code == "count_mismatch"}
    # fewer frame rows than counted: rows of frames.csv are lost (as labrig process says it)
    assert found.pop(("frames.csv", None)) == ("holds 5 readable frames but the session was "
                                              "closed with 7 (session.yaml: counts.frames): "
                                              "rows are lost")
    [(file, line)] = found
    assert file == "session.yaml" and line and "streams.stage is 1" in found[file, line]
    edit_meta(path, counts={**d["counts"], "frames": 4})  # more rows than counted
    assert [(p.file, p.message) for p in validate_session(path).problems
            if p.code == "count_mismatch"] == [("session.yaml", "counts: frames is 4 but the "
                                                                "session holds 5")]


def test_bad_meta_fields_name_their_line(make_session):
    path = make_session()
    edit_meta(path, kind="party", status="paused", created_utc="yesterday", camera={"fx": 1.0},
              image_format="jpeg", devices=[1, 2], extra_key=1)
    lines = (path / "session.yaml").read_text().splitlines()
    line_of = {ln.split(":")[0]: i + 1 for i, ln in enumerate(lines) if not ln.startswith(" ")}
    r = validate_session(path)
    bad = {p.message.split(":")[0]: p for p in r.problems if p.code == "bad_meta"}
    assert set(bad) >= {"kind", "status", "created_utc", "camera", "image_format", "devices"}
    for key, p in bad.items():
        assert p.line == line_of[key], key
    assert where(r, "unknown_key") == [("session.yaml", line_of["extra_key"], "warning")]


def test_yaml_syntax_error_and_not_a_session(tmp_path, make_session):
    r = validate_session(tmp_path / "nothing")
    assert [p.code for p in r.problems] == ["not_a_session"]
    path = make_session()
    (path / "session.yaml").write_text("schema_version: 1\nkind: [sweep\n")
    r = validate_session(path)
    assert [(p.code, p.line) for p in r.problems] == [("not_a_session", 3)]
    assert not r.ok
    with pytest.raises(SessionError, match="YAML syntax error at line 3"):
        open_session(path)


def test_declared_stream_missing_and_bad_flags_and_sweep_angles(make_session):
    path = make_session()
    (path / "streams" / "stage.csv").unlink()
    f = path / "frames.csv"
    set_cell(f, 2, "flags", "dropped frames")
    set_cell(f, 3, "flags", "a;;b")
    set_cell(f, 4, "nominal_angle_deg", "")
    r = validate_session(path)
    assert where(r, "missing_file") == [("streams/stage.csv", None, "error")]
    assert sorted(where(r, "bad_flag")) == [("frames.csv", 2, "error"), ("frames.csv", 3, "error")]
    assert where(r, "non_finite") == [("frames.csv", 4, "error")]


def test_results_rules(make_session):
    path = make_session()
    with ResultsWriter.create(path, "svd", quality_columns={"n_lines": "int"}) as rw:
        rw.append({"index": 0, "success": True, "T_cam_model": np.eye(4), "n_lines": 12})
        rw.append({"index": 42, "success": False, "reason": "no lines"})
        rw.append({"index": 1, "success": True, "x_m": 0.0, "y_m": 0.0, "z_m": 1.0, "qx": 0.0,
                   "qy": 0.0, "qz": 0.0, "qw": 2.0})
    r = validate_session(path)
    assert where(r, "unknown_frame") == [("results/svd/estimates.csv", 3, "error")]
    assert where(r, "bad_quaternion") == [("results/svd/estimates.csv", 4, "error")]


def test_all_problems_are_reported_at_once(make_session, tmp_path):
    path = make_session()
    (path / "images" / "frame_000000.png").unlink()
    set_cell(path / "frames.csv", 3, "target_qw", "3.0")
    set_cell(path / "streams" / "stage.csv", 4, "host_time_s", "0.0")
    set_line(path / "streams" / "mocap.csv", 5, "bad")
    (path / "images" / "frame_000001.png").write_bytes(b"not a png")
    (path / "notes.txt").write_text("hello")
    r = validate_session(path)
    assert {"missing_image", "bad_quaternion", "time_order", "malformed_row", "bad_image",
            "unexpected_file", "count_mismatch"} <= r.codes()
    text = str(r)
    for loc in ("frames.csv:2", "frames.csv:3", "streams/stage.csv:4", "streams/mocap.csv:5",
                "images/frame_000001.png", "notes.txt"):
        assert loc in text
    assert text.splitlines()[-1].startswith(f"{path}: INVALID")
    with pytest.raises(SessionValidationError) as e:
        open_session(path, strict=True)
    assert len(e.value.problems) == len(r.errors)


def test_problems_of_one_rule_are_capped(make_session):
    path = make_session(n=2)
    f = path / "streams" / "mocap.csv"
    lines = f.read_text().splitlines()
    f.write_text("\n".join(lines + ["x"] * 80) + "\n")
    r = validate_session(path)
    mal = [p for p in r.problems if p.code == "malformed_row"]
    assert len(mal) == 51 and "and 30 more" in mal[-1].message


def test_labrig_calibrates_default_output_is_part_of_the_folder(make_session):
    # `labrig calibrate SESSION` writes SESSION/calibration.yaml and its report folder:
    # check must not call the tool's own output a stray file (a name beside it still is)
    path = make_session()
    (path / "calibration.yaml").write_text("format: labrig-calibration\n")
    (path / "calibration_report").mkdir()
    (path / "calibration_report" / "residuals.png").write_bytes(b"")
    (path / "calibration.yml").write_text("")
    r = validate_session(path)
    assert r.ok
    assert where(r, "unexpected_file") == [("calibration.yml", None, "warning")]


def test_non_session_files_inside_are_warnings(make_session):
    path = make_session()
    (path / "README.txt").write_text("operator notes")
    (path / "images" / "thumbs.db").write_bytes(b"")
    os.symlink(path / "images" / "frame_000000.png", path / "images" / "alias.png")
    r = validate_session(path)
    assert r.ok
    assert ("README.txt", None, "warning") in where(r, "unexpected_file")
    assert ("images/alias.png", None, "warning") in where(r, "symlink")
