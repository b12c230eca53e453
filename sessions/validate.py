"""Validation of a session folder: every rule, every problem at once, each with file and line.

The rules are listed in ``docs/session-format.md`` ("Validation"); each problem
carries the rule's ``code``. Errors make a session invalid. Warnings do not:
they are the expected traces of an interruption (a half-written last row, an
image whose row was never written, a leftover temporary file) or harmless
oddities (an undeclared stream, an unknown key).

At most :data:`MAX_PER_RULE` problems of one rule are listed per file, then one
line that counts the rest.
"""

from __future__ import annotations

import os
import re
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from rigcore.errors import SessionError
from sessions._files import parse_utc, path_escape_reason
from sessions._table import Table
from sessions.images import read_image_file
from sessions.meta import USER_KEYS, WRITER_KEYS, load_meta_raw
from sessions.problems import Problem, ValidationReport
from sessions.reader import Session, open_session, read_declared_table
from sessions.schema import (
    CALIBRATION_FILE,
    CALIBRATION_REPORT_DIR,
    COLUMN_KINDS,
    FLAG_RE,
    FRAMES_FILE,
    IMAGE_FILE_RE,
    IMAGE_FORMATS,
    IMAGES_DIR,
    KINDS,
    LOGS_DIR,
    META_FILE,
    NAME_RE,
    RESULTS_DIR,
    STATUSES,
    STREAM_COLUMNS,
    STREAMS_DIR,
    SUPPORTED_SCHEMA_VERSIONS,
    TMP_SUFFIX,
    TRUTH_COLUMNS,
    TRUTH_DIR,
    WRITER_LOCK_FILE,
    Column,
    pose_column_names,
    split_flags,
)

MAX_PER_RULE = 50
QUAT_NORM_TOL = 5e-4
"""Allowed | |q| - 1 | of a stored quaternion: the mocap driver's own test for a tracked pose
(``| |q|^2 - 1 | < 1e-3``); float32 NatNet quaternions are within about 1e-7."""

_TOP_LEVEL = {META_FILE, FRAMES_FILE, IMAGES_DIR, STREAMS_DIR, TRUTH_DIR, RESULTS_DIR, LOGS_DIR,
              WRITER_LOCK_FILE, CALIBRATION_FILE, CALIBRATION_REPORT_DIR}

RULES: dict[str, str] = {
    "not_a_session": "no readable session.yaml mapping",
    "unknown_schema": "a schema_version this labrig does not read",
    "bad_meta": "a session.yaml value that is not allowed",
    "unknown_key": "a session.yaml key outside the format",
    "not_closed": "the session was never closed (the recorder was killed)",
    "interrupted": "the session was closed as interrupted",
    "no_camera": "no camera intrinsics recorded",
    "rig_config": "the recorded rig is not a valid configuration for this labrig",
    "time_order": "a time that goes backwards",
    "count_mismatch": "session.yaml counts that differ from the data",
    "truncated_row": "a half-written last line",
    "malformed_row": "a line that is not a row of the table",
    "malformed_header": "a header line that cannot be read",
    "empty_table": "a table file without even a header",
    "bad_value": "a cell that does not fit its column's kind",
    "wrong_columns": "a header that is not the declared columns",
    "index_order": "frame indices that do not strictly increase",
    "non_finite": "a missing or infinite value where one is required",
    "bad_quaternion": "a quaternion that is not of unit norm",
    "bad_flag": "a badly spelled flag",
    "path_escape": "a path that leaves the session folder",
    "symlink": "a symlink inside the folder",
    "image_outside_images": "a frame image outside images/",
    "image_name": "a frame image not named after its index",
    "missing_image": "a row whose image does not exist",
    "duplicate_image": "two rows with one image",
    "bad_image": "an image that does not decode",
    "image_size": "an image whose size differs from the intrinsics",
    "extra_image": "an image no row references",
    "missing_file": "a declared file that is missing",
    "undeclared_table": "a table not declared in session.yaml",
    "temp_file": "a leftover temporary file",
    "unexpected_file": "a file that is not part of the format",
    "bad_yaml": "a truth document that is not YAML",
    "bad_results": "results that cannot be read",
    "bad_calibration": "a recorded calibration that cannot be read or is not a rigid transform",
    "calibration_changed": "the calibration file a recorded calibration came from has changed",
    "unknown_frame": "a result for a frame that is not recorded",
}
"""Every rule's code, with what it finds (documented in docs/session-format.md)."""


