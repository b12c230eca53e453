"""``labrig calibrate``: calibration sessions written with SessionWriter, through ``labrig.cli.main``.

Every bad-input case of the issue (no markers, ambiguous associations, degenerate
geometry, too few usable images) exits non-zero and writes no calibration file,
unless ``--force`` (where a transform exists at all).
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from calibration.solve import error_vector
from calibration.synthetic import render_marker_image, simulate_calibration
from drivers.world import ManualClock, SimWorld, StageAxis, reference_geometry
from labrig.cli import main
from rigcore import geometry as g
from rigcore.optics import zed_hd1080_nominal
from sessions import SessionWriter
from sessions.calibration_file import load_calibration
from sessions.schema import pose_column_names

CAM = zed_hd1080_nominal()
SEED = 11


@pytest.fixture(scope="module")
def rig():
    """Six rendered images of the simulated world's marker field, noisy mocap, hidden truth."""
    geo = reference_geometry(rng=SEED)
    clock = ManualClock()
    world = SimWorld(clock, StageAxis(clock), CAM, geo, seed=SEED)
    poses = world.calibration_support_poses(6)
    return simulate_calibration(CAM, poses, geo.T_support_cam, geo.marker_field_world[:10], rng=SEED)


def write_session(path, images, T_world_support, markers, *, prior=None, valid=None, camera=CAM,
                  rig_config=None):
    """A calibration session as ``labrig acquire --plan calibration`` records one."""
    meta = {"plan": "calibration"}
    if markers is not None:
        meta["markers_world_m"] = np.asarray(markers).tolist()
    if prior is not None:
        meta["T_support_cam_prior"] = np.asarray(prior).tolist()
    cols = pose_column_names("support")
    head = {"kind": "calibration", "camera": camera, "metadata": meta}
    if rig_config is not None:
        head["rig"] = rig_config
    with SessionWriter.create(path, head) as w:
        for k, (img, T) in enumerate(zip(images, T_world_support, strict=True)):
            t, q = g.to_quat_xyzw(T)
            ok = True if valid is None else bool(valid[k])
            row = {"index": k, "image": w.write_image(k, img), "trigger_host_time_s": float(k),
                   "exposure_host_time_s": k + 0.01, "support_valid": ok}
            row.update({c: float(v) for c, v in zip(cols, [*t, *q], strict=True)} if ok else {})
            w.append_frame(row)
    return path


def run(args, capsys):
    code = main(["calibrate", *map(str, args)])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_calibrates_a_session_and_writes_the_file_and_report(tmp_path, rig, capsys):
    s = write_session(tmp_path / "cal", rig.images, rig.T_world_support, rig.markers_world)
    code, out, err = run([s, "--seed", "3"], capsys)
    assert code == 0, err
    assert "T_support_cam from 6 of 6 images" in out and "95.45 % bounds" in out
    cal = load_calibration(s / "calibration.yaml")
    assert cal.status == "ok" and cal.problems == []
    e = error_vector(cal.T_support_cam, rig.truth_T_support_cam)
    assert np.linalg.norm(e[:3]) < 1e-3 and np.degrees(np.linalg.norm(e[3:])) < 0.05
    # the truth is inside a generous multiple of the bounds the file reports (mm, deg)
    b = cal.bounds["reported"]
    assert np.linalg.norm(e[:3]) * 1e3 < 3 * b["position_norm_mm"]["p95_45"]
    assert np.degrees(np.linalg.norm(e[3:])) < 3 * b["angle_norm_deg"]["p95_45"]
    d = cal.data
    # people's units beside the full-precision matrix, and they agree
    t_mm = np.array(d["T_support_cam"]["translation_mm"])
    assert np.allclose(t_mm, cal.T_support_cam[:3, 3] * 1e3, atol=1e-5)
    assert np.array(d["covariance"]["matrix"]).shape == (6, 6)
    assert {"sigma_1", "k2_95_45"} <= set(b["position_mm"]["x"])
    assert "95.45" in d["bounds"]["meaning"]
    assert len(d["images"]) == 6 and all(im["used"] for im in d["images"])
    assert d["residuals"]["rms_px"] < 0.1 and d["monte_carlo_samples"] > 0
    # the camera model (exact here) corrected within its uncertainty, reported per parameter
    assert "camera model" in out and "observable" in out
    intr = d["intrinsics"]["parameters"]
    for name, p in intr.items():
        assert abs(p["correction"]) <= 4 * p["sigma_1"], (name, p)
        assert p["sigma_1"] <= p["prior_sigma_1"]
    assert cal.camera_corrected.cx == pytest.approx(intr["cx"]["corrected"])
    report = s / "calibration_report"
    assert (report / "residuals.png").is_file()
    assert len(list(report.glob("frame_*.png"))) == 6
    # --out elsewhere, no report, and a previous calibration as the prior
    out_file = tmp_path / "elsewhere" / "cal.yaml"
    code, out, err = run([s, "--out", out_file, "--no-report", "--prior", s / "calibration.yaml"], capsys)
    assert code == 0, err
    assert out_file.is_file() and not (out_file.parent / "cal_report").exists()
    assert np.allclose(load_calibration(out_file).T_support_cam, cal.T_support_cam, atol=1e-6)


