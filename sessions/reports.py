"""Report folders of pictures that a command writes beside its results, possibly inside a
session folder (``labrig calibrate``'s default ``SESSION/calibration_report/``, a known
entry of the session format: :data:`sessions.schema.CALIBRATION_REPORT_DIR`).

Every file is written atomically (:func:`sessions._files.atomic_write_bytes`): a killed run
leaves each picture absent, the old one or complete, never half written. Only the files
a report writes are ever removed.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Iterable
from pathlib import Path

from numpy.typing import NDArray

from sessions._files import atomic_write_bytes
from sessions.images import write_image_file

__all__ = ["ReportFolder"]


class ReportFolder:
    """A folder of report files: created, cleared of the files an earlier report of the same
    kind wrote (names matching ``stale``, shell patterns), then written one file at a time
    (one picture held in memory at a time)."""

    def __init__(self, folder: str | Path, stale: Iterable[str] = ()) -> None:
        self.path = Path(folder)
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"the report folder {self.path} is a file: move it away or "
                                  "choose another report folder")
        self.path.mkdir(parents=True, exist_ok=True)
        patterns = tuple(stale)
        # an earlier report's picture of a frame this report does not draw would otherwise
        # stay beside the new ones and read as part of it
        for old in self.path.iterdir():
            if old.is_file() and any(fnmatch.fnmatchcase(old.name, p) for p in patterns):
                old.unlink()

    def _target(self, name: str) -> Path:
        if Path(name).name != name or name in ("", ".", ".."):
            raise ValueError(f"a report file name, not a path: {name!r}")
        return self.path / name

    def write_bytes(self, name: str, data: bytes) -> Path:
        """Write ``data`` as the file ``name`` of the folder (atomically); its path."""
        p = self._target(name)
        atomic_write_bytes(p, data)
        return p

    def write_image(self, name: str, image: NDArray) -> Path:
        """Write a picture (uint8 grey or BGR, as :func:`sessions.images.encode_image`
        takes) as the PNG ``name`` (atomically); its path."""
        p = self._target(name)
        write_image_file(p, image, "png", 3, False)
        return p