class _Collector:
    """Problems in order, with the per-rule cap."""

    def __init__(self) -> None:
        self.problems: list[Problem] = []
        self._counts: dict[tuple[str, str], int] = defaultdict(int)

    def add(self, severity: str, file: str, line: int | None, message: str, code: str) -> None:
        assert code in RULES, f"undeclared validation rule {code!r}"
        key = (file, code)
        self._counts[key] += 1
        if self._counts[key] <= MAX_PER_RULE:
            self.problems.append(Problem(severity, file, line, message, code))  # type: ignore[arg-type]

    def extend(self, ps: Iterable[Problem]) -> None:
        for p in ps:
            self.add(p.severity, p.file, p.line, p.message, p.code)

    def finish(self) -> list[Problem]:
        out = list(self.problems)
        for (file, code), n in self._counts.items():
            if n > MAX_PER_RULE:
                sev = next(p.severity for p in self.problems if p.file == file and p.code == code)
                out.append(Problem(sev, file, None, f"... and {n - MAX_PER_RULE} more [{code}] problems",  # type: ignore[arg-type]
                                   code))
        return out


def validate_session(path: str | Path, decode_images: bool = True) -> ValidationReport:
    """Check a session folder against every rule of the format.

    Parameters
    ----------
    path : the session folder.
    decode_images : decode every image (finds corrupt files and wrong sizes);
        False only checks that each one exists.

    Returns
    -------
    ValidationReport : every problem found (``report.ok`` is True without errors).
    Never raises for a bad session; raises nothing but OS errors on an unreadable disk.
    """
    root = Path(path)
    rep = ValidationReport(str(root))
    c = _Collector()
    try:
        meta_raw, lines = load_meta_raw(root)
    except SessionError as e:
        c.add("error", META_FILE, _line_of(str(e)), str(e), "not_a_session")
        rep.problems = c.finish()
        return rep
    ok_version = _check_meta(meta_raw, lines, c)
    if not ok_version:
        rep.problems = c.finish()
        rep.status = str(meta_raw.get("status", ""))
        return rep
    try:
        s = open_session(root)
    except SessionError as e:  # pragma: no cover - _check_meta already caught what open refuses
        c.add("error", META_FILE, None, str(e), "bad_meta")
        rep.problems = c.finish()
        return rep
    rep.status = s.status
    closed_complete = s.meta.status_on_disk == "complete"
    c.extend(frame_table_problems(s))
    _check_frames(s, c)
    n_images = _check_images(s, c, decode_images, closed_complete)
    rows = _check_tables(s, STREAMS_DIR, s.meta.streams, STREAM_COLUMNS, c, closed_complete)
    truth_rows = _check_tables(s, TRUTH_DIR, s.meta.truth_tables, TRUTH_COLUMNS, c, closed_complete)
    _check_truth_docs(root, c)
    _check_results(s, c)
    _check_calibration(s, c)
    _check_tree(root, c)
    if closed_complete:
        _check_counts(s, lines, n_images, rows, truth_rows, c)
    rep.n_frames = len(s.frames)
    rep.n_images = n_images
    rep.problems = c.finish()
    return rep


# =========================================================================== session.yaml


def _line_of(msg: str) -> int | None:
    m = re.search(r"line (\d+)", msg)
    return int(m.group(1)) if m else None


