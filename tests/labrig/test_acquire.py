"""Acquisition on the simulated rig: real drivers in front of their simulators.

Tolerances come from the set-up: the stage reports its position at 10 Hz, the
mocap noise is 0.1 mm / 0.03 deg, the target turns at 1.5 deg/s (its surface,
0.15 m from the axis, moves at about 4 mm/s), and host timestamps on the
accelerated clock carry the scheduling latency of a loaded 2-core machine times
the time scale.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from labrig.acquire import Acquisition, PreflightError, StopRequest, frame_count
from labrig.cli import main
from rigcore import config as cfgmod
from rigcore import geometry as g
from rigcore.target import load_target
from sessions import open_session, validate_session
from sessions.groundtruth import session_ground_truth
from sessions.truth import read_truth

TIME_SCALE = 3.0


def rig_config(**acq) -> cfgmod.RigConfig:
    cfg = cfgmod.RigConfig()
    sim = dataclasses.replace(cfg.simulation, time_scale=TIME_SCALE, stage_homed=True, seed=3)
    a = dataclasses.replace(cfg.acquisition, **acq)
    # 40 Hz mocap at 3x is 120 packets per real second: light enough for a loaded CI machine
    m = dataclasses.replace(cfg.mocap, rate_hz=40.0)
    return dataclasses.replace(cfg, simulation=sim, acquisition=a, mocap=m)


def run(cfg, out, **kw):
    acq = Acquisition(cfg, out, **kw)
    return acq, acq.run()


def _wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def test_short_sweep_matches_truth(tmp_path: Path) -> None:
    cfg = rig_config(start_deg=10.0)
    n = 8
    acq, summary = run(cfg, tmp_path / "s", max_frames=n)
    assert summary.status == "complete", summary.reason
    assert summary.frames == n
    rep = validate_session(tmp_path / "s")
    assert rep.ok, str(rep)
    s = open_session(tmp_path / "s")
    f = s.frames
    assert list(f["index"]) == list(range(n))
    np.testing.assert_allclose(np.diff(f["nominal_angle_deg"]), 0.84, atol=1e-9)
    assert f["nominal_angle_deg"].iloc[0] == pytest.approx(10.0)
    # each frame is exposed after its crossing and within one frame period + exposure
    lag = (f["exposure_host_time_s"] - f["trigger_host_time_s"]).to_numpy()
    assert (lag >= 0).all() and (lag < 1.0 / 30 + 0.02).all(), lag
    truth = read_truth(tmp_path / "s")
    tf = truth.frames.set_index("index").loc[f["index"]]
    # stage angle at exposure from the least-delayed of ~20 status samples around it:
    # its error is that sample's delay (a few ms real on a quiet machine; 20 ms allowed for
    # a loaded one, whose threads can all wait that long for the GIL) times the time
    # scale, at 1.5 deg/s
    err_deg = _wrap_deg(f["angle_deg"].to_numpy() - tf["angle_deg"].to_numpy())
    assert np.abs(err_deg).max() < 1.5 * 0.020 * TIME_SCALE + 0.005
    # recorded poses give the true T_cam_model with the hidden T_support_cam
    T_support_cam = truth.transform("T_support_cam")
    T_target_model = load_target(cfg.target).T_target_model
    T_gt, valid = session_ground_truth(s, T_support_cam, T_target_model)
    assert valid.all(), f["flags"].tolist()
    _, T_true = truth.T_cam_model()
    # the support's 0.03 deg rotation noise moves a point 1.64 m away by ~0.86 mm per axis;
    # 4 sigma of its two perpendicular axes, plus 0.1 mm position noise of each body
    sigma_perp_m = 1.64 * math.radians(cfg.simulation.mocap_rotation_noise_deg)
    pos_tol_m = 4 * math.sqrt(2) * sigma_perp_m + 4 * math.sqrt(2) * 1e-4
    # rotation: both bodies' 0.03 deg noise per axis, 4 sigma of the 3-axis norm
    rot_tol_deg = 4 * math.sqrt(2 * 3) * cfg.simulation.mocap_rotation_noise_deg
    for T_a, T_b in zip(T_gt, T_true, strict=True):
        assert np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) < pos_tol_m
        assert math.degrees(g.rotation_error_rad(T_a, T_b)) < rot_tol_deg
    # raw streams recorded
    assert len(s.stream("stage")) > n
    assert set(s.stream("mocap")["body"]) == {cfg.mocap.target_body, cfg.mocap.support_body}
    assert s.meta.devices["stage"]["serial_number"]


def test_homing_when_not_homed(tmp_path: Path) -> None:
    cfg = rig_config()
    # homing may take a whole turn (36 s at 10 deg/s): a faster clock, and a 15 fps camera
    # whose simulated grabber then reads 90 (not 180) frame slots per real second
    cfg = dataclasses.replace(
        cfg, simulation=dataclasses.replace(cfg.simulation, stage_homed=False, time_scale=6.0),
        camera=dataclasses.replace(cfg.camera, fps=15, frame_timeout_s=10.0))
    acq, summary = run(cfg, tmp_path / "s", max_frames=2)
    assert summary.status == "complete", summary.reason
    assert open_session(tmp_path / "s").stream("stage")["homed"].iloc[-1]


def test_homing_refused_when_not_allowed(tmp_path: Path) -> None:
    cfg = rig_config()
    cfg = dataclasses.replace(
        cfg, stage=dataclasses.replace(cfg.stage, allow_homing=False),
        simulation=dataclasses.replace(cfg.simulation, stage_homed=False))
    # a pre-flight failure: nothing is written
    with pytest.raises(PreflightError, match="not homed") as e:
        run(cfg, tmp_path / "s", max_frames=2)
    assert e.value.check == "stage" and "labrig doctor" in str(e.value)
    assert not (tmp_path / "s").exists()


def _while_stage_between(acq: Acquisition, frame_a: float, frame_b: float):
    """A condition on world time: the stage is between the trigger angles of (fractional)
    frames ``frame_a`` and ``frame_b``. A fault placed with it sits on the world's timeline,
    not on the host's progress, which lags the stage by seconds (up to 12 s of world time)
    on a loaded machine: a fault injected when frame 1 or 2 was written then fell after
    the last trigger."""
    a = acq.cfg.acquisition
    lo_deg, hi_deg = (a.start_deg + x * a.step_deg for x in (frame_a, frame_b))

    def between(t: float) -> bool:
        return lo_deg <= math.degrees(acq.rig.world.stage.state(t)[0]) <= hi_deg

    return between


def test_faults_are_recorded_per_frame(tmp_path: Path) -> None:
    cfg = rig_config()
    built: list[tuple[float, bool]] = []  # (mocap frame's mid-exposure, target lost)
    placed: list[bool] = []

    def on_progress(p) -> None:
        if acq.rig is not None and not placed:  # "moving to the start angle", before the sweep
            between = _while_stage_between(acq, 3.5, 6.5)

            def lost(t: float) -> bool:
                built.append((t, between(t)))
                return built[-1][1]

            acq.rig.simulators["mocap"].lose_tracking_when(cfg.mocap.target_body, lost)
            placed.append(True)

    # the target is lost while the stage turns from the trigger angle of frame 3.5 to that of
    # frame 6.5 (1.7 s): the exposures of frames 4, 5 and 6 lie inside, those of 3 and 7 are
    # 0.28 s (0.42 deg) outside, far more than max_gap_s and a frame period (1/30 s)
    acq = Acquisition(cfg, tmp_path / "s", max_frames=10, on_progress=on_progress)
    summary = acq.run()
    assert summary.status == "complete", summary.reason
    f = open_session(tmp_path / "s").frames
    flags = [set(x.split(";")) if isinstance(x, str) and x else set() for x in f["flags"]]
    untracked = [int(i) for i, fl in zip(f["index"], flags, strict=True) if "target_untracked" in fl]
    assert untracked == [4, 5, 6], f[["index", "exposure_host_time_s", "flags"]]
    # the outage as the mocap frames had it: from the first lost frame to the next tracked one
    t_lost = [t for t, is_lost in built if is_lost]
    t0 = min(t_lost)
    t1 = min(t for t, is_lost in built if not is_lost and t > max(t_lost))
    lost = f.loc[~f["target_valid"]]
    # frames whose exposure lies inside the outage are invalid (bounded by max_gap_s)
    inside = (f["exposure_host_time_s"] > t0 + cfg.mocap.max_gap_s) & \
        (f["exposure_host_time_s"] < t1 - cfg.mocap.max_gap_s)
    assert list(f.loc[inside, "index"]) == [4, 5, 6]
    assert (~f.loc[inside, "target_valid"]).all()
    assert lost["target_x_m"].isna().all()
    assert f["support_valid"].all()
    assert (f.loc[~inside & ~f["target_valid"], "exposure_host_time_s"]
            .between(t0 - cfg.mocap.max_gap_s, t1 + cfg.mocap.max_gap_s)).all()


def test_camera_drops_flagged(tmp_path: Path) -> None:
    cfg = rig_config()
    a = cfg.acquisition

    def on_progress(p) -> None:
        if acq.rig is not None:  # from "moving to the start angle" on, before the sweep
            acq.rig.camera.source.drop_when = _while_stage_between(acq, 3.5, 6.5)

    # the camera drops every frame exposed while the stage turns from the trigger angle of
    # frame 3.5 to that of frame 6.5 (2.5 deg, 1.7 s, 50 frames at 30 fps): triggers 4, 5 and
    # 6 fall inside the gap and get its first frame; triggers 3 and 7 are 0.42 deg (0.28 s)
    # from its ends, far more than a frame period (0.05 deg)
    acq = Acquisition(cfg, tmp_path / "s", max_frames=10, on_progress=on_progress)
    summary = acq.run()
    s = open_session(tmp_path / "s")
    f = s.frames
    assert summary.status == "complete", summary.reason
    flagged = [int(i) for i, x in zip(f["index"], f["flags"], strict=True)
               if "dropped_frames" in str(x)]
    assert flagged == [4, 5, 6], f[["index", "camera_frame_counter", "flags"]]
    assert f["camera_frame_counter"].nunique() == 8  # 4, 5 and 6 share the gap's first frame
    # the gap's frames, counted once (not once per trigger that fell in it)
    gap_frames = 3 * a.step_deg / a.speed_deg_s * cfg.camera.fps
    assert summary.dropped_frames == s.meta.metadata["camera_dropped_frames"]
    assert summary.dropped_frames in (math.floor(gap_frames), math.ceil(gap_frames))


def test_the_pose_at_an_exposure_waits_for_late_samples_and_not_for_a_real_outage(
        monkeypatch) -> None:
    """The mocap's samples reach the host late when its receiving thread is held back: the
    clock being past the exposure does not mean the samples are (the demo's calibration
    session lost 4 of 6 support poses under load that way). The wait runs on a fake
    monotonic clock, 2 ms a question, so the bounds are checked without real time."""
    import types

    import labrig.acquire as acq_mod

    fake = types.SimpleNamespace(t=0.0)

    def monotonic() -> float:
        fake.t += 0.002
        return fake.t

    monkeypatch.setattr(acq_mod.time, "monotonic", monotonic)
    monkeypatch.setattr(acq_mod.time, "sleep", lambda s: None)

    from drivers.mocap.history import BodyPose

    class LateMocap:
        """The samples after the exposure arrive at the ``arrive``-th question."""

        def __init__(self, arrive: int, lost: bool = False, trickle: bool = False) -> None:
            self.asked, self.arrive, self.lost, self.trickle = 0, arrive, lost, trickle

        def pose_at(self, body, t):
            self.asked += 1
            if self.asked < self.arrive:
                # trickle: a newer sample each time, always short of the exposure (a late but
                # live stream); else the same last sample (a stream that stopped)
                ext = 0.05 * (1 + 1 / self.asked) if self.trickle else 0.05
                return BodyPose(False, np.eye(4), f"{ext:.3f} s after the last tracked sample",
                                t, ext)
            if self.lost:
                return BodyPose(False, np.eye(4), "tracking lost", t, 0.0)
            return BodyPose(True, np.eye(4), "ok", t)

    acq = Acquisition(rig_config(), Path("unused"))
    clock = types.SimpleNamespace(now=lambda: 100.0)  # long past the exposure at 10 s
    late = LateMocap(arrive=20)
    assert acq._pose_at_exposure(types.SimpleNamespace(mocap=late, clock=clock), "b", 10.0).valid
    assert late.asked == 20
    # a real outage (samples after the exposure say tracking was lost) is said at once
    lost = LateMocap(arrive=1, lost=True)
    p = acq._pose_at_exposure(types.SimpleNamespace(mocap=lost, clock=clock), "b", 10.0)
    assert not p.valid and p.reason == "tracking lost" and lost.asked == 1
    # samples that keep coming but never reach the exposure: invalid after the bounded wait
    # (1 s at most)
    bound = min(1.0, acq.cfg.mocap.timeout_s)
    t0 = fake.t
    never = LateMocap(arrive=10**9, trickle=True)
    assert not acq._pose_at_exposure(types.SimpleNamespace(mocap=never, clock=clock), "b", 10.0).valid
    assert bound <= fake.t - t0 <= bound + 0.01
    # a stream that stopped (no newer sample at all): said well before the bound, so a frame
    # whose two bodies are both silent does not hold the next trigger's frame past the
    # camera's ring buffer
    stalled = max(0.1, 10.0 / acq.cfg.mocap.rate_hz)
    t0 = fake.t
    dead = LateMocap(arrive=10**9)
    assert not acq._pose_at_exposure(types.SimpleNamespace(mocap=dead, clock=clock), "b", 10.0).valid
    assert stalled <= fake.t - t0 <= stalled + 0.01 < bound


def test_stage_stops_answering_ends_cleanly(tmp_path: Path) -> None:
    cfg = rig_config()
    cfg = dataclasses.replace(cfg, stage=dataclasses.replace(cfg.stage, timeout_s=0.5))
    fault_deg: list[float] = []

    def on_progress(p) -> None:
        if p.done == 3:
            acq.rig.simulators["stage"].inject("no_reply")
            fault_deg.append(math.degrees(acq.rig.world.stage.state()[0]))

    # Status samples queue up while the host writes frames; on a loaded machine the queue held
    # 13 frames' worth at the moment of the fault, so a short sweep could finish from the queue
    # alone. 200 frames (112 s of simulated sweep) is far more than any queue holds. The run
    # writes the frames of the samples sent before the fault, then stops: how long that takes
    # depends on the host (30 s, 2 minutes under load), which frames it writes does not; a
    # run that does not end is the suite's timeout (300 s)
    acq = Acquisition(cfg, tmp_path / "s", max_frames=200, on_progress=on_progress)
    summary = acq.run()
    assert summary.status == "interrupted", summary.reason
    assert "stage" in summary.reason.lower()
    s = open_session(tmp_path / "s")
    assert s.status == "interrupted" and s.meta.reason
    assert 3 <= len(s.frames) < 200
    # no frame after the fault: every one was triggered by a sample the stage sent before it
    assert s.frames["nominal_angle_deg"].max() <= fault_deg[0]
    assert validate_session(tmp_path / "s").ok


def test_interrupt_then_resume_gives_complete_session(tmp_path: Path) -> None:
    cfg = rig_config(sweep_deg=6 * 0.84)
    total = frame_count(cfg.acquisition.sweep_deg, cfg.acquisition.step_deg)
    assert total == 6
    stop = StopRequest()

    def on_progress(p) -> None:
        if p.done == 3:
            stop.set("stopped by SIGINT")

    acq = Acquisition(cfg, tmp_path / "s", stop=stop, on_progress=on_progress)
    first = acq.run()
    assert first.status == "interrupted" and "SIGINT" in first.reason
    s = open_session(tmp_path / "s")
    assert s.interrupted and len(s.frames) == 3
    # resume from the recorded configuration
    cfg2 = cfgmod.from_dict(cfgmod.RigConfig, s.meta.rig)
    second = Acquisition(cfg2, tmp_path / "s", resume=True).run()
    assert second.status == "complete", second.reason
    s = open_session(tmp_path / "s")
    assert list(s.frames["index"]) == list(range(total))
    np.testing.assert_allclose(s.frames["nominal_angle_deg"], np.arange(total) * 0.84, atol=1e-9)
    assert validate_session(tmp_path / "s").ok


def test_calibration_plan(tmp_path: Path) -> None:
    cfg = rig_config()
    seen: list[tuple[str, int]] = []
    acq, summary = run(cfg, tmp_path / "c", plan="calibration", images=4,
                       on_progress=lambda p: seen.append((p.message, p.done)))
    assert summary.status == "complete", summary.reason
    # the progress names the view being recorded (not the pre-flight's last words)
    assert ("calibration view 4 of 4", 4) in seen
    s = open_session(tmp_path / "c")
    assert s.meta.kind == "calibration"
    assert len(s.frames) == 4
    markers = np.array(s.meta.metadata["markers_world_m"])
    assert markers.shape[1] == 3 and len(markers) >= 6
    # the support moved between images
    xyz = s.frames[["support_x_m", "support_y_m", "support_z_m"]].to_numpy()
    assert np.min(np.linalg.norm(np.diff(xyz, axis=0), axis=1)) > 0.01


def test_calibration_views_take_the_mean_of_their_dwell(tmp_path: Path) -> None:
    """Each view's support pose is the robust mean of the mocap samples over its dwell.

    The simulated mocap's jitter (0.03 deg and 0.1 mm per sample) averages down over the
    dwell's samples; the placement's systematic error (0.01 deg, 0.1 mm) does not: the
    mean is that far from the truth, and the spread recorded is the jitter's.
    """
    from drivers.world import SimWorld

    cfg = rig_config()
    acq, summary = run(cfg, tmp_path / "c", plan="calibration", images=3)
    assert summary.status == "complete", summary.reason
    s = open_session(tmp_path / "c")
    d = s.stream("support_dwell")
    assert list(d["index"]) == [0, 1, 2]
    rate, dwell = acq.cfg.mocap.rate_hz, cfg.acquisition.calibration_dwell_s
    # every sample of the dwell (one period either end, and a loaded machine's slack)
    n = d["used"].to_numpy()
    assert np.all(n >= 0.8 * rate * dwell) and np.all(d["samples"] <= rate * dwell + 2), d
    sim = cfg.simulation
    jit_r, jit_t = math.radians(sim.mocap_rotation_noise_deg), sim.mocap_position_noise_mm * 1e-3
    # n samples tell the per-axis spread to ~1/sqrt(2 * 3 n) (RMS over 3 axes); 4 of those
    tol = 4 / np.sqrt(6 * n)
    assert np.all(np.abs(d["rotation_std_rad"] / jit_r - 1) < tol), d["rotation_std_rad"]
    assert np.all(np.abs(d["position_std_m"] / jit_t - 1) < tol), d["position_std_m"]
    # white jitter: no serial correlation to speak of; the standard error is spread / sqrt(n)
    assert np.all(d["n_effective"] >= 0.7 * n)
    np.testing.assert_allclose(d["rotation_sem_rad"], d["rotation_std_rad"] / np.sqrt(d["n_effective"]),
                               rtol=1e-9)
    # the frames' support poses are those means: off the truth by the systematic part (and
    # the mean's error), 4.5 sigma of a 3-axis norm
    truth = SimWorld.from_config(acq.cfg).calibration_support_poses(3)
    sys_r, sys_t = math.radians(sim.mocap_rotation_systematic_deg), sim.mocap_position_systematic_mm * 1e-3
    cols = ["support_x_m", "support_y_m", "support_z_m", "support_qx", "support_qy", "support_qz",
            "support_qw"]
    for row, T_true, sem_r, sem_t in zip(s.frames[cols].to_numpy(), truth, d["rotation_sem_rad"],
                                         d["position_sem_m"], strict=True):
        T = g.from_quat_xyzw(row[3:], row[:3])
        assert g.rotation_error_rad(T, T_true) < 4.5 * math.hypot(sys_r, sem_r)
        assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 4.5 * math.hypot(sys_t, sem_t)


def test_print_config_round_trip(tmp_path: Path, capsys) -> None:
    assert main(["acquire", "--print-config"]) == 0
    text = capsys.readouterr().out
    (tmp_path / "rig.yaml").write_text(text)
    assert cfgmod.load_rig(tmp_path / "rig.yaml") == cfgmod.RigConfig()
    assert main(["acquire", "--config", str(tmp_path / "rig.yaml"), "--print-config",
                 "--time-scale", "4"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["simulation"]["time_scale"] == 4.0


def test_cli_refuses_non_empty_out_and_bad_config(tmp_path: Path, capsys) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    assert main(["acquire", "--out", str(out), "--quiet"]) != 0
    assert "not empty" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "precious"
    bad = tmp_path / "bad.yaml"
    bad.write_text("acquisition:\n  speed_deg_s: -2\n")
    assert main(["acquire", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "acquisition.speed_deg_s" in err and "> 0" in err
    assert not (tmp_path / "x").exists()


def _spawn(out: Path, frames: int) -> subprocess.Popen:
    cfg = tmp_cfg = out.parent / "rig.yaml"
    rc = rig_config()
    tmp_cfg.write_text(cfgmod.dump_yaml(rc))
    return subprocess.Popen(
        [sys.executable, "-m", "labrig", "acquire", "--config", str(cfg), "--out", str(out),
         "--quiet", "--frames", str(frames)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def _wait_frames(out: Path, n: int, proc: subprocess.Popen, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        f = out / "frames.csv"
        if f.exists() and f.read_bytes().count(b"\n") > n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"acquire ended early: {proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.1)
    proc.kill()
    raise AssertionError("no frames recorded in time")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_signal_or_kill_leaves_readable_session(tmp_path: Path, sig: int) -> None:
    out = tmp_path / "s"
    proc = _spawn(out, 200)
    try:
        _wait_frames(out, 3, proc)
        proc.send_signal(sig)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    s = open_session(out)
    assert s.interrupted
    assert len(s.frames) >= 3
    rep = validate_session(out)
    assert not rep.errors, str(rep)
    if sig == signal.SIGTERM:
        assert rc == 130  # interrupted by the operator, not a device error
        assert "SIGTERM" in s.meta.reason


@pytest.mark.parametrize("value", ["inf", "nan", "1e9", "1e-9", "0", "-1"])
def test_time_scale_is_held_to_the_configurations_limits(value, capsys):
    """--time-scale sets simulation.time_scale: the same limits as in rig.yaml, exit 2."""
    from rigcore.config import SimulationConfig, _range_text

    rc = main(["acquire", "--frames", "1", "--time-scale", value, "--print-config"])
    err = capsys.readouterr().err
    assert rc == 2 and "--time-scale" in err and "simulation.time_scale" in err, err
    md = next(f.metadata for f in dataclasses.fields(SimulationConfig) if f.name == "time_scale")
    assert value in ("inf", "nan") or _range_text(md) in err
    assert main(["acquire", "--frames", "1", "--time-scale", "20", "--print-config"]) == 0
    assert "time_scale: 20.0" in capsys.readouterr().out


def test_out_with_print_config_or_resume_is_a_usage_error(tmp_path, capsys):
    """--out was silently ignored beside --print-config and --resume: refused (exit 2)."""
    rc = main(["acquire", "--print-config", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "--print-config" in err and "--out" in err and not (tmp_path / "x").exists()
    old = tmp_path / "old"
    old.mkdir()
    rc = main(["acquire", "--resume", str(old), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "--resume" in err and "--out" in err and not (tmp_path / "x").exists()
