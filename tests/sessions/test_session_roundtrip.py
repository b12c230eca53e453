"""Write random frames, streams and images with the real writer; read back exactly the same."""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from sessionkit import CAMERA, frame_row, image_for, write_frames

from rigcore.config import RigConfig, from_dict
from rigcore.errors import SessionError
from rigcore.optics import CameraModel
from sessions import SessionWriter, open_session, split_flags, validate_session
from sessions.schema import FRAME_COLUMNS, STREAM_COLUMNS

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
int64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\n\r\x00"), max_size=20)
flag = st.from_regex(r"\A[A-Za-z0-9_.-]{1,12}\Z")


def _same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        a, b = float(a), float(b)
        return (math.isnan(a) and math.isnan(b)) or a == b
    return a == b


@st.composite
def frame_rows(draw):
    n = draw(st.integers(0, 6))
    idx = sorted(draw(st.sets(st.integers(0, 10**6), min_size=n, max_size=n)))
    rows = []
    for k in idx:
        row = {"index": k}
        for c in FRAME_COLUMNS[1:]:
            if c.name == "image" or draw(st.booleans()) is False and c.kind != "bool":
                continue  # omitted: the default must come back
            if c.kind == "float":
                row[c.name] = draw(floats)
            elif c.kind == "int":
                row[c.name] = draw(int64)
            elif c.kind == "bool":
                row[c.name] = draw(st.booleans())
            elif c.kind == "flags":
                row[c.name] = draw(st.lists(flag, max_size=3))
        rows.append(row)
    return rows


@SETTINGS
@given(rows=frame_rows())
def test_frames_round_trip_exactly(rows):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s"
        with SessionWriter.create(path, {"kind": "imported"}) as w:
            for r in rows:
                w.append_frame(r)
        s = open_session(path)
        assert s.status == "complete" and s.problems == []
        assert len(s.frames) == len(rows)
        assert list(s.frames.columns) == [c.name for c in FRAME_COLUMNS]
        for r, (_, got) in zip(rows, s.frames.iterrows(), strict=True):
            for c in FRAME_COLUMNS:
                want = r.get(c.name, c.default)
                if c.kind == "flags":
                    want = ";".join(want) if isinstance(want, list) else want
                    assert split_flags(got[c.name]) == split_flags(want)
                assert _same(got[c.name], want), (c.name, got[c.name], want)
        assert s.last_index == (rows[-1]["index"] if rows else -1)


KINDS = {"f": "float", "i": "int", "b": "bool", "s": "str"}
VALUES = {"float": floats, "int": int64, "bool": st.booleans(), "str": text}


@st.composite
def stream_spec(draw):
    names = draw(st.lists(st.from_regex(r"\A[a-z][a-z0-9_]{0,8}\Z"), min_size=1, max_size=5, unique=True))
    kinds = {n: draw(st.sampled_from(list(KINDS.values()))) for n in names}
    rows = draw(st.lists(st.fixed_dictionaries({n: VALUES[k] for n, k in kinds.items()}), max_size=8))
    return kinds, rows


@SETTINGS
@given(spec=stream_spec())
def test_declared_stream_round_trips_exactly(spec):
    kinds, rows = spec
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s"
        with SessionWriter.create(path, {"kind": "imported"}) as w:
            sw = w.stream("custom", kinds)
            for r in rows:
                sw.append(r)
        s = open_session(path)
        df = s.stream("custom")
        assert list(df.columns) == list(kinds)
        assert len(df) == len(rows)
        for r, (_, got) in zip(rows, df.iterrows(), strict=True):
            for n in kinds:
                assert _same(got[n], r[n]), (n, got[n], r[n])
        assert s.stream_table("custom").problems == []


images = st.one_of(
    hnp.arrays(st.sampled_from([np.uint8, np.uint16]), st.tuples(st.integers(1, 9), st.integers(1, 9))),
    hnp.arrays(st.sampled_from([np.uint8, np.uint16]),
               st.tuples(st.integers(1, 9), st.integers(1, 9), st.sampled_from([3, 4]))),
)


