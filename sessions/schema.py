"""The session format, declared once: schema version, file layout, tables and their columns.

Everything that reads or writes a session folder takes its names, column sets
and units from here, and ``docs/session-format.md`` describes the same
declarations for people. A column is declared with a *kind* that fixes how a
value is written to and read back from CSV:

========  ==========================================  ===============================
kind      written as                                  read back as
========  ==========================================  ===============================
``int``   decimal integer                             ``int64``
``float`` ``repr`` of the float (round-trips          ``float64`` (empty cell = NaN)
          exactly); NaN as an empty cell
``bool``  ``true`` / ``false``                        ``bool``
``str``   text (CSV-quoted when it holds ``,``/``"``) ``object`` (``str``)
``flags`` flag names joined by ``;``                  ``object`` (``str``; see
                                                      :func:`split_flags`)
``auto``  by the Python type of the value             int, float, bool or str,
                                                      inferred per column
========  ==========================================  ===============================
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

# The column type and the pose columns are declared in the base layer, beside the device
# streams' rows, so the drivers that write those rows and this module share one declaration
# (re-exported here: everything in sessions takes its names from this module).
from rigcore import streams
from rigcore.streams import (  # noqa: F401  (re-exported)
    COLUMN_KINDS,
    POSE_SUFFIXES,
    Column,
    ColumnKind,
    columns_by_name,
    pose_column_names,
)
from rigcore.streams import pose_columns as _pose_columns

SCHEMA_VERSION = 1
"""Version of the session format written by this labrig (``session.yaml: schema_version``)."""

SUPPORTED_SCHEMA_VERSIONS = (1,)

META_FILE = "session.yaml"
FRAMES_FILE = "frames.csv"
IMAGES_DIR = "images"
STREAMS_DIR = "streams"
TRUTH_DIR = "truth"
RESULTS_DIR = "results"
#: run logs (``sessions.logs``): ``logs/<run>-<UTC time>.log``, plain text
LOGS_DIR = "logs"
#: where ``labrig calibrate SESSION`` writes by default, beside the recorded data: the
#: calibration file and its report folder (``<file stem>_report``); not data of the session
CALIBRATION_FILE = "calibration.yaml"
CALIBRATION_REPORT_DIR = "calibration_report"

KINDS = ("sweep", "calibration", "imported")
STATUSES = ("running", "complete", "interrupted")
IMAGE_FORMATS = {"png": ".png", "tiff": ".tiff"}

TMP_SUFFIX = ".tmp"
"""Suffix of a file being written; renamed to its final name once complete."""

WRITER_LOCK_FILE = ".writer.lock"
"""The session writer's lock file (top level of the folder): while a :class:`SessionWriter`
is open it holds an exclusive ``flock`` on it, so that one process at a time writes a
session. Its text (the holder's PID, host and start time) is for messages only; the file
stays after the writer closes and is never part of the recorded data."""

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""Allowed names of streams, truth tables and result methods (one safe path component)."""

FLAG_RE = re.compile(r"^[A-Za-z0-9_.-]+$")

IMAGE_FILE_RE = re.compile(r"^frame_(\d+)\.(png|tiff)$")
"""Names of frame images in ``images/`` (the group is the frame index)."""


FRAME_COLUMNS: tuple[Column, ...] = (
    Column("index", "int", "frame number, 0, 1, 2, ... in trigger order", required=True),
    Column("nominal_angle_deg", "float", "stage angle the frame was planned at, deg (empty for calibration)"),
    Column("angle_deg", "float", "stage angle at exposure, deg (empty if unknown)"),
    Column("trigger_host_time_s", "float", "host clock when the frame was triggered (chosen), s"),
    Column("exposure_host_time_s", "float", "host clock at mid-exposure of the image, s"),
    Column("camera_frame_counter", "int", "the camera's own frame counter (-1 if none)"),
    Column("image", "str", "image file relative to the session folder (empty: no image)"),
    *_pose_columns("target", "T_world_target at exposure"),
    Column("target_valid", "bool", "the target pose is tracked and interpolated within bounds"),
    *_pose_columns("support", "T_world_support at exposure"),
    Column("support_valid", "bool", "the support pose is tracked and interpolated within bounds"),
    Column("flags", "flags", "what went wrong with this frame, e.g. dropped_frames;target_untracked"),
)

KNOWN_FLAGS = {
    "dropped_frames": "the camera skipped frames before this one (frame counter jumped)",
    "target_untracked": "no valid mocap pose of the target around the exposure time",
    "support_untracked": "no valid mocap pose of the camera support around the exposure time",
    "late_trigger": "the frame was picked later than planned (beyond half a frame period)",
    "stage_stalled": "the stage did not move as commanded around this frame",
    "no_image": "the frame was triggered but no image could be captured",
}

STREAM_COLUMNS: dict[str, tuple[Column, ...]] = {
    "stage": streams.STAGE_STREAM,
    "mocap": streams.MOCAP_STREAM,
}
"""Standard streams: a stream of one of these names has at least these columns, in this order."""

TRUTH_COLUMNS: dict[str, tuple[Column, ...]] = {
    "frames": (
        Column("index", "int", "frame number (as in frames.csv)", required=True),
        Column("camera_frame_counter", "int", "the simulated camera's frame counter"),
        Column("exposure_time_s", "float", "world clock at mid-exposure, s"),
        Column("angle_deg", "float", "exact stage angle at mid-exposure, deg"),
        *_pose_columns("", "exact T_cam_model at mid-exposure"),
    ),
}
"""Standard truth tables (simulator only), written to ``truth/<name>.csv``."""

RESULT_COLUMNS: tuple[Column, ...] = (
    Column("index", "int", "frame number (as in frames.csv)", required=True),
    Column("success", "bool", "the method returned a pose", required=True),
    *_pose_columns("", "estimated T_cam_model"),
    Column("time_s", "float", "processing time of this frame, s"),
    Column("reason", "str", "why the method failed (or a note), empty on success"),
)
"""Fixed columns of ``results/<method>/estimates.csv``; quality signals follow as declared columns."""


def declare_columns(
    name: str,
    columns: Sequence[str] | Mapping[str, str] | Sequence[Column] | None,
    standard: Mapping[str, tuple[Column, ...]],
) -> tuple[Column, ...]:
    """The full column list of a table named ``name`` from a declaration.

    ``columns`` may be None (the standard columns of ``name``), a list of names
    (kind ``auto``, or the standard kind for standard names), a mapping
    name -> kind, or :class:`Column` objects. A standard table must keep its
    standard columns, in order, first; declared ones follow.
    """
    std = standard.get(name, ())
    if columns is None:
        if not std:
            raise ValueError(
                f"table {name!r} is not a standard one ({', '.join(sorted(standard))}): "
                "declare its columns"
            )
        return tuple(std)
    std_by_name = columns_by_name(std)
    decl: list[Column] = []
    items: Iterable[Any] = columns.items() if isinstance(columns, Mapping) else columns
    for item in items:
        if isinstance(item, Column):
            decl.append(item)
        elif isinstance(item, tuple):
            decl.append(Column(item[0], item[1]))
        elif isinstance(item, str):
            decl.append(std_by_name.get(item, Column(item, "auto")))
        else:
            raise ValueError(f"cannot declare a column from {item!r}")
    names = [c.name for c in decl]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"table {name!r}: duplicate columns {dup}")
    extra = [c for c in decl if c.name not in std_by_name]
    for c in decl:
        s = std_by_name.get(c.name)
        if s is not None and s.kind != c.kind:
            raise ValueError(f"table {name!r}: column {c.name!r} is a standard {s.kind!r} column")
    return tuple(std) + tuple(extra)


