"""The evaluation report: self-contained HTML, PNG figures, table, confidence, overlays."""

from __future__ import annotations

import re
import shutil

import cv2
import numpy as np
import pytest
from processkit import CAMERA, extra_methods, make_sweep_session

from labrig import process as P
from labrig.report import build_report, draw_wireframe, pick_typical
from rigcore import geometry as g
from rigcore.errors import CalibrationError
from rigcore.target import load_target

OPTS = {"markers": {"min_markers": 3}}


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    root = tmp_path_factory.mktemp("r")
    d = make_sweep_session(root / "sweep", n=36, step_deg=10.0, untracked=(4,))
    with extra_methods():
        P.process_session(d.path, "markers", executor="serial", options=OPTS, progress=False)
    return d


def test_report_is_self_contained_with_the_figures_as_png(processed, tmp_path):
    rep = build_report(processed.path, tmp_path / "rep", calibration=processed.T_support_cam)
    assert set(rep.figures) == {"errors_vs_angle", "cdf", "confidence", "overlays_markers"}
    for name, p in rep.figures.items():
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape[0] > 100, name
    text = rep.html.read_text()
    embedded = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(embedded) == len(rep.figures)
    # nothing is fetched from elsewhere: every src is embedded data
    assert len(re.findall(r'src="', text)) == len(embedded)
    import base64

    assert base64.b64decode(embedded[0]) == rep.figures["errors_vs_angle"].read_bytes()
    # the comparison table and the confidence section
    assert "markers (ours)" in text and "Chiodini" in text and "precision" in text
    s = rep.evaluation.methods["markers"].summary
    assert f"{s.success_rate * 100:.1f} %" in rep.table
    assert (tmp_path / "rep" / "table.txt").read_text().startswith("quantity")
    import yaml

    summ = yaml.safe_load((tmp_path / "rep" / "summary.yaml").read_text())
    assert summ["methods"]["markers"]["n_success"] == s.n_success
    assert summ["methods"]["markers"]["n_no_truth"] == 1
    conf = summ["methods"]["markers"]["confidence"]
    assert set(conf) == {"quality signals", "quality signals + neighbour agreement"}
    assert all("alternate" in c["how"] for c in conf.values())
    assert set(rep.confidence) == {"markers", "markers + neighbours"}


