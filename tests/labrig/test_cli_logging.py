"""``labrig -v/-vv --log-file``: what the operator sees, and the run log in the session."""

from __future__ import annotations

import logging

import pytest
from test_acquire import rig_config

from labrig.cli import main
from labrig.cli._logging import configure, reset, verbosity_level
from rigcore import config as cfgmod
from sessions import validate_session


def test_verbosity_levels_and_reset():
    assert [verbosity_level(v) for v in (0, 1, 2, 5)] == [logging.WARNING, logging.INFO,
                                                          logging.DEBUG, logging.DEBUG]
    root = logging.getLogger()
    before = (root.level, list(root.handlers))
    configure(2)
    assert root.level == logging.DEBUG and len(root.handlers) == len(before[1]) + 1
    configure(0)  # replaces, does not add
    assert root.level == logging.INFO and len(root.handlers) == len(before[1]) + 1
    reset()
    assert (root.level, list(root.handlers)) == before


def test_vv_and_log_file_show_the_run_and_the_session_keeps_its_log(tmp_path, capsys):
    (tmp_path / "rig.yaml").write_text(cfgmod.dump_yaml(rig_config()))
    log_file = tmp_path / "run.log"
    out = tmp_path / "s"
    rc = main(["-vv", "--log-file", str(log_file), "acquire", "--config", str(tmp_path / "rig.yaml"),
               "--out", str(out), "--quiet", "--frames", "2"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "INFO labrig.acquire: pre-flight: stage K10CR1" in err
    assert "DEBUG sessions.logs: logging run acquire" in err
    text = log_file.read_text()
    assert "pre-flight passed" in text and "closed complete" in text
    (session_log,) = (out / "logs").glob("acquire-*.log")
    st = session_log.read_text()
    assert "pre-flight passed" in st and "closed complete: 2 frames of 2" in st
    assert validate_session(out).ok
    # without -v the console shows no INFO, but the session still gets its log
    out2 = tmp_path / "s2"
    assert main(["acquire", "--config", str(tmp_path / "rig.yaml"), "--out", str(out2), "--quiet",
                 "--frames", "1"]) == 0
    assert "INFO" not in capsys.readouterr().err
    (log2,) = (out2 / "logs").glob("acquire-*.log")
    assert "INFO labrig.acquire: pre-flight passed" in log2.read_text()


def test_a_library_warning_is_one_log_line_once(tmp_path, capsys):
    """A stage step that is not a whole number of encoder counts warns (TriggerStepWarning)
    from the driver and again from the pre-flight: the command shows one WARNING line."""
    import warnings

    from drivers.stage.base import TriggerStepWarning

    (tmp_path / "rig.yaml").write_text(cfgmod.dump_yaml(rig_config(step_deg=10.0)))
    shown, filters = warnings.showwarning, list(warnings.filters)
    rc = main(["acquire", "--config", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "s"),
               "--quiet", "--frames", "1"])
    # main gave Python's warning machinery back as it found it
    assert warnings.showwarning is shown and warnings.filters == filters
    err = capsys.readouterr().err
    assert rc == 0, err
    lines = [ln for ln in err.splitlines() if "TriggerStepWarning" in ln]
    assert len(lines) == 1, err
    assert lines[0].startswith("WARNING drivers.stage.base: TriggerStepWarning: trigger step 10.0 deg")
    assert ".py:" not in err  # no source location, no source line
    # library users still get the warning class; main restored Python's warning machinery
    with pytest.warns(TriggerStepWarning):
        warnings.warn("x", TriggerStepWarning, stacklevel=1)
