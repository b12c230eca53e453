"""The rows of the device streams, declared once: the drivers build them, ``sessions`` stores them.

A device stream is one row per sample: the stage's status updates
(:data:`STAGE_STREAM`, built by :meth:`drivers.stage.base.StageStatus.stream_row`)
and the motion capture's rigid-body poses (:data:`MOCAP_STREAM`, one row per body per
frame, built by :class:`drivers.mocap.client.NatNetClient`). ``sessions.schema``
declares the session's ``streams/<name>.csv`` tables from these same tuples, so a
column renamed here is renamed for the driver and for the session format together.
(The camera has no stream of its own: its frames are rows of ``frames.csv``, which
the acquisition runner assembles from all three devices; see ``sessions.schema``.)

This module is in the base layer because the drivers and ``sessions`` must not
import each other (the import-linter layers contract in ``pyproject.toml``).

A column is declared with a *kind* that fixes how it is written to and read back
from CSV (the table in ``sessions.schema``'s docstring).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

ColumnKind = Literal["int", "float", "bool", "str", "flags", "auto"]
COLUMN_KINDS: tuple[str, ...] = ("int", "float", "bool", "str", "flags", "auto")


@dataclass(frozen=True)
class Column:
    """One declared CSV column.

    Attributes
    ----------
    name : header name (units in the name: ``_m``, ``_deg``, ``_s``).
    kind : one of :data:`COLUMN_KINDS`.
    doc : what the value is, with its unit.
    required : a row must give it (no default).
    """

    name: str
    kind: str = "float"
    doc: str = ""
    required: bool = False

    def __post_init__(self) -> None:
        if self.kind not in COLUMN_KINDS:
            raise ValueError(f"column {self.name!r}: kind {self.kind!r} is not one of {COLUMN_KINDS}")
        if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", self.name):
            raise ValueError(
                f"column name {self.name!r} must be letters, digits and underscores "
                "(and not start with a digit)"
            )

    @property
    def default(self) -> Any:
        """Value written when a row omits the column (``int`` columns default to -1)."""
        return {"int": -1, "float": math.nan, "bool": False}.get(self.kind, "")


def columns_by_name(cols: Iterable[Column]) -> dict[str, Column]:
    return {c.name: c for c in cols}


def column_names(cols: Iterable[Column]) -> tuple[str, ...]:
    """The names of ``cols``, in order."""
    return tuple(c.name for c in cols)


POSE_SUFFIXES = ("x_m", "y_m", "z_m", "qx", "qy", "qz", "qw")
"""Suffixes of the seven pose columns (translation in metres, quaternion x, y, z, w)."""

_POSE_DOCS = (
    "translation x, m", "translation y, m", "translation z, m",
    "rotation quaternion x (order x, y, z, w)", "rotation quaternion y", "rotation quaternion z",
    "rotation quaternion w",
)


def pose_column_names(prefix: str = "") -> list[str]:
    """``[prefix_x_m, ..., prefix_qw]`` (no prefix: ``[x_m, ..., qw]``)."""
    p = f"{prefix}_" if prefix else ""
    return [p + s for s in POSE_SUFFIXES]


def pose_columns(prefix: str, what: str) -> list[Column]:
    """The seven float columns of a pose named ``what`` (e.g. ``"T_world_body"``)."""
    return [Column(n, "float", f"{what}: {d}")
            for n, d in zip(pose_column_names(prefix), _POSE_DOCS, strict=True)]


STAGE_STREAM: tuple[Column, ...] = (
    Column("host_time_s", "float", "host clock when the status was received, s", required=True),
    Column("position_deg", "float", "stage position reported by the controller, deg"),
    Column("velocity_deg_s", "float", "stage velocity reported (or differentiated), deg/s"),
    Column("moving", "bool", "the controller reports motion"),
    Column("homed", "bool", "the controller reports a homed axis"),
)
"""One row per status sample of the stage controller (``streams/stage.csv``)."""

MOCAP_STREAM: tuple[Column, ...] = (
    Column("host_time_s", "float", "host clock at the frame's mid-exposure (clock-model estimate), s", required=True),
    Column("server_time_s", "float", "the server's timestamp of the frame, s"),
    Column("frame_number", "int", "NatNet frame number"),
    Column("body", "str", "rigid body name", required=True),
    *pose_columns("", "T_world_body"),
    Column("mean_error_m", "float", "mean marker error reported by the server, m"),
    Column("tracked", "bool", "the server reports the body as tracked"),
)
"""One row per selected rigid body per mocap frame (``streams/mocap.csv``)."""

STAGE_COLUMNS: tuple[str, ...] = column_names(STAGE_STREAM)
"""The names of :data:`STAGE_STREAM`, in order (the keys of a stage row)."""

MOCAP_COLUMNS: tuple[str, ...] = column_names(MOCAP_STREAM)
"""The names of :data:`MOCAP_STREAM`, in order (the keys of a mocap row)."""
