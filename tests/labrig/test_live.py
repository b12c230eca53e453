"""``labrig acquire --live``: the live worker on short sweeps of the simulated rig (3x clock).

The live method is the test initializer ``markers`` (:mod:`processkit`, a real PnP on the
target's bright markers, fast), or ``slow`` (the same, half a second per frame: longer than
a frame period at 3x, 0.19 s, so that a one-frame queue must overflow). No timing asserts:
behaviour only.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from processkit import extra_methods

from labrig import process as P
from labrig.acquire import Acquisition, StopRequest
from labrig.live import LiveOptions
from rigcore import config as cfgmod
from rigcore.errors import ConfigError
from sessions import open_session, validate_session
from sessions.results import read_results

# a hang guard, not a time check: the worker runs at nice +10, so a loaded machine starves it
# (under 4 busy loops on the 2 cores the calibration test took 233 s, the resume test 133 s)
pytestmark = pytest.mark.timeout(480)


def rig_config(**live) -> cfgmod.RigConfig:
    cfg = cfgmod.RigConfig()
    sim = dataclasses.replace(cfg.simulation, time_scale=3.0, stage_homed=True, seed=3)
    m = dataclasses.replace(cfg.mocap, rate_hz=40.0)  # light for a loaded machine (as test_acquire)
    return dataclasses.replace(cfg, simulation=sim, mocap=m,
                               live=dataclasses.replace(cfg.live, **live))


@pytest.fixture
def methods():
    with extra_methods():
        P.register_method("slow", "processkit:make_slow_initializer")
        yield


def _acquire(out: Path, frames: int, live: LiveOptions | None, **kw):
    acq = Acquisition(rig_config(), out, max_frames=frames, live=live, **kw)
    return acq, acq.run()


def _rows(path: Path, method: str):
    est = read_results(path, method).estimates.sort_values("index").reset_index(drop=True)
    return est.drop(columns=["time_s"])


def test_live_results_are_labrig_process_results(tmp_path, methods):
    out = tmp_path / "s"
    lines: list[str] = []
    acq: Acquisition | None = None

    def progress(p) -> None:
        lines.append(p.live)
        # the sweep waits (up to 120 s) at frame 3 for the worker's first frame: on a loaded
        # machine the worker at +10 could otherwise leave every frame to the backlog pool
        deadline = time.monotonic() + 120.0
        while (p.done == 3 and acq.live is not None and acq.live.alive
               and acq.live.done_frames < 1 and time.monotonic() < deadline):
            time.sleep(0.05)
            acq.live.poll()

    acq = Acquisition(rig_config(), out, max_frames=5, live=LiveOptions(methods=("markers",)),
                      on_progress=progress)
    summary = acq.run()
    assert summary.status == "complete" and summary.frames == 5
    assert summary.live.status == "complete", summary.live.reason
    assert summary.live.methods["markers"].processed == 5
    # the worker took the pixels from the frame ring (shared memory), not the PNG, and
    # the results below are labrig process's, which reads the PNG
    assert 1 <= summary.live.ring_frames <= summary.live.image_frames <= 5
    assert any(line.startswith("live: markers pose") for line in lines)
    assert validate_session(out).ok
    # the same results labrig process makes of the same session, in the same format
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    shutil.rmtree(copy / "results")
    P.process_session(copy, "markers", executor="serial", progress=False)
    live_run, proc_run = (read_results(p, "markers").run for p in (out, copy))
    assert live_run["params"] == proc_run["params"] and live_run["columns"] == proc_run["columns"]
    assert live_run["status"] == "complete"
    a, b = _rows(out, "markers"), _rows(copy, "markers")
    assert list(a.columns) == list(b.columns) and list(a["index"]) == list(range(5))
    np.testing.assert_array_equal(a["success"], b["success"])
    assert list(a["reason"]) == list(b["reason"])
    # and labrig process afterwards has nothing to do
    runs = P.process_session(out, "markers", executor="serial", progress=False)
    assert runs["markers"].processed == 0 and runs["markers"].skipped == 5


def test_full_queue_leaves_a_backlog_finished_after_the_sweep(tmp_path, methods):
    out = tmp_path / "s"
    # backlog_workers=1: the live worker finishes the backlog itself (the pool: other tests)
    _, summary = _acquire(out, 6, LiveOptions(methods=("slow",), queue_frames=1, backlog_workers=1))
    assert summary.status == "complete"
    live = summary.live
    assert live.skipped >= 1  # 0.5 s per frame against 0.19 s between frames, one slot
    assert live.backlog_after_sweep >= 1
    assert live.status == "complete"
    assert sorted(read_results(out, "slow").estimates["index"]) == list(range(6))
    assert [h[1] for h in live.history] == list(range(1, 7))  # one sample per frame


def test_a_worker_behind_the_sweep_is_a_warning(tmp_path, methods, caplog):
    # 0.5 s per frame against 0.19 s between frames: about 3 frames arrive while one runs,
    # so a queue of 6 that the worker drains (newest_first) never fills, but the backlog
    # outgrows it; the warning says so once
    # the sweep waits (up to 120 s) at frame 3 for the worker's first frame: a worker still
    # starting (its imports, at +10 on a loaded machine) would let the queue fill instead
    out = tmp_path / "s"
    acq: Acquisition | None = None

    def progress(p) -> None:
        deadline = time.monotonic() + 120.0
        while (p.done == 3 and acq.live is not None and acq.live.alive
               and acq.live.done_frames < 1 and time.monotonic() < deadline):
            time.sleep(0.05)
            acq.live.poll()

    acq = Acquisition(rig_config(), out, max_frames=14, on_progress=progress,
                      live=LiveOptions(methods=("slow",), queue_frames=6, backlog_workers=1))
    with caplog.at_level(logging.WARNING, logger="labrig.live"):
        summary = acq.run()
    assert summary.status == "complete" and summary.live.status == "complete"
    behind = [r.getMessage() for r in caplog.records if "falls behind" in r.getMessage()]
    assert len(behind) == 1, behind
    # once it is running, a host stall of more than six frames' time can still fill the
    # queue: then the one warning says that instead (the frames go to the backlog all the same)
    # (whichever of the two comes first: the warning is said once)
    if summary.live.skipped == 0:
        assert "more than the queue's 6" in behind[0], behind
    else:
        assert ("queue of 6 frames full" in behind[0]
                or "more than the queue's 6" in behind[0]), behind
    assert sorted(read_results(out, "slow").estimates["index"]) == list(range(14))


def test_a_killed_worker_is_a_warning_and_the_session_stays_valid(tmp_path, methods, caplog):
    out = tmp_path / "s"
    acq: Acquisition | None = None

    def kill_at_frame_2(p) -> None:
        if p.done == 2 and acq.live is not None and acq.live.proc.exitcode is None:
            os.kill(acq.live.pid, signal.SIGKILL)

    acq = Acquisition(rig_config(), out, max_frames=6, live=LiveOptions(methods=("slow",)),
                      on_progress=kill_at_frame_2)
    with caplog.at_level(logging.WARNING, logger="labrig.live"):
        summary = acq.run()
    assert summary.status == "complete" and summary.frames == 6
    assert summary.live.status == "crashed"
    assert any("live worker died" in r.getMessage() for r in caplog.records)
    assert validate_session(out).ok
    assert len(open_session(out).frames) == 6
    # labrig process finishes what the worker left
    P.process_session(out, "slow", executor="serial", progress=False)
    assert sorted(read_results(out, "slow").estimates["index"]) == list(range(6))


def test_resume_resumes_the_live_results(tmp_path, methods):
    out = tmp_path / "s"
    stop = StopRequest()
    acq: Acquisition | None = None

    def stop_once_some_are_done(p) -> None:
        # stop at frame 3 once the worker has written a frame. Its start takes seconds, far
        # more on a loaded machine, where the sweep went on recording meanwhile (up to all 40
        # frames) and the resumed run's backlog of them ran past the test's timeout: so wait
        # for it here (the acquisition waits too) and the first run records about 3 frames
        if p.done >= 3 and not stop.is_set() and acq.live is not None:
            deadline = time.monotonic() + 180.0
            while (acq.live.alive and acq.live.stats["markers"].processed < 1
                   and time.monotonic() < deadline):
                time.sleep(0.05)
                acq.live.poll()
            stop.set("test stop")

    acq = Acquisition(rig_config(), out, max_frames=40, live=LiveOptions(methods=("markers",)),
                      stop=stop, on_progress=stop_once_some_are_done)
    first = acq.run()
    assert first.status == "interrupted" and first.live.status == "interrupted"
    res = read_results(out, "markers")
    done_before = set(res.estimates["index"])
    assert res.run["status"] == "interrupted" and done_before
    n_before = first.recorded_frames
    # the live methods come from the session (metadata.live), as with labrig acquire --resume
    second = Acquisition(rig_config(), out, resume=True, max_frames=2).run()
    # --frames 2 bounds the run, not the session's plan of 40: the session stays resumable,
    # and the live worker, stopped as planned, finishes what was recorded
    assert second.status == "interrupted" and "--frames" in second.reason
    assert second.live.status == "complete"
    n = len(open_session(out).frames)
    assert n == n_before + 2
    est = read_results(out, "markers")
    assert sorted(est.estimates["index"]) == list(range(n))  # every frame, each once
    # resumed by the live worker, then (the backlog) by labrig process's pool
    assert est.run["status"] == "complete" and len(est.run["resumed_utc"]) >= 1
    # the resumed worker did only what was missing: the earlier run's backlog and the new frames
    assert second.live.methods["markers"].processed == n - len(done_before)


def test_calibration_gives_errors_and_the_comparison_table(tmp_path):
    from drivers.world import SimWorld
    from labrig.live import live_table
    from sessions.calibration_file import write_calibration

    cfg = rig_config()
    # the evaluation's calibration: the simulator's hidden T_support_cam, as a test may use it
    # to judge (the initializer never sees it; labrig demo uses an estimated one)
    T_sc = np.array(SimWorld.from_config(cfg).truths()["T_support_cam"])
    cal = write_calibration(tmp_path / "cal.yaml", {
        "T_support_cam": {"matrix": T_sc.tolist()}, "covariance": {"matrix": np.eye(6).tolist()}})
    # a confidence model that finds every returned pose confident (probability expit(5))
    import yaml

    from rigcore.confidence import ConfidenceModel

    (tmp_path / "conf").mkdir()
    model = ConfidenceModel("svd", (), (), np.zeros(0), np.ones(0), np.zeros(0), 5.0, 0.5)
    (tmp_path / "conf" / "confidence_svd.yaml").write_text(yaml.safe_dump(model.to_dict()))
    acq = Acquisition(cfg, tmp_path / "s", max_frames=3,
                      live=LiveOptions(methods=("svd",), calibration=str(cal),
                                       confidence=str(tmp_path / "conf")))
    summary = acq.run()
    st = summary.live.methods["svd"]
    assert st.processed == 3 and st.evaluated == 3
    # the line after the backlog: the running success rate (and E_T/E_R if the last had a pose)
    assert st.confidence_known == 3 and st.confident == st.poses
    share = f"{100 * st.poses / 3:.0f}%"
    assert f"svd pose {share} conf {share} ok {100 * st.successes / 3:.0f}%" in acq.progress.live
    table = live_table(tmp_path / "s", cal, ["svd"])
    assert "svd (ours)" in table and "26.5 %" in table
    ev = P.evaluate_session(tmp_path / "s", cal, ["svd"])
    assert ev.methods["svd"].summary.n_success == st.successes


def test_live_options_are_checked_before_anything_is_written(tmp_path):
    with pytest.raises(ConfigError, match="live.methods"):
        Acquisition(rig_config(), tmp_path / "a", live=LiveOptions(methods=("sdv",))).run()
    with pytest.raises(ConfigError, match="live.calibration"):
        Acquisition(rig_config(), tmp_path / "b",
                    live=LiveOptions(methods=("svd",), calibration=str(tmp_path / "no.yaml"))).run()
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    with pytest.raises(ConfigError, match=r"live\.methods\[0\].*'svd', 'silhouette', 'all'"):
        cfgmod.from_dict(cfgmod.RigConfig, {"live": {"methods": ["sdv"]}})
    with pytest.raises(ConfigError, match="live.queue_frames"):
        cfgmod.from_dict(cfgmod.RigConfig, {"live": {"queue_frames": 0}})
    assert LiveOptions.from_config(cfgmod.from_dict(
        cfgmod.RigConfig, {"live": {"methods": ["all"]}}).live).check() == ["svd", "silhouette"]



def test_command_line(tmp_path, methods, capsys):
    from labrig.cli import main

    cfg_path = tmp_path / "rig.yaml"
    cfg_path.write_text(cfgmod.dump_yaml(rig_config()))
    rc = main(["acquire", "--config", str(cfg_path), "--out", str(tmp_path / "s"), "--frames", "2",
               "--live", "markers", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "live: complete" in out and "markers pose" in out
    assert sorted(read_results(tmp_path / "s", "markers").estimates["index"]) == [0, 1]
    bad = tmp_path / "bad.yaml"
    bad.write_text(cfgmod.dump_yaml(rig_config()).replace("queue_frames: 32", "queue_frames: -1"))
    rc = main(["acquire", "--config", str(bad), "--out", str(tmp_path / "b"), "--frames", "2"])
    err = capsys.readouterr().err
    assert rc == 2 and "live.queue_frames" in err and not (tmp_path / "b").exists()
    rc = main(["acquire", "--config", str(cfg_path), "--out", str(tmp_path / "c"), "--plan",
               "calibration", "--live", "svd"])
    assert rc == 2 and "not on a calibration set" in capsys.readouterr().err


def test_the_backlog_pool_runs_at_the_acquisitions_priority(tmp_path, methods):
    # the worker takes live.nice for the sweep; the pool that finishes the backlog after it
    # is the acquisition's child, so it does not inherit that (other work would starve it),
    # and it takes the frames still queued at the sweep's end too (not the worker alone)
    mine = os.nice(0)
    if mine + 1 > 19:
        pytest.skip("no niceness left to add")
    P.register_method("niceness", "processkit:make_niceness_initializer")
    out = tmp_path / "s"
    _, summary = _acquire(out, 8, LiveOptions(methods=("niceness",), queue_frames=32, nice=10,
                                              backlog_workers=2))
    assert summary.status == "complete" and summary.live.status == "complete"
    live = summary.live
    assert live.skipped == 0  # every frame was queued
    assert live.backlog_after_sweep > 1  # 0.5 s per frame against 0.19 s between frames
    res = read_results(out, "niceness")
    est = res.estimates
    assert sorted(est["index"]) == list(range(8)) and res.run["status"] == "complete"
    worker, pool = min(mine + 10, 19), mine
    assert set(est["niceness"]) <= {worker, pool}
    # the frames still to do when the worker got the sweep's end, less the one it was on
    # and the idle helper's (written by the worker when it finished in time)
    in_progress = 1 + LiveOptions().idle_helpers
    assert (est["niceness"] == pool).sum() >= max(1, live.backlog_after_sweep - in_progress)
    # every frame reported and judged once; the run's figures are the worker's and the pool's
    assert live.methods["niceness"].processed == 8
    assert live.runs["niceness"].startswith("niceness: 8 frames processed")


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_an_idle_helper_takes_frames_at_the_idle_priority(tmp_path, methods):
    # the helper gets only CPU no one else wants: the sweep pauses at frame 4 (up to 120 s)
    # until it has done one, so that a loaded machine cannot leave it without a frame
    P.register_method("sched", "processkit:make_niceness_initializer")
    out = tmp_path / "s"
    acq: Acquisition | None = None

    def wait_for_a_helper_frame(p) -> None:
        if p.done == 4 and acq.live is not None:
            deadline = time.monotonic() + 120.0
            while (acq.live.alive and acq.live.stats["sched"].helper_frames < 1
                   and time.monotonic() < deadline):
                time.sleep(0.05)
                acq.live.poll()

    acq = Acquisition(rig_config(), out, max_frames=10,
                      live=LiveOptions(methods=("sched",), idle_helpers=1, backlog_workers=1),
                      on_progress=wait_for_a_helper_frame)
    summary = acq.run()
    assert summary.status == "complete" and summary.live.status == "complete"
    est = read_results(out, "sched").estimates
    assert sorted(est["index"]) == list(range(10))  # every frame once, one writer
    policy = est["sched_policy"].astype(int)
    assert set(policy) <= {os.SCHED_OTHER, os.SCHED_IDLE}
    stats = summary.live.methods["sched"]
    assert stats.helper_frames >= 1 and stats.processed == 10
    # the helpers' memory is reported (they import numpy and OpenCV: tens of MB at least)
    assert summary.live.helper_peak_rss_mb > 20
    # the frames the helper ran are the idle-priority ones, and only those
    assert (policy == os.SCHED_IDLE).sum() == stats.helper_frames


def test_a_dead_helper_hands_its_frame_back(tmp_path, methods, caplog):
    from labrig.live import _IdleHelpers

    out = tmp_path / "s"
    _acquire(out, 2, None)
    job = P.Processing(out, ["slow"])
    helpers = _IdleHelpers(1, {"slow": P.METHODS["slow"]})
    try:
        assert helpers.free
        helpers.submit(0, ["slow"], [job.task("slow", 0)])
        assert not helpers.free and helpers.frames == {0}
        deadline = time.monotonic() + 120.0
        while not helpers.pool._processes and time.monotonic() < deadline:
            time.sleep(0.05)
        for p in list(helpers.pool._processes.values()):
            os.kill(p.pid, signal.SIGKILL)
        got: list = []
        with caplog.at_level(logging.WARNING, logger="labrig.live"):
            while not got and time.monotonic() < deadline:
                got = helpers.collect()
                time.sleep(0.05)
        # the frame comes back without rows (the worker does it), the helpers are gone
        assert got == [(0, ["slow"], None)]
        assert not helpers.free and helpers.pool is None
        assert any("live helper failed" in r.getMessage() for r in caplog.records)
    finally:
        helpers.close()
        job.close("interrupted")


def test_a_helper_holds_its_next_frame(tmp_path, methods):
    from labrig.live import _IdleHelpers

    out = tmp_path / "s"
    _acquire(out, 3, None)
    job = P.Processing(out, ["markers"])
    helpers = _IdleHelpers(1, {"markers": P.METHODS["markers"]})
    try:
        assert helpers.free and helpers.can_queue
        assert helpers.submit(0, ["markers"], [job.task("markers", 0)])
        # busy, but it takes the next frame to start after this one
        assert not helpers.free and helpers.can_queue
        assert helpers.submit(1, ["markers"], [job.task("markers", 1)])
        assert not helpers.can_queue and helpers.frames == {0, 1}
        got: list = []
        # the helper runs at SCHED_IDLE: on a machine whose cores other work fills it gets
        # no CPU at all, hence the long bound (a hang guard, not a time check)
        deadline = time.monotonic() + 300.0
        while len(got) < 2 and time.monotonic() < deadline:
            got += helpers.collect()
            time.sleep(0.05)
        assert sorted(i for i, _, _ in got) == [0, 1]
        assert all(rows is not None and rows[0]["index"] == i for i, _, rows in got)
        assert helpers.images == [2, 0]  # no frame ring here: both read from the session
        assert helpers.free
    finally:
        helpers.close()
        job.close("interrupted")


def test_a_worker_behind_the_sweep_runs_the_newest_frame_first():
    """The worker runs the newest frame received, keeps the next newest for its helpers
    (newest first, the sweep's end after them) and leaves the older ones to the backlog;
    one frame at a time (a worker that keeps up) is run as it comes."""
    from labrig.live import _END, newest_first

    assert newest_first(7, [], 2) == (7, [])
    assert newest_first(3, [4, 5, 6, 7, 8], 2) == (8, [7, 6])
    assert newest_first(3, [4, 5, _END], 1) == (5, [4, _END])
    assert newest_first(3, [4, 5, _END], 0) == (5, [_END])
    assert newest_first(5, [5, 4], 4) == (5, [4])  # each frame once