def columns_to_yaml(cols: Sequence[Column]) -> dict[str, str]:
    """Declaration as stored in ``session.yaml``: ``{column: kind}`` in column order."""
    return {c.name: c.kind for c in cols}


def columns_from_yaml(
    name: str, d: Mapping[str, str], standard: Mapping[str, tuple[Column, ...]]
) -> tuple[Column, ...]:
    """Inverse of :func:`columns_to_yaml` (standard columns keep their docs and requirements)."""
    std = columns_by_name(standard.get(name, ()))
    out = []
    for k, v in d.items():
        s = std.get(k)
        out.append(s if s is not None and s.kind == v else Column(str(k), str(v)))
    return tuple(out)


def check_name(name: str, what: str) -> str:
    """``name`` if it is a safe single path component (:data:`NAME_RE`), else ValueError."""
    if not isinstance(name, str) or not NAME_RE.match(name) or name in (".", ".."):
        raise ValueError(
            f"{what} name {name!r} is not allowed: use 1-64 letters, digits, '_', '-', '.', "
            "starting with a letter or digit"
        )
    return name


def split_flags(flags: str | float | None) -> list[str]:
    """The flag names of a ``flags`` cell (``"a;b"`` -> ``["a", "b"]``; empty -> ``[]``)."""
    if not isinstance(flags, str) or not flags:
        return []
    return [f for f in flags.split(";") if f]


def image_name(index: int, image_format: str = "png") -> str:
    """Relative path of frame ``index``'s image: ``images/frame_000042.png``."""
    return f"{IMAGES_DIR}/frame_{int(index):06d}{IMAGE_FORMATS[image_format]}"