def _check_meta(d: dict[str, Any], lines: dict[str, int], c: _Collector) -> bool:
    """Rules on session.yaml; False if the schema version is unknown (nothing else can be trusted)."""

    def bad(key: str, msg: str, code: str = "bad_meta", severity: str = "error") -> None:
        c.add(severity, META_FILE, lines.get(key), f"{key}: {msg}", code)

    v = d.get("schema_version")
    if "schema_version" not in d:
        bad("schema_version", "missing", "unknown_schema")
        return False
    if isinstance(v, bool) or not isinstance(v, int) or v not in SUPPORTED_SCHEMA_VERSIONS:
        bad("schema_version", f"{v!r} is not a schema version this labrig reads "
            f"({', '.join(map(str, SUPPORTED_SCHEMA_VERSIONS))}); read it with the labrig that wrote "
            f"it (labrig_version {d.get('labrig_version')!r}) or a newer one", "unknown_schema")
        return False
    for k in d:
        if k not in USER_KEYS and k not in WRITER_KEYS:
            bad(k, "unknown key (kept, but not part of the format)", "unknown_key", "warning")
    for k in ("labrig_version",):
        if not isinstance(d.get(k), str):
            bad(k, f"must be a string, got {d.get(k)!r}")
    if "kind" not in d or d.get("kind") is None:
        bad("kind", f"missing, allowed: {', '.join(KINDS)}")
    elif d.get("kind") not in KINDS:
        bad("kind", f"got {d.get('kind')!r}, allowed: {', '.join(KINDS)}")
    status = d.get("status")
    if status is None:
        bad("status", f"missing, allowed: {', '.join(STATUSES)}")
    elif status not in STATUSES:
        bad("status", f"got {status!r}, allowed: {', '.join(STATUSES)}")
    elif status == "running":
        bad("status", "the session was never closed (still 'running'): read as interrupted; "
            "the data up to the last complete row is kept", "not_closed", "warning")
    elif status == "interrupted":
        bad("status", f"interrupted: {d.get('reason') or 'no reason recorded'}", "interrupted", "warning")
    if not isinstance(d.get("reason", ""), str):
        bad("reason", "must be a string")
    created = ended = None
    try:
        created = parse_utc(d.get("created_utc"))
    except ValueError as e:
        bad("created_utc", str(e))
    if status in ("complete", "interrupted"):
        try:
            ended = parse_utc(d.get("ended_utc"))
        except ValueError as e:
            bad("ended_utc", str(e))
    if created and ended and ended < created:
        bad("ended_utc", f"{d['ended_utc']} is before created_utc {d['created_utc']}", "time_order")
    for k in d.get("resumed_utc") or []:
        try:
            parse_utc(k)
        except ValueError as e:
            bad("resumed_utc", str(e))
    if not isinstance(d.get("target", ""), str):
        bad("target", "must be the target model's name (a string)")
    if d.get("image_format", "png") not in IMAGE_FORMATS:
        bad("image_format", f"got {d.get('image_format')!r}, allowed: {', '.join(IMAGE_FORMATS)}")
    for k in ("rig", "devices", "metadata", "counts"):
        if d.get(k) is not None and not isinstance(d.get(k), dict):
            bad(k, f"must be a mapping, got {type(d.get(k)).__name__}")
    cam = d.get("camera")
    if cam is None:
        bad("camera", "no camera intrinsics recorded: processing will need them from elsewhere",
            "no_camera", "warning")
    else:
        from rigcore.optics import CameraModel

        try:
            CameraModel.from_dict(cam if isinstance(cam, dict) else {})
        except (ValueError, TypeError) as e:
            bad("camera", f"not valid intrinsics: {e}")
    if isinstance(d.get("rig"), dict) and d.get("rig"):
        from rigcore import config

        try:
            config.from_dict(config.RigConfig, d["rig"], "rig")
        except config.ConfigError as e:
            bad("rig", f"not a valid rig configuration for this labrig ({e})", "rig_config", "warning")
    for key in ("streams", "truth_tables"):
        decl = d.get(key) or {}
        if not isinstance(decl, dict):
            bad(key, "must be a mapping name -> {column: kind}")
            continue
        for name, cols in decl.items():
            if not isinstance(name, str) or not NAME_RE.match(name):
                bad(key, f"table name {name!r} is not allowed (letters, digits, '_', '-', '.')",
                    "path_escape")
            elif not isinstance(cols, dict) or not all(
                isinstance(v, str) and v in COLUMN_KINDS for v in cols.values()
            ):
                bad(key, f"{name}: columns must map names to kinds ({', '.join(COLUMN_KINDS)})")
            else:
                try:
                    [Column(str(k), v) for k, v in cols.items()]
                except ValueError as e:
                    bad(key, f"{name}: {e}")
    return True


