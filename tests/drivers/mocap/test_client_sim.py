"""The NatNet client against the simulator on loopback: streams, faults, clock, poses."""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import pytest
from mocap_scene import own_group as _group
from mocap_scene import support_pose, target_pose

from drivers.mocap.client import MOCAP_COLUMNS, NatNetClient, NatNetOptions
from drivers.mocap.sim import NatNetSimulator, SimBody
from rigcore import geometry as g
from rigcore.errors import DeviceNotFound, DeviceTimeout

RATE = 360.0
POS_NOISE = 1e-4
ROT_NOISE = math.radians(0.03)
MARKERS = np.array([[0.05, 0.05, 0.11], [-0.05, 0.05, 0.11], [0.05, -0.05, -0.11]])
CAL = np.array([[0.3, 0.1, 1.0], [-0.2, 0.0, 0.9]])




@contextlib.contextmanager
def running(version="4.1", client_version="same", multicast=False, rate=RATE, client_kw=None,
            **sim_kw):
    bodies = [SimBody(1, "cubesat", target_pose, MARKERS), SimBody(2, "camera_support", support_pose)]
    sim = NatNetSimulator(bodies, fixed_markers=CAL, version=version, rate_hz=rate,
                          multicast=multicast, multicast_group=_group(), rng=7,
                          position_noise_m=POS_NOISE, rotation_noise_rad=ROT_NOISE, **sim_kw)
    sim.start()
    rows: list[dict] = []
    kw = dict(command_port=sim.command_port, data_port=sim.data_port, multicast=multicast,
              multicast_group=sim.multicast_group, bodies=("cubesat", "camera_support"),
              timeout_s=2.0)
    kw["version"] = version if client_version == "same" else client_version
    kw.update(client_kw or {})
    sink = kw.pop("on_sample", rows.append)
    client = NatNetClient(NatNetOptions(**kw), on_sample=sink)
    try:
        client.start()
        yield sim, client, rows
    finally:
        client.close()
        sim.close()


def drain(sim: NatNetSimulator, client: NatNetClient, timeout_s: float = 2.0) -> None:
    """Stop the stream and wait until the client has the last frame sent (or timeout)."""
    sim.set_faults(loss=0, reorder=0, duplicate=0, truncate=0, garbage=0)
    # a few clean frames flush a held (reordered) frame and expose a trailing loss
    n = sim.stats().frames_built
    deadline = time.monotonic() + timeout_s
    while sim.stats().frames_built < n + 5 and time.monotonic() < deadline:
        time.sleep(0.005)
    sim.close()
    last = sim.stats().last_frame_number
    while client.stats().last_frame_number != last and time.monotonic() < deadline:
        time.sleep(0.005)
    time.sleep(0.02)
    assert client.flush(timeout_s)


def wait_for_sample_after(client, body: str, t: float, timeout_s: float = 3.0) -> float:
    """Wait until ``body`` has a sample later than host time ``t``; the newest sample's time."""
    deadline = time.monotonic() + timeout_s
    while True:
        h = client.samples(body)["host_time_s"]
        if len(h) and h.max() > t or time.monotonic() > deadline:
            return float(h.max()) if len(h) else math.nan
        time.sleep(0.01)


def frame_numbers(rows, body="cubesat"):
    return [r["frame_number"] for r in rows if r["body"] == body]


# =========================================================================== clean streams


@pytest.mark.parametrize("version", ["3.0", "3.1", "4.0", "4.1"])
def test_every_frame_in_order_without_faults(version):
    with running(version) as (sim, client, rows):
        assert client.version == tuple(int(x) for x in version.split("."))
        time.sleep(0.3)
        drain(sim, client)
        st = client.stats()
        sent = sim.stats()
        assert (st.missing, st.late, st.duplicates, st.malformed, st.restarts) == (0, 0, 0, 0, 0)
        nums = frame_numbers(rows)
        assert nums == list(range(nums[0], nums[-1] + 1))
        assert nums[-1] == sent.last_frame_number
        # (frames sent before the client knew its bodies are not recorded)
        assert st.frames == len(nums) and sent.datagrams_sent >= len(nums)
        assert frame_numbers(rows, "camera_support") == nums
        assert set(rows[0]) == set(MOCAP_COLUMNS)
        assert all(r["tracked"] for r in rows)


