"""The stage attribution of ``bench/diagnose.py`` names the stage a frame was lost at.

Known outcomes on one frame of the built-in simulated sweep (world seed 0, 1.63 m): the
true pose is "right"; the true pose moved 50 cm along the optical axis is a wrong position
in the target's own region; the true pose turned 180 deg about the model's z axis is a
symmetric flip; no pose with the truth where the image shows the target is a rejected fit;
and no pose with a "truth" 60 cm to the side, where no ROI candidate is, is lost at the
ROI. The silhouette overlap is high at the true pose and nil 30 cm beside it, and the
placement probe finds a right pose from the true place and none from 30 cm beside it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from poseinit.result import PoseInitResult
from rigcore import geometry as g


@pytest.fixture(scope="module")
def diag(bench_script):
    return bench_script("diagnose")


@pytest.fixture(scope="module")
def sweep(diag):
    return diag.gen.SimSweep()


@pytest.fixture(scope="module")
def frame(sweep):
    return sweep.frame(0)


def _moved(T: np.ndarray, dx_m: float = 0.0, dz_m: float = 0.0) -> np.ndarray:
    out = T.copy()
    out[0, 3] += dx_m
    out[2, 3] += dz_m
    return out


def test_known_outcomes_are_attributed_to_their_stage(diag, sweep, frame):
    from labrig.process import svd_initializer

    init = svd_initializer(sweep.model, sweep.camera)
    T = frame.T_cam_model_true
    prior = sweep.nominal_range_m

    def stage(res, fr=frame):
        return diag.attribute("svd", init, sweep, fr, prior, res, 0.6)

    def pose(T_est):
        return PoseInitResult(method="svd", success=True, T_cam_model=T_est)

    assert stage(pose(T))[0] == "right"
    s, info = stage(pose(_moved(T, dz_m=0.5)))
    assert s == "fit position" and info["e_t"] == pytest.approx(0.5)
    flip = T @ g.rot_z(np.pi)
    s, info = stage(pose(flip))
    assert s == "fit flip" and info["e_r_deg"] == pytest.approx(180.0, abs=1e-6)
    failed = PoseInitResult.failure("svd", "no fit")
    s, info = stage(failed)
    assert s == "fit rejected" and info["roi_index"] >= 0
    elsewhere = dataclasses.replace(frame, T_cam_model_true=_moved(T, dx_m=0.6))
    s, info = stage(failed, elsewhere)
    assert s == "roi" and info["roi_index"] == -1 and info["roi_cover"] == 0.0


def test_a_roi_holds_the_target_when_it_covers_enough_of_its_box(diag):
    target = (100.0, 200.0, 40.0, 20.0)
    assert diag.box_cover((90, 190, 100, 100), target) == 1.0
    assert diag.box_cover((120, 150, 100, 100), target) == pytest.approx(0.5)
    assert diag.box_cover((0, 0, 50, 50), target) == 0.0


def test_silhouette_overlap_is_high_at_the_truth_and_nil_beside_it(diag, sweep, frame, tmp_path):
    from labrig.process import silhouette_initializer

    # a coarse view grid: the overlap needs the ROI and the extraction, not the matching
    init = silhouette_initializer(sweep.model, sweep.camera,
                                  grid={"ranges_mm": [1630.0], "elevations_deg": [-30, 0, 30],
                                        "azimuth_step_deg": 30.0},
                                  cache_dir=str(tmp_path))
    T = frame.T_cam_model_true
    iou, ratio = diag.silhouette_overlap(init, frame.image, sweep.nominal_range_m, 0, T)
    assert iou > 0.7 and 0.8 < ratio < 1.25
    iou, _ = diag.silhouette_overlap(init, frame.image, sweep.nominal_range_m, 0,
                                     _moved(T, dx_m=0.3))
    assert iou < 0.05


def test_the_placement_probe_finds_a_view_at_the_true_place_only(diag, sweep, tmp_path):
    from labrig.process import silhouette_initializer

    # the tests' view grid (one range, elevations -30..30 deg, azimuth every 10 deg): the
    # exhaustive round needs views near the true one, not the matching
    init = silhouette_initializer(sweep.model, sweep.camera,
                                  grid={"ranges_mm": [1630.0],
                                        "elevations_deg": [-30, -20, -10, 0, 10, 20, 30],
                                        "azimuth_step_deg": 10.0},
                                  cache_dir=str(tmp_path))
    fr = sweep.frame(50)
    T = fr.T_cam_model_true
    assert diag.placement_probe(init, fr.image, sweep.nominal_range_m, 0, T)["placed_true"] == 1.0
    # placed 30 cm aside, no view lies on the target's edges there
    assert diag.placement_probe(init, fr.image, sweep.nominal_range_m, 0,
                                _moved(T, dx_m=0.3)) == {"placed_true": 0.0, "placed_near": 0.0}
