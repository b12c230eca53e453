"""The silhouette initializer away from the built-in sweep: other ranges and lightings, and
a range prior that is off by 20 % or absent (issue 17: the prior is a hint, never a gate)."""

from __future__ import annotations

import numpy as np
import pytest
from scenekit import lab_id, lab_scene

from poseinit.silhouette.initializer import SilhouetteInitializer
from rigcore import geometry as g

#: (range m, lighting, background, (elevation, azimuth, roll)): not the built-in 1.63 m lab
LABS = [(2.3, "sun", "curtain", (20.0, 35.0, 10.0)),
        (1.25, "dim", "curtain", (-15.0, 130.0, -25.0))]


@pytest.fixture(scope="module")
def init(nominal, camera, database):
    return SilhouetteInitializer(nominal, camera, database)


@pytest.fixture(scope="module", params=LABS, ids=lab_id)
def lab(request, built, camera):
    return lab_scene(request.param, built, camera)


@pytest.mark.parametrize("prior_off", [None, -0.2, 0.2], ids=["none", "-20%", "+20%"])
def test_pose_with_no_prior_or_one_20_percent_off(init, lab, prior_off):
    # without a prior the range window comes from the ROI size alone (+-60 %); at 1.25 m
    # the best first fit is wrong, and the exhaustive round placed where another
    # hypothesis put the target finds the right one (EdgeRankOptions.exhaustive_refs: with
    # one reference this case fails the gates)
    rng_m, T, img = lab
    prior = None if prior_off is None else rng_m * (1.0 + prior_off)
    res = init.estimate(img, range_prior_m=prior)
    assert res.success, res.reason
    e_t = g.position_error(res.T_cam_model[:3, 3], T[:3, 3])
    e_r = np.degrees(g.rotation_error_rad(res.T_cam_model[:3, :3], T[:3, :3]))
    # 3 cm at 1.63 m scaled as the depth error of an edge fit grows (with the square of the
    # range: a pixel of size error is r^2 / (f L) of depth); 5 deg: hard shadows and a dim
    # target give weaker edges than the clean test scenes
    assert e_t < 0.03 * (rng_m / 1.63) ** 2 and e_r < 5.0, (e_t, e_r)
    # the range found lies in the window the prior allows (+-25 % of the true range)
    r = float(np.linalg.norm(res.T_cam_model[:3, 3]))
    if prior is not None:
        assert prior / 1.25 <= r <= prior / 0.75
