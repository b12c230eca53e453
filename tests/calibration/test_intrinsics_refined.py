"""The camera model refined by the joint adjustment: a model off by known errors, a degenerate plan.

The scenes are the simulated world's calibration geometry (its marker field and hidden
``T_support_cam``) seen at the calibration plan's views (:mod:`rigcore.viewplan`) by the true
camera; the adjustment is given a camera model off by a known principal-point shift and
focal error, with that error's size as its prior, as a factory file would be.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import noisy_centres

from calibration.pipeline import CalibrationOptions, calibrate
from calibration.solve import Observations, SolveOptions, bounds, error_vector, solve_joint
from calibration.synthetic import simulate_calibration
from drivers.world import reference_geometry
from rigcore import geometry as g
from rigcore.optics import zed_hd1080_nominal
from rigcore.viewplan import CalibrationView, calibration_views, view_camera_pose

TRUE = zed_hd1080_nominal()
#: the given model's errors: principal point (+1.5, -1.0) px, focal lengths +0.3 %
OFF = dataclasses.replace(TRUE, fx=TRUE.fx * 1.003, fy=TRUE.fy * 1.003, cx=TRUE.cx + 1.5, cy=TRUE.cy - 1.0)
#: the prior states errors of that size (1 sigma): fx, fy 0.3 % = 4.2 px, cx, cy 1.5 px
PRIOR = (4.2, 4.2, 1.5, 1.5, 0.002, 0.0005)
PIXEL_SIGMA = 0.05


def plan_rig(views, seed: int, render: bool = False):
    """A calibration session of the seeded world at the given views, seen by the TRUE camera."""
    geo = reference_geometry(rng=seed)
    T0 = geo.T_world_support @ geo.T_support_cam
    T_cam_support = g.invert(geo.T_support_cam)
    poses = [view_camera_pose(v, T0, geo.marker_field_world, TRUE) @ T_cam_support for v in views]
    return simulate_calibration(TRUE, poses, geo.T_support_cam, geo.marker_field_world,
                                render=render, rng=seed + 1000)


def solve(rig, camera, sigma, rng):
    per = noisy_centres(rig, PIXEL_SIGMA, rng)
    obs = Observations.from_lists([uv for uv, _ in per], [m for _, m in per])
    return solve_joint(obs, rig.T_world_support, rig.markers_world, camera, rig.truth_T_support_cam,
                       SolveOptions(intrinsics_sigma=sigma))


def norms(sol):
    b = bounds(sol.covariance, None, rng=0)["reported"]
    return b["position_norm"][1], b["angle_norm"][1]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_model_off_by_known_errors_is_corrected_within_its_uncertainty(seed):
    rig = plan_rig(calibration_views(12, rng=seed, jitter=0.5), seed)
    sol = solve(rig, OFF, PRIOR, rng=seed)
    est = sol.intrinsics
    assert est.observable[:4].all(), est.sigma / est.prior_sigma
    true = np.array([TRUE.fx, TRUE.fy, TRUE.cx, TRUE.cy, TRUE.k1, TRUE.k2])
    z = (est.given + est.correction - true) / est.sigma
    # every correction comes back within 3 of its reported sigmas (a 99.7 % interval each)
    assert np.all(np.abs(z) < 3), z
    # and the views say far more than the prior: the principal point to a fraction of a pixel
    assert np.all(est.sigma[2:4] < 0.5 * est.prior_sigma[2:4])
    assert est.camera.cx == pytest.approx(OFF.cx + est.correction[2])


def test_with_the_model_corrected_the_bounds_hold():
    """The 95.45 % bounds of ``T_support_cam`` hold in at least 6 of 8 seeds (with honest
    bounds, a position or angle bound is missed in 8 seeds at most twice 99.5 % of the
    time; the given model's errors here are a fixed 1 sigma, not a random draw, which
    makes a miss a little likelier still)."""
    misses = []
    for seed in range(8):
        rig = plan_rig(calibration_views(12, rng=seed, jitter=0.5), seed)
        sol = solve(rig, OFF, PRIOR, rng=seed)
        e = error_vector(sol.T_support_cam, rig.truth_T_support_cam)
        pos, ang = norms(sol)
        if np.linalg.norm(e[:3]) > pos or np.linalg.norm(e[3:]) > ang:
            misses.append((seed, np.linalg.norm(e[:3]) / pos, np.linalg.norm(e[3:]) / ang))
    assert len(misses) <= 2, misses


def test_the_same_model_taken_as_exact_misses_its_bounds():
    """What the refinement fixes: the 1.5 px principal-point error turns the frame by
    1.5 / 1400 rad = 0.06 deg, far beyond the exact camera's bounds."""
    rig = plan_rig(calibration_views(12, rng=0, jitter=0.5), 0)
    sol = solve(rig, OFF, None, rng=0)
    assert sol.intrinsics is None
    e = error_vector(sol.T_support_cam, rig.truth_T_support_cam)
    _, ang = norms(sol)
    assert np.linalg.norm(e[3:]) > 2 * ang
    assert np.degrees(np.linalg.norm(e[3:])) > 0.03


