"""Reading a session folder: the only code that reads one (with :mod:`sessions.results`).

The reader is lenient, so that an interrupted session can still be used: a
half-written last row is ignored, a malformed row is skipped, and each is
listed in :attr:`Session.problems`. :func:`sessions.validate.validate_session`
checks everything and reports every problem at once; ``open_session(path,
strict=True)`` refuses a session that fails it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from rigcore.config import RigConfig
from rigcore.config import from_dict as config_from_dict
from rigcore.errors import SessionError, SessionValidationError
from rigcore.optics import CameraModel
from sessions._files import safe_path
from sessions._table import Table, empty_frame, read_table
from sessions.images import read_image_file
from sessions.meta import SessionMeta, load_meta
from sessions.problems import Problem
from sessions.schema import (
    FRAME_COLUMNS,
    FRAMES_FILE,
    STREAM_COLUMNS,
    STREAMS_DIR,
    SUPPORTED_SCHEMA_VERSIONS,
    TMP_SUFFIX,
    Column,
    columns_from_yaml,
)

NOT_CLOSED_REASON = (
    "the recording process ended without closing the session (status 'running' on disk): "
    "the data up to the last complete row is kept"
)


@dataclass
class Session:
    """An opened session folder (see :func:`open_session`).

    Attributes
    ----------
    path : the session folder.
    meta : ``session.yaml``; ``meta.status`` is ``interrupted`` for a session
        left ``running`` on disk (``meta.status_on_disk`` keeps what was found).
    frames : ``frames.csv`` as a DataFrame, one row per good line, typed (see
        ``docs/session-format.md``); the ``image`` column holds relative paths.
    problems : what the reader met and skipped (truncated or malformed lines).
    frame_lines : (len(frames),) line of each row in ``frames.csv``.
    """

    path: Path
    meta: SessionMeta
    frames: pd.DataFrame
    problems: list[Problem] = field(default_factory=list)
    frame_lines: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    _tables: dict[str, Table] = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ status
    @property
    def status(self) -> str:
        """``complete`` or ``interrupted`` (a session never closed counts as interrupted)."""
        return self.meta.status

    @property
    def interrupted(self) -> bool:
        return self.meta.status != "complete"

    @property
    def last_index(self) -> int:
        """Index of the last frame read, or -1 when there is none."""
        return int(self.frames["index"].max()) if len(self.frames) else -1

    def __len__(self) -> int:
        return len(self.frames)

    # ------------------------------------------------------------------ meta as objects
    def camera_model(self) -> CameraModel:
        """The recorded intrinsics as a :class:`rigcore.optics.CameraModel`."""
        if not self.meta.camera:
            raise SessionError(
                f"session {self.path} records no camera intrinsics: calibrate the camera "
                "and give the intrinsics to the processing explicitly"
            )
        try:
            return CameraModel.from_dict(self.meta.camera)
        except (ValueError, TypeError) as e:
            raise SessionError(f"{self.path}/session.yaml: camera: {e}") from None

    def rig_config(self) -> RigConfig:
        """The recorded rig configuration (ConfigError, naming the key, if it is not valid)."""
        return config_from_dict(RigConfig, self.meta.rig or {})

    # ------------------------------------------------------------------ images
    def _row(self, index: int) -> pd.Series:
        hit = self.frames.index[self.frames["index"] == int(index)]
        if len(hit) == 0:
            raise SessionError(
                f"session {self.path} has no frame {index} "
                f"(frames {self.frames['index'].min() if len(self) else '-'}..{self.last_index})"
            )
        return self.frames.loc[hit[0]]

    def image_path(self, index: int) -> Path:
        """Path of frame ``index``'s image; SessionError if it has none or it leaves the folder."""
        rel = self._row(index)["image"]
        if not rel:
            raise SessionError(f"frame {index} of {self.path} has no image (see its flags)")
        return safe_path(self.path, rel, f"the image of frame {index}")

    def image(self, index: int) -> NDArray:
        """Frame ``index``'s image, as written (grey (H, W) or BGR (H, W, 3), uint8 or uint16)."""
        return read_image_file(self.image_path(index))

    def iter_frames(self, images: bool = True) -> Iterator[tuple[pd.Series, NDArray | None]]:
        """Yield ``(row, image)`` for each frame in order, loading one image at a time.

        ``image`` is None for a frame without one (or when ``images`` is False).
        """
        for _, row in self.frames.iterrows():
            img = None
            if images and row["image"]:
                img = read_image_file(safe_path(self.path, row["image"], f"frame {row['index']}'s image"))
            yield row, img

    # ------------------------------------------------------------------ streams
    def stream_names(self) -> list[str]:
        """Declared streams and any other ``streams/*.csv`` present."""
        names = set(self.meta.streams or {})
        d = self.path / STREAMS_DIR
        if d.is_dir():
            names |= {
                p.stem for p in d.iterdir() if p.suffix == ".csv" and not p.name.endswith(TMP_SUFFIX)
            }
        return sorted(names)

    def stream(self, name: str) -> pd.DataFrame:
        """Raw device stream ``streams/<name>.csv`` as a typed DataFrame (cached)."""
        return self.stream_table(name).df

    def stream_table(self, name: str) -> Table:
        """Like :meth:`stream`, with the line of each row and the problems met."""
        if name not in self._tables:
            self._tables[name] = read_declared_table(
                self.path, STREAMS_DIR, name, self.meta.streams or {}, STREAM_COLUMNS
            )
        return self._tables[name]


