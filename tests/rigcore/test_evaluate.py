"""Evaluation metrics against hand-computed cases; the success rule at its boundaries."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rigcore import geometry as g
from rigcore.evaluate import (
    REFERENCE,
    SuccessRule,
    comparison_rows,
    comparison_table,
    empirical_cdf,
    frame_errors,
    pose_errors,
    reference_for,
    summarize,
)


def test_pose_errors_hand_computed():
    T_true = g.make_transform(np.eye(3), [0.0, 0.0, 2.0])
    # 0.3 m along x and 0.4 m along y: E_T = 0.5 m; 30 deg about z: E_R = 30 deg
    T_est = g.make_transform(g.rot_z(math.radians(30))[:3, :3], [0.3, 0.4, 2.0])
    e_t, e_r, speed = pose_errors(T_est, T_true)
    assert e_t[0] == pytest.approx(0.5, abs=1e-12)
    assert e_r[0] == pytest.approx(math.radians(30), abs=1e-12)
    # SPEED: |dt| / |t*| + rotation angle = 0.5 / 2 + pi / 6
    assert speed[0] == pytest.approx(0.25 + math.pi / 6, abs=1e-9)


def test_pose_errors_rotation_is_the_relative_angle():
    # the error angle does not depend on a common rotation of both poses
    R0 = g.from_rotvec([0.3, -1.2, 0.5])
    T_true = R0 @ g.translation([0.1, 0.0, 1.6])
    T_est = R0 @ g.rot_x(math.radians(7.0)) @ g.translation([0.1, 0.0, 1.6])
    _, e_r, _ = pose_errors(T_est, T_true)
    assert math.degrees(e_r[0]) == pytest.approx(7.0, abs=1e-9)


def test_pose_errors_refuse_non_finite_and_mismatched():
    with pytest.raises(ValueError):
        pose_errors(np.full((4, 4), np.nan), np.eye(4))
    with pytest.raises(ValueError):
        pose_errors(np.tile(np.eye(4), (2, 1, 1)), np.eye(4))


def test_success_rule_strict_at_both_boundaries():
    rule = SuccessRule()
    ok_r = math.radians(5.0)
    assert not rule.is_success(0.30, ok_r)              # exactly 30 cm: a failure
    assert rule.is_success(np.nextafter(0.30, 0.0), ok_r)
    lim = math.radians(10.0)
    assert not rule.is_success(0.1, lim)                # exactly 10 deg: a failure
    assert rule.is_success(0.1, np.nextafter(lim, 0.0))
    assert not rule.is_success(np.nan, ok_r) and not rule.is_success(0.1, np.nan)
    both = rule.is_success([0.29, 0.31, 0.29], [math.radians(9.9), ok_r, math.radians(10.1)])
    assert both.tolist() == [True, False, False]


def test_success_rule_configurable_and_validated():
    rule = SuccessRule(max_position_error_m=0.05, max_rotation_error_deg=2.0)
    assert rule.is_success(0.049, math.radians(1.9))
    assert not rule.is_success(0.051, math.radians(1.9))
    assert not rule.is_success(0.049, math.radians(2.1))
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            SuccessRule(max_position_error_m=bad)
        with pytest.raises(ValueError):
            SuccessRule(max_rotation_error_deg=bad)


def _case():
    """Ten frames: frame 9 has no truth; 2, 5, 7 return no pose; known errors elsewhere."""
    n = 10
    T_true = np.stack([g.translation([0.0, 0.0, 1.6])] * n)
    T_est = T_true.copy()
    returned = np.ones(n, bool)
    returned[[2, 5, 7]] = False
    T_est[[2, 5, 7]] = np.nan
    # (dx m, rotation deg about x) per frame
    errs = {0: (0.10, 2.0), 1: (0.20, 4.0), 3: (0.05, 3.0), 4: (0.50, 2.0), 6: (0.10, 45.0),
            8: (0.40, 90.0), 9: (0.0, 0.0)}
    for k, (dx, deg) in errs.items():
        T_est[k] = T_true[k] @ g.rot_x(math.radians(deg))
        T_est[k, 0, 3] += dx
    valid = np.ones(n, bool)
    valid[9] = False
    return frame_errors(np.arange(n), T_est, returned, T_true, valid,
                        angle_deg=np.arange(n) * 36.0), errs


def test_frame_errors_and_summary_hand_computed():
    fe, errs = _case()
    assert fe.position_error_m[0] == pytest.approx(0.10)
    assert math.degrees(fe.rotation_error_rad[6]) == pytest.approx(45.0)
    assert np.isnan(fe.position_error_m[[2, 5, 7, 9]]).all()
    assert fe.success.tolist() == [True, True, False, True, False, False, False, False, False, False]
    s = summarize(fe, "svd")
    assert (s.n_frames, s.n_no_truth, s.n_returned, s.n_success) == (9, 1, 6, 3)
    # as the reference counts it: successes over every frame with truth (no pose = failure)
    assert s.success_rate == pytest.approx(3 / 9)
    assert s.mean_position_error_m == pytest.approx((0.10 + 0.20 + 0.05) / 3)
    assert s.mean_rotation_error_deg == pytest.approx((2.0 + 4.0 + 3.0) / 3)
    assert s.median_position_error_m == pytest.approx(0.10)
    # over the six returned poses with truth: 0.10 0.20 0.05 0.50 0.10 0.40
    assert s.median_position_error_all_m == pytest.approx(0.15)
    assert s.median_rotation_error_all_deg == pytest.approx(3.5)
    assert s.percentiles_position_m[90] == pytest.approx(np.percentile([.1, .2, .05, .5, .1, .4], 90))


def test_summary_of_nothing_is_nan_not_an_error():
    fe = frame_errors([0, 1], np.full((2, 4, 4), np.nan), [False, False],
                      np.tile(g.translation([0, 0, 1.0]), (2, 1, 1)), [True, True])
    s = summarize(fe, "svd")
    assert s.success_rate == 0.0 and s.n_success == 0
    assert math.isnan(s.mean_position_error_m) and math.isnan(s.median_rotation_error_all_deg)


def test_frame_errors_checks_lengths():
    with pytest.raises(ValueError):
        frame_errors([0, 1], np.tile(np.eye(4), (2, 1, 1)), [True], np.tile(np.eye(4), (2, 1, 1)),
                     [True, True])


def test_empirical_cdf_levels_off_at_the_returned_fraction():
    x, F = empirical_cdf([0.3, np.nan, 0.1, 0.2, np.nan], n_total=5)
    assert x.tolist() == [0.1, 0.2, 0.3]
    assert F.tolist() == pytest.approx([0.2, 0.4, 0.6])
    with pytest.raises(ValueError):
        empirical_cdf([1.0, 2.0], n_total=1)


def test_comparison_table_has_the_reference_beside_ours():
    fe, _ = _case()
    s_svd = summarize(fe, "svd")
    s_sil = summarize(fe, "silhouette")
    rows = comparison_rows([s_svd, s_sil])
    assert rows[0] == ["quantity", "svd (ours)", "svd (reference)", "silhouette (ours)",
                       "silhouette (reference)"]
    table = {r[0]: r[1:] for r in rows[1:]}
    assert table["success rate"] == ["33.3 %", "26.5 %", "33.3 %", "35.2 %"]
    assert table["mean E_T of successes"][1] == "10 cm" and table["mean E_T of successes"][3] == "14 cm"
    assert table["mean E_R of successes"][1] == "4.7 deg" and table["mean E_R of successes"][3] == "5.7 deg"
    assert table["successes"][1] == "126" and table["frames"][3] == "475"
    text = comparison_table([s_svd, s_sil])
    assert "Chiodini" in text and "11.7 cm" in text
    assert reference_for("svd-v2") is REFERENCE["svd"] and reference_for("markers") is None
