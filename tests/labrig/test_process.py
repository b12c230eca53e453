"""Offline processing: results per frame, resume, force, errors, executors, evaluation."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
from processkit import extra_methods, make_sweep_session

from labrig import process as P
from rigcore.errors import CalibrationError, LabrigError, SessionError
from sessions import SessionWriter, open_session, validate_session
from sessions.results import read_results

OPTS = {"markers": {"min_markers": 3}}
N = 16  # frames of the test sweep


@pytest.fixture(autouse=True)
def methods():
    with extra_methods():
        yield


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """N frames 22.5 deg apart; frame 3 has no image, frame 5 no target tracking."""
    return make_sweep_session(tmp_path_factory.mktemp("p") / "sweep", n=N, step_deg=360 / N,
                              no_image=(3,), untracked=(5,))


def _copy(sweep, tmp_path: Path) -> Path:
    import shutil

    dst = tmp_path / "s"
    shutil.copytree(sweep.path, dst)
    return dst


def _digest(root: Path) -> dict[str, str]:
    """Hashes of every recorded file (everything but results/ and the run logs in logs/)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))
            if p.is_file() and "results" not in p.parts and "logs" not in p.parts}


def _append_copied_frame(w: SessionWriter, src, k: int) -> None:
    """Append frame ``k`` of the open session ``src`` (its row and image) to writer ``w``."""
    row = src.frames[src.frames["index"] == k].iloc[0].to_dict()
    row["image"] = w.write_image(k, src.image(k))
    w.append_frame(row)


def _table(path: Path, method: str = "markers"):
    """The results without the timings, in frame order (an interrupted run may leave the
    frames it had finished out of order rather than lose them)."""
    est = read_results(path, method).estimates.drop(columns=["time_s"])
    return est.sort_values("index").reset_index(drop=True)


def test_processing_writes_one_row_per_frame_and_touches_nothing_recorded(sweep, tmp_path):
    path = _copy(sweep, tmp_path)
    before = _digest(path)
    runs = P.process_session(path, "markers", executor="serial", options=OPTS, progress=False)
    r = runs["markers"]
    assert (r.frames, r.processed, r.skipped, r.errors, r.status) == (N, N, 0, 0, "complete")
    assert _digest(path) == before
    res = read_results(path, "markers")
    est = res.estimates
    assert est["index"].tolist() == list(range(N))           # in frame order
    assert res.status == "complete" and res.run["params"]["options"] == {"min_markers": 3}
    assert res.run["params"]["range_prior_m"] == pytest.approx(1.63)
    assert {"n_markers", "rms_px", "ambiguity"} <= set(est.columns)
    row3 = est[est["index"] == 3].iloc[0]
    assert not row3["success"] and "no image" in row3["reason"]
    ok = est["success"].to_numpy()
    assert ok.sum() == r.poses and 0 < ok.sum() < N
    assert (est.loc[ok, "time_s"] > 0).all()
    failed = est[~est["success"] & (est["index"] != 3)]
    assert all(("markers seen" in s) or ("prior" in s) for s in failed["reason"])
    assert validate_session(path).ok


def test_second_run_resumes_and_force_redoes(sweep, tmp_path):
    path = _copy(sweep, tmp_path)
    straight = tmp_path / "straight"
    import shutil

    shutil.copytree(sweep.path, straight)
    P.process_session(straight, "markers", executor="serial", options=OPTS, progress=False)

    seen = []

    def stop_after_ten(method, done, total):
        seen.append(done)
        if done == 10:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        P.process_session(path, "markers", executor="serial", options=OPTS, progress=stop_after_ten)
    part = read_results(path, "markers")
    assert part.status == "interrupted" and len(part.estimates) == 10
    runs = P.process_session(path, "markers", executor="serial", options=OPTS, progress=False)
    assert (runs["markers"].skipped, runs["markers"].processed) == (10, N - 10)
    done = read_results(path, "markers")
    assert done.status == "complete" and done.run["resumed_utc"]
    assert _table(path).equals(_table(straight))
    # nothing left to do: the results are not even reopened
    run_yaml = (path / "results/markers/run.yaml").read_bytes()
    again = P.process_session(path, "markers", executor="serial", options=OPTS, progress=False)
    assert (again["markers"].skipped, again["markers"].processed) == (N, 0)
    assert again["markers"].status == "up to date"
    assert (path / "results/markers/run.yaml").read_bytes() == run_yaml
    forced = P.process_session(path, "markers", executor="serial", options=OPTS, force=True,
                               progress=False)
    assert (forced["markers"].skipped, forced["markers"].processed) == (0, N)
    assert _table(path).equals(_table(straight))


