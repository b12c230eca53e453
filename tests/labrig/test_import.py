"""``labrig import``: a small generated data set becomes a session that evaluates as such."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from processkit import CAMERA, _shade, extra_methods

from labrig import process as P
from labrig.importer import import_dataset, read_dataset
from rigcore import geometry as g
from rigcore.errors import DataError, SessionError
from rigcore.render import render
from rigcore.target import as_built, load_target
from sessions import open_session, validate_session
from sessions.groundtruth import session_ground_truth

HEADER = "image,x_m,y_m,z_m,qx,qy,qz,qw,angle_deg\n"


def _poses(n: int) -> list[np.ndarray]:
    """Seen from the side, the target turning about the camera's vertical axis."""
    return [g.compose(g.translation([0.0, 0.0, 1.5]), g.rot_x(math.radians(100)),
                      g.rot_z(math.radians(40 * k))) for k in range(n)]


def make_dataset(root: Path, n: int = 5, no_truth: tuple[int, ...] = (2,), jpeg: tuple[int, ...] = (1,)):
    """An external data set in the documented layout, rendered at known poses."""
    model = load_target("cubesat_2u")
    built = as_built(model, 3)
    (root / "images" / "sub").mkdir(parents=True)
    (root / "camera.yaml").write_text(yaml.safe_dump({"camera": CAMERA.to_dict()}))
    rng = np.random.default_rng(0)
    lines = [HEADER]
    poses = _poses(n)
    for k, T in enumerate(poses):
        res = render(built.vertices, built.faces, T @ g.invert(model.T_target_model)
                     @ built.T_target_model, CAMERA, outputs=("face_id",), cull_backfaces=True)
        img = cv2.cvtColor(_shade(built, res, rng), cv2.COLOR_GRAY2BGR)
        name = f"images/sub/view{k}.jpg" if k in jpeg else f"images/view{k}.png"
        cv2.imwrite(str(root / name), img)
        if k in no_truth:
            lines.append(f"{name},,,,,,,,{10.0 * k}\n")
        else:
            t, q = g.to_quat_xyzw(T)
            lines.append(",".join([name, *(repr(float(v)) for v in [*t, *q]), str(10.0 * k)]) + "\n")
    (root / "poses.csv").write_text("".join(lines))
    return poses


