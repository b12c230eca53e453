"""``import labrig``: cheap, and it exposes what a notebook needs; docs/examples run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from processkit import extra_methods, make_sweep_session

import labrig
from labrig import process as P
from sessions.calibration_file import record_session_calibration, write_calibration

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "docs" / "examples"


def test_import_labrig_loads_nothing_heavy():
    code = ("import sys, labrig; heavy = [m for m in ('numpy', 'pandas', 'cv2', 'click', "
            "'drivers', 'sessions', 'labrig.cli') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_front_door_name_resolves():
    for name in labrig.__all__:
        assert getattr(labrig, name) is not None, name
    assert set(labrig._LAZY) <= set(dir(labrig))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        labrig.nope  # noqa: B018


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """A tiny simulated sweep, processed, with its calibration recorded."""
    root = tmp_path_factory.mktemp("front")
    d = make_sweep_session(root / "sweep", n=6, step_deg=60.0)
    with extra_methods():
        P.process_session(d.path, "markers", executor="serial",
                          options={"markers": {"min_markers": 3}}, progress=False)
    cal = write_calibration(root / "calibration.yaml", {
        "T_support_cam": {"matrix": d.T_support_cam.tolist()},
        "covariance": {"matrix": (np.eye(6) * 1e-8).tolist()}})
    record_session_calibration(d.path, cal)
    return d


def test_a_notebook_session(processed):
    s = labrig.open_session(processed.path)
    assert isinstance(s.frames, pd.DataFrame) and len(s.frames) == 6
    df = labrig.errors_table(s)
    assert list(df["index"]) == list(s.frames["index"]) and set(df["method"]) == {"markers"}
    ev = labrig.evaluate_session(processed.path)  # the calibration recorded in it
    summary = ev.methods["markers"].summary
    assert df["success"].sum() == summary.n_success
    judged = df["returned"] & df["truth_valid"]
    assert judged.any() and np.isfinite(df.loc[judged, "position_error_m"]).all()
    assert df.loc[~judged, "position_error_m"].isna().all()
    assert (df.loc[df["success"], "rotation_error_deg"] < 10).all()
    assert labrig.load_calibration(processed.path / "results" / "calibration.yaml").status == "ok"
    assert len(labrig.load_target("cubesat_2u").segments) > 0


def test_the_notebook_initializer_uses_the_processing_camera(processed, tmp_path):
    """labrig.initializer and labrig.overlay see the camera model labrig process runs with:
    a calibration's corrected intrinsics once it is recorded in the session."""
    import dataclasses
    import shutil

    from processkit import CAMERA

    from labrig import api

    d = tmp_path / "sweep"
    shutil.copytree(processed.path, d)
    assert api.initializer("svd", d).camera == CAMERA
    fixed = dataclasses.replace(CAMERA, fx=CAMERA.fx + 2.5, cx=CAMERA.cx - 1.25)
    cal = write_calibration(tmp_path / "cal.yaml", {
        "T_support_cam": {"matrix": processed.T_support_cam.tolist()},
        "covariance": {"matrix": (np.eye(6) * 1e-8).tolist()},
        "intrinsics": {"estimated": True, "camera_corrected": fixed.to_dict()}})
    record_session_calibration(d, cal)
    assert api.initializer("svd", d).camera == fixed
    assert api.initializer("svd", d, camera=CAMERA).camera == CAMERA
    # the overlay draws through the same model: a pose straight ahead lands on (cx, cy)
    img = np.zeros((CAMERA.height, CAMERA.width), np.uint8)
    T = np.eye(4)
    T[2, 3] = 1.6
    a = api.overlay(img, processed.path, T)
    b = api.overlay(img, d, T)
    assert a.shape == (CAMERA.height, CAMERA.width, 3) and not np.array_equal(a, b)
    from labrig.report import draw_wireframe

    grey = np.repeat(img[:, :, None], 3, axis=2)
    model = P.nominal_model(labrig.open_session(d))
    np.testing.assert_array_equal(b, draw_wireframe(grey.copy(), model, T, fixed, (0, 255, 0), 2))
    np.testing.assert_array_equal(a, draw_wireframe(grey.copy(), model, T, CAMERA, (0, 255, 0), 2))


def _run(script: str, *args: str) -> str:
    out = subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True,
                         text=True, timeout=240, env={"MPLBACKEND": "Agg", **__import__("os").environ})
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_example_one_frame(processed, tmp_path):
    out = _run("one_frame.py", str(processed.path), "--index", "1", "--method", "svd",
               "--out", str(tmp_path / "overlay.png"))
    assert "frame 1: stage angle 60.0" in out and "svd: " in out
    # a pose is compared with the ground truth the session's calibration gives
    assert "error against the ground truth" in out or "svd: no pose: " in out
    assert (tmp_path / "overlay.png").stat().st_size > 1000


def test_example_session_errors(processed, tmp_path):
    out = _run("session_errors.py", str(processed.path), "--csv", str(tmp_path / "e.csv"))
    assert "markers: success" in out
    df = pd.read_csv(tmp_path / "e.csv")
    assert {"position_error_m", "rotation_error_deg", "reason"} <= set(df.columns)