def test_no_range_prior_overrides_the_rig_configuration(sweep, tmp_path):
    path = _copy(sweep, tmp_path)
    session = open_session(path)
    assert P.range_prior_m(session) == pytest.approx(1.63)
    assert P.range_prior_m(session, 2000.0) == pytest.approx(2.0)
    assert P.range_prior_m(session, no_prior=True) is None
    with pytest.raises(LabrigError, match="not both"):
        P.range_prior_m(session, 2000.0, no_prior=True)
    P.process_session(path, "markers", executor="serial", options=OPTS, no_range_prior=True,
                      progress=False)
    assert read_results(path, "markers").run["params"]["range_prior_m"] is None


def test_results_of_other_parameters_are_not_mixed(sweep, tmp_path):
    path = _copy(sweep, tmp_path)
    P.process_session(path, "markers", executor="serial", options=OPTS, progress=False)
    with pytest.raises(SessionError, match="other parameters.*--force"):
        P.process_session(path, "markers", executor="serial", progress=False)
    with pytest.raises(SessionError, match="other parameters"):
        P.process_session(path, "markers", executor="serial", options=OPTS, range_prior_mm=2000.0,
                          progress=False)
    runs = P.process_session(path, "markers", executor="serial", force=True, progress=False)
    assert read_results(path, "markers").run["params"]["options"] == {}
    assert runs["markers"].processed == N


def test_a_session_resumed_with_more_frames_gets_only_the_new_ones(tmp_path):
    d = make_sweep_session(tmp_path / "s", n=4, step_deg=90.0, close="interrupted")
    P.process_session(d.path, "markers", executor="serial", options=OPTS, progress=False)
    more = make_sweep_session(tmp_path / "more", n=6, step_deg=90.0)
    from sessions import open_session

    w = SessionWriter.resume(d.path)
    src = open_session(more.path)
    for k in (4, 5):
        _append_copied_frame(w, src, k)
    w.close()
    runs = P.process_session(d.path, "markers", executor="serial", options=OPTS, progress=False)
    assert (runs["markers"].skipped, runs["markers"].processed) == (4, 2)
    assert read_results(d.path, "markers").estimates["index"].tolist() == list(range(6))


def test_frames_whose_initializer_raises_are_reported_and_retried(sweep, tmp_path):
    path = _copy(sweep, tmp_path)
    runs = P.process_session(path, "broken", executor="serial", progress=False)
    r = runs["broken"]
    assert 0 < r.errors < N - 1 and "RuntimeError: bug" in r.first_error
    assert r.status == "interrupted" and "raised errors" in r.reason
    res = read_results(path, "broken")
    assert res.status == "interrupted" and len(res.estimates) == N - r.errors
    again = P.process_session(path, "broken", executor="serial", progress=False)
    # the same frames raise again (the bug is deterministic); none is written, none is lost
    assert again["broken"].skipped == N - r.errors and again["broken"].errors == r.errors