@SETTINGS
@given(imgs=st.lists(images, min_size=1, max_size=4), fmt=st.sampled_from(["png", "tiff"]))
def test_images_round_trip_exactly(imgs, fmt):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s"
        with SessionWriter.create(path, {"kind": "imported", "image_format": fmt}) as w:
            for k, img in enumerate(imgs):
                rel = w.write_image(k, img)
                assert rel == f"images/frame_{k:06d}.{fmt}"
                w.append_frame({"index": k, "trigger_host_time_s": float(k), "image": rel})
        s = open_session(path)
        for k, img in enumerate(imgs):
            got = s.image(k)
            assert got.dtype == img.dtype and got.shape == img.shape
            np.testing.assert_array_equal(got, img)
        for (_row, got), img in zip(s.iter_frames(), imgs, strict=True):
            np.testing.assert_array_equal(got, img)



def _png_row_filters(data: bytes) -> set[int]:
    """The filter-type bytes of a non-interlaced PNG's rows (PNG spec, sections 5.3 and 7.3)."""
    import struct
    import zlib

    pos, idat, header = 8, b"", None
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    width, height, depth, colour = header[:4]
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[colour]
    row = 1 + width * channels * depth // 8
    raw = zlib.decompress(idat)
    return {raw[k * row] for k in range(height)}


@pytest.mark.parametrize("level", [0, 1, 3, 9])
@pytest.mark.parametrize("dtype, channels", [(np.uint8, 3), (np.uint8, 1), (np.uint16, 4)])
def test_png_levels_keep_pixels_and_use_one_row_filter(level, dtype, channels):
    # the encoder's fixed filter (SUB when compressing, none when storing) is a speed choice:
    # every level must still give the pixels back exactly
    import cv2

    from sessions.images import encode_image

    rng = np.random.default_rng(level)
    shape = (37, 53) if channels == 1 else (37, 53, channels)
    ramp = np.arange(53.0).reshape((1, 53) + (1,) * (len(shape) - 2)) * 3  # rows worth filtering
    img = (rng.normal(100, 20, shape) + ramp).clip(0, 255).astype(dtype)
    data = encode_image(img, "png", level)
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), img)
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):
        assert _png_row_filters(data) == ({1} if level > 0 else {0})  # 1: SUB, 0: none


@pytest.mark.parametrize("dtype, channels", [(np.uint8, 3), (np.uint8, 1), (np.uint8, 4),
                                             (np.uint16, 1), (np.uint16, 3), (np.uint16, 4)])
def test_fast_png_is_read_by_other_decoders_and_matches_opencvs(dtype, channels, monkeypatch):
    # the fast encoder writes the PNG container itself around ISA-L's deflate: its files must
    # be standard PNGs (Pillow reads them, with its own zlib and its own chunk parser) holding
    # the pixels OpenCV's libpng encoder stores, in PNG's RGB order and big-endian samples
    import io

    import cv2

    from sessions import images

    Image = pytest.importorskip("PIL.Image")  # Pillow: matplotlib's dependency
    if images._isal_zlib is None:
        pytest.skip("no isal: the fast encoder is not used")
    rng = np.random.default_rng(channels)
    top = 255 if dtype == np.uint8 else 65535
    shape = (41, 67) if channels == 1 else (41, 67, channels)
    img = rng.integers(0, top + 1, shape).astype(dtype)
    img[:, :20] = img[:, :1]  # runs, as a dark background gives
    fast = images.encode_image(img, "png", 3)
    assert _png_row_filters(fast) == {1}
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(fast, np.uint8), cv2.IMREAD_UNCHANGED), img)
    monkeypatch.setattr(images, "_isal_zlib", None)  # the fallback: OpenCV's libpng + zlib
    slow = images.encode_image(img, "png", 3)
    assert slow != fast
    for data in (fast, slow):
        with Image.open(io.BytesIO(data)) as pil:
            pil.load()
            mode = pil.mode
            got = np.array(pil)
        if dtype == np.uint16 and channels > 1:
            continue  # Pillow opens 16-bit colour PNGs as 8 bits: compared by OpenCV above
        want = img if channels == 1 else cv2.cvtColor(
            img, cv2.COLOR_BGR2RGB if channels == 3 else cv2.COLOR_BGRA2RGBA)
        np.testing.assert_array_equal(got.astype(dtype), want, err_msg=mode)


