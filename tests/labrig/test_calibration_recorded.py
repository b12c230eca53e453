"""Sessions that remember their calibration: process --calibration records it, check verifies it,
report and report --train take it as it is."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from processkit import extra_methods, make_sweep_session

from labrig.cli import main
from sessions.calibration_file import SESSION_CALIBRATION, load_calibration, write_calibration

OPTS = "markers: {min_markers: 3}\n"


@pytest.fixture(scope="module")
def two_sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("cal")
    a = make_sweep_session(root / "a", n=16, step_deg=22.5, seed=0)
    b = make_sweep_session(root / "b", n=16, step_deg=22.5, seed=0, untracked=(2,))
    cal = write_calibration(root / "calibration.yaml", {
        "T_support_cam": {"matrix": a.T_support_cam.tolist()},
        "covariance": {"matrix": (np.eye(6) * 1e-8).tolist()}})
    (root / "opts.yaml").write_text(OPTS)
    return root, a, b, cal


def _process(path, root, *extra) -> int:
    with extra_methods():
        return main(["process", str(path), "--method", "markers", "--executor", "serial",
                     "--quiet", "--options", str(root / "opts.yaml"), *extra])


def test_process_records_the_calibration_and_check_verifies_it(two_sessions, capsys):
    root, a, _, cal = two_sessions
    assert _process(a.path, root, "--calibration", str(cal)) == 0
    out = capsys.readouterr().out
    assert f"recorded in {a.path / SESSION_CALIBRATION}" in out
    rec = load_calibration(a.path / SESSION_CALIBRATION)
    assert np.array_equal(rec.T_support_cam, a.T_support_cam)
    assert rec.data["recorded_from"]["path"] == str(cal.resolve())
    # the run's log is in the session
    (log,) = (a.path / "logs").glob("process-*.log")
    assert "processing" in log.read_text() and "markers: 16 frames processed" in log.read_text()
    assert main(["check", str(a.path), "--no-decode"]) == 0
    assert "calibration" not in capsys.readouterr().out
    # a report needs no --calibration now
    assert main(["report", str(a.path), "--out", str(root / "rep-a")]) == 0
    assert "recorded in the session by processing" in (root / "rep-a" / "report.html").read_text()


def test_report_trains_on_a_session_as_it_is(two_sessions, capsys):
    root, a, b, cal = two_sessions
    if not (a.path / SESSION_CALIBRATION).exists():
        assert _process(a.path, root, "--calibration", str(cal)) == 0
    assert _process(b.path, root) == 0
    capsys.readouterr()
    assert main(["report", str(b.path), "--calibration", str(cal), "--train", str(a.path),
                 "--out", str(root / "rep-b")]) == 0
    out = capsys.readouterr().out
    assert "fitted on 1 other session(s)" in out


def test_check_says_when_the_calibration_changed_or_is_damaged(two_sessions, tmp_path, capsys):
    root, a, _, _ = two_sessions
    d = make_sweep_session(tmp_path / "c", n=2, step_deg=90.0)
    mine = write_calibration(tmp_path / "mine.yaml", {
        "T_support_cam": {"matrix": d.T_support_cam.tolist()},
        "covariance": {"matrix": np.eye(6).tolist()}})
    assert _process(d.path, root, "--calibration", str(mine)) == 0
    # the source file is recalibrated afterwards: the recorded copy stays, check warns
    data = yaml.safe_load(mine.read_text())
    data["T_support_cam"]["matrix"][0][3] += 0.001
    write_calibration(mine, data)
    capsys.readouterr()
    assert main(["check", str(d.path), "--no-decode"]) == 0
    out = capsys.readouterr().out
    assert "calibration_changed" in out and "has changed since it was recorded" in out
    # a damaged copy is an error
    (d.path / SESSION_CALIBRATION).write_text("format: labrig-calibration\nversion: 1\n")
    assert main(["check", str(d.path), "--no-decode"]) == 1
    assert "bad_calibration" in capsys.readouterr().out
