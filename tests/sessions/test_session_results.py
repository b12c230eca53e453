"""Offline results live in results/<method>/ and never touch the recorded data."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from rigcore import geometry as g
from rigcore.errors import SessionError
from sessions import validate_session
from sessions.results import ResultsWriter, list_results, read_results


def tree_digest(root: Path) -> dict[str, str]:
    out = {}
    for dirpath, _, files in os.walk(root):
        for n in files:
            p = Path(dirpath) / n
            rel = p.relative_to(root).as_posix()
            if not rel.startswith("results/"):
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_results_round_trip_and_leave_recorded_data_alone(make_session, rng):
    path = make_session(n=4)
    before = tree_digest(path)
    T = [g.from_rotvec(rng.normal(size=3), rng.normal(size=3)) for _ in range(3)]
    with ResultsWriter.create(path, "svd", quality_columns={"n_lines": "int", "score": "float"},
                              params={"canny_low": 50, "roi_px": np.int64(450)}) as rw:
        for k in range(3):
            rw.append({"index": k, "success": True, "T_cam_model": T[k], "n_lines": 10 + k,
                       "score": 0.5 * k, "time_s": 0.01})
        rw.append({"index": 3, "success": False, "reason": "no silhouette, target too dark"})
        rel = rw.write_debug_image(3, np.zeros((4, 5, 3), np.uint8), "edges")
    assert rel == "results/svd/debug/frame_000003_edges.png" and (path / rel).is_file()
    assert tree_digest(path) == before
    res = read_results(path, "svd")
    assert res.status == "complete" and res.run["params"] == {"canny_low": 50, "roi_px": 450}
    df = res.estimates
    assert list(df.columns[-2:]) == ["n_lines", "score"]
    assert list(df["n_lines"]) == [10, 11, 12, -1] and df["reason"].iloc[3].startswith("no silhouette")
    Ts, ok = res.poses()
    assert list(ok) == [True, True, True, False]
    for k in range(3):
        assert g.rotation_error_rad(Ts[k], T[k]) < 1e-12
        np.testing.assert_allclose(Ts[k][:3, 3], T[k][:3, 3], atol=1e-15)
    np.testing.assert_array_equal(Ts[3], np.eye(4))
    assert list_results(path) == ["svd"]
    assert validate_session(path).ok


def test_results_refuse_to_overwrite_unless_asked(make_session):
    path = make_session(n=2)
    ResultsWriter.create(path, "silhouette").close()
    with pytest.raises(SessionError, match="overwrite=True"):
        ResultsWriter.create(path, "silhouette")
    with ResultsWriter.create(path, "silhouette", overwrite=True) as rw:
        rw.append({"index": 1, "success": False})
    assert len(read_results(path, "silhouette").estimates) == 1


def test_results_resume_knows_what_is_done(make_session):
    path = make_session(n=5)
    rw = ResultsWriter.create(path, "svd")
    for k in range(3):
        rw.append({"index": k, "success": False, "reason": "x"})
    del rw  # killed: never closed
    est = path / "results" / "svd" / "estimates.csv"
    with open(est, "a") as f:
        f.write("3,tr")  # half a row
    assert read_results(path, "svd").status == "interrupted"
    rw = ResultsWriter.resume(path, "svd")
    assert rw.done_indices == {0, 1, 2}
    rw.append({"index": 3, "success": False})
    rw.close()
    res = read_results(path, "svd")
    assert list(res.estimates["index"]) == [0, 1, 2, 3] and res.problems == []
    assert len(res.run["resumed_utc"]) == 1


def test_results_resume_refuses_a_damaged_table_without_changing_it(make_session):
    path = make_session(n=5)
    rw = ResultsWriter.create(path, "svd")
    for k in range(3):
        rw.append({"index": k, "success": False, "reason": "x"})
    rw.close("interrupted", "test")
    est = path / "results" / "svd" / "estimates.csv"
    good = est.read_bytes()
    garbage = bytes(range(128, 256)) * 15 + b"\x00\xff\xfe\n\x01\x02"  # no final newline
    lines = good.decode().splitlines(keepends=True)
    for content in (garbage, "".join([*lines[:2], "oops,garbage\n", *lines[2:]]).encode() + b"3,tr"):
        est.write_bytes(content)
        with pytest.raises(SessionError, match="cannot resume results/svd/estimates.csv.*nothing was changed"):
            ResultsWriter.resume(path, "svd")
        assert est.read_bytes() == content


def test_results_names_and_misuse(make_session, tmp_path):
    path = make_session(n=1)
    for bad in ("../frames", "a/b", "", ".hidden"):
        with pytest.raises(ValueError, match="not allowed"):
            ResultsWriter.create(path, bad)
    with pytest.raises(SessionError, match="not a labrig session"):
        (tmp_path / "empty").mkdir()
        ResultsWriter.create(tmp_path / "empty", "svd")
    rw = ResultsWriter.create(path, "svd")
    with pytest.raises(ValueError, match="unknown column"):
        rw.append({"index": 0, "success": True, "inliers": 3})
    with pytest.raises(ValueError, match="required"):
        rw.append({"index": 0})
    rw.close()
    with pytest.raises(SessionError, match="closed"):
        rw.append({"index": 0, "success": True})
