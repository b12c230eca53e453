"""The acquisition when the stage misbehaves in ways its status bits do not say, when the
operator stops a homing, and when ``--frames`` cuts a resumed run short.

Real drivers in front of their simulators, as in ``test_acquire.py``. Each test checks what
the session and the summary say and where the simulated stage is, never how long anything
took: a run that does not end is the suite's timeout.
"""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

from labrig.acquire import Acquisition, StopRequest
from rigcore import config as cfgmod
from sessions import open_session, validate_session

TIME_SCALE = 3.0


def rig_config(**sim) -> cfgmod.RigConfig:
    cfg = cfgmod.RigConfig()
    s = dataclasses.replace(cfg.simulation, time_scale=TIME_SCALE, stage_homed=True, seed=3)
    s = dataclasses.replace(s, **sim)
    m = dataclasses.replace(cfg.mocap, rate_hz=40.0)  # light for a loaded CI machine
    return dataclasses.replace(cfg, simulation=s, mocap=m)


def test_a_stage_that_stops_turning_without_a_fault_ends_the_sweep(tmp_path: Path) -> None:
    # the motion stopped from outside (the controller's front panel, another program):
    # the controller goes on reporting its status, at rest, with no fault bit
    def on_progress(p) -> None:
        if p.done == 2 and not stopped:
            stopped.append(True)
            acq.rig.simulators["stage"].axis.stop(immediate=True)

    stopped: list[bool] = []
    acq = Acquisition(rig_config(), tmp_path / "s", max_frames=200, on_progress=on_progress)
    summary = acq.run()
    assert stopped
    assert summary.status == "interrupted"
    assert "stopped turning" in summary.reason and "--resume" in summary.reason
    s = open_session(tmp_path / "s")
    assert s.interrupted and 2 <= len(s.frames) < 200
    assert validate_session(tmp_path / "s").ok


def test_a_lost_connection_is_reported_in_the_drivers_words_with_the_failed_stop(
        tmp_path: Path) -> None:
    # the driver sees the port go at once (its receive thread); the sweep must say so,
    # not "no status for 2 s", and must say that the stage could not be stopped
    def on_progress(p) -> None:
        if p.done == 2 and not cut:
            cut.append(True)
            acq.rig.simulators["stage"].inject("disconnect")

    cut: list[bool] = []
    acq = Acquisition(rig_config(), tmp_path / "s", max_frames=200, on_progress=on_progress)
    summary = acq.run()
    assert cut and summary.status == "interrupted"
    assert "connection" in summary.reason.lower(), summary.reason
    assert "could not be stopped" in summary.reason and "by hand" in summary.reason
    s = open_session(tmp_path / "s")
    assert s.meta.reason == summary.reason
    assert validate_session(tmp_path / "s").ok


def test_a_silence_shorter_than_the_status_request_is_asked_through(tmp_path: Path) -> None:
    # the stream falls silent for 1.5 stage timeouts (a host that held the process back, a
    # controller busy for a moment): the sweep asks for a status before calling it a
    # silence, the request's retry is answered, and the sweep goes on to its end
    cfg = rig_config()
    timeout_s = cfg.stage.timeout_s

    def on_progress(p) -> None:
        if p.done == 3 and not hung:
            hung.append(True)
            sim = acq.rig.simulators["stage"]
            sim.inject("no_reply")
            threading.Timer(1.5 * timeout_s, sim.clear_faults).start()

    hung: list[bool] = []
    acq = Acquisition(cfg, tmp_path / "s", max_frames=12, on_progress=on_progress)
    summary = acq.run()
    assert hung
    assert summary.status == "complete", summary.reason
    assert validate_session(tmp_path / "s").ok


def test_ctrl_c_during_homing_stops_the_stage_before_it_is_homed(tmp_path: Path) -> None:
    # at the real speed a homing may take a whole turn at the homing speed: Ctrl-C must
    # not wait for it (the stage is stopped where it is, never homed, and nothing recorded)
    stop = StopRequest()
    asked: list[bool] = []

    def on_progress(p) -> None:
        if p.message == "homing the stage" and not asked:
            asked.append(True)
            threading.Timer(0.5, stop.set, args=("stopped by SIGINT",)).start()

    cfg = rig_config(stage_homed=False, time_scale=1.0)
    acq = Acquisition(cfg, tmp_path / "s", stop=stop, max_frames=2, on_progress=on_progress)
    summary = acq.run()
    assert asked and summary.status == "interrupted" and "SIGINT" in summary.reason
    stage = acq.rig.world.stage
    assert not stage.homed and not stage.is_moving()
    s = open_session(tmp_path / "s")
    assert s.interrupted and len(s.frames) == 0
    assert validate_session(tmp_path / "s").ok


def test_frames_bounds_the_run_not_the_session_it_resumes(tmp_path: Path) -> None:
    out = tmp_path / "s"
    stop = StopRequest()

    def stop_at_1(p) -> None:
        if p.done == 1:
            stop.set("stopped by SIGINT")

    cfg = rig_config()
    first = Acquisition(cfg, out, stop=stop, max_frames=4, on_progress=stop_at_1).run()
    assert first.status == "interrupted" and first.recorded_frames == 1
    assert open_session(out).meta.metadata["planned_frames"] == 4
    rec = cfgmod.from_dict(cfgmod.RigConfig, open_session(out).meta.rig)
    # one more frame: the session's plan of 4 is not recorded, so it is not complete
    second = Acquisition(rec, out, resume=True, max_frames=1).run()
    assert second.status == "interrupted", second.reason
    assert second.recorded_frames == 2 and "--frames" in second.reason and "--resume" in second.reason
    assert second.stopped_as_asked and not second.stopped_by_user
    # and it can be resumed: the rest of the plan, no more
    third = Acquisition(rec, out, resume=True).run()
    assert third.status == "complete", third.reason
    s = open_session(out)
    assert list(s.frames["index"]) == [0, 1, 2, 3]
    assert validate_session(out).ok


def test_the_cli_exits_0_when_frames_stopped_a_resumed_run_as_asked(tmp_path: Path, capsys) -> None:
    # a planned stop is neither a device fault (3) nor an operator's interruption (130)
    from labrig.cli import main

    out = tmp_path / "s"
    stop = StopRequest()

    def stop_at_1(p) -> None:
        if p.done == 1:
            stop.set("stopped by SIGINT")

    Acquisition(rig_config(), out, stop=stop, max_frames=3, on_progress=stop_at_1).run()
    capsys.readouterr()
    assert main(["acquire", "--resume", str(out), "--frames", "1", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "status: interrupted" in text and f"continue with: labrig acquire --resume {out}" in text
    assert len(open_session(out).frames) == 2
