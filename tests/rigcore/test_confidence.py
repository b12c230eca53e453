"""Confidence without ground truth: precision/recall, threshold choice, the logistic model."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from rigcore.confidence import (
    ConfidenceModel,
    angular_folds,
    choose_threshold,
    cross_fit,
    fit_confidence,
    precision_recall,
    precision_recall_curve,
    wilson_lower,
)


def test_precision_recall_hand_computed():
    conf = [True, True, True, False, False, True]
    succ = [True, True, False, True, False, False]
    pr = precision_recall(conf, succ)
    assert (pr.n_confident, pr.n_success, pr.n_true_positive) == (4, 3, 2)
    assert pr.precision == pytest.approx(0.5) and pr.recall == pytest.approx(2 / 3)
    none = precision_recall([False, False], [True, False])
    assert math.isnan(none.precision) and none.recall == 0.0 and not none.meets()
    assert precision_recall([True, True], [True, True]).meets()
    from rigcore.confidence import percent_down

    # rounded down: a precision just under 95 % never reads as 95.0 %
    assert percent_down(0.94996) == "94.9%" and percent_down(0.95) == "95.0%"
    assert pr.describe() == "precision 50.0%, recall 66.6% (4 confident, 3 successes)"
    with pytest.raises(ValueError):
        precision_recall([True], [True, False])


def test_precision_recall_curve_takes_ties_together():
    t, p, r = precision_recall_curve([0.9, 0.8, 0.8, 0.1, np.nan], [True, True, False, True, False])
    assert t.tolist() == [0.9, 0.8, 0.1]
    assert p.tolist() == pytest.approx([1.0, 2 / 3, 3 / 4])
    assert r.tolist() == pytest.approx([1 / 3, 2 / 3, 1.0])


def test_choose_threshold_plain_and_conservative():
    scores = np.arange(20, 0, -1) / 20.0          # 1.00, 0.95, ..., 0.05
    success = np.array([True] * 10 + [False] + [True] * 3 + [False] * 6)
    # plain ratio: the first 10 are all successes, the 11th is not; at 14 frames 13/14 < 0.95
    assert choose_threshold(scores, success, 0.95, z=0.0) == pytest.approx(0.55)
    assert choose_threshold(scores, success, 0.9, z=0.0) == pytest.approx(0.35)   # 13/14
    # the Wilson lower bound of 10/10 at z = 1 is 10/11 < 0.95: nothing qualifies
    assert wilson_lower(10, 10, 1.0) == pytest.approx(10 / 11)
    assert choose_threshold(scores, success, 0.95, z=1.0) == math.inf
    assert choose_threshold(scores, success, 0.9, z=1.0) == pytest.approx(0.55)
    with pytest.raises(ValueError):
        choose_threshold(scores, success, 0.0)


def _frames(n: int, seed: int) -> tuple[pd.DataFrame, np.ndarray, np.ndarray]:
    """Quality signals of a plausible method: successes have small residuals, many inliers."""
    r = np.random.default_rng(seed)
    success = r.random(n) < 0.4
    returned = success | (r.random(n) < 0.7)
    rms = np.where(success, r.lognormal(math.log(0.8), 0.4, n), r.lognormal(math.log(4.0), 0.5, n))
    inliers = np.where(success, r.poisson(40, n), r.poisson(12, n)).astype(float)
    noise = r.normal(0, 1, n)  # an uninformative signal
    q = pd.DataFrame({"rms_px": rms, "n_inliers": inliers, "noise": noise})
    q.loc[~returned, ["rms_px", "n_inliers"]] = np.nan
    return q, returned, success


def test_fitted_model_meets_the_target_on_other_frames():
    q_train, ret_train, s_train = _frames(600, seed=1)
    m = fit_confidence(q_train, ret_train, s_train, method="svd")
    assert set(m.features) == {"rms_px", "n_inliers", "noise"}
    assert m.log_features[m.features.index("rms_px")] and not m.log_features[m.features.index("noise")]
    # the informative signals carry the weight: residual down, inliers up
    w = dict(zip(m.features, m.coef, strict=True))
    assert w["rms_px"] < 0 < w["n_inliers"] and abs(w["noise"]) < min(-w["rms_px"], w["n_inliers"])
    q_test, ret_test, s_test = _frames(600, seed=2)
    pr = precision_recall(m.confident(q_test, ret_test), s_test)
    assert pr.precision >= 0.95 and pr.recall >= 0.5, pr
    # frames without a pose are never confident, whatever their signals say
    assert not m.confident(q_test, ret_test)[~ret_test].any()
    assert (m.score(q_test, ret_test)[~ret_test] == 0).all()


def test_empirical_rule_takes_more_recall_near_the_target_precision():
    q_train, ret_train, s_train = _frames(600, seed=1)
    prob = fit_confidence(q_train, ret_train, s_train)
    emp = fit_confidence(q_train, ret_train, s_train, rule="empirical")
    assert prob.threshold == 0.95 and emp.threshold < prob.threshold
    q_test, ret_test, s_test = _frames(600, seed=2)
    pr_p = precision_recall(prob.confident(q_test, ret_test), s_test)
    pr_e = precision_recall(emp.confident(q_test, ret_test), s_test)
    assert pr_e.recall >= pr_p.recall and pr_e.precision <= pr_p.precision
    # chosen for 95 % on held-out training scores: close to it on new frames
    assert pr_e.precision > 0.9
    with pytest.raises(ValueError, match="rule"):
        fit_confidence(q_train, ret_train, s_train, rule="magic")


def test_model_round_trips_and_tolerates_missing_columns():
    q, ret, s = _frames(300, seed=3)
    m = fit_confidence(q, ret, s, method="silhouette")
    m2 = ConfidenceModel.from_dict(m.to_dict())
    assert np.array_equal(m.score(q, ret), m2.score(q, ret))
    assert m2.threshold == m.threshold and m2.features == m.features
    # a column missing at prediction time counts as its training mean, not an error
    assert np.isfinite(m.score(q.drop(columns=["noise"]), ret)).all()
    with pytest.raises(ValueError):
        ConfidenceModel.from_dict({"method": "x"})


def test_single_class_training_gives_a_constant_model():
    q, ret, _ = _frames(50, seed=4)
    never = fit_confidence(q, ret, np.zeros(len(ret), bool))
    assert never.threshold == math.inf and not never.confident(q, ret).any()
    assert never.to_dict()["threshold"] is None
    always = fit_confidence(q, ret, ret.copy())
    assert np.array_equal(always.confident(q, ret), ret)


def test_angular_folds_keep_blocks_together():
    a = np.arange(0, 360, 5.0)
    f = angular_folds(a, block_deg=45, n_folds=2)
    assert f[(a >= 0) & (a < 45)].tolist() == [0] * 9
    assert set(f[(a >= 45) & (a < 90)]) == {1}
    assert set(f[(a >= 90) & (a < 135)]) == {0}
    # no angles (imported data): blocks of frame indices of the same size
    f2 = angular_folds(np.full(72, np.nan), block_deg=45)
    assert f2[:9].tolist() == [0] * 9 and f2[9] == 1
    with pytest.raises(ValueError):
        angular_folds(a, n_folds=1)


def test_cross_fit_scores_each_fold_with_a_model_that_never_saw_it():
    q, ret, s = _frames(400, seed=5)
    folds = angular_folds(np.linspace(0, 360, 400, endpoint=False))
    cf = cross_fit(q, ret, s, folds, method="svd")
    assert len(cf.models) == 2
    for k, m in enumerate(cf.models):
        test = folds == k
        assert m.train["frames"] == int((~test).sum())
        assert np.array_equal(cf.scores[test], m.score(q[test].reset_index(drop=True), ret[test]))
    assert cf.result.n_frames == 400 and cf.result.precision >= 0.9


def test_neighbour_agreement_spots_a_flipped_pose():
    from rigcore import geometry as g
    from rigcore.confidence import neighbour_agreement

    # a sweep: the target turns 1 deg per frame; frame 4 is flipped by 180 deg, 6 has no pose
    T = np.stack([g.translation([0, 0, 1.6]) @ g.rot_z(math.radians(k)) for k in range(10)])
    T[4] = T[4] @ g.rot_x(math.pi)
    ret = np.ones(10, bool)
    ret[6] = False
    a = neighbour_agreement(T, ret, np.arange(10), window=2, max_rotation_deg=5.0)
    assert a[4] == 0.0 and a[6] == 0.0
    # frame 5: neighbours 3 and 7 agree (2 deg), 4 is flipped, 6 has no pose: 2 of 4
    assert a[5] == pytest.approx(0.5)
    # frame 0: only 1 and 2 exist on one side: 2 of 4
    assert a[0] == pytest.approx(0.5)
    assert a[8] == pytest.approx(0.5)        # 7, 9 agree; 6 none; 10 missing
    # a gap in the frame numbers is not a neighbour
    b = neighbour_agreement(T[[0, 5]], ret[[0, 5]], [0, 5], window=2)
    assert b.tolist() == [0.0, 0.0]
    with pytest.raises(ValueError):
        neighbour_agreement(T, ret, np.arange(9))


def test_method_agreement_counts_the_other_methods_that_found_the_same_pose():
    from rigcore import geometry as g
    from rigcore.confidence import method_agreement

    T = np.stack([g.translation([0, 0, 1.6]) @ g.rot_z(math.radians(10 * k)) for k in range(4)])
    other = T.copy()
    other[1] = other[1] @ g.rot_x(math.pi)                 # the other method flipped frame 1
    other[2, 0, 3] += 0.2                                  # and put frame 2 20 cm off
    ret = np.array([True, True, True, False])
    a = method_agreement(T, ret, [0, 1, 2, 3], [(other, np.ones(4, bool), [0, 1, 2, 3])])
    assert a.tolist() == [1.0, 0.0, 0.0, 0.0]
    # by frame number, not by position; a frame the other did not process disagrees
    b = method_agreement(T, np.ones(4, bool), [0, 1, 2, 3], [(other[[3, 0]], [True, True], [3, 0])])
    assert b.tolist() == [1.0, 0.0, 0.0, 1.0]
    assert method_agreement(T, ret, [0, 1, 2, 3], []).tolist() == [0.0] * 4


def test_default_features_are_the_shared_quality_keys_when_present():
    from rigcore.confidence import NEIGHBOUR_FEATURE, QUALITY_KEYS, default_features

    rng = np.random.default_rng(0)
    n = 40
    q = pd.DataFrame({"q_support": rng.uniform(0, 1, n), "q_contrast": rng.uniform(0, 2, n),
                      "range_m": rng.uniform(1, 3, n), "segments": rng.integers(3, 90, n),
                      NEIGHBOUR_FEATURE: rng.uniform(0, 1, n), "q_margin": np.zeros(n)})
    # the scene-specific columns (range, counts), the scene descriptor q_contrast and a
    # constant key are left out
    assert default_features(q) == ["q_support", NEIGHBOUR_FEATURE]
    assert set(default_features(q)) - {NEIGHBOUR_FEATURE} <= set(QUALITY_KEYS)
    # results of an older version (no shared key): every usable column, as before
    old = q.drop(columns=["q_support", "q_contrast", "q_margin"])
    assert default_features(old) == ["range_m", "segments", NEIGHBOUR_FEATURE]
    m = fit_confidence(q, np.ones(n, bool), q["q_support"].to_numpy() > 0.5)
    assert m.features == ("q_support", NEIGHBOUR_FEATURE)


def test_per_group_threshold_keeps_each_lab_within_the_target():
    from rigcore.confidence import choose_threshold_per_group

    # lab A: 40 successes scored 0.5-0.9 and 4 failures at 0.52-0.55; lab B: 60 clean
    # successes over 0.5-0.9 and 1 failure at 0.2
    sa = np.r_[np.linspace(0.5, 0.9, 40), [0.52, 0.53, 0.54, 0.55]]
    ya = np.r_[np.ones(40, bool), np.zeros(4, bool)]
    sb = np.r_[np.linspace(0.5, 0.9, 60), 0.2]
    yb = np.r_[np.ones(60, bool), False]
    sc, y = np.r_[sa, sb], np.r_[ya, yb]
    grp = np.r_[np.zeros(len(sa)), np.ones(len(sb))]
    # pooled, precision 95 % is reached at 0.5 (100 successes, 4 failures of 105) ...
    t_pooled = choose_threshold(sc, y, 0.95)
    assert t_pooled <= 0.5
    # ... which passes lab A's 4 failures (9 % of its frames)
    assert ((sc >= t_pooled) & ~y & (grp == 0)).sum() == 4
    # per lab: above A's failures, where both labs keep >= 80 % of their successes
    t = choose_threshold_per_group(sc, y, grp, 0.95, 0.80, 0.01)
    assert 0.55 < t
    conf = sc >= t
    assert not (conf & ~y).any()
    for k, n_s in ((0, 40), (1, 60)):
        assert (conf & y)[grp == k].sum() / n_s >= 0.80
    # when no threshold meets every lab, the one that meets most: here lab B alone
    sa2 = np.r_[np.linspace(0.5, 0.9, 40), [0.85, 0.86, 0.87, 0.88]]
    t2 = choose_threshold_per_group(np.r_[sa2, sb], y, grp, 0.95, 0.80, 0.01)
    c2 = np.r_[sa2, sb] >= t2
    assert (c2 & y)[grp == 1].sum() / 60 >= 0.80 and not (c2 & ~y)[grp == 1].any()
    # frames without a pose (-inf) are never confident; nothing finite: never confident
    assert choose_threshold_per_group([-np.inf, -np.inf], [True, False], [0, 0]) == math.inf
    with pytest.raises(ValueError, match="groups"):
        choose_threshold_per_group([0.1], [True], [0, 1])


def test_monotone_weights_hold_the_direction_of_each_quality_key():
    # a training lab where, by accident, a larger chamfer goes with success: an
    # unconstrained model learns that; the monotone default does not
    rng = np.random.default_rng(4)
    n = 300
    sup = rng.uniform(0.3, 1.0, n)
    s = rng.uniform(0, 1, n) < sup
    cham = np.where(s, 0.006, 0.004) + rng.normal(0, 0.0005, n)
    q = pd.DataFrame({"q_support": sup, "q_chamfer_rel": cham})
    free = fit_confidence(q, np.ones(n, bool), s, signs={})
    mono = fit_confidence(q, np.ones(n, bool), s)
    j = list(mono.features).index("q_chamfer_rel")
    assert free.coef[j] > 0.5 and mono.coef[j] <= 1e-9
    assert mono.coef[list(mono.features).index("q_support")] > 0


def test_groups_rule_needs_the_groups_and_scores_each_on_a_model_of_the_others():
    rng = np.random.default_rng(5)
    n = 240
    sup = rng.uniform(0.2, 1.0, n)
    s = sup + rng.normal(0, 0.05, n) > 0.5
    q = pd.DataFrame({"q_support": sup})
    lab = np.arange(n) % 4
    with pytest.raises(ValueError, match="threshold_folds"):
        fit_confidence(q, np.ones(n, bool), s, rule="groups")
    m = fit_confidence(q, np.ones(n, bool), s, rule="groups", threshold_folds=lab)
    assert m.train["rule"] == "groups" and 0 < m.threshold < 1
    pr = precision_recall(m.confident(q, np.ones(n, bool)), s)
    assert pr.precision >= 0.95 and pr.recall >= 0.80