def test_the_pipeline_corrects_the_model_from_rendered_images():
    rig = plan_rig(calibration_views(8, rng=3, jitter=0.5), 3, render=True)
    o = CalibrationOptions(solve=dataclasses.replace(SolveOptions(), intrinsics_sigma=PRIOR))
    res = calibrate(rig.images, rig.T_world_support, rig.markers_world, OFF,
                    g.translation([0.0, 0.05, -0.03]), o, rng=3)
    assert res.success, res.problems
    est = res.intrinsics
    true = np.array([TRUE.fx, TRUE.fy, TRUE.cx, TRUE.cy, TRUE.k1, TRUE.k2])
    assert np.all(np.abs(est.given + est.correction - true) < 3 * est.sigma)
    e = error_vector(res.T_support_cam, rig.truth_T_support_cam)
    b = res.bounds["reported"]
    assert np.linalg.norm(e[:3]) <= b["position_norm"][1]
    assert np.linalg.norm(e[3:]) <= b["angle_norm"][1]
    # the bounds the camera model exact would give are narrower: the model's share is in
    assert res.bounds["exact_camera"]["angle_norm"][1] < b["angle_norm"][1]


def degenerate_views(n: int, rng: int):
    """Every view from one side (20 deg right, 5 deg above) at one depth, the field in the middle."""
    r = np.random.default_rng(rng)
    return [CalibrationView(0.0, 0.0, 1.0, 20.0 + r.uniform(-2, 2), 5.0 + r.uniform(-2, 2),
                            r.uniform(-2, 2)) for _ in range(n)]


def test_a_degenerate_plan_reports_the_intrinsics_not_observable_and_widens_the_bounds():
    factory = (1.5, 1.5, 1.0, 1.0, 0.002, 0.0005)
    given = dataclasses.replace(TRUE, cx=TRUE.cx + 1.0, cy=TRUE.cy - 0.7)  # within the prior
    flat = plan_rig(degenerate_views(12, 4), 4)
    sol = solve(flat, given, factory, rng=4)
    est = sol.intrinsics
    # the principal point is a turn of the camera to these views: the prior alone stands
    assert not est.observable[2] and not est.observable[3], est.sigma / est.prior_sigma
    assert np.all(est.sigma[2:4] > 0.7 * est.prior_sigma[2:4])
    # and its uncertainty is in the bounds: about 1 px / 1400 px of angle, not the views' spread
    pos, ang = norms(sol)
    exact = bounds(sol.covariance_exact_camera, None, rng=0)["reported"]["angle_norm"][1]
    assert ang > 2 * exact
    assert ang > math.radians(0.03)
    # which is wider than the spread plan's, where the views tell the principal point
    spread = solve(plan_rig(calibration_views(12, rng=4, jitter=0.5), 4), given, factory, rng=4)
    assert spread.intrinsics.observable[2:4].all()
    assert ang > 1.5 * norms(spread)[1]
    # the bounds still hold: the prior was honest
    e = error_vector(sol.T_support_cam, flat.truth_T_support_cam)
    assert np.linalg.norm(e[:3]) <= pos and np.linalg.norm(e[3:]) <= ang, (e, pos, ang)