def test_multicast_stream():
    with running("4.1", multicast=True) as (sim, client, rows):
        time.sleep(0.3)
        drain(sim, client)
        st = client.stats()
        assert (st.missing, st.late, st.duplicates, st.malformed) == (0, 0, 0, 0)
        nums = frame_numbers(rows)
        assert nums == list(range(nums[0], nums[-1] + 1)) and nums[-1] == sim.stats().last_frame_number
        assert st.frames == len(nums)  # frames sent before we joined the group are not ours


# =========================================================================== faults


def _run_with(fault: str, p: float, duration_s: float = 0.6):
    ctx = running("4.1")
    sim, client, rows = ctx.__enter__()
    try:
        time.sleep(0.05)
        sim.set_faults(**{fault: p})
        time.sleep(duration_s)
        drain(sim, client)
        return sim.stats(), client.stats(), rows
    finally:
        ctx.__exit__(None, None, None)


def test_packet_loss_is_counted():
    sent, st, rows = _run_with("loss", 0.1)
    assert sent.dropped > 5
    assert st.missing == sent.dropped and st.gap_count >= 1
    assert sum(gp.missing for gp in st.gaps) == sent.dropped
    nums = frame_numbers(rows)
    assert len(nums) + st.missing == nums[-1] - nums[0] + 1
    assert (st.late, st.duplicates, st.malformed) == (0, 0, 0)


def test_reordered_frames_are_accepted_late():
    sent, st, rows = _run_with("reorder", 0.1)
    assert sent.reordered > 5
    assert st.late == sent.reordered and st.missing == 0 and st.duplicates == 0
    nums = frame_numbers(rows)
    assert sorted(nums) == list(range(nums[0], nums[-1] + 1))
    # the history is in time order whatever the arrival order
    t = client_samples_time(rows)
    assert np.all(np.diff(np.sort(t)) > 0)


def client_samples_time(rows):
    return np.array([r["server_time_s"] for r in rows if r["body"] == "cubesat"])


def test_duplicates_are_dropped():
    sent, st, rows = _run_with("duplicate", 0.1)
    assert sent.duplicated > 5
    assert st.duplicates == sent.duplicated and st.missing == 0
    nums = frame_numbers(rows)
    assert len(nums) == len(set(nums))


@pytest.mark.parametrize("fault", ["truncate", "garbage"])
def test_truncated_and_garbage_datagrams_are_counted(fault):
    sent, st, rows = _run_with(fault, 0.1)
    bad = sent.truncated + sent.garbage
    assert bad > 5
    assert st.malformed == bad and st.missing == bad
    assert st.last_protocol_error
    nums = frame_numbers(rows)
    assert nums[-1] == sent.last_frame_number  # the client kept running


@pytest.mark.parametrize("multicast", [False, True])
def test_server_restart(multicast):
    with running("4.1", multicast=multicast,
                 client_kw=dict(reconnect_after_s=0.25)) as (sim, client, rows):
        time.sleep(0.15)
        before = client.stats().frames
        sim.restart(downtime_s=0.3)
        # unicast: the server forgot us, the client must reconnect
        deadline = time.monotonic() + 3.0
        while client.stats().restarts == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        st = client.stats()
        assert st.restarts == 1
        assert client.wait_for_frames(st.frames + 20, 2.0)
        assert client.stats().frames >= before + 20
        if not multicast:
            assert st.reconnects >= 1 and sim.clients
        # the rows after the restart carry the new numbering (checked against the truth)
        assert client.flush()
        recent = [r for r in rows if r["body"] == "cubesat"][-20:]
        for r in recent:
            t_true = sim.frame_time(r["frame_number"])
            assert abs(r["server_time_s"] - sim.server_seconds(t_true)) < 1e-6
        assert client.stats().malformed == 0


