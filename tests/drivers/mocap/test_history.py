"""Pose history: interpolation, gaps, tracking loss, out-of-order samples."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.mocap.history import PoseHistory
from rigcore import geometry as g


def _pose(t):
    return g.make_transform(Rotation.from_rotvec([0, 0, 0.5 * t]).as_matrix(), [t, 2 * t, 0.5])


def hq(h, t, max_gap_s, max_extrapolation_s=0.0):
    return h.query(t, max_gap_s, max_extrapolation_s)[:3]


def _fill(h, times, tracked=None):
    for i, t in enumerate(times):
        p, q = g.to_quat_xyzw(_pose(t))
        h.append(t, p, q, True if tracked is None else tracked[i])


def test_interpolates_between_samples():
    h = PoseHistory()
    _fill(h, np.arange(0.0, 1.0, 0.01))
    T, v, r = hq(h, [0.505, 0.2], max_gap_s=0.05)
    assert v.all() and r == ["ok", "ok"]
    assert g.position_error(T[0][:3, 3], _pose(0.505)[:3, 3]) < 1e-12
    assert g.rotation_error_rad(T[0][:3, :3], _pose(0.505)[:3, :3]) < 1e-9


def test_no_extrapolation_and_no_interpolation_across_gaps():
    h = PoseHistory()
    _fill(h, [0.0, 0.01, 0.02, 0.2, 0.21])
    T, v, r = hq(h, [-0.001, 0.1, 0.215, 0.3], max_gap_s=0.05)
    assert not v.any()
    assert r[0] == "0.001 s before the first tracked sample" and r[1].startswith("gap of 0.180")
    assert r[3] == "0.090 s after the last tracked sample"
    assert v.shape == (4,) and np.allclose(T[1], np.eye(4))
    _, v, _ = hq(h, [0.205], max_gap_s=0.05)
    assert v.all()


def test_tracking_lost_between_samples_voids_the_query_whatever_the_gap():
    h = PoseHistory()
    times = np.arange(0.0, 0.1, 0.01)
    tracked = [True] * 10
    tracked[5] = False
    _fill(h, times, tracked)
    _, v, r = hq(h, [0.045, 0.05, 0.055, 0.065, 0.04], max_gap_s=1.0)
    assert list(v) == [False, False, False, True, True]
    assert r[:3] == ["tracking lost"] * 3
    h2 = PoseHistory()
    _fill(h2, [0.0, 0.01], [True, False])
    _, v, r = hq(h2, [0.02], max_gap_s=1.0)
    assert not v[0] and r[0] == "tracking lost"
    h3 = PoseHistory()
    _fill(h3, [0.0], [False])
    assert hq(h3, [0.0], 1.0)[2] == ["tracking lost"]
    assert hq(PoseHistory(), [0.0], 1.0)[2] == ["no samples"]


def test_out_of_order_and_repeated_samples_are_sorted():
    h = PoseHistory()
    _fill(h, [0.0, 0.02, 0.01, 0.03, 0.03])
    t, p, q, ok = h.snapshot()
    assert list(t) == [0.0, 0.01, 0.02, 0.03]
    T, v, _ = hq(h, [0.015], 0.05)
    assert v[0] and g.position_error(T[0][:3, 3], _pose(0.015)[:3, 3]) < 1e-12


def test_old_samples_are_dropped_and_storage_grows():
    h = PoseHistory(keep_s=1.0, initial_capacity=16)
    _fill(h, np.arange(0.0, 5.0, 0.01))
    t, *_ = h.snapshot()
    assert t[0] >= 5.0 - 0.01 - 1.0 - 1e-9 and len(h) == len(t) <= 102
    _, v, _ = hq(h, [0.5, 4.5], 0.05)
    assert list(v) == [False, True]


def test_query_non_finite():
    h = PoseHistory()
    _fill(h, [0.0, 0.01])
    _, v, r = hq(h, [np.nan], 0.05)
    assert not v[0] and r[0] == "time is not finite"


@pytest.mark.parametrize("n", [1, 2])
def test_single_samples(n):
    h = PoseHistory()
    _fill(h, [0.0, 0.01][:n])
    _, v, _ = hq(h, [0.0], 0.05)
    assert v[0]


def test_bounded_hold_outside_the_samples():
    h = PoseHistory()
    _fill(h, [0.0, 0.01, 0.02])
    T, v, r, ext = h.query([0.03, 0.08, -0.005], max_gap_s=0.05, max_extrapolation_s=0.02)
    assert list(v) == [True, False, True]
    assert g.position_error(T[0][:3, 3], _pose(0.02)[:3, 3]) < 1e-12  # held, not extrapolated
    assert ext == pytest.approx([0.01, 0.06, 0.005])
    # never across a loss of tracking
    _fill(h, [0.03], [False])
    _, v, r, _ = h.query([0.035], max_gap_s=0.05, max_extrapolation_s=0.02)
    assert not v[0] and r[0] == "tracking lost"
