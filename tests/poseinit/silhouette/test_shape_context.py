"""Shape contexts, chi-square costs and the optimal matching (shape_context.py)."""

from __future__ import annotations

import numpy as np
import pytest

from poseinit.silhouette.shape_context import (
    ShapeContextParams,
    chi2_cost,
    match_shape_contexts,
    nearest_neighbour_distance,
    rotate_points,
    shape_context,
    shape_context_distance,
)


def _shape(rng, n=80):
    t = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = 40 + 15 * np.cos(3 * t) + rng.normal(0, 1.0, n)
    return np.column_stack([100 + r * np.cos(t), 80 + 0.6 * r * np.sin(t)])


def test_histograms_are_normalised_and_binned_5_by_12(rng):
    P = _shape(rng)
    h = shape_context(P)
    assert h.shape == (len(P), 60) and h.dtype == np.float32
    assert np.allclose(h.sum(axis=1), 1.0, atol=1e-5)
    c = shape_context(P, counts=True)
    assert c.dtype == np.uint8 and c.sum(axis=1).max() <= len(P) - 1


def test_bins_by_hand():
    # three points on a line: mean over all 9 pairs (diagonal included) = 8/9
    P = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    p = ShapeContextParams(n_radial=5, n_angular=12, r_inner=0.125, r_outer=2.0)
    c = shape_context(P, p, counts=True).astype(int)
    # edges 1/8, 1/4, 1/2, 1, 2: distance 1 -> 1.125 (outermost bin, 4); 2 -> 2.25 (none)
    assert c[0, 4 * 12 + 0] == 1 and c[0].sum() == 1
    assert c[1, 4 * 12 + 6] == 1 and c[1, 4 * 12 + 0] == 1  # p0 at angle pi, p2 at 0
    assert c[2, 4 * 12 + 6] == 1 and c.sum() == 4


def test_a_close_neighbour_falls_in_the_innermost_bin():
    # as in Belongie's sc_compute.m and OpenCV's SCD: below r_inner is bin 0, not dropped
    P = np.array([[0.0, 0.0], [0.01, 0.0], [10.0, 0.0], [20.0, 0.0], [10.0, 10.0]])
    c = shape_context(P, counts=True).astype(int)
    assert c[0, 0 * 12 + 0] == 1 and c[1, 0 * 12 + 6] == 1


def test_distance_is_the_larger_nearest_neighbour_mean():
    C = np.array([[0.1, 0.5, 0.9], [0.4, 0.2, 0.8]], dtype=np.float32)
    # rows: (0.1 + 0.2) / 2 = 0.15; columns: (0.1 + 0.2 + 0.8) / 3 = 0.3667
    assert nearest_neighbour_distance(C) == pytest.approx(1.1 / 3, abs=1e-6)
    m = match_shape_contexts(np.eye(2, 3), np.eye(3), cost=C)
    assert m.distance == pytest.approx(1.1 / 3, abs=1e-6)
    assert m.assignment_cost == pytest.approx(0.15, abs=1e-6)
    with pytest.raises(ValueError):
        nearest_neighbour_distance(np.zeros((0, 3)))


def test_chi2_matches_the_definition(rng):
    a = shape_context(_shape(rng))[:7]
    b = shape_context(_shape(rng))[:5]
    b[0] = 0.0  # an empty histogram (every other point out of range)
    num = (a[:, None, :] - b[None, :, :]) ** 2
    den = a[:, None, :] + b[None, :, :]
    ref = 0.5 * np.where(den > 0, num / np.where(den > 0, den, 1), 0).sum(axis=2)
    assert chi2_cost(a, b) == pytest.approx(ref, abs=1e-6)
    with pytest.raises(ValueError):
        chi2_cost(a, b[:, :10])


def test_matching_recovers_a_permutation_and_invariances(rng):
    P = _shape(rng)
    perm = rng.permutation(len(P))
    m = match_shape_contexts(shape_context(P), shape_context(P[perm]))
    assert m.distance == pytest.approx(0.0, abs=1e-6)
    # neighbours can share a coarse 5 x 12 histogram (a tie of cost 0): nearly all match
    assert np.mean(perm[m.cols] == m.rows) > 0.8
    # scale and translation invariant
    assert shape_context_distance(P, 3.0 * P + [50, -20]) == pytest.approx(0.0, abs=1e-6)
    # not rotation invariant: a rotation changes it, rotating back undoes it
    Q = rotate_points(P, 0.8, P.mean(axis=0))
    assert shape_context_distance(P, Q) > 0.1
    assert shape_context_distance(P, rotate_points(Q, -0.8, P.mean(axis=0))) < 1e-6


def test_a_different_shape_is_farther(rng):
    P = _shape(rng)
    t = np.linspace(0, 2 * np.pi, len(P), endpoint=False)
    circle = np.column_stack([np.cos(t), np.sin(t)]) * 40
    noisy = P + rng.normal(0, 1.0, P.shape)
    assert shape_context_distance(P, noisy) < shape_context_distance(P, circle)


def test_bad_inputs():
    with pytest.raises(ValueError):
        shape_context(np.zeros((1, 2)))
    with pytest.raises(ValueError):
        shape_context(np.zeros((5, 2)))  # all coincide
    with pytest.raises(ValueError):
        shape_context(np.full((5, 2), np.nan))
    with pytest.raises(ValueError):
        ShapeContextParams(r_inner=2.0, r_outer=1.0)
    with pytest.raises(ValueError):
        ShapeContextParams(n_radial=1)
