"""Pre-flight of ``labrig acquire``: a device that fails its check leaves nothing on disk.

Each fault comes from the simulators' own fault injection or from a real
driver meeting a broken counterpart: a stage controller whose every reply is
corrupted, a NatNet server that does not answer, a damaged factory calibration
file ``SN<serial>.conf``. The command exits 3 (device error) and points to
``labrig doctor``; ``--resume`` is suggested only for a session with frames.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from test_acquire import rig_config

from drivers.stage import sim as stage_sim
from labrig.acquire import Acquisition, PreflightError, StopRequest
from labrig.cli import main
from rigcore import config as cfgmod
from rigcore.errors import SessionError
from sessions import SessionWriter, open_session, validate_session


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _corrupt_every_stage(monkeypatch) -> None:
    """Every simulated stage controller corrupts every reply (the simulator's CORRUPT fault)."""
    real = stage_sim.start_simulator

    def corrupted(*a, **kw):
        sim = real(*a, **kw)
        sim.inject(stage_sim.Fault.CORRUPT)
        return sim

    monkeypatch.setattr(stage_sim, "start_simulator", corrupted)


@pytest.fixture
def garbage_stage(monkeypatch):
    _corrupt_every_stage(monkeypatch)


def _with(cfg: cfgmod.RigConfig, **sections) -> cfgmod.RigConfig:
    return dataclasses.replace(cfg, **{k: dataclasses.replace(getattr(cfg, k), **v)
                                       for k, v in sections.items()})


def _silent_mocap(cfg):
    return _with(cfg, mocap={"driver": "natnet", "server_address": "127.0.0.1",
                             "command_port": _free_udp_port(), "timeout_s": 0.5})


def _damaged_conf(cfg, tmp_path: Path):
    conf = tmp_path / "SN12345.conf"
    conf.write_text("[LEFT_CAM_FHD]\nfx=1400.2\nfy=not-a-number\n", encoding="utf-8")
    return _with(cfg, camera={"calibration_file": str(conf)})


CASES = {
    "stage answers garbage": ("stage", lambda cfg, tmp: cfg),
    "mocap server silent": ("mocap", lambda cfg, tmp: _silent_mocap(cfg)),
    "damaged SN.conf": ("camera", _damaged_conf),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_command_exits_3_and_points_to_the_doctor(case, tmp_path, request, capsys):
    device, make = CASES[case]
    if device == "stage":
        request.getfixturevalue("garbage_stage")
    cfg = make(rig_config(), tmp_path)
    (tmp_path / "rig.yaml").write_text(cfgmod.dump_yaml(cfg))
    out = tmp_path / "s"
    rc = main(["acquire", "--config", str(tmp_path / "rig.yaml"), "--out", str(out), "--quiet",
               "--frames", "2"])
    err = capsys.readouterr()
    assert rc == 3, err
    assert f"pre-flight check failed ({device})" in err.err, err.err
    assert "no session folder was created" in err.err
    assert "labrig doctor" in err.err and "--resume" not in err.out + err.err
    assert "Traceback" not in err.out + err.err
    assert not out.exists()


def test_a_resume_that_fails_its_pre_flight_leaves_the_session_as_it_was(tmp_path, monkeypatch):
    cfg = rig_config(sweep_deg=4 * 0.84)
    stop = StopRequest()

    def on_progress(p) -> None:
        if p.done == 2:
            stop.set("stopped by SIGINT")

    out = tmp_path / "s"
    Acquisition(cfg, out, stop=stop, on_progress=on_progress).run()
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    _corrupt_every_stage(monkeypatch)
    with pytest.raises(PreflightError):
        Acquisition(cfg, out, resume=True).run()
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert len(open_session(out).frames) == 2


def test_a_run_that_ends_without_frames_suggests_no_resume(tmp_path, capsys):
    # the pre-flight passes, then the stage stops answering while it moves to the start
    cfg = rig_config()
    cfg = _with(cfg, stage={"timeout_s": 0.5})
    (tmp_path / "rig.yaml").write_text(cfgmod.dump_yaml(cfg))
    import labrig.acquire as acq_mod

    real = acq_mod.Acquisition._sweep

    def broken_sweep(self, rig, rec, first, total):
        rig.simulators["stage"].inject("no_reply")
        return real(self, rig, rec, first, total)

    mp = pytest.MonkeyPatch()
    mp.setattr(acq_mod.Acquisition, "_sweep", broken_sweep)
    try:
        rc = main(["acquire", "--config", str(tmp_path / "rig.yaml"), "--out",
                   str(tmp_path / "s"), "--quiet", "--frames", "3"])
    finally:
        mp.undo()
    out = capsys.readouterr().out
    assert rc == 3
    assert "--resume" not in out and "no frame was recorded" in out and "labrig doctor" in out
    # the folder holds the run's log, which says why it ended
    logs = list((tmp_path / "s" / "logs").glob("acquire-*.log"))
    assert len(logs) == 1
    text = logs[0].read_text()
    assert "pre-flight passed" in text and "closed interrupted" in text
    assert "DeviceTimeout" in text
    assert validate_session(tmp_path / "s").ok


def test_a_resume_of_a_session_being_recorded_is_refused_before_the_pre_flight(tmp_path,
                                                                                monkeypatch):
    """``labrig acquire --resume S`` from a second terminal while S is still recording (a run
    that looks hung): refused, naming the recorder's PID, before any device is opened."""
    cfg = rig_config(sweep_deg=4 * 0.84)
    out = tmp_path / "s"
    w = SessionWriter.create(out, {"kind": "sweep", "rig": cfgmod.to_dict(cfg),
                                   "metadata": {"plan": "sweep", "simulated": True}})
    try:
        w.append_frame({"index": 0, "nominal_angle_deg": 0.0, "trigger_host_time_s": 1.0})
        before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

        def no_preflight(self, rec=None):
            raise AssertionError("the pre-flight ran")

        monkeypatch.setattr(Acquisition, "preflight", no_preflight)
        with pytest.raises(SessionError, match="only one writer"):
            Acquisition(cfg, out, resume=True).run()
        # the command, from another process: exit 1 and what to do
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
        r = subprocess.run([sys.executable, "-m", "labrig", "acquire", "--resume", str(out),
                            "--quiet"], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 1, r.stdout + r.stderr
        assert f"being recorded by another process (PID {os.getpid()}" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr
        after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
        assert after == before  # no log, no repair, no resumed_utc
    finally:
        w.close("interrupted", "test")