def _png_chunks(data: bytes) -> list[tuple[bytes, int]]:
    """``(type, length)`` of each chunk of a PNG file."""
    import struct

    pos, out = 8, []
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        out.append((kind, n))
        pos += 12 + n
    return out


def test_fast_png_of_noise_splits_its_stream_into_small_idat_chunks():
    # sensor noise deflates to slightly more than its rows: one IDAT that long is beyond
    # what some decoders accept (libpng's chunk limit), chunks of at most 1 MiB are not
    import cv2

    from sessions import images

    if images._isal_zlib is None:
        pytest.skip("no isal: the fast encoder is not used")
    img = np.random.default_rng(5).integers(0, 65536, (600, 1000, 3)).astype(np.uint16)
    data = images.encode_image(img, "png", 3)
    chunks = _png_chunks(data)
    idat = [n for kind, n in chunks if kind == b"IDAT"]
    assert [k for k, _ in chunks] == [b"IHDR"] + [b"IDAT"] * len(idat) + [b"IEND"]
    assert len(idat) > 3 and max(idat) <= 1 << 20 and sum(idat) > img.nbytes
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), img)


def test_truncated_fast_png_is_a_clear_error(tmp_path):
    from rigcore.errors import SessionError
    from sessions import images
    from sessions.images import read_image_file, write_image_file

    if images._isal_zlib is None:
        pytest.skip("no isal: the fast encoder is not used")
    img = np.random.default_rng(0).integers(0, 256, (30, 40, 3)).astype(np.uint8)
    path = tmp_path / "frame.png"
    write_image_file(path, img)
    np.testing.assert_array_equal(read_image_file(path), img)
    assert [k for k, _ in _png_chunks(path.read_bytes())] == [b"IHDR", b"IDAT", b"IEND"]
    path.write_bytes(path.read_bytes()[:-40])  # the IDAT's end and IEND lost
    with pytest.raises(SessionError, match="corrupt or truncated"):
        read_image_file(path)


def test_standard_streams_and_meta_round_trip(make_session):
    path = make_session(n=4)
    s = open_session(path)
    assert s.meta.kind == "sweep" and s.meta.target == "cubesat_2u"
    assert s.camera_model() == CAMERA
    assert s.rig_config() == RigConfig()
    assert from_dict(RigConfig, s.meta.rig) == RigConfig()
    assert s.meta.devices == {"stage": {"serial": "55"}}
    assert s.meta.counts["frames"] == 4 and s.meta.counts["images"] == 4
    assert s.meta.counts["streams"] == {"mocap": 8, "stage": 4}
    assert s.stream_names() == ["mocap", "stage"]
    stage, mocap = s.stream("stage"), s.stream("mocap")
    assert list(stage.columns) == [c.name for c in STREAM_COLUMNS["stage"]]
    assert list(mocap.columns) == [c.name for c in STREAM_COLUMNS["mocap"]]
    assert stage["moving"].dtype == bool and mocap["frame_number"].dtype == np.int64
    assert set(mocap["body"]) == {"cubesat", "camera_support"}
    want = frame_row(3, "images/frame_000003.png")
    got = s.frames.iloc[3]
    for k, v in want.items():
        assert _same(got[k], v), k
    np.testing.assert_array_equal(s.image(3), image_for(3))
    assert validate_session(path).ok


def test_iter_frames_yields_one_image_at_a_time(make_session):
    s = open_session(make_session(n=3))
    it = s.iter_frames()
    row, img = next(it)
    assert row["index"] == 0 and img.shape == (CAMERA.height, CAMERA.width)
    assert [r["index"] for r, _ in it] == [1, 2]
    assert all(img is None for _, img in s.iter_frames(images=False))


