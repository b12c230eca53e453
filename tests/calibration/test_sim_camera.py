"""The calibration on images of the simulated ZED (``drivers.camera.sim``), not the synthetic renderer.

The simulated camera draws the calibration scene its own way (exact ray-sphere
coverage, the lab's clutter, the dimmed target with its own retro-reflective
markers that are not part of the field, vignetting, sensor noise); the pipeline
must find the field's markers among them and recover the world's hidden
``T_support_cam``.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import simcam_rig

from calibration.markers import detect_markers
from calibration.pipeline import calibrate
from calibration.solve import error_vector
from rigcore import geometry as g


@pytest.fixture(scope="module")
def simcam():
    return simcam_rig(seed=4, n_images=6)


@pytest.mark.parametrize("with_prior", [True, False])
def test_recovers_the_worlds_T_support_cam_from_simulated_zed_images(simcam, with_prior):
    rig, world = simcam
    if with_prior:  # from the images, starting from the nominal bracket
        res = calibrate(rig.images, rig.T_world_support, rig.markers_world, rig.camera,
                        g.translation([0.0, 0.05, -0.03]), rng=1)
    else:  # the same images' detections, with the prior-less P3P search
        dets = [detect_markers(im, rig.camera) for im in rig.images]
        res = calibrate(None, rig.T_world_support, rig.markers_world, rig.camera, None, rng=1,
                        detections=dets)
    assert res.success, res.problems
    assert all(rep.used for rep in res.images)
    e = error_vector(res.T_support_cam, world.geometry.T_support_cam)
    assert np.linalg.norm(e[:3]) < 1e-3 and np.degrees(np.linalg.norm(e[3:])) < 0.05, e
    b = res.bounds["reported"]
    assert np.linalg.norm(e[:3]) < 3 * b["position_norm"][1]
    assert np.linalg.norm(e[3:]) < 3 * b["angle_norm"][1]
    # the target's own markers are detected too, and left unmatched
    for rep in res.images:
        assert rep.n_detections > rep.n_matched >= 6
        field = rep.marker_index[rep.marker_index >= 0]
        assert len(set(field.tolist())) == len(field)
    assert res.residual_stats["rms_px"] < 0.1
