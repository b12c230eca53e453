"""``labrig demo``: a short end-to-end run on the simulated rig (few frames, a small grid)."""

from __future__ import annotations

import pytest

from labrig.demo import run_demo
from rigcore.errors import LabrigError
from sessions import open_session
from sessions.results import read_results

# a reduced silhouette grid keeps the view database small (36 views instead of 756)
SMALL_GRID = {"silhouette": {"grid": {"ranges_mm": [1600.0], "elevations_deg": [-20.0, 0.0, 20.0],
                                      "azimuth_step_deg": 30.0}}}


# a hang guard, not a time check: the live worker runs at nice +10, and under 4 busy loops on
# the 2 cores its backlog was still running at 240 s (the calibration and sweep were done)
@pytest.mark.timeout(480)
def test_short_demo_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("LABRIG_CACHE_DIR", str(tmp_path / "cache"))  # the view database
    lines: list[str] = []
    res = run_demo(tmp_path / "demo", calibration_images=6, sweep_frames=3,
                   workers=1, executor="serial", options=SMALL_GRID, calibration_report=False,
                   quiet=True, echo=lines.append)
    text = "\n".join(lines)
    for k in range(1, 6):
        assert f"[{k}/5]" in text
    # the calibration was estimated from the calibration session, then used for the truth
    assert res.calibration_file.exists()
    assert open_session(res.calibration_session).meta.kind == "calibration"
    assert res.report.evaluation.calibration_source.startswith("calibration file")
    sweep = open_session(res.sweep_session)
    assert sweep.meta.kind == "sweep" and len(sweep) == 3
    for m in ("svd", "silhouette"):
        est = read_results(res.sweep_session, m).estimates
        assert sorted(est["index"]) == [0, 1, 2]
        assert f"{m} (ours)" in res.table
    assert "26.5 %" in res.table and "35.2 %" in res.table      # the reference beside ours
    assert res.table in text
    # the sweep was processed live: step 4 found nothing left to do
    assert res.live is not None and res.live.status == "complete", res.live
    assert all(r.processed == 0 and r.skipped == 3 for r in res.runs.values()), res.runs
    assert (res.out / "report" / "report.html").exists()
    # the calibration against the simulation's truth, beside its bounds, in the summary only
    chk = res.calibration_check
    assert {"position_mm", "angle_deg", "bound_position_mm", "bound_angle_deg", "inside"} <= set(chk)
    assert 0 < chk["bound_angle_deg"] < 0.5 and chk["position_mm"] < 5
    assert text.count("calibration against the simulated truth (demo only)") == 2
    assert list((tmp_path / "cache").glob("silhouette-db-*.npz"))
    with pytest.raises(LabrigError, match="not empty"):
        run_demo(tmp_path / "demo", quiet=True, echo=lines.append)


def test_command_line_refuses_a_folder_in_use(tmp_path):
    from labrig.cli import main

    (tmp_path / "old.txt").write_text("keep me")
    assert main(["demo", "--out", str(tmp_path), "--quiet"]) == 2
    assert (tmp_path / "old.txt").read_text() == "keep me"
