"""The whole calibration on simulated sessions, and every bad-input case."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import sim_rig

from calibration.markers import MarkerDetections, detect_markers
from calibration.pipeline import calibrate
from calibration.solve import error_vector
from rigcore import geometry as g


@pytest.fixture(scope="module")
def dets(rendered_rig):
    return [detect_markers(im, rendered_rig.camera) for im in rendered_rig.images]


def _check_recovered(res, rig):
    assert res.success, res.problems
    e = error_vector(res.T_support_cam, rig.truth_T_support_cam)
    assert np.linalg.norm(e[:3]) < 1e-3
    assert np.degrees(np.linalg.norm(e[3:])) < 0.05
    # the truth lies within a generous multiple of the reported bounds
    b = res.bounds["reported"]
    assert np.linalg.norm(e[:3]) < 3 * b["position_norm"][1]


@pytest.mark.parametrize("with_prior", [True, False])
def test_recovers_hidden_T_support_cam(rendered_rig, dets, with_prior):
    prior = g.translation([0.0, 0.05, -0.03]) if with_prior else None
    res = calibrate(None, rendered_rig.T_world_support, rendered_rig.markers_world,
                    rendered_rig.camera, prior, rng=0, detections=dets)
    _check_recovered(res, rendered_rig)
    assert all(rep.used for rep in res.images)


def test_image_without_markers_is_a_problem(rendered_rig, dets):
    d = list(dets)
    d[2] = MarkerDetections.empty()
    res = calibrate(None, rendered_rig.T_world_support, rendered_rig.markers_world,
                    rendered_rig.camera, None, rng=0, detections=d)
    assert not res.success and res.has_transform
    assert any("image 2: no markers found" in p for p in res.problems)
    assert not res.images[2].used


def test_too_few_usable_images(rendered_rig, dets):
    d = [dets[0], dets[1]] + [MarkerDetections.empty()] * (len(dets) - 2)
    res = calibrate(None, rendered_rig.T_world_support, rendered_rig.markers_world,
                    rendered_rig.camera, None, rng=0, detections=d)
    assert not res.success and not res.has_transform
    assert any("too few usable images" in p for p in res.problems)


def test_degenerate_marker_field(rendered_rig, dets):
    X = rendered_rig.markers_world.copy()
    X[:] = X[0] + np.outer(np.linspace(0, 1, len(X)), [0.3, 0.0, 0.1])
    res = calibrate(None, rendered_rig.T_world_support, X, rendered_rig.camera, None, rng=0,
                    detections=dets)
    assert not res.success and any("degenerate geometry" in p for p in res.problems)


def test_ambiguous_association():
    # a symmetric (square, planar) field seen head-on: rotations by 90 deg explain it equally
    rig = sim_rig(seed=2, n_images=4, render=False)
    c = rig.truth_T_support_cam
    T_cw0 = g.invert(rig.truth_T_world_support[0] @ c)
    grid = np.array([[x, y, 0.0] for x in (-0.2, 0.0, 0.2) for y in (-0.2, 0.0, 0.2)])
    X = g.transform_points(g.invert(T_cw0), grid + [0, 0, 1.6])
    dets = []
    for Tws in rig.truth_T_world_support:
        uv = rig.camera.project(g.transform_points(g.invert(Tws @ c), X))
        z = np.zeros(len(uv))
        dets.append(MarkerDetections(uv, uv.copy(), z + 6, z + 200, z + 100, z + 1, z))
    res = calibrate(None, rig.T_world_support, X, rig.camera, None, rng=0, detections=dets)
    assert not res.success
    assert any("ambiguous" in p for p in res.problems)


def test_bad_shapes(rendered_rig, dets):
    with pytest.raises(ValueError):
        calibrate(None, rendered_rig.T_world_support[:3], rendered_rig.markers_world,
                  rendered_rig.camera, detections=dets)
    with pytest.raises(ValueError, match="images or detections"):
        calibrate(None, rendered_rig.T_world_support, rendered_rig.markers_world, rendered_rig.camera)