def test_the_session_states_a_better_known_camera(tmp_path, rig, capsys):
    """``camera.intrinsics_sigma`` of the session's rig configuration is the prior (no option)."""
    s = write_session(tmp_path / "known", rig.images, rig.T_world_support, rig.markers_world,
                      rig_config={"camera": {"intrinsics_sigma": [0.2, 0.2, 0.1, 0.1, 0.0, 0.0]}})
    code, out, err = run([s, "--no-report"], capsys)
    assert code == 0, err
    cal = load_calibration(s / "calibration.yaml")
    p = cal.data["intrinsics"]["parameters"]
    assert p["cx"]["prior_sigma_1"] == pytest.approx(0.1) and p["k1"]["status"] == "held fixed"
    assert cal.data["noise_model"]["intrinsics_sigma"]["fx_px"] == 0.2
    bad = write_session(tmp_path / "bad", rig.images, rig.T_world_support, rig.markers_world,
                        rig_config={"camera": {"intrinsics_sigma": "roughly"}})
    code, out, err = run([bad, "--no-report"], capsys)
    assert code == 1 and "intrinsics_sigma" in err and not (bad / "calibration.yaml").exists()


def test_an_image_without_markers_fails_unless_forced(tmp_path, rig, capsys):
    images = list(rig.images)
    images[3] = np.full_like(images[3], 40)
    s = write_session(tmp_path / "blank", images, rig.T_world_support, rig.markers_world,
                      prior=g.translation([0.0, 0.05, -0.03]))
    code, out, err = run([s], capsys)
    assert code == 1
    assert "image 3: no markers found in the image" in err and "--force" in err
    assert not (s / "calibration.yaml").exists() and not (s / "calibration_report").exists()
    code, out, err = run([s, "--force", "--no-report"], capsys)
    assert code == 0
    assert "problem (forced)" in err
    cal = load_calibration(s / "calibration.yaml")
    assert cal.status == "forced" and any("no markers found" in p for p in cal.problems)
    frames = {im["frame"]: im for im in cal.data["images"]}
    assert not frames[3]["used"] and frames[3]["detections"] == 0


def test_ambiguous_associations_fail(tmp_path, rig, capsys):
    # a square, planar 3x3 grid of markers seen head-on: 90-degree turns explain it as well
    c = rig.truth_T_support_cam
    T_cw0 = g.invert(rig.truth_T_world_support[0] @ c)
    grid = np.array([[x, y, 0.0] for x in (-0.2, 0.0, 0.2) for y in (-0.2, 0.0, 0.2)])
    X = g.transform_points(g.invert(T_cw0), grid + [0, 0, 1.6])
    r = np.random.default_rng(0)
    images = [render_marker_image(CAM, g.invert(T @ c), X, clutter=False, rng=r).image
              for T in rig.truth_T_world_support[:3]]
    s = write_session(tmp_path / "amb", images, rig.truth_T_world_support[:3], X)
    code, out, err = run([s], capsys)
    assert code == 1 and "ambiguous" in err
    assert not (s / "calibration.yaml").exists()
    # nothing can be forced when no image could be associated
    assert run([s, "--force"], capsys)[0] == 1
    assert not (s / "calibration.yaml").exists()