def _check_counts(s: Session, lines: dict[str, int], n_images: int, rows: dict[str, int],
                  truth_rows: dict[str, int], c: _Collector) -> None:
    counts = s.meta.counts or {}
    if not isinstance(counts, dict):
        return

    def cmp(what: str, recorded: Any, actual: int) -> None:
        if recorded is not None and recorded != actual:
            c.add("error", META_FILE, lines.get("counts"),
                  f"counts: {what} is {recorded!r} but the session holds {actual}", "count_mismatch")

    if _counted_frames_lost(s) is None:  # fewer rows than counted: frame_table_problems says it
        cmp("frames", counts.get("frames"), len(s.frames))
    cmp("images", counts.get("images"), n_images)
    for key, actual in (("streams", rows), ("truth_tables", truth_rows)):
        rec = counts.get(key) or {}
        if isinstance(rec, dict):
            for name, n in rec.items():
                cmp(f"{key}.{name}", n, actual.get(name, 0))


# =========================================================================== tables


def closed_table_problems(problems: Iterable[Problem], closed_complete: bool) -> list[Problem]:
    """The reader's ``problems`` of one table, its half-written last row (``truncated_row``)
    an error, a lost row, when the table was closed as complete (``closed_complete``), and a
    warning, the normal trace of a kill, otherwise."""
    out = []
    for p in problems:
        if p.code == "truncated_row" and closed_complete:
            p = Problem("error", p.file, p.line, p.message.replace(": ignored", "") +
                        " in a session closed as complete: that row is lost", p.code)
        out.append(p)
    return out


def _repeated_rows(s: Session) -> list[tuple[int, int, int]]:
    """``(row, index, line of its first row)`` of each frame row whose index an earlier
    row of ``frames.csv`` already has."""
    first: dict[int, int] = {}
    out = []
    for k, (i, line) in enumerate(zip(s.frames["index"], s.frame_lines, strict=True)):
        i, line = int(i), int(line)
        if i in first:
            out.append((k, i, first[i]))
        else:
            first[i] = line
    return out


def _counted_frames_lost(s: Session) -> int | None:
    """The frame count ``session.yaml`` records (``counts.frames``) when a session closed
    as complete holds fewer readable frame rows than that; None otherwise."""
    counts = s.meta.counts if isinstance(s.meta.counts, dict) else {}
    recorded = counts.get("frames")
    if s.meta.status_on_disk == "complete" and isinstance(recorded, int) and \
            not isinstance(recorded, bool) and recorded > len(s.frames):
        return recorded
    return None


def frame_table_problems(s: Session) -> list[Problem]:
    """What loses or repeats frames in an open session's ``frames.csv``, sorted by file and
    line: the rows the reader skipped (malformed, mistyped, cut; a missing or empty file), a
    half-written last row (an error in a session closed as complete,
    :func:`closed_table_problems`), an index that repeats an earlier row's (that row is not
    used), and fewer readable rows than a complete session counted (``counts.frames``).

    One list for ``labrig check`` (:func:`validate_session`) and the commands that refuse
    a session that lost frames (``labrig process``, ``report``, ``calibrate``)."""
    out = closed_table_problems(s.problems, s.meta.status_on_disk == "complete")
    for k, i, first in _repeated_rows(s):
        out.append(Problem("error", FRAMES_FILE, int(s.frame_lines[k]), f"index {i} repeats "
                           f"line {first}: this row is not used", "index_order"))
    recorded = _counted_frames_lost(s)
    if recorded is not None:
        out.append(Problem("error", FRAMES_FILE, None, f"holds {len(s.frames)} readable frames "
                           f"but the session was closed with {recorded} (session.yaml: "
                           "counts.frames): rows are lost", "count_mismatch"))
    return sorted(out, key=lambda p: (p.file, p.line or 0))


