"""One contract, every mocap implementation: what the acquisition runner relies on.

The NatNet client (:class:`drivers.mocap.client.NatNetClient`) is the one mocap
driver; the contract runs it against the NatNet server simulator on loopback in
each transport and codec generation it supports: unicast NatNet 4.1, multicast
NatNet 4.1, and unicast NatNet 3.1 (the older frame layout). Poses are compared
with the simulator's pose functions; the tolerance is the simulator's noise (6
sigma per axis) plus what the clock model's uncertainty costs at the body's speed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from mocap_scene import TARGET_RATE_RAD_S as RATE_RAD_S
from mocap_scene import TARGET_SPEED_M_S as SPEED_M_S
from mocap_scene import own_group as _group
from mocap_scene import support_pose, target_pose

from drivers.mocap.base import Mocap, MocapIdentity, MocapStats
from drivers.mocap.client import NatNetClient, NatNetOptions
from drivers.mocap.sim import NatNetSimulator, SimBody
from rigcore import geometry as g
from rigcore.clock import MONOTONIC
from rigcore.errors import DeviceError, DeviceStateError
from rigcore.streams import MOCAP_COLUMNS

RATE_HZ = 200.0
POS_NOISE_M = 1e-4
ROT_NOISE_RAD = math.radians(0.03)
FIELD_M = np.array([[0.3, 0.1, 1.0], [-0.2, 0.0, 0.9], [0.1, -0.3, 1.1]])


IMPLEMENTATIONS = [
    pytest.param(("4.1", False), id="natnet-4.1-unicast"),
    pytest.param(("4.1", True), id="natnet-4.1-multicast"),
    pytest.param(("3.1", False), id="natnet-3.1-unicast"),
]


class Rig:
    """A started mocap driver, the simulated server behind it, and the rows it recorded."""

    def __init__(self, version: str, multicast: bool) -> None:
        group = _group()
        self.sim = NatNetSimulator(
            [SimBody(1, "cubesat", target_pose), SimBody(2, "camera_support", support_pose)],
            fixed_markers=FIELD_M, version=version, rate_hz=RATE_HZ, multicast=multicast,
            multicast_group=group, rng=3, position_noise_m=POS_NOISE_M,
            rotation_noise_rad=ROT_NOISE_RAD)
        self.sim.start()
        self.rows: list[dict] = []
        self.mocap: Mocap = NatNetClient(NatNetOptions(
            command_port=self.sim.command_port, data_port=self.sim.data_port,
            multicast=multicast, multicast_group=group, version=version,
            bodies=("cubesat", "camera_support"), timeout_s=2.0), on_sample=self.rows.append)

    def close(self) -> None:
        try:
            self.mocap.close()
        finally:
            self.sim.close()


@pytest.fixture(params=IMPLEMENTATIONS)
def rig(request):
    r = Rig(*request.param)
    yield r
    r.close()


@pytest.fixture
def started(rig):
    rig.mocap.start()
    assert rig.mocap.wait_for_frames(40, 5.0)
    return rig


def _tolerances(rig) -> tuple[float, float]:
    est = rig.mocap.clock_estimate
    clock_s = (est.uncertainty_s + abs(rig.sim.clock_drift_ppm) * 1e-6 * (est.span_s + 1.0)
               + 2.0 / rig.sim.tick_hz)
    return (6 * POS_NOISE_M * math.sqrt(3) + SPEED_M_S * clock_s,
            6 * ROT_NOISE_RAD * math.sqrt(3) + RATE_RAD_S * clock_s)


class TestMocapContract:
    """The behaviour the acquisition relies on, for every transport and codec."""

    def test_is_a_mocap_on_the_given_clock(self, rig):
        assert isinstance(rig.mocap, Mocap)
        assert rig.mocap.clock is MONOTONIC  # none given: the real rig's clock
        assert not rig.mocap.started

    def test_queries_need_a_started_stream(self, rig):
        with pytest.raises(DeviceStateError, match="start"):
            rig.mocap.pose_at("cubesat", 0.0)
        with pytest.raises(DeviceStateError, match="start"):
            rig.mocap.poses_at("cubesat", [0.0])

    def test_identity_names_the_protocol_and_the_bodies(self, started):
        ident = started.mocap.identify()
        assert isinstance(ident, MocapIdentity)
        assert ident.protocol == "natnet" and ident.server == "127.0.0.1"
        assert ident.version == ".".join(str(v) for v in started.sim.stream_version)
        assert dict(ident.bodies) == {"cubesat": 1, "camera_support": 2}
        assert started.mocap.bodies == {"cubesat": 1, "camera_support": 2}

    def test_start_once_close_idempotent(self, started):
        with pytest.raises(DeviceError, match="already started"):
            started.mocap.start()
        started.mocap.close()
        started.mocap.close()
        with pytest.raises(DeviceStateError, match="closed"):
            started.mocap.start()

    def test_poses_at_host_times_are_the_truth(self, started):
        m = started.mocap
        pos_tol, rot_tol = _tolerances(started)
        newest = m.samples("cubesat")["host_time_s"].max()  # not "now": the host may be loaded
        ts = newest - np.linspace(0.01, 0.15, 8)
        T, valid = m.poses_at("cubesat", ts)
        assert T.shape == (8, 4, 4) and valid.all()
        for Tk, tk in zip(T, ts, strict=True):
            assert g.position_error(Tk[:3, 3], target_pose(tk)[:3, 3]) < pos_tol
            assert g.rotation_error_rad(Tk[:3, :3], target_pose(tk)[:3, :3]) < rot_tol
        p = m.pose_at(2, ts[0])  # by id as by name
        assert p.valid and p.reason == "ok" and p.host_time_s == ts[0]
        assert g.position_error(p.T_world_body[:3, 3], support_pose(ts[0])[:3, 3]) < pos_tol

    def test_samples_between_are_the_recorded_samples(self, started):
        """A window of the stream: every tracked sample in it, as recorded, in time order."""
        m = started.mocap
        rec = m.samples("camera_support")
        newest = rec["host_time_s"].max()
        t, T = m.samples_between("camera_support", newest - 0.2, newest)
        inside = (rec["host_time_s"] >= newest - 0.2) & (rec["host_time_s"] <= newest) & rec["tracked"]
        assert len(t) == int(inside.sum()) >= 3 and np.all(np.diff(t) > 0)
        np.testing.assert_allclose(T[:, :3, 3], rec["position_m"][inside])
        pos_tol, rot_tol = _tolerances(started)
        for Tk, tk in zip(T, t, strict=True):
            assert g.position_error(Tk[:3, 3], support_pose(tk)[:3, 3]) < pos_tol
            assert g.rotation_error_rad(Tk[:3, :3], support_pose(tk)[:3, :3]) < rot_tol
        t0, T0 = m.samples_between(2, newest + 10.0, newest + 11.0)  # by id; nothing there
        assert t0.shape == (0,) and T0.shape == (0, 4, 4)
        with pytest.raises(ValueError, match="before"):
            m.samples_between("camera_support", 1.0, 0.0)

    def test_bad_queries_are_clear_errors(self, started):
        m = started.mocap
        with pytest.raises(KeyError, match="recorded bodies"):
            m.pose_at("nosuchbody", 0.0)
        for bad in (math.nan, math.inf, "soon"):
            with pytest.raises(ValueError, match="host_time_s"):
                m.pose_at("cubesat", bad)
        with pytest.raises(ValueError, match="one-dimensional"):
            m.poses_at("cubesat", np.zeros((2, 2)))
        with pytest.raises(ValueError, match="frames"):
            m.labeled_markers(frames=0)

    def test_lost_tracking_is_an_invalid_pose(self, started):
        m = started.mocap
        t0, t1 = started.sim.lose_tracking("cubesat", 0.2)
        assert m.wait_for_frames(m.stats().frames + int(0.3 * RATE_HZ), 5.0)
        p = m.pose_at("cubesat", 0.5 * (t0 + t1))
        assert not p.valid and p.reason != "ok"
        assert m.stats().untracked["cubesat"] > 0

    def test_rows_are_the_declared_stream(self, started):
        m = started.mocap
        assert m.flush()
        n = m.stats().frames
        m.close()  # hands every remaining row to the sink
        rows = started.rows
        assert rows and all(tuple(r) == MOCAP_COLUMNS for r in rows)
        assert {r["body"] for r in rows} == {"cubesat", "camera_support"}
        st = m.stats()
        assert isinstance(st, MocapStats) and st.frames >= n
        assert len(rows) == sum(st.samples.values()) - st.sink_dropped

    def test_labeled_markers_are_the_fixed_field(self, started):
        field = started.mocap.labeled_markers()
        assert field.shape == FIELD_M.shape
        # averaged over 32 frames of per-axis noise: well inside 6 sigma of one sample
        assert np.max(np.abs(field - FIELD_M)) < 6 * POS_NOISE_M
        ids, pos = started.mocap.labeled_markers(with_ids=True)
        assert len(ids) == len(FIELD_M) and np.array_equal(pos, field)