def test_report_needs_a_calibration(processed, tmp_path):
    with pytest.raises(CalibrationError, match="--calibration"):
        build_report(processed.path, tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_confidence_threshold_from_other_sessions(processed, tmp_path):
    from labrig.report import session_confidence

    other = tmp_path / "other"
    shutil.copytree(processed.path, other)
    ev = P.evaluate_session(processed.path, processed.T_support_cam)
    train = P.evaluate_session(other, processed.T_support_cam)
    both = session_confidence(ev, [train])
    assert set(both) == {"markers", "markers + neighbours"}
    c = both["markers"]
    assert "1 other session" in c.how and len(c.models) == 1
    fe = ev.methods["markers"].errors
    assert len(c.scores) == int(fe.evaluated.sum())
    assert not c.confident[~fe.returned[fe.evaluated]].any()
    # trained on identical frames, the model scores them as it scored its training set
    m = c.models[0]
    assert m.train["frames"] == int(fe.evaluated.sum())
    np.testing.assert_equal([c.result.precision, c.result.recall],
                            [m.train["precision"], m.train["recall"]])


def test_several_training_sessions_choose_the_threshold_session_by_session(processed, tmp_path):
    from labrig.report import session_confidence

    ev = P.evaluate_session(processed.path, processed.T_support_cam)
    trains = []
    for name in ("a", "b"):
        shutil.copytree(processed.path, tmp_path / name)
        trains.append(P.evaluate_session(tmp_path / name, processed.T_support_cam))
    c = session_confidence(ev, trains, sequence=False)["markers"]
    m = c.models[0]
    # two sessions: each scored by a model of the other, the threshold met in the most
    assert m.train["rule"] == "groups" and "2 other session(s)" in c.how
    assert "in the most training sessions" in c.how
    # the score stays a probability of success; confident = score at the threshold
    assert ((c.scores >= 0) & (c.scores <= 1)).all()
    np.testing.assert_array_equal(c.confident, c.scores >= m.threshold)


def test_typical_frames_are_successes_and_failures(processed):
    ev = P.evaluate_session(processed.path, processed.T_support_cam)
    me = ev.methods["markers"]
    good, bad = pick_typical(me, 2)
    assert good and all(me.errors.success[k] for k in good)
    assert bad and not any(me.errors.success[k] for k in bad)


def test_wireframe_is_drawn_where_the_model_projects():
    model = load_target("cubesat_2u")
    T = g.compose(g.translation([0.0, 0.0, 1.6]), g.rot_x(0.4), g.rot_y(0.3))
    W, H = CAMERA.size
    img = np.zeros((H, W, 3), np.uint8)
    draw_wireframe(img, model, T, CAMERA, (0, 255, 0))
    ends = CAMERA.project(g.transform_points(T, model.segments.reshape(-1, 3)))
    drawn = img[..., 1] > 0
    assert drawn.any()
    # every segment end point has drawn pixels within 2 px
    for u, v in ends:
        ui, vi = int(round(u)), int(round(v))
        assert drawn[max(vi - 2, 0):vi + 3, max(ui - 2, 0):ui + 3].any()
    # and nothing far from the projected model
    vv, uu = np.nonzero(drawn)
    assert uu.min() >= ends[:, 0].min() - 3 and uu.max() <= ends[:, 0].max() + 3
    # a pose behind the camera draws nothing
    img2 = np.zeros_like(img)
    draw_wireframe(img2, model, g.translation([0, 0, -1.6]), CAMERA, (0, 255, 0))
    assert not img2.any()


def test_command_line(processed, tmp_path):
    from labrig.cli import main
    from sessions.calibration_file import write_calibration

    cal = write_calibration(tmp_path / "cal.yaml", {
        "T_support_cam": {"matrix": processed.T_support_cam.tolist()},
        "covariance": {"matrix": np.eye(6).tolist()}})
    out = tmp_path / "rep"
    assert main(["report", str(processed.path), "--calibration", str(cal), "--out", str(out),
                 "--max-position-error-cm", "5"]) == 0
    assert (out / "report.html").exists()
    assert "E_T &lt; 5 cm" in (out / "report.html").read_text()
    assert main(["report", str(processed.path), "--out", str(tmp_path / "x")]) == 1  # no calibration


def test_out_takes_only_a_new_folder_or_an_earlier_report(processed, tmp_path, capsys):
    """--out refuses a folder of other work, a session, or a place inside the session
    (exit 2, nothing written there); an earlier report's folder is replaced."""
    from labrig.cli import main
    from sessions.calibration_file import write_calibration

    cal = write_calibration(tmp_path / "cal.yaml", {
        "T_support_cam": {"matrix": processed.T_support_cam.tolist()},
        "covariance": {"matrix": np.eye(6).tolist()}})
    before = sorted(p.name for p in processed.path.iterdir())

    def report(out):
        rc = main(["report", str(processed.path), "--calibration", str(cal), "--out", str(out)])
        return rc, capsys.readouterr().err

    rc, err = report(processed.path)
    assert rc == 2 and "inside the session" in err
    rc, err = report(processed.path / "results" / "rep")
    assert rc == 2 and "inside the session" in err
    other = tmp_path / "other"
    shutil.copytree(processed.path, other)  # a session elsewhere
    rc, err = report(other)
    assert rc == 2 and "not an earlier report" in err and not (other / "report.html").exists()
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("precious")
    rc, err = report(busy)
    assert rc == 2 and "not empty" in err and sorted(p.name for p in busy.iterdir()) == ["keep.txt"]
    assert sorted(p.name for p in processed.path.iterdir()) == before
    rep = tmp_path / "rep"
    assert report(rep)[0] == 0
    first = (rep / "summary.yaml").stat().st_mtime_ns
    # a plot left by the earlier report (a method this one has not) and an edited summary
    (rep / "overlays_gone.png").write_bytes(b"stale")
    (rep / "summary.yaml").write_text((rep / "summary.yaml").read_text() + "# edited\n")
    rc, err = report(rep)  # an earlier report: replaced
    assert rc == 0, err
    assert (rep / "summary.yaml").stat().st_mtime_ns >= first and (rep / "report.html").is_file()
    assert not (rep / "overlays_gone.png").exists()
    assert "# edited" not in (rep / "summary.yaml").read_text()


@pytest.mark.parametrize("option,value", [("--target-precision", "nan"),
                                          ("--max-position-error-cm", "nan"),
                                          ("--max-position-error-cm", "inf"),
                                          ("--max-rotation-error-deg", "inf")])
def test_non_finite_bounds_are_usage_errors(processed, tmp_path, capsys, option, value):
    from labrig.cli import main

    rc = main(["report", str(processed.path), "--out", str(tmp_path / "r"), option, value])
    err = capsys.readouterr().err
    assert rc == 2 and option in err and "finite" in err and not (tmp_path / "r").exists()


def test_training_on_the_session_reported_is_refused(processed, tmp_path, capsys):
    """The confidence is judged out of sample (README, the report's module docstring):
    --train with the session itself would report in-sample figures."""
    from labrig.cli import main

    rc = main(["report", str(processed.path), "--out", str(tmp_path / "r"),
               "--train", str(processed.path)])
    err = capsys.readouterr().err
    assert rc == 2 and "--train" in err and "in-sample" in err and not (tmp_path / "r").exists()


def test_build_report_itself_refuses_in_sample_training_and_a_folder_in_the_session(
        processed, tmp_path):
    """The Python API refuses what the CLI refuses (exit 2 there): a --train session that is
    the session reported, a report folder inside the session or holding other work."""
    from rigcore.errors import ConfigError

    before = sorted(p.name for p in processed.path.iterdir())
    with pytest.raises(ConfigError, match="in-sample"):
        build_report(processed.path, tmp_path / "r", calibration=processed.T_support_cam,
                     train_sessions=[processed.path])
    assert not (tmp_path / "r").exists()
    with pytest.raises(ConfigError, match="inside the session"):
        build_report(processed.path, processed.path / "rep", calibration=processed.T_support_cam)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not an earlier report"):
        build_report(processed.path, busy, calibration=processed.T_support_cam)
    assert sorted(p.name for p in busy.iterdir()) == ["notes.txt"]
    assert sorted(p.name for p in processed.path.iterdir()) == before
