"""``labrig process`` / ``report`` on damaged sessions and results: one clear line, the
documented exit status, no traceback, and nothing changed in a file they refuse."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from processkit import extra_methods, make_sweep_session

from labrig.cli import main
from sessions.results import read_results

N = 4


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
