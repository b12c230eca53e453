"""The SVD chain away from the built-in sweep: other ranges, lightings, backgrounds, and a
range prior that is off by 20 % or absent (issue: the prior is a hint, never a gate)."""

from __future__ import annotations

import pytest
from scenekit import lab_id, lab_scene, pose_errors

#: (range m, lighting, background, view): none of them the built-in 1.63 m lamp-lit lab
LABS = [(2.3, "sun", "curtain", (20.0, 35.0, 10.0)),
        (1.25, "dim", "clutter", (-15.0, 130.0, -25.0))]


@pytest.fixture(scope="module", params=LABS, ids=lab_id)
def lab(request, built, camera):
    return lab_scene(request.param, built, camera)


@pytest.mark.parametrize("prior_off", [None, -0.2, 0.2], ids=["none", "-20%", "+20%"])
def test_pose_with_no_prior_or_one_20_percent_off(initializer, lab, prior_off):
    rng_m, T, img = lab
    prior = None if prior_off is None else rng_m * (1.0 + prior_off)
    res = initializer.estimate(img, range_prior_m=prior)
    assert res.success, res.reason
    e_t, e_r = pose_errors(res.T_cam_model, T)
    # the clean 1.63 m tolerance (3 cm) scaled as the depth error of an edge fit does, with
    # the square of the range (a pixel of size error is r^2 / (f L) of depth); 5 deg: the
    # harder looks (hard shadows, a dim target) give weaker edges than the clean scenes
    # (3 deg), still half the success bound of 10 deg
    assert e_t < 0.03 * (rng_m / 1.63) ** 2 and e_r < 5.0, (e_t, e_r)
    q = res.quality
    assert q["q_support"] > 0.6 and abs(q["q_range_ratio"]) < 0.6