def test_degenerate_marker_field_fails(tmp_path, rig, capsys):
    X = rig.markers_world[0] + np.outer(np.linspace(0, 1, 10), [0.3, 0.0, 0.1])  # on one line
    s = write_session(tmp_path / "line", rig.images, rig.T_world_support, X)
    code, out, err = run([s, "--force"], capsys)
    assert code == 1 and "degenerate geometry" in err and "one line" in err
    assert not (s / "calibration.yaml").exists()


def test_fewer_usable_images_than_required_fail(tmp_path, rig, capsys):
    # six frames, but the mocap lost the support in four of them: two usable, three needed
    valid = [True, False, False, True, False, False]
    s = write_session(tmp_path / "few", rig.images, rig.T_world_support, rig.markers_world, valid=valid)
    code, out, err = run([s, "--force"], capsys)
    assert code == 1 and "too few usable images: 2 of 2, need at least 3" in err
    assert not (s / "calibration.yaml").exists()


def test_session_without_a_marker_field_or_with_a_bad_prior(tmp_path, rig, capsys):
    s = write_session(tmp_path / "nofield", rig.images[:3], rig.T_world_support[:3], None)
    code, out, err = run([s], capsys)
    assert code == 1 and "markers_world_m" in err and "labrig acquire --plan calibration" in err
    s = write_session(tmp_path / "badprior", rig.images[:3], rig.T_world_support[:3],
                      rig.markers_world, prior=np.eye(3))
    code, out, err = run([s], capsys)
    assert code == 1 and "T_support_cam_prior" in err
    code, out, err = run([tmp_path / "does-not-exist"], capsys)
    assert code == 1
    code, out, err = run([], capsys)
    assert code == 2 and "exactly one SESSION" in err


def test_intrinsics_from_a_folder_of_chessboard_images(tmp_path, capsys):
    from calibration.intrinsics import BoardSpec
    from calibration.synthetic import board_texture
    from rigcore.optics import CameraModel
    from rigcore.synth import render_plane_image
    from sessions.images import write_image_file

    cam = CameraModel(fx=500.0, fy=500.0, cx=320.4, cy=240.3, width=640, height=480, k1=-0.15, k2=0.03)
    board = BoardSpec("chessboard", 9, 6, 0.025)
    tex, origin = board_texture(board, 3000.0)
    centre = np.array([0.1, 0.0625, 0.0])
    r = np.random.default_rng(5)
    folder = tmp_path / "boards"
    folder.mkdir()
    for k in range(7):
        tilt = np.radians(r.uniform(-30, 30, 2))
        eye = centre + g.transform_points(g.rot_y(tilt[0]) @ g.rot_x(tilt[1]), [0, 0, -0.5])
        T = g.rot_z(r.uniform(-0.3, 0.3)) @ g.look_at(eye, centre, up_w=(0, -1, 0))
        write_image_file(folder / f"b{k}.png", render_plane_image(cam, T, tex, origin, 3000.0, rng=r),
                         "png", 3, False)
    out_file = tmp_path / "intrinsics.yaml"
    code, out, err = run(["--intrinsics", folder, "--board-size", "9x6", "--square-mm", "25",
                          "--out", out_file], capsys)
    assert code == 0, err
    assert "camera model from 7 images" in out
    data = yaml.safe_load(out_file.read_text())
    fitted = CameraModel.from_dict(data["camera"])
    assert fitted.fx == pytest.approx(cam.fx, rel=0.01) and abs(fitted.cx - cam.cx) < 3
    # a wrong board size: the board is found nowhere, the command says so
    code, out, err = run(["--intrinsics", folder, "--board-size", "7x5", "--out", tmp_path / "x.yaml"],
                         capsys)
    assert code == 1 and "found in 0 of 7 images" in err
    assert not (tmp_path / "x.yaml").exists()
    assert run(["--intrinsics", folder, "--board-size", "9by6"], capsys)[0] == 2