def test_restarted_server_is_switched_back_to_the_clients_version():
    with running("4.1", client_version="3.1",
                 client_kw=dict(reconnect_after_s=0.25)) as (sim, client, rows):
        assert sim.stream_version == (3, 1)
        sim.restart(downtime_s=0.2)
        assert sim.stream_version == (4, 1)
        deadline = time.monotonic() + 3.0
        while sim.stream_version != (3, 1) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sim.stream_version == (3, 1)
        assert client.wait_for_frames(client.stats().frames + 20, 2.0)
        assert client.version == (3, 1)


def test_tracking_loss_marks_poses_invalid():
    with running("4.1", client_kw=dict(max_gap_s=0.05)) as (sim, client, rows):
        time.sleep(0.1)
        t0, t1 = sim.lose_tracking("cubesat", 0.15)
        wait_for_sample_after(client, "cubesat", t1 + 0.1)
        assert client.flush()
        lost = [r for r in rows if r["body"] == "cubesat" and not r["tracked"]]
        truth = [sim.frame_time(r["frame_number"]) for r in lost]
        assert lost and all(t0 <= t < t1 for t in truth)
        n_expected = sum(1 for r in rows if r["body"] == "cubesat"
                         and t0 <= sim.frame_time(r["frame_number"]) < t1)
        assert len(lost) == n_expected == client.stats().untracked["cubesat"]
        assert client.stats().untracked["camera_support"] == 0
        q = client.pose_at("cubesat", 0.5 * (t0 + t1))
        assert not q.valid and q.reason == "tracking lost"
        assert np.allclose(q.T_world_body, np.eye(4))
        # the lost interval is < 2 max_gap_s from its edges: still invalid there
        assert not client.pose_at("cubesat", t0 + 0.01).valid
        assert client.pose_at("cubesat", t0 - 0.02).valid
        assert client.pose_at("cubesat", t1 + 0.02).valid
        assert client.pose_at("camera_support", 0.5 * (t0 + t1)).valid


# =========================================================================== clock and poses


def _clock_tolerance(est, sim, now):
    """What the clock model can promise: half its slowest used round trip, the drift it
    could not yet see over its baseline, and one server tick."""
    drift = abs(sim.clock_drift_ppm) * 1e-6
    return est.uncertainty_s + drift * (abs(now - est.host_ref_s) + est.span_s) + 2.0 / sim.tick_hz


@pytest.mark.parametrize("offset_s, drift_ppm", [(1234.5, 20.0), (86_400.0, -150.0)])
def test_clock_offset_matches_the_simulator(offset_s, drift_ppm):
    with running("4.1", clock_offset_s=offset_s, clock_drift_ppm=drift_ppm,
                 client_kw=dict(clock_sync_interval_s=0.05)) as (sim, client, rows):
        # the echoes come every 0.05 s: waited for (a loaded machine may hold them up)
        deadline = time.monotonic() + 20.0
        while ((client.clock_estimate is None or client.clock_estimate.samples_used < 4)
               and time.monotonic() < deadline):
            time.sleep(0.05)
        est = client.clock_estimate
        now = time.monotonic()
        tol = _clock_tolerance(est, sim, now)
        assert est.source == "echo" and est.samples_used >= 4
        # loopback round trips are well under a few ms on a quiet machine; 0.1 s is what a
        # loaded one can stretch its fastest round trips to (the model uses the fastest)
        assert tol < 0.1
        assert abs(est.offset_at(now) - sim.true_offset_at(now)) <= tol
        # each recorded sample's mid-exposure, mapped with the estimate, is the truth
        rs = [r for r in rows if r["body"] == "cubesat"][-100:]
        srv = np.array([r["server_time_s"] for r in rs])
        true_mid = np.array([sim.frame_time(r["frame_number"]) for r in rs])
        assert np.allclose(srv, [sim.server_seconds(t) for t in true_mid], atol=2.0 / sim.tick_hz)
        host = est.to_host(srv)
        assert np.max(np.abs(host - true_mid)) <= tol
        # the rows' own host times (estimated on arrival) are close too
        on_arrival = np.array([r["host_time_s"] for r in rs])
        assert np.median(np.abs(on_arrival - true_mid)) <= 2 * tol