def test_create_refuses_a_non_empty_folder_and_accepts_an_empty_one(tmp_path):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("keep me")
    with pytest.raises(SessionError, match="not empty"):
        SessionWriter.create(tmp_path / "busy", {"kind": "sweep"})
    assert (tmp_path / "busy" / "notes.txt").read_text() == "keep me"
    (tmp_path / "empty").mkdir()
    SessionWriter.create(tmp_path / "empty", {"kind": "sweep"}).close()
    assert open_session(tmp_path / "empty").status == "complete"
    (tmp_path / "file").write_text("x")
    with pytest.raises(SessionError, match="not a folder"):
        SessionWriter.create(tmp_path / "file", {"kind": "sweep"})
    # no temporary build folders left behind
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_create_is_atomic_a_kill_before_the_rename_leaves_no_session(tmp_path, monkeypatch):
    import sessions.writer as wmod

    def killed(*a, **k):
        raise KeyboardInterrupt  # not an OSError: nothing cleans up, as with SIGKILL

    monkeypatch.setattr(wmod.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        SessionWriter.create(tmp_path / "s", {"kind": "sweep"})
    assert not (tmp_path / "s").exists()
    with pytest.raises(SessionError, match="does not exist"):
        open_session(tmp_path / "s")


def test_bad_meta_and_bad_rows_raise_before_writing(tmp_path):
    with pytest.raises(ValueError, match="kind"):
        SessionWriter.create(tmp_path / "a", {"kind": "party"})
    with pytest.raises(ValueError, match="cannot be set"):
        SessionWriter.create(tmp_path / "b", {"kind": "sweep", "status": "complete"})
    w = SessionWriter.create(tmp_path / "c", {"kind": "sweep"})
    with pytest.raises(ValueError, match="unknown column"):
        w.append_frame({"index": 0, "angel_deg": 1.0})
    with pytest.raises(ValueError, match="'angle_deg' holds float"):
        w.append_frame({"index": 0, "angle_deg": "ten"})
    with pytest.raises(ValueError, match="index"):
        w.append_frame({"angle_deg": 1.0})
    with pytest.raises(ValueError, match="newlines"):
        w.stream("notes", {"text": "str"}).append({"text": "a\nb"})
    with pytest.raises(ValueError, match="flag"):
        w.append_frame({"index": 0, "flags": ["bad flag"]})
    with pytest.raises(ValueError, match="64-bit"):
        w.append_frame({"index": 0, "camera_frame_counter": 2**64})
    w.append_frame({"index": 0})
    with pytest.raises(ValueError, match="not after the last frame 0"):
        w.append_frame({"index": 0})
    with pytest.raises(ValueError, match="not after"):
        w.write_image(0, np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="uint8 or uint16"):
        w.write_image(1, np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="standard"):
        w.stream("stage", {"host_time_s": "str"})
    with pytest.raises(ValueError, match="declare its columns"):
        w.stream("other")
    with pytest.raises(ValueError, match="not allowed"):
        w.stream("../escape", {"a": "int"})
    w.close()
    s = open_session(tmp_path / "c")
    assert len(s.frames) == 1 and s.problems == []  # nothing half-written by the refused rows
    assert s.stream("notes").empty
    with pytest.raises(SessionError, match="closed"):
        w.append_frame({"index": 1})


def test_context_manager_closes_interrupted_with_the_exception_text(tmp_path):
    with pytest.raises(RuntimeError):
        with SessionWriter.create(tmp_path / "s", {"kind": "sweep", "camera": CAMERA}) as w:
            write_frames(w, range(2))
            raise RuntimeError("stage stalled at 12.3 deg")
    s = open_session(tmp_path / "s")
    assert s.status == "interrupted" and s.meta.status_on_disk == "interrupted"
    assert s.meta.reason == "RuntimeError: stage stalled at 12.3 deg"
    assert s.meta.ended_utc and len(s.frames) == 2
    r = validate_session(tmp_path / "s")
    assert r.ok and "interrupted" in r.codes()


def test_update_meta_merges_and_rewrites_atomically(tmp_path):
    w = SessionWriter.create(tmp_path / "s", {"kind": "calibration", "metadata": {"a": 1}})
    w.update_meta(metadata={"b": np.float64(2.5)}, devices={"camera": {"serial": 1234}},
                  camera=CAMERA)
    s = open_session(tmp_path / "s")  # readable while recording
    assert s.meta.metadata == {"a": 1, "b": 2.5}
    assert s.camera_model() == CAMERA and s.meta.devices == {"camera": {"serial": 1234}}
    with pytest.raises(ValueError):
        w.update_meta(status="complete")
    w.close()
    # no temporary file is left; the one dot-file is the writer's lock file, which stays
    assert [p.name for p in (tmp_path / "s").glob(".*")] == [".writer.lock"]


def test_calibration_session_uses_the_same_table_with_empty_angles(tmp_path):
    with SessionWriter.create(tmp_path / "c", {"kind": "calibration", "camera": CAMERA}) as w:
        for k in range(3):
            rel = w.write_image(k, image_for(k))
            row = frame_row(k, rel)
            del row["nominal_angle_deg"], row["angle_deg"]
            w.append_frame(row)
    s = open_session(tmp_path / "c")
    assert s.frames["angle_deg"].isna().all() and s.frames["nominal_angle_deg"].isna().all()
    assert validate_session(tmp_path / "c").ok


def test_camera_model_missing_is_a_clear_error(tmp_path):
    SessionWriter.create(tmp_path / "s", {"kind": "imported"}).close()
    with pytest.raises(SessionError, match="no camera intrinsics"):
        open_session(tmp_path / "s").camera_model()
    with pytest.raises(SessionError, match="no frame 3"):
        open_session(tmp_path / "s").image(3)


def test_auto_columns_infer_their_kind(tmp_path):
    with SessionWriter.create(tmp_path / "s", {"kind": "imported"}) as w:
        sw = w.stream("misc", ["n", "x", "ok", "label"])
        sw.append({"n": 1, "x": 0.5, "ok": True, "label": "a,b"})
        sw.append({"n": 2, "x": float("nan"), "ok": False, "label": '"q"'})
    df = open_session(tmp_path / "s").stream("misc")
    assert df["n"].dtype == np.int64 and df["x"].dtype == np.float64 and df["ok"].dtype == bool
    assert list(df["label"]) == ["a,b", '"q"']
    pd.testing.assert_series_equal(df["n"], pd.Series([1, 2], name="n"))


def test_concurrent_stream_writers_keep_every_row_whole(tmp_path):
    import threading

    w = SessionWriter.create(tmp_path / "s", {"kind": "sweep"})
    mocap = w.stream("mocap")

    def pump(body: str) -> None:
        for k in range(300):
            mocap.append({"host_time_s": float(k), "body": body, "qw": 1.0, "tracked": False})

    threads = [threading.Thread(target=pump, args=(b,)) for b in ("a", "b", "c")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    w.close()
    s = open_session(tmp_path / "s")
    t = s.stream_table("mocap")
    assert t.problems == [] and len(t.df) == 900
    assert t.df.groupby("body").size().to_dict() == {"a": 300, "b": 300, "c": 300}
    assert s.meta.counts["streams"]["mocap"] == 900


def test_camera_model_round_trip_through_yaml_is_exact(tmp_path):
    cam = CameraModel(fx=1400.123456789, fy=1399.9, cx=962.3, cy=556.8, width=1920, height=1080,
                      k1=-0.17, k2=0.027, p1=2e-4, p2=-1e-4, k3=1e-9)
    SessionWriter.create(tmp_path / "s", {"kind": "sweep", "camera": cam}).close()
    assert open_session(tmp_path / "s").camera_model() == cam
