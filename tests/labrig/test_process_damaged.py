"""``labrig process`` / ``report`` on damaged sessions and results: one clear line, the
documented exit status, no traceback, and nothing changed in a file they refuse."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from processkit import extra_methods, make_sweep_session

from labrig.cli import main
from sessions.calibration_file import write_calibration
from sessions.results import read_results

N = 6


@pytest.fixture(autouse=True)
def methods():
    with extra_methods():
        yield


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A small sweep (N frames), and a copy of it processed with the marker method."""
    root = tmp_path_factory.mktemp("d")
    sweep = make_sweep_session(root / "sweep", n=N, step_deg=360 / N)
    done = root / "done"
    shutil.copytree(sweep.path, done)
    with extra_methods():
        assert _process(done) == 0
    write_calibration(root / "cal.yaml", {"T_support_cam": {"matrix": sweep.T_support_cam.tolist()},
                                          "covariance": {"matrix": np.eye(6).tolist()}})
    return sweep, done


def _process(path: Path, *args: str) -> int:
    return main(["process", str(path), "--method", "markers", "--executor", "serial", "--quiet",
                 "--options", str(_opts(path.parent)), *args])


def _opts(folder: Path) -> Path:
    p = folder / "opts.yaml"
    if not p.exists():
        p.write_text("markers: {min_markers: 3}\n")
    return p


def _copy(src: Path, tmp_path: Path, name: str = "s") -> Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def test_a_bad_method_option_is_one_line_without_a_traceback(base, tmp_path, capsys):
    path = _copy(base[0].path, tmp_path)
    opts = tmp_path / "bad.yaml"
    opts.write_text("svd: {bogus_opt: 1}\n")
    rc = main(["process", str(path), "--method", "svd", "--executor", "serial", "--quiet",
               "--options", str(opts)])
    err = capsys.readouterr().err
    assert rc == 2  # a configuration error (README "Exit status")
    assert "Traceback" not in err
    assert err.strip().splitlines() == [err.strip().splitlines()[-1]]
    assert err.startswith("labrig: error: svd.bogus_opt: unknown option 'bogus_opt'")


def test_results_without_run_yaml_are_refused_with_the_cli_remedy(base, tmp_path, capsys):
    path = _copy(base[1], tmp_path)
    (path / "results/markers/run.yaml").unlink()
    before = (path / "results/markers/estimates.csv").read_bytes()
    assert _process(path) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "overwrite=True" not in err
    assert "ResultsWriter" not in err
    assert f"labrig process {path} --force --method markers" in err
    assert (path / "results/markers/estimates.csv").read_bytes() == before
    assert _process(path, "--force") == 0  # the remedy works
    assert len(read_results(path, "markers").estimates) == N


def test_binary_garbage_results_are_refused_and_left_as_they_are(base, tmp_path, capsys):
    path = _copy(base[1], tmp_path)
    est = path / "results/markers/estimates.csv"
    garbage = bytes(range(128, 256)) * 15 + b"\x00\xff\n\x01\x02"  # no final newline
    est.write_bytes(garbage)
    assert _process(path) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "damaged" in err and f"labrig process {path} --force --method markers" in err
    assert est.read_bytes() == garbage  # not repaired, not truncated


@pytest.mark.parametrize("where", ["results/markers", "results"])
def test_a_results_path_that_is_a_file_is_a_clear_error_and_check_reports_it(
        base, tmp_path, capsys, where):
    path = _copy(base[0].path, tmp_path)
    if where != "results":
        (path / "results").mkdir(exist_ok=True)
    (path / where).write_bytes(b"someone's notes\n")
    for args in ((), ("--force",)):
        assert _process(path, *args) == 1
        err = capsys.readouterr().err
        assert "Traceback" not in err
        assert f"labrig: error: {path}/{where} is a file, not a folder" in err and "move it away" in err
        assert (path / where).read_bytes() == b"someone's notes\n"
    assert main(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert f"{where}: error: is a file, not a folder" in out and "[bad_results]" in out


def _edit_rows(path: Path, edit) -> None:
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(edit(lines)))


def _report(path: Path, cal: Path, tmp_path: Path, *args: str) -> int:
    return main(["report", str(path), "--calibration", str(cal),
                 "--out", str(tmp_path / "rep"), *args])


@pytest.mark.parametrize("damage, shown", [
    (lambda ls: [*ls[:2], "garbage,row\n", *ls[2:]], "frames.csv:3: error: 2 field(s)"),
    (lambda ls: [ls[0], ls[1], ls[1], *ls[2:]], "frames.csv:3: error: index 0 repeats line 2"),
    (lambda ls: [*ls[:-1], ls[-1][:25]], "frames.csv:7: error: last line is incomplete"),
    (lambda ls: ls[:1], "frames.csv: error: holds 0 readable frames"),
])
def test_process_refuses_frames_that_are_lost_or_repeated_unless_accepted(
        base, tmp_path, capsys, damage, shown):
    path = _copy(base[0].path, tmp_path)
    _edit_rows(path / "frames.csv", damage)
    assert _process(path) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and shown in err
    assert f"run 'labrig check {path}'" in err and "--accept-problems" in err
    assert not (path / "results").exists()
    assert _process(path, "--accept-problems") == 0
    assert shown in capsys.readouterr().err
    if "holds 0 readable frames" in shown:
        assert not (path / "results/markers").exists()  # nothing to process
    else:
        idx = read_results(path, "markers").estimates["index"].tolist()
        assert len(idx) == len(set(idx))  # a repeated index is processed once