def test_pose_at_interpolates_the_truth():
    with running("4.1") as (sim, client, rows):
        newest = wait_for_sample_after(client, "cubesat", time.monotonic() + 0.3)
        now = time.monotonic()
        est = client.clock_estimate
        tol_t = _clock_tolerance(est, sim, now)
        ts = newest - np.linspace(0.01, 0.25, 25)
        T, valid = client.poses_at("cubesat", ts)
        assert valid.all()
        # noise of two samples + clock error x speed (0.05 m/s, 0.4 rad/s)
        pos_tol = 6 * POS_NOISE * math.sqrt(3) + 0.06 * tol_t
        rot_tol = 6 * ROT_NOISE * math.sqrt(3) + 0.4 * tol_t
        for Tk, tk in zip(T, ts, strict=True):
            Tt = target_pose(tk)
            assert g.position_error(Tk[:3, 3], Tt[:3, 3]) < pos_tol
            assert g.rotation_error_rad(Tk[:3, :3], Tt[:3, :3]) < rot_tol
        q = client.pose_at(1, ts[0])  # by id
        assert q.valid and q.reason == "ok"
        future = client.pose_at("cubesat", now + 1.0)
        assert not future.valid and "after the last tracked sample" in future.reason
        # "now" is a few ms past the newest sample: the newest is held, and says so
        newest = client.samples("cubesat")["host_time_s"].max()
        p_now = client.pose_at("cubesat", newest + 0.5 * client.max_extrapolation_s)
        # a newer sample may land between the two calls: then less is held, never more
        assert p_now.valid
        assert 0.0 <= p_now.extrapolated_s <= 0.5 * client.max_extrapolation_s + 1e-9
        assert not client.pose_at("cubesat", newest + 1.5 * client.max_extrapolation_s).valid
        assert not client.pose_at("cubesat", now - 100).valid
        s = client.samples("cubesat")
        assert len(s["server_time_s"]) == client.stats().samples["cubesat"]


# =========================================================================== negotiation and errors


def test_client_switches_a_41_server_to_its_version():
    with running("4.1", client_version="3.1") as (sim, client, rows):
        assert client.version == (3, 1) and sim.stream_version == (3, 1)
        assert client.version_note == ""
        time.sleep(0.1)
        drain(sim, client)
        assert client.stats().malformed == 0 and client.stats().frames > 10


def test_a_30_server_cannot_switch_and_the_client_follows_it():
    with running("3.0", client_version="4.1") as (sim, client, rows):
        assert client.version == (3, 0) and "cannot switch" in client.version_note
        assert client.wait_for_frames(10, 2.0)


def test_server_version_by_default():
    with running("4.0", client_version=None) as (sim, client, rows):
        assert client.version == (4, 0) and client.server_info.app_name == "Motive"
        assert client.wait_for_frames(10, 2.0)


def test_multicast_client_does_not_switch_the_stream():
    with running("4.1", client_version="4.0", multicast=True) as (sim, client, rows):
        assert client.version == (4, 1) and sim.stream_version == (4, 1)
        assert client.version_note


def test_bodies_by_id_and_all_bodies():
    with running("4.1", client_kw=dict(bodies=(2,))) as (sim, client, rows):
        assert client.bodies == {"camera_support": 2}
        client.wait_for_frames(5, 2.0)
        assert client.flush()
        assert {r["body"] for r in rows} == {"camera_support"}
        with pytest.raises(KeyError, match="recorded bodies"):
            client.pose_at("cubesat", time.monotonic())
    with running("4.1", client_kw=dict(bodies=())) as (sim, client, rows):
        assert client.bodies == {"cubesat": 1, "camera_support": 2}


