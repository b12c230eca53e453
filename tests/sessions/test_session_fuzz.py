"""Damaged sessions: the validator reports, it never crashes; the reader raises only SessionError."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sessionkit import CAMERA, write_frames

from rigcore.errors import SessionError
from sessions import SessionWriter, open_session, validate_session
from sessions.results import ResultsWriter, read_results

FILES = ["session.yaml", "frames.csv", "streams/stage.csv", "streams/mocap.csv",
         "results/svd/estimates.csv", "results/svd/run.yaml", "truth/frames.csv", "truth/world.yaml"]


@pytest.fixture(scope="module")
def template():
    d = Path(tempfile.mkdtemp())
    path = d / "s"
    with SessionWriter.create(path, {"kind": "sweep", "camera": CAMERA}) as w:
        write_frames(w, range(3))
        w.write_truth("world", {"T_support_cam": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]})
        w.truth_table().append({"index": 0, "qw": 1.0})
    with ResultsWriter.create(path, "svd", quality_columns={"n": "int"}) as rw:
        rw.append({"index": 0, "success": False})
    yield path
    shutil.rmtree(d)


def exercise(path: Path) -> None:
    report = validate_session(path)
    assert isinstance(report.ok, bool)
    str(report)
    try:
        s = open_session(path)
    except SessionError:
        return
    s.stream_names()
    for name in s.stream_names():
        try:
            s.stream(name)
        except SessionError:
            pass
    for _, _img in s.iter_frames(images=False):
        pass
    try:
        read_results(path, "svd")
    except SessionError:
        pass


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(FILES), pos=st.floats(0, 1), junk=st.binary(min_size=0, max_size=12),
       cut=st.booleans())
def test_byte_damage_never_crashes(template, which, pos, junk, cut):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s"
        shutil.copytree(template, path)
        f = path / which
        data = f.read_bytes()
        k = int(pos * len(data))
        f.write_bytes(data[:k] + junk + (b"" if cut else data[k + len(junk):]))
        exercise(path)


HOSTILE_META = [
    {"streams": {1: {"a": "int"}, "stage": "float"}},
    {"streams": {"../x": {"a": "int"}}},
    {"streams": {"stage": {"host_time_s": "complex"}}},
    {"streams": [1, 2]},
    {"truth_tables": {"frames": None}},
    {"counts": {"frames": "many", "streams": [1]}},
    {"camera": [1, 2, 3]},
    {"rig": {"stage": {"driver": "warp"}}},
    {"status": None, "kind": 3, "image_format": None},
    {"resumed_utc": "yesterday"},
    {"resumed_utc": [1, None]},
    {"created_utc": 5, "ended_utc": None},
    {"schema_version": "1"},
    {"schema_version": True},
    {"metadata": None, "devices": None},
]


@pytest.mark.parametrize("patch", HOSTILE_META)
def test_hostile_session_yaml_values_are_reported_not_crashes(template, tmp_path, patch):
    path = tmp_path / "s"
    shutil.copytree(template, path)
    meta = yaml.safe_load((path / "session.yaml").read_text())
    meta.update(patch)
    (path / "session.yaml").write_text(yaml.safe_dump(meta))
    report = validate_session(path)
    assert not report.ok or patch.get("rig"), str(report)
    exercise(path)