def test_misuse_is_a_clear_error(sweep, tmp_path):
    with pytest.raises(LabrigError, match="unknown method 'nope'"):
        P.process_session(sweep.path, "nope", executor="serial")
    with pytest.raises(ValueError, match="executor"):
        P.process_session(_copy(sweep, tmp_path), "markers", executor="threads", progress=False)
    w = SessionWriter.create(tmp_path / "nocam", {"kind": "sweep", "target": "cubesat_2u"})
    w.close()
    with pytest.raises(SessionError, match="holds no frames"):  # refused first, as by the CLI
        P.process_session(tmp_path / "nocam", "markers", executor="serial")
    with pytest.raises(SessionError, match="no camera intrinsics"):
        P.process_session(tmp_path / "nocam", "markers", executor="serial", accept_problems=True)
    with pytest.raises(LabrigError, match="cannot build the markers initializer"):
        P.process_session(_copy(sweep, tmp_path / "y"), "markers", executor="serial",
                          options={"markers": {"no_such_option": 1}}, progress=False)
    P.register_method("gone", "no_such_module:factory")
    with pytest.raises(LabrigError, match="cannot load the initializer"):
        P.process_session(_copy(sweep, tmp_path / "x"), "gone", executor="serial", progress=False)
    assert P.resolve_methods("all") == ["svd", "silhouette"]
    assert P.resolve_methods("markers,svd,markers") == ["markers", "svd"]