def test_an_interrupted_sessions_half_written_last_row_is_a_warning_only(base, tmp_path, capsys):
    path = make_sweep_session(tmp_path / "killed", n=3, step_deg=120.0, close=None).path
    _edit_rows(path / "frames.csv", lambda ls: [*ls[:-1], ls[-1][:25]])
    assert _process(path) == 0
    err = capsys.readouterr().err
    assert "frames.csv:4: warning: last line is incomplete" in err
    assert len(read_results(path, "markers").estimates) == 2


def test_many_problems_are_counted_after_ten(base, tmp_path, capsys):
    path = _copy(base[0].path, tmp_path)
    _edit_rows(path / "frames.csv", lambda ls: [ls[0], *["x,y\n"] * 14, *ls[1:]])
    assert _process(path) == 1
    err = capsys.readouterr().err
    assert err.count("[malformed_row]") == 10
    assert f"and 4 more: run 'labrig check {path}'" in err


@pytest.mark.parametrize("damage, shown", [
    (lambda b: b[:-30], "estimates.csv:7: error: last line is incomplete"),
    (lambda b: b.replace(b"\n", b"\ngarbage,row\n", 2), "estimates.csv:2: error: 2 field(s)"),
    (lambda b: bytes(range(128, 256)) * 15 + b"\n\x01", "estimates.csv:1: error: header line cannot"),
])
def test_report_refuses_results_that_lost_frames_unless_accepted(
        base, tmp_path, capsys, damage, shown):
    path = _copy(base[1], tmp_path)
    est = path / "results/markers/estimates.csv"
    est.write_bytes(damage(est.read_bytes()))
    assert _report(path, base[1].parent / "cal.yaml", tmp_path) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and shown in err
    assert f"labrig process {path} --force --method markers" in err
    assert not (tmp_path / "rep").exists()
    rc = _report(path, base[1].parent / "cal.yaml", tmp_path, "--accept-problems")
    err = capsys.readouterr().err
    assert shown in err and "Traceback" not in err
    assert rc == (1 if b"index" not in est.read_bytes() else 0)


@pytest.mark.parametrize("content", [b"", None])
def test_report_of_results_without_a_frame_is_a_clear_error(base, tmp_path, capsys, content):
    import warnings

    path = _copy(base[1], tmp_path)
    est = path / "results/markers/estimates.csv"
    est.write_bytes(content if content is not None else est.read_bytes().split(b"\n")[0] + b"\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no matplotlib warning about an empty log axis
        assert _report(path, base[1].parent / "cal.yaml", tmp_path, "--accept-problems") == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "UserWarning" not in err
    assert "hold no frame" in err and f"labrig process {path} --force" in err


@pytest.mark.parametrize("spoil", ["delete", "empty", "garbage", "truncate", "directory"])
def test_an_unreadable_image_fails_the_run_and_is_retried_once_restored(
        base, tmp_path, capsys, spoil):
    path = _copy(base[0].path, tmp_path)
    img = path / "images/frame_000002.png"
    good = img.read_bytes()
    img.unlink()
    if spoil == "empty":
        img.write_bytes(b"")
    elif spoil == "garbage":
        img.write_bytes(b"\x89PNG but not really" * 10)
    elif spoil == "truncate":
        img.write_bytes(good[: len(good) // 2])
    elif spoil == "directory":
        img.mkdir()
    assert _process(path) == 1  # "Exit status 1 when some frames could not be processed"
    out = capsys.readouterr().out
    assert f"{N} frames processed" in out and "1 of them with an image that could not be read" in out
    assert "frame 2: image:" in out
    if img.is_dir():
        img.rmdir()
    img.write_bytes(good)
    assert _process(path) == 0
    out = capsys.readouterr().out
    assert "1 frames processed" in out and f"{N - 1} already done" in out
    est = read_results(path, "markers").estimates
    last = est[est["index"] == 2].iloc[-1]
    assert not str(last["reason"]).startswith("image:")
    assert _process(path) == 0 and f"{N} already done" in capsys.readouterr().out


def test_two_processings_of_one_method_cannot_both_write(base, tmp_path):
    # the results' lock is taken when the processing reads the results on disk, not when it
    # first writes: a second one could otherwise decide from the same state and write the
    # same frames again
    from labrig.process.run import Processing
    from rigcore.errors import SessionError

    sweep, _ = base
    path = tmp_path / "s"
    shutil.copytree(sweep.path, path)
    first = Processing(path, ["markers"])
    with pytest.raises(SessionError, match="already open for writing in this process"):
        Processing(path, ["markers"])
    first.close("interrupted", "test")
    Processing(path, ["markers"]).close("interrupted", "test")  # free again


def test_process_session_itself_refuses_lost_frames_unless_accepted(base, tmp_path):
    """The Python API refuses the damaged session the CLI refuses, before writing anything."""
    from labrig.process import process_session
    from rigcore.errors import SessionError

    path = _copy(base[0].path, tmp_path)
    _edit_rows(path / "frames.csv", lambda ls: [ls[0], ls[1], ls[1], *ls[2:]])
    opts = {"markers": {"min_markers": 3}}
    with pytest.raises(SessionError, match="frames are lost or repeated .*index 0 repeats "
                                           "line 2.*--accept-problems"):
        process_session(path, "markers", executor="serial", options=opts, progress=False)
    assert not (path / "results").exists()
    runs = process_session(path, "markers", executor="serial", options=opts, progress=False,
                           accept_problems=True)
    assert runs["markers"].processed == N
