"""Ground truth T_cam_model from mocap poses, and the simulator's hidden truths."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sessionkit import CAMERA, pose_cols

from rigcore import geometry as g
from sessions import SessionWriter, open_session, validate_session
from sessions.groundtruth import ground_truth_T_cam_model, session_ground_truth
from sessions.truth import read_truth


def random_T(r: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    return g.from_rotvec(r.normal(0, 1.5, 3), r.normal(0, scale, 3))


def scene(seed: int, n: int):
    """Camera and model placed directly in the world; mocap poses derived from them."""
    r = np.random.default_rng(seed)
    T_support_cam, T_target_model = random_T(r, 0.1), random_T(r, 0.05)
    T_world_cam = np.stack([random_T(r) for _ in range(n)])
    T_world_model = np.stack([random_T(r) for _ in range(n)])
    T_world_support = T_world_cam @ g.invert(T_support_cam)
    T_world_target = T_world_model @ g.invert(T_target_model)
    expected = g.invert(T_world_cam) @ T_world_model
    return T_world_support, T_world_target, T_support_cam, T_target_model, expected, T_world_model, T_world_cam


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 5))
def test_chain_gives_the_model_in_the_camera(seed, n):
    Ws, Wt, Tsc, Ttm, expected, T_world_model, T_world_cam = scene(seed, n)
    got = ground_truth_T_cam_model(Ws, Wt, Tsc, Ttm)
    assert got.shape == (n, 4, 4)
    np.testing.assert_allclose(got, expected, atol=1e-9)
    # a model point seen through the chain lands where the camera sees it in the world
    p_model = np.array([0.05, -0.05, 0.1135])
    for k in range(n):
        p_world = g.transform_points(T_world_model[k], p_model)
        np.testing.assert_allclose(g.transform_points(got[k], p_model),
                                   g.transform_points(g.invert(T_world_cam[k]), p_world), atol=1e-9)


def test_chain_single_pose_and_misuse():
    Ws, Wt, Tsc, Ttm, expected, *_ = scene(3, 1)
    np.testing.assert_allclose(ground_truth_T_cam_model(Ws[0], Wt[0], Tsc, Ttm), expected[0], atol=1e-9)
    with pytest.raises(ValueError):
        ground_truth_T_cam_model(np.zeros((2, 3, 3)), Wt, Tsc, Ttm)
    with pytest.raises(ValueError, match="2 support poses for 3"):
        ground_truth_T_cam_model(np.tile(Ws[0], (2, 1, 1)), np.tile(Wt[0], (3, 1, 1)), Tsc, Ttm)
    bad = Ws.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        ground_truth_T_cam_model(bad, Wt, Tsc, Ttm)


def test_session_ground_truth_from_the_frames_table(tmp_path):
    n = 6
    Ws, Wt, Tsc, Ttm, expected, *_ = scene(11, n)
    with SessionWriter.create(tmp_path / "s", {"kind": "sweep", "camera": CAMERA}) as w:
        for k in range(n):
            w.append_frame({"index": k, "nominal_angle_deg": float(k), "trigger_host_time_s": float(k),
                            **pose_cols("target", Wt[k]), "target_valid": k != 2,
                            **pose_cols("support", Ws[k]), "support_valid": k != 4})
    T, valid = session_ground_truth(open_session(tmp_path / "s"), Tsc, Ttm)
    assert list(valid) == [True, True, False, True, False, True]
    np.testing.assert_allclose(T[valid], expected[valid], atol=1e-9)
    np.testing.assert_array_equal(T[~valid], np.tile(np.eye(4), (2, 1, 1)))


def test_truths_round_trip_and_stay_out_of_the_processing_reader(tmp_path):
    Ws, Wt, Tsc, Ttm, expected, *_ = scene(5, 3)
    truths = {"T_support_cam": Tsc, "camera_true": CAMERA.to_dict(), "seed": np.int64(7)}
    with SessionWriter.create(tmp_path / "s", {"kind": "sweep", "camera": CAMERA}) as w:
        assert w.write_truth("world", truths) == "truth/world.yaml"
        tt = w.truth_table("frames")
        for k in range(3):
            w.append_frame({"index": k, "nominal_angle_deg": 0.84 * k, "trigger_host_time_s": float(k)})
            tt.append({"index": k, "camera_frame_counter": 30 * k, "exposure_time_s": 0.5 * k,
                       "angle_deg": 0.84 * k, **pose_cols("", expected[k])})
    tr = read_truth(tmp_path / "s")
    np.testing.assert_array_equal(tr.transform("T_support_cam"), Tsc)
    assert tr.world["seed"] == 7 and tr.world["camera_true"] == CAMERA.to_dict()
    idx, T = tr.T_cam_model()
    assert list(idx) == [0, 1, 2]
    np.testing.assert_allclose(T, expected, atol=1e-12)
    assert list(tr.frames["camera_frame_counter"]) == [0, 30, 60]
    s = open_session(tmp_path / "s")
    assert "frames" not in s.stream_names() and not hasattr(s, "truth")
    r = validate_session(tmp_path / "s")
    assert r.ok and not r.problems, str(r)
    # processing code importing sessions does not even load the truth reader
    code = "import sys, sessions, sessions.reader, sessions.groundtruth; print('sessions.truth' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_simulated_world_agrees_with_the_chain():
    world = pytest.importorskip("drivers.world")
    try:
        w = world.SimWorld.create(seed=3, clock=world.ManualClock())
    except ImportError as e:  # the target model of the base layer is not there yet
        pytest.skip(str(e))
    G = w.geometry
    T_tm = np.asarray(getattr(w.target_nominal, "T_target_model", np.eye(4)))
    for t in (0.0, 1.0):
        got = ground_truth_T_cam_model(w.T_world_support(t), w.T_world_target(t), G.T_support_cam, T_tm)
        np.testing.assert_allclose(got, w.T_cam_model(t), atol=1e-12)