def test_import_round_trips_the_ground_truth(tmp_path):
    poses = make_dataset(tmp_path / "ds")
    s = import_dataset(tmp_path / "ds", tmp_path / "sess")
    # no prior unless one is given: never one made from the ground truth
    assert (s.frames, s.with_truth, s.range_prior_mm) == (5, 4, None)
    assert validate_session(tmp_path / "sess").ok
    sess = open_session(tmp_path / "sess")
    assert sess.meta.kind == "imported" and sess.camera_model() == CAMERA
    assert sess.rig_config().acquisition.range_prior_mm is None
    assert P.range_prior_m(sess) is None
    # the evaluation's chain gives back the data set's T_cam_model exactly
    T_sc, source = P.session_T_support_cam(sess)
    assert source == "recorded in the session" and np.array_equal(T_sc, np.eye(4))
    T, valid = session_ground_truth(sess, T_sc, load_target("cubesat_2u").T_target_model)
    assert valid.tolist() == [True, True, False, True, True]
    for k in (0, 1, 3, 4):
        assert np.allclose(T[k], poses[k], atol=1e-12)
    assert "target_untracked" in sess.frames["flags"][2]
    assert sess.frames["angle_deg"].tolist() == [0.0, 10.0, 20.0, 30.0, 40.0]
    # images kept pixel for pixel (the JPEG as decoded), and where they came from
    src = cv2.imread(str(tmp_path / "ds" / "images" / "sub" / "view1.jpg"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(sess.image(1), src)
    assert sess.stream("source_images")["file"].tolist()[1] == "images/sub/view1.jpg"


def test_imported_session_is_processed_and_evaluated_without_a_calibration_file(tmp_path):
    make_dataset(tmp_path / "ds", n=5)
    import_dataset(tmp_path / "ds", tmp_path / "sess", range_prior_mm=1600)
    with extra_methods():
        P.process_session(tmp_path / "sess", "markers", executor="serial",
                          options={"markers": {"min_markers": 3}}, progress=False)
    ev = P.evaluate_session(tmp_path / "sess")
    me = ev.methods["markers"]
    assert me.summary.n_frames == 4 and me.summary.n_no_truth == 1
    assert ev.methods["markers"].run["params"]["range_prior_m"] == pytest.approx(1.6)
    # a pose found from four or more markers is right to within centimetres
    four = (me.quality["n_markers"].to_numpy() >= 4) & me.errors.compared
    assert four.any()
    assert (me.errors.position_error_m[four] < 0.05).all()
    assert np.degrees(me.errors.rotation_error_rad[four]).max() < 5


def test_bad_data_sets_are_refused_listing_every_problem(tmp_path):
    make_dataset(tmp_path / "ds", n=3, no_truth=(), jpeg=())
    p = tmp_path / "ds" / "poses.csv"
    lines = p.read_text().splitlines(keepends=True)
    lines[1] = lines[1].replace("images/view0.png", "missing.png")
    lines[2] = "images/view1.png,0,0,1.5,0,0,0,2,\n"        # quaternion norm 2
    lines[3] = "images/view2.png,0,0,abc,0,0,0,1,\n"
    lines.append("../outside.png,0,0,1.5,0,0,0,1,\n")
    lines.append("images/view1.png,,,,,,,,\n")
    p.write_text("".join(lines))
    with pytest.raises(DataError) as e:
        import_dataset(tmp_path / "ds", tmp_path / "sess")
    msg = str(e.value)
    assert "line 2: image missing.png not found" in msg
    assert "line 3: the quaternion" in msg and "norm 2" in msg
    assert "line 4: the pose must be seven numbers" in msg
    assert "line 5: image ../outside.png lies outside" in msg
    assert "line 6: image images/view1.png is already on line 3" in msg
    assert "5 problem(s), nothing was imported" in msg
    assert not (tmp_path / "sess").exists()
    p.write_text("image,x,y\n")
    with pytest.raises(DataError, match="header lacks"):
        read_dataset(tmp_path / "ds")
    (tmp_path / "ds" / "camera.yaml").write_text("fx: 100\n")
    with pytest.raises(DataError, match="missing"):
        read_dataset(tmp_path / "ds")
    with pytest.raises(DataError, match="does not exist"):
        read_dataset(tmp_path / "nowhere")


@pytest.mark.parametrize("bad", ["size", "undecodable"])
def test_a_bad_image_imports_nothing(tmp_path, bad):
    """An image of another size than camera.yaml's, or one that does not decode, is found
    while importing: the import stops (DataError, exit 1) and removes what it wrote, so a
    rerun after the fix goes through (it left a 0-2 frame 'interrupted' session before)."""
    from labrig.cli import main

    make_dataset(tmp_path / "ds", n=3, no_truth=(), jpeg=())
    view2 = tmp_path / "ds" / "images" / "view2.png"
    good = view2.read_bytes()
    if bad == "size":
        cv2.imwrite(str(view2), np.zeros((10, 10), np.uint8))
        match = "line 4: image images/view2.png is 10x10 but camera.yaml says 640x360"
    else:
        view2.write_bytes(b"not a PNG")
        match = "line 4: image images/view2.png cannot be decoded"
    with pytest.raises(DataError, match=match):
        import_dataset(tmp_path / "ds", tmp_path / "sess")
    assert not (tmp_path / "sess").exists()
    empty = tmp_path / "empty"
    empty.mkdir()  # an empty folder given: it stays, empty
    assert main(["import", str(tmp_path / "ds"), "--out", str(empty)]) == 1
    assert empty.is_dir() and not any(empty.iterdir())
    busy = tmp_path / "busy"  # a folder that is not empty is refused, and kept as it was
    busy.mkdir()
    (busy / "keep.txt").write_text("precious")
    with pytest.raises(SessionError, match="not empty"):
        import_dataset(tmp_path / "ds", busy)
    assert sorted(p.name for p in busy.iterdir()) == ["keep.txt"]
    view2.write_bytes(good)
    assert main(["import", str(tmp_path / "ds"), "--out", str(empty)]) == 0
    assert len(open_session(empty)) == 3


def test_a_data_set_without_camera_yaml_is_bad_data(tmp_path, capsys):
    from labrig.cli import main

    make_dataset(tmp_path / "ds", n=2, no_truth=(), jpeg=())
    (tmp_path / "ds" / "camera.yaml").unlink()
    assert main(["import", str(tmp_path / "ds"), "--out", str(tmp_path / "sess")]) == 1
    err = capsys.readouterr().err
    assert "has no camera.yaml" in err and "fx, fy, cx, cy" in err and "width, height" in err
    assert not (tmp_path / "sess").exists()
    (tmp_path / "ds" / "camera.yaml").write_text("fx: 1\nfx: 2\n")  # a key twice: bad data too
    assert main(["import", str(tmp_path / "ds"), "--out", str(tmp_path / "sess")]) == 1
    assert "duplicate key" in capsys.readouterr().err


def test_command_line(tmp_path):
    from labrig.cli import main

    make_dataset(tmp_path / "ds", n=2, no_truth=(), jpeg=())
    assert main(["import", str(tmp_path / "ds"), "--out", str(tmp_path / "sess"),
                 "--range-prior-mm", "1400"]) == 0
    assert open_session(tmp_path / "sess").rig_config().acquisition.range_prior_mm == 1400
    assert main(["import", str(tmp_path / "ds"), "--out", str(tmp_path / "sess")]) == 2