def _monotonic(df: pd.DataFrame, lines: np.ndarray, col: str, file: str, c: _Collector,
               strict: bool = False, what: str = "time", require_finite: bool = True,
               where: np.ndarray | None = None, severity: str = "error") -> None:
    v = df[col].to_numpy(dtype=float)
    sel = np.ones(len(v), dtype=bool) if where is None else where
    if require_finite:
        for k in np.flatnonzero(sel & ~np.isfinite(v)):
            c.add("error", file, int(lines[k]), f"{col} must be a finite {what}, got {v[k]}", "non_finite")
    idx = np.flatnonzero(sel & np.isfinite(v))
    if len(idx) < 2:
        return
    d = np.diff(v[idx])
    badk = np.flatnonzero(d <= 0 if strict else d < 0)
    order = "strictly increasing" if strict else "non-decreasing"
    code = "index_order" if what == "index" else "time_order"
    def text(x: float) -> str:  # plain numbers, never np.float64(...)
        return str(int(x)) if what == "index" and float(x).is_integer() else repr(float(x))

    for k in badk:
        a, b = idx[k], idx[k + 1]
        c.add(severity, file, int(lines[b]),
              f"{col} must be {order}: {text(v[b])} after {text(v[a])} (line {int(lines[a])})", code)


def _check_poses(df: pd.DataFrame, lines: np.ndarray, prefix: str, valid: np.ndarray, file: str,
                 c: _Collector) -> None:
    """Valid rows: finite position, finite unit quaternion."""
    names = pose_column_names(prefix)
    if not len(df) or not all(n in df and pd.api.types.is_numeric_dtype(df[n]) for n in names):
        return  # an undeclared table with text in its pose columns: nothing to check
    vals = df[names].to_numpy(dtype=float)
    fin = np.isfinite(vals).all(axis=1)
    norm = np.linalg.norm(vals[:, 3:], axis=1)
    label = f"{prefix} pose" if prefix else "pose"
    for k in np.flatnonzero(valid & ~fin):
        bad = [n for n, x in zip(names, vals[k], strict=True) if not np.isfinite(x)]
        c.add("error", file, int(lines[k]), f"{label} is marked valid but {bad} are not finite", "non_finite")
    for k in np.flatnonzero(valid & fin & (np.abs(norm - 1.0) > QUAT_NORM_TOL)):
        c.add("error", file, int(lines[k]),
              f"{label} quaternion has norm {norm[k]:.9g}, not 1 (within {QUAT_NORM_TOL:g})",
              "bad_quaternion")


def _check_frames(s: Session, c: _Collector) -> None:
    f, L, F = s.frames, s.frame_lines, FRAMES_FILE
    if not len(f):
        return
    first_rows = np.ones(len(f), dtype=bool)  # a repeated index: frame_table_problems says it
    first_rows[[k for k, _, _ in _repeated_rows(s)]] = False
    _monotonic(f, L, "index", F, c, strict=True, what="index", where=first_rows)
    _monotonic(f, L, "trigger_host_time_s", F, c)
    has_image = f["image"].to_numpy(dtype=object) != ""
    _monotonic(f, L, "exposure_host_time_s", F, c, where=has_image)
    for col in ("nominal_angle_deg", "angle_deg"):
        v = f[col].to_numpy(dtype=float)
        for k in np.flatnonzero(np.isinf(v)):
            c.add("error", F, int(L[k]), f"{col} is {v[k]}: leave it empty when unknown", "non_finite")
    if s.meta.kind == "sweep":
        v = f["nominal_angle_deg"].to_numpy(dtype=float)
        for k in np.flatnonzero(~np.isfinite(v)):
            c.add("error", F, int(L[k]), "nominal_angle_deg is required in a sweep session", "non_finite")
    for prefix in ("target", "support"):
        _check_poses(f, L, prefix, f[f"{prefix}_valid"].to_numpy(dtype=bool), F, c)
    for k, flags in enumerate(f["flags"]):
        bad = [x for x in split_flags(flags) if not FLAG_RE.match(x)]
        if bad or (isinstance(flags, str) and (flags.startswith(";") or flags.endswith(";") or ";;" in flags)):
            c.add("error", F, int(L[k]), f"flags {flags!r}: names are letters, digits, '_', '-', '.' "
                  "joined by single ';'", "bad_flag")