@pytest.mark.timeout(180)
def test_end_to_end_acquire_then_calibrate(tmp_path, capsys):
    """``labrig acquire --plan calibration`` on the simulated rig, then ``labrig calibrate``.

    The session records the camera's simulated factory calibration, not its true
    intrinsics: its errors (focal lengths ~1.5 px, principal point ~1 px) would move the
    result by up to ~2 mm and ~0.1 deg (a principal point off by 1 px turns the optical
    frame by 1/1400 rad). By default the calibration corrects the model with the factory
    file's uncertainty as the prior and the bounds include what remains of it;
    ``--intrinsics-sigma exact`` takes the model as exact.
    """
    from sessions.truth import read_truth

    s = tmp_path / "acq"
    # time scale 1: the simulated mocap keeps pace with the world's clock (much faster
    # clocks leave the support untracked at the exposures: a limitation of the simulator)
    code = main(["acquire", "--plan", "calibration", "--images", "5", "--time-scale", "1",
                 "--out", str(s), "--quiet"])
    out = capsys.readouterr()
    assert code == 0, out.err
    code, text, err = run([s, "--no-report"], capsys)
    assert code == 0, err
    cal = load_calibration(s / "calibration.yaml")
    truth = np.asarray(read_truth(s).world["T_support_cam"], dtype=float)
    e = error_vector(cal.T_support_cam, truth)
    assert np.linalg.norm(e[:3]) < 3e-3, e
    assert np.degrees(np.linalg.norm(e[3:])) < 0.15, e
    assert all(im["used"] for im in cal.data["images"])
    # each view's support pose is its dwell's mean, and the calibration takes its measured
    # standard error with the stated systematic part (0.01 deg): the rotation prior of a
    # view is then near that, not one sample's 0.03 deg
    nm = cal.data["noise_model"]
    assert nm["support_poses"].startswith("dwell means")
    assert nm["mocap_rotation_systematic_deg"] == pytest.approx(0.01)
    assert 0.01 <= nm["support_rotation_sigma_deg_median"] < 0.03
    assert set(nm["variance_factors"]) == {"support_position", "support_rotation"}
    # the factory calibration's errors are the prior of the corrections, and in the bounds
    assert cal.data["noise_model"]["intrinsics_sigma"]["cx_px"] == 1.0
    intr = cal.data["intrinsics"]
    assert intr["estimated"] and set(intr["parameters"]) == {"fx", "fy", "cx", "cy", "k1", "k2"}
    cx = intr["parameters"]["cx"]
    assert 0 < cx["sigma_1"] <= cx["prior_sigma_1"] == 1.0
    assert cx["corrected"] == pytest.approx(cx["given"] + cx["correction"])
    assert "camera model" in text and "cx" in text
    b = cal.bounds["reported"]
    assert np.linalg.norm(e[:3]) * 1e3 < 2 * b["position_norm_mm"]["p95_45"]
    assert np.degrees(np.linalg.norm(e[3:])) < 2 * b["angle_norm_deg"]["p95_45"]
    assert cal.bounds["exact_camera"]["angle_norm_deg"]["p95_45"] <= b["angle_norm_deg"]["p95_45"]
    # a camera stated exact: no corrections, narrower bounds
    code, text, err = run([s, "--no-report", "--intrinsics-sigma", "exact", "--out",
                           tmp_path / "exact.yaml"], capsys)
    assert code == 0, err
    exact = load_calibration(tmp_path / "exact.yaml")
    assert not exact.data["intrinsics"]["estimated"] and exact.data["noise_model"]["intrinsics_sigma"] is None
    assert run([s, "--intrinsics-sigma", "1,2,3"], capsys)[0] == 2


