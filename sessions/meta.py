"""``session.yaml``: what was recorded, with what, and how it ended."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from rigcore.errors import SessionError
from sessions._files import plain, software_version
from sessions.schema import IMAGE_FORMATS, KINDS, META_FILE, SCHEMA_VERSION

# Keys a caller may set at creation or with SessionWriter.update_meta; the others belong to the writer.
USER_KEYS = ("kind", "rig", "camera", "target", "devices", "image_format", "metadata")
WRITER_KEYS = (
    "schema_version", "labrig_version", "status", "reason", "created_utc", "ended_utc",
    "resumed_utc", "counts", "streams", "truth_tables",
)

HEADER_COMMENT = (
    "# labrig session: the description of this recording.\n"
    "# Format: docs/session-format.md (schema_version below). Written by labrig; edit with care.\n"
)


@dataclass
class SessionMeta:
    """The content of ``session.yaml``.

    Attributes
    ----------
    kind : ``sweep``, ``calibration`` or ``imported``.
    rig : the full rig configuration as plain data (``rigcore.config.to_dict(RigConfig)``).
    camera : the camera intrinsics (``CameraModel.to_dict()``) of the recorded image mode, or None.
    target : name of the target model (``cubesat_2u``).
    devices : identities of the devices (free mapping: serial numbers, firmware, addresses).
    image_format : ``png`` or ``tiff`` (both lossless).
    metadata : anything else worth keeping (free mapping).
    schema_version, labrig_version : the format and the program that wrote the session.
    status : ``running`` while recording, then ``complete`` or ``interrupted``.
    reason : why the session was interrupted (empty when complete).
    created_utc, ended_utc : ISO 8601 UTC times (``ended_utc`` empty while running).
    resumed_utc : times at which recording was resumed (:meth:`SessionWriter.resume`).
    counts : ``frames``, ``images`` and the rows of each stream, as of the last close.
    streams, truth_tables : declared tables, ``{name: {column: kind}}``.
    status_on_disk : (reader only) the status found in the file before interpretation:
        a session still ``running`` on disk that nobody is writing was interrupted.
    """

    kind: str = "sweep"
    rig: dict[str, Any] = field(default_factory=dict)
    camera: dict[str, Any] | None = None
    target: str = ""
    devices: dict[str, Any] = field(default_factory=dict)
    image_format: str = "png"
    metadata: dict[str, Any] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION
    labrig_version: str = field(default_factory=software_version)
    status: str = "running"
    reason: str = ""
    created_utc: str = ""
    ended_utc: str = ""
    resumed_utc: list[str] = field(default_factory=list)
    counts: dict[str, Any] = field(default_factory=dict)
    streams: dict[str, dict[str, str]] = field(default_factory=dict)
    truth_tables: dict[str, dict[str, str]] = field(default_factory=dict)
    status_on_disk: str = field(default="", compare=False)

    @classmethod
    def from_user(cls, meta: SessionMeta | Mapping[str, Any]) -> SessionMeta:
        """A new session's meta from the caller's fields (:data:`USER_KEYS`); ValueError on others."""
        if isinstance(meta, SessionMeta):
            d = {k: getattr(meta, k) for k in USER_KEYS}
        else:
            d = dict(meta)
            bad = [k for k in d if k not in USER_KEYS]
            if bad:
                raise ValueError(
                    f"session meta key(s) {bad} cannot be set by the caller; allowed: "
                    f"{', '.join(USER_KEYS)} (put anything else under 'metadata')"
                )
        m = cls()
        m.set_user(**d)
        return m

    def set_user(self, **kw: Any) -> None:
        """Set caller-owned fields, converting RigConfig / CameraModel / numpy to plain data."""
        for k, v in kw.items():
            if k not in USER_KEYS:
                raise ValueError(
                    f"session meta key {k!r} cannot be set; allowed: {', '.join(USER_KEYS)}"
                )
            if k == "kind" and v not in KINDS:
                raise ValueError(f"session kind must be one of {KINDS}, got {v!r}")
            if k == "image_format" and v not in IMAGE_FORMATS:
                raise ValueError(f"image_format must be one of {tuple(IMAGE_FORMATS)}, got {v!r}")
            if k == "target" and not isinstance(v, str):
                raise ValueError(f"target must be the target model's name, got {v!r}")
            v = plain(v)
            if k in ("rig", "devices", "metadata") and not isinstance(v, dict):
                raise ValueError(f"session meta {k!r} must be a mapping, got {type(v).__name__}")
            if k == "camera" and v is not None and not isinstance(v, dict):
                raise ValueError("session meta 'camera' must be CameraModel.to_dict() or a CameraModel")
            setattr(self, k, v)

    def to_dict(self) -> dict[str, Any]:
        """Plain data in the order a person reads it (writer fields first, the big rig last)."""
        order = (
            "schema_version", "labrig_version", "kind", "status", "reason", "created_utc",
            "ended_utc", "resumed_utc", "target", "image_format", "camera", "devices", "counts",
            "streams", "truth_tables", "metadata", "rig",
        )
        return {k: plain(getattr(self, k)) for k in order}

    def to_yaml(self) -> str:
        return HEADER_COMMENT + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=100)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SessionMeta:
        """Meta from ``session.yaml`` data; unknown keys are kept under ``metadata['_unknown']``.

        Types are not checked here (the validator does, with line numbers).
        """
        names = {f.name for f in dataclasses.fields(cls)} - {"status_on_disk"}
        known = {k: v for k, v in d.items() if k in names}
        unknown = {k: v for k, v in d.items() if k not in names}
        m = cls(**known)
        if unknown:
            m.metadata = {**(m.metadata or {}), "_unknown": unknown}
        m.status_on_disk = str(known.get("status", ""))
        m._sanitize()
        return m

    def _sanitize(self) -> None:
        """Drop what a damaged or hand-edited file holds in the wrong shape.

        The validator reports those values from the raw file; the reader keeps
        going with what is usable (no stream declared under a bad name, etc.).
        """
        from sessions.schema import COLUMN_KINDS, NAME_RE

        for k in ("rig", "devices", "metadata", "counts"):
            if not isinstance(getattr(self, k), dict):
                setattr(self, k, {})
        for k in ("streams", "truth_tables"):
            decl = getattr(self, k)
            setattr(self, k, {
                name: {str(c): v for c, v in cols.items()}
                for name, cols in (decl.items() if isinstance(decl, dict) else ())
                if isinstance(name, str) and NAME_RE.match(name) and isinstance(cols, dict)
                and all(isinstance(v, str) and v in COLUMN_KINDS for v in cols.values())
            })
        if not isinstance(self.resumed_utc, list):
            self.resumed_utc = []
        if self.camera is not None and not isinstance(self.camera, dict):
            self.camera = None
        for k in ("kind", "status", "reason", "created_utc", "ended_utc", "target", "image_format",
                  "labrig_version"):
            v = getattr(self, k)
            if not isinstance(v, str):
                setattr(self, k, "" if v is None else str(v))


#: libyaml's safe loader where PyYAML has it: the same data, parsed about ten times faster
#: than PyYAML's pure-Python one (a session's meta holds its whole rig configuration, and a
#: live worker rereads it as the session grows)
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_meta(root: Path) -> tuple[SessionMeta, dict[str, int]]:
    """Read ``root/session.yaml``: the meta and the line of each top-level key.

    Raises SessionError when the folder is not a session (no ``session.yaml``) or
    the file is not a YAML mapping; content is not otherwise checked.
    """
    data, lines = load_meta_raw(root)
    return SessionMeta.from_dict(data), lines


def load_meta_raw(root: Path) -> tuple[dict[str, Any], dict[str, int]]:
    """Like :func:`load_meta`, but the plain data as found in the file."""
    p = Path(root) / META_FILE
    if not Path(root).is_dir():
        raise SessionError(f"session folder {root} does not exist or is not a folder")
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SessionError(
            f"{root} is not a labrig session: it has no {META_FILE} (give the session folder itself)"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise SessionError(f"cannot read {p}: {e}") from None
    try:
        # one parse: the node tree gives the keys' lines, and the data is built from it
        loader = _YAML_LOADER(text)
        try:
            node = loader.get_single_node()
            data = loader.construct_document(node) if node is not None else None
        finally:
            loader.dispose()
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise SessionError(f"{p}: YAML syntax error{where}: {getattr(e, 'problem', e)}") from None
    if not isinstance(data, dict):
        raise SessionError(f"{p} must hold a mapping of keys, got {type(data).__name__}")
    lines: dict[str, int] = {}
    if isinstance(node, yaml.MappingNode):
        for k, _ in node.value:
            lines[str(k.value)] = k.start_mark.line + 1
    return data, lines
