"""File-system primitives of the session format: atomic writes, safe paths, plain data."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import importlib.metadata
import os
from pathlib import Path, PurePosixPath
from typing import Any, TypeVar

import numpy as np

from rigcore.errors import SessionError
from sessions.schema import TMP_SUFFIX


def software_version() -> str:
    """The installed labrig distribution's version, recorded in every session and results file.

    Read from the distribution's metadata (not from the ``labrig`` package, which sits above
    ``sessions``); ``"unknown"`` when the code runs from a tree that was never installed.
    """
    try:
        return importlib.metadata.version("labrig")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def utc_now_iso() -> str:
    """Current UTC time as ISO 8601 with microseconds and a ``Z`` (``2026-01-02T03:04:05.123456Z``)."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def parse_utc(text: Any) -> _dt.datetime:
    """Inverse of :func:`utc_now_iso` (any ISO 8601 time with a zone); ValueError if it is not one."""
    if not isinstance(text, str):
        raise ValueError(f"expected an ISO 8601 UTC time string, got {text!r}")
    t = _dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    if t.tzinfo is None:
        raise ValueError(f"time {text!r} has no time zone (write it in UTC with a trailing Z)")
    return t


def tmp_path(path: Path) -> Path:
    """The temporary name a file is written under before it is renamed: ``.name.tmp``."""
    return path.with_name(f".{path.name}{TMP_SUFFIX}")


def atomic_write_bytes(path: Path, data: bytes, durable: bool = False) -> None:
    """Write ``data`` to ``path`` so that ``path`` is either absent, the old file, or complete.

    The bytes go to :func:`tmp_path` first and are renamed over ``path``
    (``os.replace`` is atomic on POSIX). With ``durable`` the file and the
    folder are fsync'ed too (survives power loss, not only a killed process).
    """
    tmp = tmp_path(path)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        if durable:
            os.fsync(f.fileno())
    os.replace(tmp, path)
    if durable:
        fsync_dir(path.parent)


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def path_escape_reason(root: Path, rel: str) -> str | None:
    """Why the session-relative path ``rel`` is not allowed, or None if it is safe.

    Refused: empty, absolute (``/x``, ``C:\\x``), backslashes, ``..`` components,
    and paths that resolve (through symlinks) outside ``root``.
    """
    if not isinstance(rel, str) or not rel:
        return "path is empty"
    if "\\" in rel or (len(rel) > 1 and rel[1] == ":"):
        return f"path {rel!r} is not a relative POSIX path (use '/' and no drive letter)"
    p = PurePosixPath(rel)
    if p.is_absolute():
        return f"path {rel!r} is absolute: paths in a session are relative to its folder"
    if ".." in p.parts:
        return f"path {rel!r} contains '..': paths in a session may not leave its folder"
    root_r = Path(os.path.realpath(root))
    full = Path(os.path.realpath(root_r / p))
    if full != root_r and root_r not in full.parents:
        return f"path {rel!r} resolves (through a symlink) to {full}, outside the session folder"
    return None


def safe_path(root: Path, rel: str, what: str = "file") -> Path:
    """``root / rel`` if ``rel`` stays inside the session folder, else SessionError."""
    why = path_escape_reason(root, rel)
    if why is not None:
        raise SessionError(f"refusing to open {what}: {why}")
    return Path(root) / PurePosixPath(rel)


def plain(obj: Any) -> Any:
    """Plain YAML-safe data from numpy arrays/scalars, dataclasses, tuples, paths and mappings."""
    if hasattr(obj, "to_dict") and callable(obj.to_dict) and not isinstance(obj, dict):
        return plain(obj.to_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        from rigcore.config import to_dict  # base layer

        return plain(to_dict(obj))
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ValueError(f"cannot store {type(obj).__name__} {obj!r} in a session file (metadata, "
                     "calibration): use plain data")


_W = TypeVar("_W", bound="ClosesOnExit")


class ClosesOnExit:
    """Context manager of a writer: ``close("complete")``, or ``close("interrupted", why)`` on error."""

    def close(self, status: str = "complete", reason: str = "") -> None:  # pragma: no cover
        raise NotImplementedError

    def __enter__(self: _W) -> _W:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: object) -> None:
        if exc_type is None:
            self.close("complete")
        else:
            self.close("interrupted", f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__)


def yaml_error_text(e: Exception) -> str:
    """One line of a PyYAML error: `` at line N: what`` (PyYAML's own text spans several)."""
    mark = getattr(e, "problem_mark", None)
    where = f" at line {mark.line + 1}" if mark is not None else ""
    lines = str(e).splitlines()
    what = getattr(e, "problem", None) or (lines[0] if lines else type(e).__name__)
    return f"{where}: {what}"