def test_the_rig_states_the_mocaps_systematic_error(rig, tmp_path):
    """The mocap's systematic error of a static body comes from the session's rig
    configuration (mocap.systematic_*), not from the simulator: the calibration uses and
    records the stated one; a session without dwell statistics (recorded before the dwell
    mean) says its poses are one sample each; a malformed value is refused by name."""
    from labrig.calibrate import load_inputs

    imgs, T_ws = rig.images, rig.T_world_support
    a = write_session(tmp_path / "a", imgs, T_ws, rig.markers_world)
    b = write_session(tmp_path / "b", imgs, T_ws, rig.markers_world,
                      rig_config={"mocap": {"systematic_rotation_deg": 0.2,
                                            "systematic_position_mm": 1.0}})
    ia, ib = load_inputs(a), load_inputs(b)
    assert ia.mocap_systematic == pytest.approx((1e-4, np.radians(0.01)))
    assert ib.mocap_systematic == pytest.approx((1e-3, np.radians(0.2)))
    assert any("support_dwell" in n for n in ia.notes)
    models = []
    for ses in (a, b):
        out = tmp_path / f"{ses.name}.yaml"
        assert main(["calibrate", str(ses), "--out", str(out)]) == 0
        models.append(load_calibration(out).data["noise_model"])
    assert models[0]["mocap_rotation_systematic_deg"] == pytest.approx(0.01)
    assert models[1]["mocap_rotation_systematic_deg"] == pytest.approx(0.2)
    assert models[1]["mocap_position_systematic_mm"] == pytest.approx(1.0)
    assert all(m["support_poses"].startswith("one mocap sample") for m in models)
    bad = write_session(tmp_path / "bad", imgs, T_ws, rig.markers_world,
                        rig_config={"mocap": {"systematic_rotation_deg": "small"}})
    with pytest.raises(Exception, match="systematic"):
        load_inputs(bad)


def test_out_is_a_file_and_nothing_is_overwritten_without_asking(tmp_path, rig, capsys):
    """--out a folder is a usage error (no ``.tmp`` left); an existing file, or a second run
    on the same session, is refused (exit 2, the file untouched) unless --overwrite."""
    s = write_session(tmp_path / "cal", rig.images, rig.T_world_support, rig.markers_world)
    folder = tmp_path / "outdir"
    folder.mkdir()
    code, out, err = run([s, "--out", folder, "--no-report"], capsys)
    assert code == 2 and "outdir" in err and "Traceback" not in err
    assert not (tmp_path / "outdir.tmp").exists() and not any(folder.iterdir())
    mine = tmp_path / "precious.yaml"
    mine.write_text("mine\n")
    code, out, err = run([s, "--out", mine, "--no-report"], capsys)
    assert code == 2 and "exists" in err and "--overwrite" in err
    assert mine.read_text() == "mine\n"
    assert run([s, "--no-report"], capsys)[0] == 0
    first = (s / "calibration.yaml").read_text()
    code, out, err = run([s, "--no-report", "--seed", "4"], capsys)
    assert code == 2 and "calibration.yaml exists" in err and "--overwrite" in err
    assert (s / "calibration.yaml").read_text() == first
    code, out, err = run([s, "--no-report", "--seed", "4", "--overwrite"], capsys)
    assert code == 0, err
    assert load_calibration(s / "calibration.yaml").status == "ok"
    # with --overwrite an earlier report's pictures are replaced, not mixed with the new ones
    rep = s / "calibration_report"
    rep.mkdir(exist_ok=True)
    (rep / "frame_999999.png").write_bytes(b"stale")
    code, out, err = run([s, "--seed", "4", "--overwrite"], capsys)
    assert code == 0, err
    assert not (rep / "frame_999999.png").exists() and (rep / "residuals.png").is_file()
    # an earlier report folder counts too: it is not mixed with a new one's images
    (tmp_path / "other_report").mkdir()
    (tmp_path / "other_report" / "residuals.png").write_bytes(b"old")
    code, out, err = run([s, "--out", tmp_path / "other.yaml"], capsys)
    assert code == 2 and "other_report" in err and not (tmp_path / "other.yaml").exists()
    # intrinsics: the same rule
    code, out, err = run(["--intrinsics", tmp_path, "--out", mine], capsys)
    assert code == 2 and "--overwrite" in err and mine.read_text() == "mine\n"


