"""Exit statuses: the same scheme in every command, as the README and ``labrig --help`` say.

0 success, 1 invalid data or frames that failed, 2 usage or configuration error,
3 device error, 130 interrupted. Each command is run here on the cases that are
cheap to make; the longer ones (a failed pre-flight: 3, SIGTERM: 130, frames
that failed: 1) are in the commands' own tests (test_preflight, test_acquire,
test_process).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from labrig.cli import COMMANDS, EXIT_TEXT, exit_status, main
from rigcore.errors import (
    CalibrationError,
    ConfigError,
    DeviceTimeout,
    LabrigError,
    ProtocolError,
    SessionError,
)

REPO = Path(__file__).resolve().parents[2]


def _bad_config(tmp: Path) -> str:
    p = tmp / "bad.yaml"
    p.write_text("mocap:\n  rate_hz: 0\n")
    return str(p)


def _busy(tmp: Path) -> str:
    d = tmp / "busy"
    d.mkdir(exist_ok=True)
    (d / "keep.txt").write_text("precious")
    return str(d)


def _dataset(tmp: Path) -> str:
    d = tmp / "dataset"
    d.mkdir(exist_ok=True)
    (d / "camera.yaml").write_text("fx: 1\n")  # no poses.csv: not a data set
    return str(d)


# command -> [(arguments, expected status)], each argument list built in tmp_path
CASES = {
    "acquire": [(lambda t: ["acquire", "--frames", "0"], 2),
                (lambda t: ["acquire", "--config", _bad_config(t), "--out", str(t / "s")], 2)],
    "calibrate": [(lambda t: ["calibrate"], 2),
                  (lambda t: ["calibrate", str(t / "absent")], 1)],
    "check": [(lambda t: ["check", str(t)], 1), (lambda t: ["check", "--bogus", str(t)], 2)],
    "config": [(lambda t: ["config", "--schema"], 0), (lambda t: ["config", "--bogus"], 2)],
    "demo": [(lambda t: ["demo", "--out", _busy(t), "--quiet"], 2)],
    "devices": [(lambda t: ["devices", "--bogus"], 2)],
    "doctor": [(lambda t: ["doctor", "--config", _bad_config(t)], 2)],
    "import": [(lambda t: ["import", _dataset(t), "--out", _busy(t)], 2),
               (lambda t: ["import", _dataset(t), "--out", str(t / "s")], 1)],
    "process": [(lambda t: ["process", str(t), "--quiet"], 1),
                (lambda t: ["process", str(t), "--executor", "dask"], 2)],
    "report": [(lambda t: ["report", str(t)], 1),
               (lambda t: ["report", str(t), "--target-precision", "2"], 2)],
    "sim": [(lambda t: ["sim", "mocap", "--natnet-version", "9.9"], 2),
            (lambda t: ["sim", "stage"], 2)],
}


def test_every_command_has_exit_status_cases():
    assert set(CASES) == set(COMMANDS)


@pytest.mark.parametrize("command,k", [(c, k) for c, cases in CASES.items()
                                       for k in range(len(cases))])
def test_exit_status(command, k, tmp_path, capsys):
    args, expected = CASES[command][k]
    rc = main(args(tmp_path))
    captured = capsys.readouterr()
    assert rc == expected, captured
    assert "Traceback" not in captured.out + captured.err
    if rc:
        assert (captured.out + captured.err).strip(), "a failure says why"


def test_error_types_map_to_their_status():
    assert exit_status(ConfigError("x", "a.b")) == 2
    assert exit_status(DeviceTimeout("x")) == 3 and exit_status(ProtocolError("x")) == 3
    assert exit_status(SessionError("x")) == 1 and exit_status(CalibrationError("x")) == 1
    assert exit_status(LabrigError("x")) == 1


def _codes(text: str) -> dict[int, str]:
    return {int(m.group(1)): m.group(2).strip()
            for m in re.finditer(r"^\s*\|?\s*`?(\d+)`?\s*\|?\s+(\S.*?)\s*\|?\s*$", text, re.M)}


def test_readme_and_help_document_the_same_statuses(capsys):
    assert main(["--help"]) == 0
    help_text = capsys.readouterr().out
    for code in (0, 1, 2, 3, 130):
        assert re.search(rf"^\s+{code}\s+\S", help_text, re.M), (code, help_text)
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("## Exit status"):]
    section = section[:section.index("\n## ", 3)]
    documented = {int(m.group(1)) for m in re.finditer(r"^\| `(\d+)` \|", section, re.M)}
    assert documented == {0, 1, 2, 3, 130}
    assert {int(m.group(1)) for m in re.finditer(r"^\s+(\d+)\s+\S", EXIT_TEXT, re.M)} == documented


def test_root_command_summaries_fit(capsys):
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    listing = text[text.index("Commands:"):text.index("Exit status")]
    lines = [ln for ln in listing.splitlines()[1:] if ln.strip()]
    assert {ln.split()[0] for ln in lines} == set(COMMANDS)
    assert not any("..." in ln for ln in lines), listing


def test_an_unexpected_error_is_one_line_and_status_1(tmp_path, capsys, monkeypatch):
    """The last resort of ``main``: a bug in a command prints no traceback; the traceback
    is at DEBUG (``-vv``, ``--log-file``) and the line says how to see it."""
    import labrig.report

    def boom(*_args, **_kwargs):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(labrig.report, "build_report", boom)
    assert main(["report", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip() == ("labrig: error: RuntimeError: kaboom (details in the log: rerun with "
                           "'labrig -vv ...' or 'labrig --log-file PATH ...')")
    log_file = tmp_path / "debug.log"
    assert main(["--log-file", str(log_file), "report", str(tmp_path)]) == 1
    assert "Traceback" not in capsys.readouterr().err
    text = log_file.read_text()
    assert "Traceback" in text and "RuntimeError: kaboom" in text


def test_an_unexpected_error_in_a_run_points_to_the_run_log(tmp_path, capsys):
    """Inside a run's session log (labrig.runlog.run_log) the traceback goes to that file."""
    from labrig.cli import _unexpected
    from labrig.runlog import failed_run_log, run_log

    session = tmp_path / "s"
    session.mkdir()
    with pytest.raises(ZeroDivisionError) as info, run_log(session, "calibrate") as path:
        1 / 0  # noqa: B018
    assert failed_run_log(info.value) == path
    assert "Traceback" in path.read_text() and "ZeroDivisionError" in path.read_text()
    assert _unexpected(info.value) == 1
    err = capsys.readouterr().err
    assert err.startswith("labrig: error: ZeroDivisionError: division by zero (details in the log ")
    assert str(path) in err and "Traceback" not in err
    # a LabrigError is the command's own message: not marked, no traceback in the run log
    with pytest.raises(LabrigError) as info, run_log(session, "calibrate") as path:
        raise LabrigError("expected")
    assert failed_run_log(info.value) is None and "Traceback" not in path.read_text()
