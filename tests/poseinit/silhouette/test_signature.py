"""Polar signatures and the roll search (signature.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from poseinit.silhouette.contour import outer_contour, shape_moments
from poseinit.silhouette.shape_context import rotate_points
from poseinit.silhouette.signature import (
    SignatureParams,
    best_rolls,
    polar_signature,
    roll_correlation,
)


def _asymmetric_mask():
    m = np.zeros((300, 300), bool)
    m[100:200, 120:160] = True  # a body
    m[110:116, 160:240] = True  # an antenna on one side only
    m[185:200, 90:120] = True  # a bump on the other
    return m


def _sig(contour):
    mo = shape_moments(contour)
    return polar_signature(contour, mo.centroid, mo.area)


@pytest.mark.parametrize("roll_deg", [0.0, 37.0, 143.0, -100.0])
def test_roll_is_recovered(roll_deg):
    c = outer_contour(_asymmetric_mask())
    ref = _sig(c)
    rolled = rotate_points(c, math.radians(roll_deg), (150.0, 150.0))
    corr = roll_correlation(_sig(rolled), ref[None])
    rolls, scores = best_rolls(corr, SignatureParams().bin_rad, peaks=2)
    err = (math.degrees(rolls[0, 0]) - roll_deg + 180) % 360 - 180
    assert abs(err) < 2.5  # a 5 deg bin, refined by a parabola
    assert scores[0, 0] > scores[0, 1]
    assert scores[0, 0] == pytest.approx(1.0, abs=0.05)


def test_signature_is_unit_and_scale_invariant():
    c = outer_contour(_asymmetric_mask())
    s1 = _sig(c)
    s2 = _sig(2.0 * c + 7.0)
    assert np.linalg.norm(s1) == pytest.approx(1.0, abs=1e-5)
    assert float((s1 * s2).sum()) > 0.97
    with pytest.raises(ValueError):
        polar_signature(np.zeros((2, 2)), (0, 0), 1.0)
    with pytest.raises(ValueError):
        roll_correlation(s1, np.zeros((3, 2, 2)))


def test_roll_correlation_from_precomputed_spectra(database):
    from poseinit.silhouette.signature import roll_correlation

    m = database.signature[3]
    direct = roll_correlation(m, database.signature[:20])
    fast = roll_correlation(m, spectra=database.signature_spectra()[:20])
    assert np.allclose(direct, fast, atol=1e-9)
    assert direct[3].max() == pytest.approx(1.0, abs=1e-6)  # itself, unturned
    with pytest.raises(ValueError):
        roll_correlation(m, spectra=database.signature_spectra()[:2, :, :3])