def test_run_calibration_itself_writes_over_nothing_without_overwrite(tmp_path, rig):
    """The Python API refuses what the CLI refuses (exit 2 there), before calibrating."""
    from labrig.calibrate import run_calibration, run_intrinsics
    from rigcore.errors import ConfigError

    s = write_session(tmp_path / "cal", rig.images, rig.T_world_support, rig.markers_world)
    mine = tmp_path / "precious.yaml"
    mine.write_text("mine\n")
    with pytest.raises(ConfigError, match="precious.yaml exists: .*--overwrite"):
        run_calibration(s, mine, report=False)
    with pytest.raises(ConfigError, match="precious.yaml exists"):
        run_intrinsics([tmp_path], mine, None)
    assert mine.read_text() == "mine\n"
    (tmp_path / "other_report").mkdir()
    (tmp_path / "other_report" / "residuals.png").write_bytes(b"old")
    with pytest.raises(ConfigError, match="other_report exists and is not empty"):
        run_calibration(s, tmp_path / "other.yaml")
    assert not (tmp_path / "other.yaml").exists()
    with pytest.raises(ConfigError, match="is a folder"):
        run_calibration(s, tmp_path / "other_report", report=False, overwrite=True)
    run = run_calibration(s, mine, report=False, overwrite=True)
    assert run.out_path == mine and load_calibration(mine).status == "ok"


def test_write_calibration_leaves_no_temporary_file(tmp_path, rig):
    from sessions.calibration_file import write_calibration

    folder = tmp_path / "calibration.yaml"
    folder.mkdir()
    data = {"T_support_cam": {"matrix": np.eye(4).tolist()},
            "covariance": {"matrix": (np.eye(6) * 1e-8).tolist()}}
    with pytest.raises(OSError):
        write_calibration(folder, data)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.yaml"]


def test_a_negative_seed_is_a_usage_error(tmp_path, rig, capsys):
    s = write_session(tmp_path / "cal", rig.images[:3], rig.T_world_support[:3], rig.markers_world)
    code, out, err = run([s, "--seed", "-5"], capsys)
    assert code == 2 and "--seed" in err and "Traceback" not in err
    assert not (s / "calibration.yaml").exists()


def test_an_unknown_charuco_dictionary_is_a_usage_error(tmp_path, capsys):
    (tmp_path / "imgs").mkdir()
    code, out, err = run(["--intrinsics", tmp_path / "imgs", "--board", "charuco",
                          "--dictionary", "NOPE"], capsys)
    assert code == 2 and "unknown ArUco dictionary 'NOPE'" in err and "DICT_5X5_100" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("cut", [True, False])
def test_a_calibration_set_that_lost_frames_is_refused(tmp_path, rig, capsys, cut):
    s = write_session(tmp_path / "cal", rig.images, rig.T_world_support, rig.markers_world)
    lines = (s / "frames.csv").read_bytes().split(b"\n")
    tail = lines[4][:20] if cut else b""  # 3 of 6 rows, then half a row or nothing
    (s / "frames.csv").write_bytes(b"\n".join(lines[:4]) + b"\n" + tail)
    code, out, err = run([s, "--no-report"], capsys)
    assert code == 1
    assert "Traceback" not in err and "T_support_cam from" not in out
    if cut:
        assert "frames.csv:5: error: last line is incomplete" in err
    assert "frames.csv: error: holds 3 readable frames but the session was closed with 6" in err
    assert f"run 'labrig check {s}'" in err and "--force" in err
    assert not (s / "calibration.yaml").exists()
