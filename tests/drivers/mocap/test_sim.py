"""The NatNet simulator on its own: measurement model, command channel, faults bookkeeping."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.mocap import natnet as nn
from drivers.mocap import sim as S
from drivers.mocap.sim import CALIBRATION_MODEL_ID, NatNetSimulator, SimBody
from rigcore import geometry as g

T_BODY = g.make_transform(Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix(), [0.1, 0.2, 1.3])
MARKERS = np.array([[0.05, 0.0, 0.1], [-0.05, 0.02, 0.1]])


def _sim(**kw) -> NatNetSimulator:
    kw.setdefault("rng", 5)
    return NatNetSimulator([SimBody(3, "cubesat", lambda t: T_BODY, MARKERS)],
                           fixed_markers=np.array([[0.0, 0.0, 1.0]]), **kw)


def test_quaternion_helpers_match_scipy():
    rng = np.random.default_rng(0)
    for R in Rotation.random(200, random_state=1):
        q = np.array(S._quat_from_matrix(R.as_matrix().tolist()))
        assert min(np.abs(q - R.as_quat()).max(), np.abs(q + R.as_quat()).max()) < 1e-12
        v = rng.normal(0, 1, 3)
        p = np.array(S._quat_mul(tuple(R.as_quat()), S._quat_from_rotvec(*v)))
        ref = (R * Rotation.from_rotvec(v)).as_quat()
        assert min(np.abs(p - ref).max(), np.abs(p + ref).max()) < 1e-12


def test_measurement_noise_has_the_stated_spread():
    sp, sr = 1e-4, math.radians(0.03)
    sim = _sim(position_noise_m=sp, rotation_noise_rad=sr)
    frames = [sim.build_frame(i, 0.01 * i, 0.01 * i) for i in range(3000)]
    rb = np.array([f.rigid_bodies[0][1:8] for f in frames])
    dp = rb[:, :3] - T_BODY[:3, 3]
    # per-axis std within 10 % (3000 samples: the std's own spread is ~1.3 %)
    assert np.allclose(dp.std(axis=0), sp, rtol=0.1) and np.all(np.abs(dp.mean(axis=0)) < sp / 10)
    ang = np.array([g.rotation_error_rad(Rotation.from_quat(q).as_matrix(), T_BODY[:3, :3])
                    for q in rb[:, 3:]])
    assert np.sqrt(np.mean(ang**2)) == pytest.approx(sr * math.sqrt(3), rel=0.1)
    assert np.all(rb[:, 6] >= 0)  # w >= 0
    lm = frames[0].labeled_markers
    assert [(m.model_id, m.member_id) for m in lm] == [(3, 1), (3, 2), (CALIBRATION_MODEL_ID, 1)]
    mk = np.array([[m.x, m.y, m.z] for f in frames for m in f.labeled_markers[:2]]).reshape(-1, 2, 3)
    assert np.allclose(mk.mean(axis=0), g.transform_points(T_BODY, MARKERS), atol=2e-5)


def test_systematic_error_stays_with_a_placement_and_changes_with_another():
    """A static body's frames share one systematic error (the mean of 2000 frames keeps it);
    over many placements further apart than the correlation lengths it has the stated spread."""
    sp, sr = 1e-4, math.radians(0.01)
    sim = _sim(position_noise_m=1e-4, rotation_noise_rad=math.radians(0.03),
               systematic_position_m=sp, systematic_rotation_rad=sr)
    frames = [sim.build_frame(i, 0.01 * i, 0.01 * i) for i in range(2000)]
    rb = np.array([f.rigid_bodies[0][1:8] for f in frames])
    field = sim._systematic[3]
    dp, dw = field.error(T_BODY)
    # the mean keeps the systematic error: the jitter's mean is 0.1 mm / sqrt(2000) = 2.2 um
    assert np.allclose(rb[:, :3].mean(axis=0) - T_BODY[:3, 3], dp, atol=4 * 1e-4 / math.sqrt(2000))
    R_mean = g.mean_rotation(Rotation.from_quat(rb[:, 3:]).as_matrix())
    w = g.so3_log(T_BODY[:3, :3].T @ R_mean)  # body frame, as applied
    assert np.allclose(w, dw, atol=4 * math.radians(0.03) / math.sqrt(2000))
    # the field over 3000 random placements: its spread is the stated one (a field of 256
    # random features has its own spread off by ~1 / sqrt(2 * 256) = 4.4 %; 4 of those)
    rng = np.random.default_rng(2)
    E = np.array([np.r_[field.error(g.make_transform(Rotation.random(random_state=k).as_matrix(),
                                                     rng.uniform(-2, 2, 3)))]
                  for k in range(3000)])
    assert np.allclose(E[:, :3].std(axis=0), sp, rtol=0.18)
    assert np.allclose(E[:, 3:].std(axis=0), sr, rtol=0.18)
    # smooth: 1 mm and 0.05 deg away, almost the same error (lengths 0.2 m, 10 deg)
    T2 = g.compose(g.translation([1e-3, 0, 0]), T_BODY, g.from_rotvec([0, 0, math.radians(0.05)]))
    dp2, dw2 = field.error(T2)
    assert np.linalg.norm(dp2 - dp) < 0.05 * sp * math.sqrt(3)
    assert np.linalg.norm(dw2 - dw) < 0.05 * sr * math.sqrt(3)
    # none by default
    assert not _sim()._systematic


def test_stamps_follow_the_server_clock():
    sim = _sim(clock_offset_s=100.0, clock_drift_ppm=50.0, tick_hz=1_000_000, latency_s=0.004)
    f = sim.build_frame(7, 10.0, 10.005)
    assert f.stamp_camera_mid_exposure == round((100.0 + 10.0 * (1 + 50e-6)) * 1e6)
    assert f.stamp_transmit - f.stamp_camera_mid_exposure == pytest.approx(5000, abs=1)
    assert f.stamp_data_received - f.stamp_camera_mid_exposure == pytest.approx(2000, abs=1)
    assert sim.true_offset_at(10.0) == pytest.approx(100.0 + 10.0 * 50e-6)


def test_tracking_loss_interval():
    sim = _sim()
    sim.lose_tracking("cubesat", 1.0, start_s=5.0)
    assert sim.build_frame(0, 4.99, 4.99).rigid_bodies[0].tracking_valid
    f = sim.build_frame(1, 5.5, 5.5)
    assert not f.rigid_bodies[0].tracking_valid and all(m.occluded for m in f.labeled_markers[:2])
    assert not f.labeled_markers[2].occluded
    assert sim.build_frame(2, 6.0, 6.0).rigid_bodies[0].tracking_valid
    with pytest.raises(KeyError, match="cubesat"):
        sim.lose_tracking("nobody", 1.0)


def test_tracking_loss_by_a_condition_on_world_time():
    sim = _sim()
    asked = []
    sim.lose_tracking_when("cubesat", lambda t: asked.append(t) or 5.0 <= t < 6.0)
    assert [sim.build_frame(i, t, t).rigid_bodies[0].tracking_valid
            for i, t in enumerate((4.99, 5.0, 5.99, 6.0))] == [True, False, False, True]
    assert asked == [4.99, 5.0, 5.99, 6.0]  # each frame's mid-exposure, once
    with pytest.raises(KeyError, match="cubesat"):
        sim.lose_tracking_when("nobody", lambda t: True)


def _ask(sock, addr, msg, version=(4, 1)):
    """Send a command, return the reply (frames streamed to us meanwhile are skipped)."""
    sock.sendto(msg if isinstance(msg, bytes) else nn.encode(msg, version), addr)
    while True:
        d, _ = sock.recvfrom(65536)
        if d[:2] != b"\x07\x00" or isinstance(msg, nn.RequestFrameOfData):
            return nn.decode(d, version)


def _socket():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def test_command_channel_answers_like_a_server():
    with _sim(version="4.1", rate_hz=50) as sim, _socket() as s:
        addr = sim.address
        info = _ask(s, addr, nn.Connect())
        assert isinstance(info, nn.ServerInfo) and info.version == (4, 1)
        assert info.clock_frequency_hz == sim.tick_hz and not info.multicast
        assert sim.clients == [s.getsockname()]
        assert _ask(s, addr, nn.Request("Bitstream")) == nn.Response("Bitstream,4.1")
        assert _ask(s, addr, nn.Request("FrameRate")) == nn.Response("50")
        assert _ask(s, addr, nn.Request("TimelinePlay")) == nn.Response(0)
        assert _ask(s, addr, nn.Request("Bitstream,5.0")) == nn.Response(-1)
        assert _ask(s, addr, nn.Request("Rewind the tape")) == nn.UnrecognizedRequest()
        assert _ask(s, addr, b"\x00\x01garbage") == nn.UnrecognizedRequest()
        echo = _ask(s, addr, nn.EchoRequest(42))
        assert echo.token == 42 and abs(echo.server_ticks - sim.ticks(time.monotonic())) < sim.tick_hz
        defs = _ask(s, addr, nn.RequestModelDef())
        assert defs.rigid_body_ids() == {"cubesat": 3}
        assert _ask(s, addr, nn.Request("Bitstream,3.1")) == nn.Response(0)
        assert sim.stream_version == (3, 1)
        defs31 = _ask(s, addr, nn.RequestModelDef(), (3, 1))
        assert defs31.datasets[-1].marker_names == ()  # 3.x carries no marker names
        # frames flow to the subscribed client; a frame request returns the newest
        deadline = time.monotonic() + 2.0
        while sim.stats().frames_built < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        got = _ask(s, addr, nn.RequestFrameOfData(), (3, 1))
        assert isinstance(got, nn.FrameOfData)
        s.sendto(nn.encode(nn.Disconnect()), addr)
        deadline = time.monotonic() + 2.0
        while sim.clients and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sim.clients == []
        assert sim.stats().bad_commands == 1


def test_a_3x_server_refuses_to_switch():
    with _sim(version="3.0") as sim, _socket() as s:
        assert _ask(s, sim.address, nn.Request("Bitstream,4.1"), (3, 0)) == nn.UnrecognizedRequest()


def test_settings_are_checked():
    with pytest.raises(ValueError):
        _sim(rate_hz=0)
    with pytest.raises(ValueError, match="distinct"):
        NatNetSimulator([SimBody(1, "a", lambda t: np.eye(4)), SimBody(1, "b", lambda t: np.eye(4))])
    with pytest.raises(ValueError, match="loss"):
        _sim().set_faults(loss=1.5)