def test_local_processes_give_the_serial_results(sweep, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    import shutil

    shutil.copytree(sweep.path, a)
    shutil.copytree(sweep.path, b)
    P.process_session(a, "markers", executor="serial", options=OPTS, progress=False)
    import processkit

    processkit.PREPARED.clear()
    runs = P.process_session(b, "markers", executor="local", workers=2, options=OPTS,
                             progress=False, max_in_flight=3)
    assert runs["markers"].processed == N
    assert _table(b).equals(_table(a))
    # the factory's prepare hook ran once, here in the parent, before the workers
    assert processkit.PREPARED == [{"model": "cubesat_2u", "width": 640, "min_markers": 3}]


def test_dask_cluster_gives_the_local_results(sweep, tmp_path):
    distributed = pytest.importorskip("distributed")
    a, b = tmp_path / "a", tmp_path / "b"
    import shutil

    shutil.copytree(sweep.path, a)
    shutil.copytree(sweep.path, b)
    P.process_session(a, "markers", executor="serial", options=OPTS, progress=False)
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        runs = P.process_session(b, "markers", executor="dask", scheduler=client, options=OPTS,
                                 progress=False)
        assert runs["markers"].processed == N
        # by address too, as the command line gives it
        P.process_session(b, "markers", executor="dask", scheduler=cluster.scheduler_address,
                          options=OPTS, force=True, progress=False)
    assert _table(b).equals(_table(a))
    with pytest.raises(LabrigError, match="--scheduler"):
        P.process_session(b, "markers", executor="dask", options=OPTS, force=True, progress=False)


# --------------------------------------------------------------------------- evaluation


def test_evaluation_needs_a_calibration_and_never_uses_the_hidden_truth(sweep, tmp_path):
    path = _copy(sweep, tmp_path)
    P.process_session(path, "markers", executor="serial", options=OPTS, progress=False)
    with pytest.raises(CalibrationError, match="--calibration"):
        P.evaluate_session(path)
    ev = P.evaluate_session(path, sweep.T_support_cam)
    m = ev.methods["markers"]
    fe = m.errors
    assert len(fe) == N and m.missing == 0
    assert not fe.truth_valid[fe.index == 5].any()          # untracked target: no truth
    assert m.summary.n_frames == N - 1 and m.summary.n_no_truth == 1
    # successes agree with the exact poses the session was rendered at (mocap noise 0.2 mm)
    from rigcore.evaluate import pose_errors

    est = read_results(path, "markers")
    T, ok = est.poses()
    k = np.flatnonzero(ok & fe.truth_valid)
    e_t, e_r, _ = pose_errors(T[k], sweep.T_cam_model[k])
    assert np.allclose(e_t, fe.position_error_m[k], atol=2e-3)
    assert np.allclose(e_r, fe.rotation_error_rad[k], atol=math.radians(0.1))
    assert m.summary.n_success >= 3 and m.summary.mean_position_error_m < 0.05
    assert list(m.quality.columns) == ["ambiguity", "n_markers", "rms_px"]


def test_calibration_from_a_file_or_recorded_in_the_session(sweep, tmp_path):
    from sessions.calibration_file import write_calibration

    path = _copy(sweep, tmp_path)
    P.process_session(path, "markers", executor="serial", options=OPTS, progress=False)
    cal = write_calibration(tmp_path / "calibration.yaml", {
        "T_support_cam": {"matrix": sweep.T_support_cam.tolist()},
        "covariance": {"matrix": (np.eye(6) * 1e-8).tolist()}})
    ev_file = P.evaluate_session(path, cal)
    assert "calibration file" in ev_file.calibration_source
    ev_arr = P.evaluate_session(path, sweep.T_support_cam)
    assert np.array_equal(ev_file.methods["markers"].errors.success,
                          ev_arr.methods["markers"].errors.success)
    rec = make_sweep_session(tmp_path / "rec", n=2, step_deg=90.0, metadata={
        "calibration": {"T_support_cam": {"matrix": sweep.T_support_cam.tolist()}}})
    P.process_session(rec.path, "markers", executor="serial", options=OPTS, progress=False)
    assert P.evaluate_session(rec.path).calibration_source == "recorded in the session"
    with pytest.raises(SessionError, match="no results of 'svd'"):
        P.evaluate_session(rec.path, methods=["svd"])


def test_command_line(sweep, tmp_path):
    from labrig.cli import main

    path = _copy(sweep, tmp_path)
    from sessions.calibration_file import write_calibration

    cal = write_calibration(tmp_path / "cal.yaml", {
        "T_support_cam": {"matrix": sweep.T_support_cam.tolist()},
        "covariance": {"matrix": np.eye(6).tolist()}})
    opts = tmp_path / "opts.yaml"
    opts.write_text("markers: {min_markers: 3}\n")
    rc = main(["process", str(path), "--method", "markers", "--executor", "serial", "--quiet",
               "--options", str(opts), "--calibration", str(cal)])
    assert rc == 0
    assert len(read_results(path, "markers").estimates) == N
    rc = main(["process", str(path), "--method", "broken", "--executor", "serial", "--quiet"])
    assert rc == 1
    assert main(["process", str(path), "--method", "markers", "--executor", "dask"]) == 2


def test_method_options_fill_nested_dataclasses_and_name_bad_keys():
    from dataclasses import dataclass, field

    from rigcore.errors import ConfigError

    @dataclass(frozen=True)
    class Inner:
        steps: tuple = (1, 2)
        size: float = 1.0

        def __post_init__(self):
            if self.size <= 0:
                raise ValueError("size must be > 0")

    @dataclass(frozen=True)
    class Outer:
        inner: Inner = field(default_factory=Inner)
        n: int = 3

    o = P.dataclass_options(Outer, {"n": 5, "inner": {"steps": [4, 5]}}, "m")
    assert o == Outer(Inner((4, 5), 1.0), 5)
    with pytest.raises(ConfigError, match="m.inner.nope"):
        P.dataclass_options(Outer, {"inner": {"nope": 1}}, "m")
    with pytest.raises(ConfigError, match="size must be > 0"):
        P.dataclass_options(Outer, {"inner": {"size": -1.0}}, "m")
    # the real initializers' options are such dataclasses
    from poseinit.svd.initializer import SvdOptions

    assert P.dataclass_options(SvdOptions, {"refine_top": 2}, "svd").refine_top == 2


def test_each_frame_image_is_read_once_for_all_methods(sweep, tmp_path, monkeypatch):
    from sessions.reader import Session

    P.register_method("markers2", "processkit:make_marker_initializer")
    alone = _copy(sweep, tmp_path / "alone")
    P.process_session(alone, "markers", executor="serial", options=OPTS, progress=False)
    both = _copy(sweep, tmp_path / "both")
    (both / open_session(both).frames.set_index("index").loc[7, "image"]).unlink()  # unreadable
    reads: list[int] = []
    real = Session.image
    monkeypatch.setattr(Session, "image", lambda self, i: (reads.append(int(i)), real(self, i))[1])
    runs = P.process_session(both, "markers,markers2", executor="serial",
                             options={**OPTS, "markers2": OPTS["markers"]}, progress=False)
    assert runs["markers"].processed == runs["markers2"].processed == N
    # one read per frame with an image (frame 3 has none), whatever the number of methods
    assert sorted(reads) == [i for i in range(N) if i != 3]
    a, b = _table(both, "markers"), _table(both, "markers2")
    assert a.equals(b)
    assert a.loc[7, "reason"].startswith("image: ") and not a.loc[7, "success"]
    ref = _table(alone).drop(index=7)
    assert a.drop(index=7).equals(ref)


def test_run_frame_tasks_takes_one_frame_only(sweep):
    job = P.Processing(sweep.path, "markers", options=OPTS)
    assert P.run_frame_tasks([]) == []
    with pytest.raises(ValueError, match="one frame"):
        P.run_frame_tasks([job.task("markers", 0), job.task("markers", 1)])


def test_the_initializers_run_with_a_calibrations_corrected_intrinsics(sweep, tmp_path):
    """``labrig calibrate`` corrects the session's factory intrinsics (calibration.yaml:
    intrinsics.camera_corrected); processing with that calibration runs the initializers
    with the corrected model, and results made with other intrinsics are not mixed."""
    import dataclasses

    from processkit import CAMERA

    from sessions.calibration_file import record_session_calibration, write_calibration

    def reasons(path):
        return set(read_results(path, "camera_probe").estimates["reason"]) - {
            "no image (see the frame's flags)"}

    def cal_file(name, camera):
        return write_calibration(tmp_path / name, {
            "T_support_cam": {"matrix": sweep.T_support_cam.tolist()},
            "covariance": {"matrix": (np.eye(6) * 1e-8).tolist()},
            "intrinsics": {"estimated": True, "camera_corrected": camera.to_dict()}})

    fixed = dataclasses.replace(CAMERA, fx=CAMERA.fx + 2.5, cx=CAMERA.cx - 1.25)
    cal = cal_file("cal.yaml", fixed)
    a = _copy(sweep, tmp_path / "a")
    P.process_session(a, "camera_probe", executor="serial", progress=False, calibration=cal)
    assert reasons(a) == {f"fx={fixed.fx!r} cx={fixed.cx!r} 640x360"}
    assert read_results(a, "camera_probe").run["params"]["camera"] == pytest.approx(fixed.to_dict())
    # no calibration anywhere: the session's own intrinsics, and no camera in the parameters
    b = _copy(sweep, tmp_path / "b")
    P.process_session(b, "camera_probe", executor="serial", progress=False)
    assert reasons(b) == {f"fx={CAMERA.fx!r} cx={CAMERA.cx!r} 640x360"}
    assert "camera" not in read_results(b, "camera_probe").run["params"]
    # recorded in the session, the calibration's intrinsics are the processing's from then on:
    # results made with the factory's are not resumed with the corrected ones
    record_session_calibration(b, cal)
    assert P.processing_camera(open_session(b))[0] == fixed
    with pytest.raises(SessionError, match="other parameters"):
        P.process_session(b, "camera_probe", executor="serial", progress=False)
    P.process_session(b, "camera_probe", executor="serial", progress=False, force=True)
    assert reasons(b) == {f"fx={fixed.fx!r} cx={fixed.cx!r} 640x360"}
    # a bare T_support_cam, or corrections for another image size: the session's intrinsics
    s = open_session(a)
    assert P.processing_camera(s, sweep.T_support_cam)[0] == CAMERA
    other = cal_file("other.yaml", dataclasses.replace(fixed, width=1280, height=720))
    cam, source = P.processing_camera(s, other)
    assert cam == CAMERA and source == "the session's intrinsics"


def test_results_camera_is_the_one_the_results_were_made_with(sweep, tmp_path):
    """What ``labrig report`` draws its overlays with: per method, run.yaml's camera."""
    import dataclasses

    from processkit import CAMERA

    from sessions.calibration_file import write_calibration

    fixed = dataclasses.replace(CAMERA, fx=CAMERA.fx + 2.5, cx=CAMERA.cx - 1.25)
    cal = write_calibration(tmp_path / "cal.yaml", {
        "T_support_cam": {"matrix": sweep.T_support_cam.tolist()},
        "covariance": {"matrix": (np.eye(6) * 1e-8).tolist()},
        "intrinsics": {"estimated": True, "camera_corrected": fixed.to_dict()}})
    s = _copy(sweep, tmp_path / "s")
    assert P.results_camera(open_session(s), "camera_probe") is None  # no results yet
    P.process_session(s, "camera_probe", executor="serial", progress=False)
    assert P.results_camera(open_session(s), "camera_probe") == CAMERA
    P.process_session(s, "camera_probe", executor="serial", progress=False, calibration=cal,
                      force=True)
    assert P.results_camera(open_session(s), "camera_probe") == fixed


def test_a_growing_session_is_reread_once_per_new_frame_for_all_methods(tmp_path, monkeypatch):
    # a live helper runs every method of a frame of a session still being recorded: its
    # new rows are read once for the frame (the first method's state rereads it, the others
    # get the frame's image), not once per method (each method has its own state)
    from labrig.process import worker

    P.register_method("markers2", "processkit:make_marker_initializer")
    d = make_sweep_session(tmp_path / "s", n=2, step_deg=90.0, close="interrupted")
    more = make_sweep_session(tmp_path / "more", n=4, step_deg=90.0)
    opts = {**OPTS, "markers2": OPTS["markers"]}
    job = P.Processing(d.path, "markers,markers2", options=opts)
    worker._STATES.clear()
    try:
        opened: list[str] = []
        real = worker.open_session
        monkeypatch.setattr(worker, "open_session", lambda p: (opened.append(str(p)), real(p))[1])
        rows = P.run_frame_tasks([job.task(m, 1) for m in ("markers", "markers2")])
        assert len(rows) == 2 and len(opened) == 2  # the two states built: each opens it once
        w = SessionWriter.resume(d.path)
        src = open_session(more.path)
        for k in (2, 3):
            _append_copied_frame(w, src, k)
            opened.clear()
            rows = P.run_frame_tasks([job.task(m, k) for m in ("markers", "markers2")])
            assert [r["index"] for r in rows] == [k, k]
            assert all("error" not in r for r in rows), rows
            assert len(opened) == 1  # one reread of the grown session for both methods
        w.close()
        opened.clear()
        P.run_frame_tasks([job.task(m, 2) for m in ("markers", "markers2")])
        assert opened == []  # a frame the sessions held already: nothing reread
    finally:
        worker._STATES.clear()
        job.close("interrupted", "test")


def test_a_frame_retried_once_its_image_is_back_has_one_result(sweep, tmp_path):
    # estimates.csv is only appended to: the failed try and the retry are both in the file,
    # and the results read hold the retry alone
    from sessions.results import read_results_table

    path = _copy(sweep, tmp_path)
    img = path / open_session(path).frames.set_index("index").loc[2, "image"]
    data = img.read_bytes()
    img.unlink()
    P.process_session(path, "markers", executor="serial", options=OPTS, progress=False)
    first = _table(path).set_index("index")
    assert first.loc[2, "reason"].startswith("image: ") and not first.loc[2, "success"]
    img.write_bytes(data)
    runs = P.process_session(path, "markers", executor="serial", options=OPTS, progress=False)
    assert (runs["markers"].processed, runs["markers"].skipped) == (1, N - 1)
    _, raw = read_results_table(path, "markers")
    assert (raw.df["index"] == 2).sum() == 2  # both tries kept on disk
    est = read_results(path, "markers").estimates
    assert sorted(est["index"]) == list(range(N))
    again = est.set_index("index").loc[2]
    assert not str(again["reason"]).startswith("image: ")
    ref = _copy(sweep, tmp_path / "ref")  # the same session processed in one go
    P.process_session(ref, "markers", executor="serial", options=OPTS, progress=False)
    want = _table(ref).set_index("index").loc[2]
    assert bool(again["success"]) == bool(want["success"]) and again["reason"] == want["reason"]
