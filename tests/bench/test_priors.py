"""bench/priors.py: the tuning labs with chosen range priors (its cells and its options)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def priors(bench_script):
    return bench_script("priors")


def test_each_lab_gets_each_prior_and_its_own_number(priors):
    labs = priors.gen.TRAIN[:2]
    cells = priors.prior_cells([0.0, 0.8, 1.0, 1.2], labs)
    assert [c.number for c in cells] == list(range(1, 9))
    assert [c.prior for c in cells[:4]] == ["none", "-20", "+0", "+20"]
    for c in cells:
        base = labs[(c.number - 1) // 4]
        assert (c.seed, c.range_m, c.lighting, c.background) == (
            base.seed, base.range_m, base.lighting, base.background)
        assert c.seed in priors.gen.TUNING_SEEDS  # nothing held out
    # the prior the methods get: the set-up range times the factor, or none
    assert cells[0].prior_m(True) is None
    assert cells[1].prior_m(True) == pytest.approx(0.8 * labs[0].range_m)
    assert cells[2].prior_m(True) == pytest.approx(labs[0].range_m)
    assert cells[3].prior_m(True) == pytest.approx(1.2 * labs[0].range_m)


def test_options_name_a_method_and_hold_a_json_object(priors):
    got = priors.parse_options(['svd={"marker_weight": 0.3}'], ("svd", "silhouette"))
    assert got == {"svd": {"marker_weight": 0.3}}
    for bad, match in [("svd", "METHOD=JSON"), ('sil={"a": 1}', "METHOD=JSON"),
                       ("svd={oops", "not JSON"), ("svd=[1, 2]", "JSON object")]:
        with pytest.raises(ValueError, match=match):
            priors.parse_options([bad], ("svd", "silhouette"))


def test_a_tally_counts_right_and_wrong_returned_poses(priors):
    rows = [{"returned": True, "e_t": 0.01, "e_r": 0.01, "cpu_s": 0.5},
            {"returned": True, "e_t": 0.5, "e_r": 0.01, "cpu_s": 0.5},
            {"returned": True, "e_t": 0.01, "e_r": 0.5, "cpu_s": 0.5},  # 29 deg
            {"returned": False, "e_t": float("nan"), "e_r": float("nan"), "cpu_s": 1.0}]
    assert priors.tally(rows) == (1, 2, 2.5)


def test_bad_arguments_are_refused_with_the_reason(priors, capsys):
    for argv, match in [(["--factors", "x"], "comma-separated numbers"),
                        (["--factors", "-1"], ">= 0"),
                        (["--methods", "foo"], "--methods"),
                        (["--cells", "11"], "numbered"),
                        (["--options", "svd"], "METHOD=JSON"),
                        (["--options", 'svd={"nope": 1}'], "unknown option 'nope'"),
                        (["--options", 'silhouette={"regions": {"fallback_edge_levels": [2]}}'],
                         "fallback_edge_levels")]:
        with pytest.raises(SystemExit):
            priors.main(argv)
        assert match in capsys.readouterr().err


def test_a_quick_run_prints_each_prior_and_its_total(priors, capsys):
    assert priors.main(["--methods", "svd", "--cells", "1", "--factors", "0,1.2",
                        "--quick", "1", "--options", 'svd={"marker_weight": 0.6}']) == 0
    out = capsys.readouterr().out
    assert "nothing held out" in out and '"marker_weight": 0.6' in out
    assert "total svd        prior   none:" in out and "total svd        prior    +20:" in out
    assert "of 1 frames" in out and "peak RSS" in out