def _check_images(s: Session, c: _Collector, decode: bool, closed_complete: bool) -> int:
    """Frame rows vs image files; returns the number of frame images in images/."""
    f, L, root = s.frames, s.frame_lines, s.path
    cam_size = None
    try:
        cam = s.camera_model()
        cam_size = (cam.height, cam.width)
    except SessionError:
        pass
    fmt = s.meta.image_format if s.meta.image_format in IMAGE_FORMATS else "png"
    seen: dict[str, int] = {}
    referenced: set[str] = set()
    for k, (rel, idx) in enumerate(zip(f["image"], f["index"], strict=True)):
        line = int(L[k])
        if not rel:
            continue
        why = path_escape_reason(root, rel)
        if why:
            c.add("error", FRAMES_FILE, line, f"image: {why}", "path_escape")
            continue
        norm = os.path.normpath(rel)
        if norm in seen:
            c.add("error", FRAMES_FILE, line, f"image {rel!r} is also the image of line {seen[norm]}",
                  "duplicate_image")
            continue
        seen[norm] = line
        referenced.add(norm)
        if not norm.startswith(IMAGES_DIR + "/"):
            c.add("error", FRAMES_FILE, line, f"image {rel!r} is not in {IMAGES_DIR}/", "image_outside_images")
        expected = f"{IMAGES_DIR}/frame_{int(idx):06d}{IMAGE_FORMATS[fmt]}"
        if norm != expected:
            c.add("warning", FRAMES_FILE, line, f"image {rel!r} of frame {idx} is not named {expected!r}",
                  "image_name")
        p = root / norm
        if not p.is_file():
            c.add("error", FRAMES_FILE, line, f"image {rel!r} does not exist", "missing_image")
            continue
        if decode:
            try:
                img = read_image_file(p)
            except SessionError as e:
                c.add("error", norm, None, str(e), "bad_image")
                continue
            if cam_size and img.shape[:2] != cam_size:
                c.add("error", norm, None, f"image is {img.shape[1]}x{img.shape[0]} but the recorded "
                      f"camera model is {cam_size[1]}x{cam_size[0]}", "image_size")
    n_images = 0
    d = root / IMAGES_DIR
    if not d.is_dir():
        if len(f):
            c.add("error", IMAGES_DIR, None, "the images folder is missing", "missing_file")
        return 0
    last = s.last_index
    for p in sorted(d.iterdir()):
        rel = f"{IMAGES_DIR}/{p.name}"
        if p.name.endswith(TMP_SUFFIX):
            c.add("warning", rel, None, "leftover temporary file of an interrupted write", "temp_file")
            continue
        m = IMAGE_FILE_RE.match(p.name)
        if not m:
            c.add("warning", rel, None, "not a frame image of this session", "unexpected_file")
            continue
        n_images += 1
        if rel not in referenced:
            if not closed_complete and int(m.group(1)) > last:
                c.add("warning", rel, None, "image without a frame row: the writer stopped between "
                      "writing the image and its row", "extra_image")
            else:
                c.add("error", rel, None, "image is not referenced by any row of frames.csv",
                      "extra_image")
    return n_images