def test_unknown_body_name_is_reported_with_the_known_ones():
    with pytest.raises(DeviceNotFound, match=r"\['nosuchbody'\].*camera_support"):
        with running("4.1", client_kw=dict(bodies=("cubesat", "nosuchbody"))):
            pass


def test_no_server_times_out_quickly():
    c = NatNetClient(NatNetOptions(command_port=9, timeout_s=0.3))  # discard port: nobody answers
    t = time.monotonic()
    with pytest.raises(DeviceTimeout, match="did not answer NAT_CONNECT"):
        c.start()
    assert time.monotonic() - t < 2.0


def test_a_failing_sink_does_not_stop_the_recording():
    calls = []

    def sink(row):
        calls.append(row)
        if len(calls) % 3 == 0:
            raise OSError("disk full")

    with running("4.1", client_kw=dict(on_sample=sink)) as (sim, client, rows):
        n = client.stats().frames
        assert client.wait_for_frames(n + 30, 2.0)
    st = client.stats()
    assert st.sink_errors == len(calls) // 3 and isinstance(client.sink_error, OSError)
    assert len(calls) == 2 * st.frames  # every row was handed over before close returned


def test_close_is_idempotent_and_start_twice_refused():
    with running("4.1") as (sim, client, rows):
        with pytest.raises(Exception, match="already started"):
            client.start()
    client.close()


def test_labeled_markers_average_the_fixed_field_and_the_bodies():
    with running("4.1") as (sim, client, rows):
        client.wait_for_frames(client.stats().frames + 40, 2.0)
        ids, pos = client.labeled_markers(with_ids=True)
        assert [i >> 16 for i in ids] == [1000, 1000] and [i & 0xFFFF for i in ids] == [1, 2]
        # 32 frames averaged: noise / sqrt(32) per axis
        assert np.max(np.abs(pos - CAL)) < 6 * POS_NOISE / math.sqrt(32) + 1e-6
        ids, pos = client.labeled_markers(model_id=1, frames=1, with_ids=True)
        assert len(ids) == len(MARKERS)
        assert client.labeled_markers(model_id=77).shape == (0, 3)


def test_a_server_without_echo_is_mapped_from_frame_arrivals():
    with running("4.1", answer_echo=False) as (sim, client, rows):
        newest = wait_for_sample_after(client, "cubesat", time.monotonic() + 0.2)
        est = client.clock_estimate
        assert est.source == "one-way" and client.stats().echo_samples == 0
        # arrival is never before transmission: the estimate errs late by the transit only
        now = time.monotonic()
        err = est.offset_at(now) - sim.true_offset_at(now)
        assert -0.05 < err <= 1e-6
        q = client.pose_at("cubesat", newest - 0.05)
        assert q.valid


def test_no_frames_is_a_timeout_that_names_the_transport():
    with NatNetSimulator([SimBody(1, "cubesat", target_pose)], multicast=True,
                         multicast_group=_group(), rate_hz=100) as sim:
        c = NatNetClient(NatNetOptions(
            command_port=sim.command_port, data_port=sim.data_port, multicast=True,
            multicast_group="239.255.254.254", bodies=("cubesat",), timeout_s=0.5))
        with pytest.raises(DeviceTimeout, match="received no frame.*multicast 239.255.254.254"):
            c.start()


def test_packets_are_summarised_at_debug(caplog):
    """The NatNet side of the conversation for an operator's -vv log: commands out, packets in."""
    with caplog.at_level("DEBUG", logger="drivers.mocap.client"), running() as (sim, client, rows):
        deadline = time.monotonic() + 10.0
        while len(rows) < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert len(rows) >= 5
    text = caplog.text
    assert "NatNet > 127.0.0.1" in text and "Connect" in text
    assert "NatNet < ServerInfo" in text
    assert "rigid bodies (2 tracked)" in text and "mid-exposure" in text

