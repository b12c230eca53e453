"""Marker centres weighted by their ellipse fit: the scale, and the adjustment that uses it."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import noisy_centres

from calibration.pipeline import centre_noise_scale
from calibration.solve import Observations, SolveOptions, error_vector, solve_joint


def test_scale_from_the_edge_rms():
    s = centre_noise_scale([np.array([0.03, 0.03, 0.06]), np.array([0.015, 0.03])], 2.0)
    # median 0.03: at or below it a scale of 1, twice it (2)^2
    np.testing.assert_allclose(np.concatenate(s), [1, 1, 4, 1, 1])
    assert centre_noise_scale([np.zeros(3)], 2.0) is None  # the centroid refinement: no fits
    assert centre_noise_scale([np.array([0.03, 0.06])], 0.0) is None
    # a missing edge RMS (0) counts as typical
    np.testing.assert_allclose(centre_noise_scale([np.array([0.0, 0.03, 0.09])], 1.0)[0], [1, 1, 1.5])


def test_a_centre_known_to_be_worse_counts_less(point_rig):
    """Centres whose noise is 10 times the others' (and said so) do not pull the solution;
    unweighted they do, and the residuals come back in pixels either way."""
    rig = point_rig
    r = np.random.default_rng(5)
    per = noisy_centres(rig, 0.02, r)
    uv = [u.copy() for u, _ in per]
    mk = [m for _, m in per]
    scales = [np.ones(len(m)) for m in mk]
    for k in range(0, len(uv), 2):  # one centre in every other image: 10 times the noise
        uv[k][0] += r.normal(0, 0.2, 2)
        scales[k][0] = 10.0
    o = SolveOptions(pixel_sigma_px=0.02, intrinsics_sigma=None, min_outlier_px=10.0,
                     variance_components=())
    args = (rig.T_world_support, rig.markers_world, rig.camera, rig.truth_T_support_cam, o)
    w = solve_joint(Observations.from_lists(uv, mk, scales), *args)
    u = solve_joint(Observations.from_lists(uv, mk), *args)
    # the weighted covariance: the noisy centres, 1 % of the weight of a good one, add little
    cut = [slice(1, None) if k % 2 == 0 else slice(None) for k in range(len(uv))]
    clean = solve_joint(Observations.from_lists([x[c] for x, c in zip(uv, cut, strict=True)],
                                                [m[c] for m, c in zip(mk, cut, strict=True)]), *args)
    assert np.all(np.diag(w.covariance) <= np.diag(clean.covariance) * (1 + 1e-6))
    assert np.all(np.diag(w.covariance) >= 0.97 * np.diag(clean.covariance))
    # residuals in pixels: the noisy centres' are about 0.2 px
    first = np.r_[0, np.cumsum([len(m) for m in mk])[:-1]][::2]
    assert np.median(np.linalg.norm(w.residuals_px[first], axis=1)) > 0.1
    d_w = error_vector(w.T_support_cam, clean.T_support_cam)
    d_u = error_vector(u.T_support_cam, clean.T_support_cam)
    assert np.linalg.norm(d_w) < np.linalg.norm(d_u)
    with pytest.raises(ValueError, match="noise scales"):
        Observations.from_lists(uv[:1], mk[:1], [np.zeros(len(mk[0]))])