def _check_tables(s: Session, folder: str, declared: dict[str, Any] | None,
                  standard: dict[str, tuple[Column, ...]], c: _Collector,
                  closed_complete: bool) -> dict[str, int]:
    """Declared tables of ``folder`` (streams or truth); returns the rows of each."""
    root = s.path
    declared = declared if isinstance(declared, dict) else {}
    d = root / folder
    present = set()
    if d.is_dir():
        for p in d.iterdir():
            if p.suffix == ".csv" and not p.name.startswith("."):
                present.add(p.stem)
    rows: dict[str, int] = {}
    for name in sorted(set(declared) | present):
        rel = f"{folder}/{name}.csv"
        if not isinstance(name, str) or not NAME_RE.match(name):
            if name in present:
                c.add("warning", rel, None, "not a table name of the format", "unexpected_file")
            continue  # a bad declared name is reported with session.yaml
        if name not in present:
            c.add("error", rel, None, "declared in session.yaml but the file is missing", "missing_file")
            continue
        if name not in declared:
            c.add("warning", rel, None, "table not declared in session.yaml (read with inferred types)",
                  "undeclared_table")
        std = standard.get(name, ())
        if name in declared and std and isinstance(declared[name], dict):
            names = list(declared[name])
            want = [col.name for col in std]
            if names[: len(want)] != want:
                c.add("error", META_FILE, None, f"{folder} {name!r} must start with the standard "
                      f"columns {want}, declared {names}", "wrong_columns")
        try:
            t = read_declared_table(root, folder, name, declared, standard)
        except SessionError as e:
            c.add("error", rel, None, str(e), "path_escape")
            continue
        c.extend(closed_table_problems(t.problems, closed_complete))
        rows[name] = len(t.df)
        _check_table_content(name, folder, t, c)
    return rows


def _check_table_content(name: str, folder: str, t: Table, c: _Collector) -> None:
    df, L = t.df, t.lines
    if not len(df):
        return
    if "host_time_s" in df and pd.api.types.is_numeric_dtype(df["host_time_s"]):
        # the mocap stream is recorded in arrival order and its host times are the clock
        # model's estimates of mid-exposure: a refined clock model or a reordered packet
        # may step them back a little, which is worth a warning, not an invalid session
        _monotonic(df, L, "host_time_s", t.file, c,
                   severity="warning" if name == "mocap" and folder == STREAMS_DIR else "error")
    if "index" in df and pd.api.types.is_integer_dtype(df["index"]):
        _monotonic(df, L, "index", t.file, c, strict=True, what="index")
    if all(n in df for n in pose_column_names("")):
        if "tracked" in df:
            valid = df["tracked"].to_numpy(dtype=bool)
        else:
            valid = np.ones(len(df), dtype=bool)
        _check_poses(df, L, "", valid, t.file, c)


