"""open_mocap on a simulated world and on a "real" server; the standalone simulator and its CLI."""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from drivers.mocap import open_mocap
from drivers.mocap.base import Mocap
from drivers.mocap.client import NatNetClient, NatNetOptions
from drivers.mocap.sim import NatNetSimulator, SimBody, make_world, run_standalone
from rigcore import geometry as g
from rigcore.clock import MONOTONIC
from rigcore.config import MocapConfig, SimulationConfig


def _check_poses(client, sim, body, pose_fn, speed_m_s, rate_rad_s, n=10):
    """Poses within the noise of two samples, plus what the clock error costs at speed."""
    est = client.clock_estimate
    clock_tol = (est.uncertainty_s + abs(sim.clock_drift_ppm) * 1e-6 * (est.span_s + 1.0)
                 + 2.0 / sim.tick_hz)
    pos_tol = 6 * sim.position_noise_m * math.sqrt(3) + speed_m_s * clock_tol
    rot_tol = 6 * sim.rotation_noise_rad * math.sqrt(3) + rate_rad_s * clock_tol
    newest = client.samples(body)["host_time_s"].max()  # not "now": the host may be loaded
    ts = newest - np.linspace(0.01, 0.25, n)
    T, valid = client.poses_at(body, ts)
    assert valid.all()
    for Tk, tk in zip(T, ts, strict=True):
        Tt = pose_fn(tk)
        assert g.position_error(Tk[:3, 3], Tt[:3, 3]) < pos_tol
        assert g.rotation_error_rad(Tk[:3, :3], Tt[:3, :3]) < rot_tol


@pytest.mark.parametrize("time_scale", [1.0, 4.0])
def test_open_mocap_simulated_world(time_scale):
    world = make_world(seed=3, time_scale=time_scale)
    world.stage.move_velocity(math.radians(10.0))
    cfg = MocapConfig(driver="simulated", rate_hz=120.0)
    rows = []
    opened = open_mocap(cfg, world=world, on_sample=rows.append, simulation=SimulationConfig())
    client, sim = opened.device, opened.simulator
    try:
        assert isinstance(client, Mocap) and client.clock is world.clock
        assert client.bodies == {"cubesat": 1, "camera_support": 2}
        assert sim.command_port != 1510  # ephemeral, parallel runs do not clash
        assert sim.position_noise_m == pytest.approx(1e-4)
        assert sim.rotation_noise_rad == pytest.approx(math.radians(0.03))
        world.clock.sleep(0.4)
        # the target's origin is within 0.3 m of the stage axis turning at 10 deg/s
        omega = math.radians(10.0)
        _check_poses(client, sim, "cubesat", world.T_world_target, 0.3 * omega, omega)
        _check_poses(client, sim, "camera_support", world.T_world_support, 0.0, 0.0)
        assert client.flush()
        assert {r["body"] for r in rows} == {"cubesat", "camera_support"}
        est = client.clock_estimate
        now = world.clock.now()
        assert abs(est.offset_at(now) - sim.true_offset_at(now)) < est.uncertainty_s + 1e-3
        field = client.labeled_markers()
        assert field.shape == world.geometry.marker_field_world.shape
        assert np.max(np.abs(field - world.geometry.marker_field_world)) < 1e-3
    finally:
        opened.close()
    assert not any(t.name.startswith("natnet-sim") for t in threading.enumerate())


def test_open_mocap_real_driver_against_a_server():
    with NatNetSimulator([SimBody(5, "cubesat", lambda t: g.translation([0, 0, t])),
                          SimBody(6, "camera_support", lambda t: np.eye(4))],
                         rate_hz=100, version="4.0", rng=1) as sim:
        cfg = MocapConfig(driver="natnet", command_port=sim.command_port, version="4.0")
        opened = open_mocap(cfg)
        client = opened.device
        try:
            assert opened.simulator is None
            assert client.bodies == {"cubesat": 5, "camera_support": 6}
            assert client.version == (4, 0) and client.clock is MONOTONIC
            assert client.wait_for_frames(10, 2.0)
        finally:
            opened.close()


def test_make_world_without_a_target_model(monkeypatch):
    from drivers import world as w

    def no_target(*a, **k):
        raise ImportError("rigcore.target is not there yet")

    monkeypatch.setattr(w.SimWorld, "create", classmethod(lambda cls, **k: no_target()))
    world = make_world(seed=1)
    assert world.target_nominal is None
    sim = NatNetSimulator.from_world(world, rate_hz=50)
    assert [b.name for b in sim.bodies] == ["cubesat", "camera_support"]
    assert sim.bodies[0].markers_body.shape == (0, 3)
    f = sim.build_frame(0, world.clock.now(), world.clock.now())
    assert len(f.rigid_bodies) == 2 and len(f.labeled_markers) == len(world.geometry.marker_field_world)


def test_run_standalone_serves_until_stopped():
    stop = threading.Event()
    ready = []
    out = {}
    th = threading.Thread(target=lambda: out.update(stats=run_standalone(
        command_port=0, data_port=0, rate_hz=100, stop=stop, on_ready=ready.append)))
    th.start()
    try:
        deadline = time.monotonic() + 10
        while not ready and time.monotonic() < deadline:
            time.sleep(0.01)
        sim = ready[0]
        with NatNetClient(NatNetOptions(command_port=sim.command_port, bodies=("cubesat",))) as c:
            assert c.wait_for_frames(10, 2.0)
            # at a received sample's time (50 ms before "now" may be after the newest sample
            # when the host held the receiving thread back)
            t_newest = float(c.samples("cubesat")["host_time_s"].max())
            T0 = c.pose_at("cubesat", t_newest - 0.015)
            assert T0.valid
    finally:
        stop.set()
        th.join(5)
    assert not th.is_alive() and out["stats"].datagrams_sent >= 10


def test_cli_serves_until_interrupted():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "labrig", "sim", "mocap", "--port", "0",
                          "--data-port", "0", "--rate", "100", "--natnet-version", "3.1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = p.stdout.readline()
        m = re.search(r"NatNet 3\.1 simulator serving on 127\.0\.0\.1:(\d+)", line)
        assert m, line + p.stderr.read()
        with NatNetClient(NatNetOptions(command_port=int(m.group(1)), version=None,
                                        bodies=("cubesat", "camera_support"))) as c:
            assert c.version == (3, 1)
            assert c.wait_for_frames(5, 3.0)
        p.send_signal(signal.SIGINT)
        # bounded: three service threads joined (2 s each) on a possibly loaded machine
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        assert "stopped:" in out
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
