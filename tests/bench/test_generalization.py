"""The held-out scenario benchmark runs end to end (a smoke test: one frame per sweep).

``bench/generalization.py --quick 1 --cells 1,6 --methods svd``: five tuning sweeps (seeds
0-4) fit the confidence model, two held-out cells (seeds 100 and 105: 1.63 m with no prior
under the lamp in the cluttered lab; 1.2 m with a prior 20 % long under the hard sun in
front of the curtain) are scored. The figures of one frame say nothing of the methods:
the test checks the bench's bookkeeping (what each cell got as prior, what it counts and
prints), not the initializer.
"""

from __future__ import annotations

import json

import pytest


@pytest.fixture
def gen(bench_script):
    return bench_script("generalization")


def test_matrix_is_held_out_and_covers_the_factors(gen):
    assert 12 <= len(gen.CELLS) <= 16
    assert {c.seed for c in gen.CELLS} <= set(range(100, 110))
    assert {c.seed for c in gen.TRAIN} <= {0, 1, 2, 3, 4}
    assert {c.range_m for c in gen.CELLS} >= {1.2, 1.63, 2.5}
    assert {c.prior for c in gen.CELLS} == {"none", "-20", "+20"}
    assert {c.lighting for c in gen.CELLS} == {"lamp", "sun", "dim"}
    assert {c.background for c in gen.CELLS} >= {"clutter", "curtain"}
    # a prior 20 % off is off the set-up range, never the simulator's exact one
    c = next(c for c in gen.CELLS if c.prior == "+20")
    assert c.prior_m(True) == c.range_m * 1.2
    none = next(c for c in gen.CELLS if c.prior == "none")
    assert none.prior_m(True) is None and none.prior_m(False) == gen.RIG_PRIOR_M


def test_quick_run_prints_cells_worst_cell_and_targets(gen, tmp_path, capsys):
    out = tmp_path / "figures.json"
    frames = tmp_path / "frames"
    assert gen.main(["--quick", "1", "--cells", "1,6", "--methods", "svd", "--json", str(out),
                     "--save-frames", str(frames)]) == 0
    text = capsys.readouterr().out
    assert "confidence fitted on the tuning seeds [0, 1, 2, 3, 4] only" in text
    assert "worst cell" in text and "mean of 2 cells" in text
    for target in ("success >= 90 % in every cell", "median time per frame <= 0.45 s",
                   "confidence precision >= 95 % at recall >= 80 % in every cell"):
        line = next(ln for ln in text.splitlines() if target in ln)
        assert line.split(target)[1].split()[0] in ("met", "MISSED")
    assert "peak memory of one estimate" in text
    # the machine's speed beside the times: before and after, and the frame times in its units
    assert "machine speed reference (before): " in text
    assert "machine speed reference (after): " in text
    assert "time per frame in reference units" in text
    data = json.loads(out.read_text())
    assert len(data["speed_reference_s"]) == 2 and all(r > 0 for r in data["speed_reference_s"])
    figs = {f["cell"]: f for f in data["figures"]["svd"]}
    assert set(figs) == {1, 6}
    assert figs[1]["prior_m"] is None  # SVD takes no prior: "none" is none
    assert abs(figs[6]["prior_m"] - 1.2 * 1.2) < 1e-12
    for f in figs.values():
        assert f["n"] == 1 and 0.0 <= f["success"] <= 1.0
        assert f["false_pos"] <= f["returned"] <= f["n"]
        assert f["median_s"] > 0

    # the frames cache: one CSV per sweep and method, and the same figures without a re-run
    assert (frames / "frames.json").is_file()
    assert len(list(frames.glob("tuning_*_svd.csv"))) == len(gen.TRAIN)
    assert sorted(p.name for p in frames.glob("cell_*_svd.csv")) == [
        "cell_01_seed100_svd.csv", "cell_06_seed105_svd.csv"]
    again = tmp_path / "again.json"
    assert gen.main(["--from-frames", str(frames), "--cells", "1,6", "--methods", "svd",
                     "--json", str(again)]) == 0
    assert "the initializers do not run" in capsys.readouterr().out
    redo = {f["cell"]: f for f in json.loads(again.read_text())["figures"]["svd"]}
    for k, f in figs.items():
        for key in ("n", "success", "returned", "false_pos", "prior_m", "median_s"):
            assert redo[k][key] == f[key], (k, key)
    # a method or a cell that was not saved: a clear error, not a crash
    assert gen.main(["--from-frames", str(frames), "--cells", "2", "--methods", "svd"]) == 2
    assert "--save-frames" in capsys.readouterr().err


def test_per_group_rule_in_the_bench_is_fitted_on_tuning_labs_only(gen):
    assert len(gen.TRAIN) >= 5 and {c.seed for c in gen.TRAIN} <= set(gen.TUNING_SEEDS)
    # the tuning labs differ from every held-out cell in the world seed
    assert not {c.seed for c in gen.TRAIN} & {c.seed for c in gen.CELLS}


def test_cells_are_chosen_by_number_with_a_clear_error(gen):
    assert gen.select_cells("", gen.CELLS) == gen.CELLS
    assert [c.number for c in gen.select_cells("8, 1", gen.CELLS)] == [1, 8]
    with pytest.raises(ValueError, match="comma-separated cell numbers 1-16"):
        gen.select_cells("1;8", gen.CELLS)
    with pytest.raises(ValueError, match=r"numbered 1-10, got \[11\]"):
        gen.select_cells("11", gen.TRAIN)