def _check_truth_docs(root: Path, c: _Collector) -> None:
    import yaml

    d = root / TRUTH_DIR
    if not d.is_dir():
        return
    for p in sorted(d.glob("*.yaml")):
        try:
            yaml.safe_load(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
            mark = getattr(e, "problem_mark", None)
            c.add("error", f"{TRUTH_DIR}/{p.name}", mark.line + 1 if mark else None,
                  f"not readable YAML: {e}", "bad_yaml")


def _check_results(s: Session, c: _Collector) -> None:
    from sessions.results import RUN_FILE, read_results_table

    d = s.path / RESULTS_DIR
    if d.exists() and not d.is_dir():
        c.add("error", RESULTS_DIR, None, "is a file, not a folder: processing cannot write its "
              "results there; move it away", "bad_results")
        return
    if not d.is_dir():
        return
    known = set(int(i) for i in s.frames["index"])
    for p in sorted(d.iterdir()):
        rel = f"{RESULTS_DIR}/{p.name}"
        if p.is_symlink():
            continue
        if not p.is_dir():
            # results/calibration.yaml and other files with a suffix are not method folders
            if not p.suffix and not p.name.startswith(".") and NAME_RE.match(p.name):
                c.add("error", rel, None, f"is a file, not a folder: processing cannot write the "
                      f"results of {p.name} there; move it away", "bad_results")
            continue
        if not NAME_RE.match(p.name):
            c.add("error", rel, None, "result folder name is not a method name", "path_escape")
            continue
        if not (p / RUN_FILE).exists():
            c.add("warning", rel, None, f"no {RUN_FILE}: not labrig results", "unexpected_file")
            continue
        try:
            run, t = read_results_table(s.path, p.name)
        except SessionError as e:
            msg = str(e)
            line = _line_of(msg) if "not valid YAML" in msg else None
            c.add("error", f"{rel}/{RUN_FILE}" if line else rel, line,
                  f"{msg}: redo these results with 'labrig process {s.path} --force --method "
                  f"{p.name}'", "bad_results")
            continue
        c.extend(closed_table_problems(t.problems, run.get("status") == "complete"))
        df, L = t.df, t.lines
        if not len(df):
            continue
        _check_poses(df, L, "", df["success"].to_numpy(dtype=bool), t.file, c)
        for k, i in enumerate(df["index"]):
            if int(i) not in known:
                c.add("error", t.file, int(L[k]), f"result for frame {i}, which frames.csv does not hold",
                      "unknown_frame")


def _check_calibration(s: Session, c: _Collector) -> None:
    """The calibration processing recorded (results/calibration.yaml) and one recorded at creation."""
    from rigcore.errors import CalibrationError
    from rigcore.geometry import check_rigid
    from sessions.calibration_file import (
        SESSION_CALIBRATION,
        calibration_source_changed,
        session_calibration,
    )

    try:
        cal = session_calibration(s.path)
    except CalibrationError as e:
        msg = str(e)
        line = _line_of(msg) if "not valid YAML" in msg else None
        c.add("error", SESSION_CALIBRATION, line, f"{msg}; then record it in the session again "
              f"with 'labrig process {s.path} --calibration calibration.yaml'", "bad_calibration")
    else:
        if cal is not None and (why := calibration_source_changed(cal)):
            c.add("warning", SESSION_CALIBRATION, None, why, "calibration_changed")
    rec = (s.meta.metadata or {}).get("calibration")
    if rec is not None:
        try:
            block = rec["T_support_cam"]
            check_rigid(np.asarray(block["matrix"] if isinstance(block, dict) else block,
                                   dtype=float), "T_support_cam")
        except (KeyError, TypeError, ValueError) as e:
            c.add("error", META_FILE, None, f"metadata.calibration: not a usable T_support_cam "
                  f"({e})", "bad_calibration")


def _check_tree(root: Path, c: _Collector) -> None:
    """Symlinks (none may leave the folder), leftover temporary files, unexpected top-level entries."""
    root_r = Path(os.path.realpath(root))
    for entry in sorted(root.iterdir()):
        if entry.name not in _TOP_LEVEL and not entry.name.endswith(TMP_SUFFIX):
            c.add("warning", entry.name, None, "not part of the session format", "unexpected_file")
    logs = root / LOGS_DIR
    if logs.is_dir() and not logs.is_symlink():
        # run logs are free text: any *.log file is part of the format, read by people only
        for p in sorted(logs.iterdir()):
            if not (p.is_file() and p.suffix == ".log"):
                c.add("warning", f"{LOGS_DIR}/{p.name}", None, "not a run log (*.log)",
                      "unexpected_file")
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for n in sorted(dirnames + filenames):
            p = Path(dirpath) / n
            rel = p.relative_to(root).as_posix()
            if p.is_symlink():
                target = Path(os.path.realpath(p))
                if target != root_r and root_r not in target.parents:
                    c.add("error", rel, None, f"symlink to {target}, outside the session folder",
                          "path_escape")
                else:
                    c.add("warning", rel, None, "symlink (the writer never makes one)", "symlink")
            elif n.endswith(TMP_SUFFIX) and Path(dirpath) != root / IMAGES_DIR:
                c.add("warning", rel, None, "leftover temporary file of an interrupted write", "temp_file")