def read_declared_table(
    root: Path, folder: str, name: str, declared: dict[str, dict[str, str]],
    standard: dict[str, tuple[Column, ...]],
) -> Table:
    """Read ``root/folder/name.csv`` against its declaration (or as ``auto`` if undeclared)."""
    rel = f"{folder}/{name}.csv"
    p = safe_path(root, rel, f"table {name!r}")
    if not p.is_file():
        raise SessionError(f"session {root} has no table {rel}")
    cols = None
    if name in declared and isinstance(declared[name], dict):
        try:
            cols = columns_from_yaml(name, declared[name], standard)
        except ValueError:
            cols = None
    return read_table(p, rel, cols)


def open_session(path: str | Path, strict: bool = False) -> Session:
    """Open a session folder for reading.

    Parameters
    ----------
    path : the session folder (the one holding ``session.yaml``).
    strict : validate everything first (:func:`sessions.validate.validate_session`)
        and raise :class:`~rigcore.errors.SessionValidationError` listing every error.

    Raises
    ------
    SessionError : not a session folder, unreadable ``session.yaml``, or a schema
        version this labrig does not know.
    """
    root = Path(path)
    if strict:
        from sessions.validate import validate_session

        report = validate_session(root)
        if not report.ok:
            raise SessionValidationError(report.errors)
    meta, _ = load_meta(root)
    if meta.schema_version not in SUPPORTED_SCHEMA_VERSIONS:
        raise SessionError(
            f"{root}/session.yaml: schema_version {meta.schema_version!r} is not one this labrig "
            f"reads ({', '.join(map(str, SUPPORTED_SCHEMA_VERSIONS))}): use the labrig version "
            f"that wrote it (labrig_version {meta.labrig_version!r}) or a newer one"
        )
    if meta.status == "running":
        meta.status = "interrupted"
        meta.reason = NOT_CLOSED_REASON
    f = root / FRAMES_FILE
    if f.is_file():
        t = read_table(f, FRAMES_FILE, FRAME_COLUMNS)
    else:
        t = Table(FRAMES_FILE, None, empty_frame(FRAME_COLUMNS), np.zeros(0, dtype=int),
                  problems=[Problem("error", FRAMES_FILE, None, "file is missing", "missing_file")])
    return Session(root, meta, t.df, list(t.problems), t.lines)
