"""The calibration plan's views: spread across the image, the depth, the direction and the roll."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.world import calibration_truth
from rigcore import geometry as g
from rigcore.viewplan import IMAGE_POSITIONS, CalibrationView, calibration_views, view_camera_pose


def test_twelve_views_hold_every_position_depth_direction_and_roll():
    views = calibration_views(12)
    assert {(round(v.image_x / 0.85), round(v.image_y / 0.85)) for v in views} == set(IMAGE_POSITIONS)
    assert {round(v.depth, 2) for v in views} == {0.7, 1.0, 1.3}
    assert len({(v.azimuth_deg, v.elevation_deg) for v in views}) == 5
    assert len({v.roll_deg for v in views}) == 4
    # jitter scatters the views, seeded
    a, b = calibration_views(12, rng=3, jitter=0.5), calibration_views(12, rng=3, jitter=0.5)
    assert a == b and a != views
    with pytest.raises(ValueError):
        calibration_views(-1)
    with pytest.raises(ValueError):
        calibration_views(3, jitter=2.0)


def test_instructions_say_where_how_far_and_how_turned():
    v = CalibrationView(-0.85, -0.85, 0.7, 20.0, 5.0, 15.0)
    text = v.instruction()
    assert "upper left" in text and "closer" in text and "20 deg right" in text and "+15 deg" in text
    assert CalibrationView(0, 0, 1.0, 0, 0, 0).instruction() == (
        "marker field in the middle of the image, at the nominal distance")


def test_the_simulated_views_put_the_field_where_the_plan_says_and_keep_it_in_the_image():
    cam, poses, T_sc, X = calibration_truth(0, 12)
    views = calibration_views(12, np.random.default_rng(1), jitter=0.5)
    centres = []
    for T in poses:
        uv = cam.project(g.transform_points(g.invert(T @ T_sc), X))
        assert cam.in_image(uv, 39.0).all()
        centres.append(cam.project(g.transform_points(g.invert(T @ T_sc), X.mean(axis=0)[None]))[0])
    c = (np.array(centres) - [cam.width / 2, cam.height / 2]) / [cam.width / 2, cam.height / 2]
    # each view's field centre lies on its side of the image (pulled in only to fit; a near
    # view's field fills the image)
    for (u, v), view in zip(c, views, strict=True):
        if view.depth < 0.9:
            continue
        for got, want in ((u, view.image_x), (v, view.image_y)):
            if abs(want) > 0.5:
                assert np.sign(got) == np.sign(want) and abs(got) > 0.2, (got, want)
    # the camera turns: distances from 0.7 to 1.3 of the nominal, rolls up to 90 deg
    d = np.array([np.linalg.norm((T @ T_sc)[:3, 3] - X.mean(axis=0)) for T in poses])
    assert max(d) / min(d) > 1.6
    # ... at the distances asked: the camera steps back only where the field cannot fit
    d0 = np.linalg.norm((poses[0] @ T_sc)[:3, 3] - X.mean(axis=0)) / views[0].depth
    ratio = d / (d0 * np.array([v.depth for v in views]))
    assert np.all(ratio > 0.999) and np.median(ratio) < 1.001 and ratio.max() < 1.25, ratio


def test_a_view_pose_looks_at_the_field_from_the_asked_distance():
    cam, poses, T_sc, X = calibration_truth(0, 1)
    T0 = poses[0] @ T_sc
    view = CalibrationView(0.0, 0.0, 0.8, 0.0, 0.0, 0.0)
    T = view_camera_pose(view, T0, X, cam)
    centre = X.mean(axis=0)
    assert np.linalg.norm(T[:3, 3] - centre) == pytest.approx(0.8 * np.linalg.norm(T0[:3, 3] - centre))
    p = g.transform_points(g.invert(T), centre[None])[0]
    assert abs(p[0]) < 1e-9 and abs(p[1]) < 1e-9 and p[2] > 0
