"""The configuration documented from its own model: a key reference and a JSON Schema.

Both are generated from the dataclasses of :mod:`rigcore.config` that validate a
``rig.yaml`` (their types, defaults and the ``limits(...)`` metadata of each field:
range, unit, doc), so they cannot drift from what :func:`rigcore.config.from_dict`
accepts. ``labrig config --reference`` prints the Markdown reference
(``docs/configuration.md``) and ``labrig config --schema`` the JSON Schema
(``docs/rig-config.schema.json``, for editors: VS Code's YAML extension, JetBrains'
schema mappings); a test checks that both files are current.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal, Union, get_args, get_origin

from rigcore.config import RigConfig, _range_text, _type_name, to_dict


@dataclass(frozen=True)
class KeyDoc:
    """One key of the configuration: its dotted path and what the validator allows."""

    path: str
    type_text: str
    unit: str
    default: Any
    allowed: str
    doc: str


def _metadata(f: dataclasses.Field) -> dict[str, Any]:
    return dict(f.metadata) if f.metadata else {}


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _sections(cls: type) -> list[tuple[str, type, list[dataclasses.Field]]]:
    """(section name, its class, its plain fields); the top level first, as ``""``."""
    hints = typing.get_type_hints(cls)
    top: list[dataclasses.Field] = []
    out: list[tuple[str, type, list[dataclasses.Field]]] = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if dataclasses.is_dataclass(hints[f.name]):
            sub = hints[f.name]
            out.append((f.name, sub, [g for g in dataclasses.fields(sub) if g.init]))
        else:
            top.append(f)
    return [("", cls, top), *out]


def _kind(tp: Any) -> str:
    """The type as the reference states it: a choice is "a string" (its values are "allowed")."""
    if get_origin(tp) is Literal:
        return "a string"
    if get_origin(tp) in (Union, types.UnionType):
        return " or ".join(_kind(a) for a in get_args(tp))
    return _type_name(tp)


def iter_keys(cls: type = RigConfig) -> Iterator[KeyDoc]:
    """Every key of ``cls`` (a config dataclass with dataclass sections), in file order."""
    for section, sub, fields in _sections(cls):
        hints = typing.get_type_hints(sub)
        for f in fields:
            md = _metadata(f)
            tp = hints[f.name]
            allowed = _range_text({k: md.get(k) for k in ("gt", "ge", "lt", "le")})
            if get_origin(tp) is Literal or any(get_origin(a) is Literal for a in get_args(tp)):
                allowed = ", ".join(str(a) for t in (tp, *get_args(tp)) if get_origin(t) is Literal
                                    for a in get_args(t))
            yield KeyDoc(f"{section}.{f.name}" if section else f.name, _kind(tp),
                         md.get("unit", ""), to_dict(_default(f)), allowed, md.get("doc", ""))


def _yaml_value(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def reference_markdown(cls: type = RigConfig) -> str:
    """The Markdown key reference of ``docs/configuration.md``."""
    lines = [
        "# Configuration reference (`rig.yaml`)",
        "",
        "Generated from `rigcore/config.py` by `labrig config --reference` (regenerate with",
        "`labrig config --reference > docs/configuration.md`; a test checks that this file is",
        "current). Every key is optional: a missing key takes its default, an unknown key, a",
        "wrong type or a value out of range is refused with the key's path. Units are in the",
        "key names (`_mm`, `_deg`, `_s`, `_hz`). `labrig acquire --print-config` prints a",
        "complete file to start from; `docs/rig-config.schema.json` (`labrig config --schema`)",
        "is the same model as a JSON Schema, for editors that complete and check YAML.",
        "",
    ]
    keys = {k.path: k for k in iter_keys(cls)}
    for section, sub, fields in _sections(cls):
        title = f"`{section}`" if section else "top level"
        doc = (sub.__doc__ or "").strip()
        lines += [f"## {title}", "", " ".join(doc.split()), "",
                  "| key | type | unit | default | allowed | meaning |",
                  "|---|---|---|---|---|---|"]
        for f in fields:
            k = keys[f"{section}.{f.name}" if section else f.name]
            cell = [f"`{k.path}`", k.type_text, k.unit, f"`{_yaml_value(k.default)}`",
                    k.allowed, k.doc]
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cell) + " |")
        lines.append("")
    return "\n".join(lines)


def _schema_of(tp: Any, md: dict[str, Any]) -> dict[str, Any]:
    origin = get_origin(tp)
    if origin is Literal:
        return {"enum": list(get_args(tp))}
    if origin in (Union, types.UnionType):
        return {"anyOf": [_schema_of(a, md) for a in get_args(tp)]}
    if tp is type(None):
        return {"type": "null"}
    if dataclasses.is_dataclass(tp):
        return dataclass_schema(tp)
    if origin in (list, tuple):
        args = [a for a in get_args(tp) if a is not Ellipsis]
        out: dict[str, Any] = {"type": "array"}
        if origin is tuple and get_args(tp) and get_args(tp)[-1] is not Ellipsis:
            out.update(prefixItems=[_schema_of(a, md) for a in args], minItems=len(args),
                       maxItems=len(args))
        elif args:
            out["items"] = _schema_of(args[0], md)
        return out
    if origin is dict:
        return {"type": "object"}
    if tp is bool:
        return {"type": "boolean"}
    if tp is str:
        return {"type": "string"}
    if tp in (int, float):
        out = {"type": "integer" if tp is int else "number"}
        for key, name in (("gt", "exclusiveMinimum"), ("ge", "minimum"),
                          ("lt", "exclusiveMaximum"), ("le", "maximum")):
            if md.get(key) is not None:
                out[name] = md[key]
        return out
    if tp is Any:
        return {}
    raise TypeError(f"no JSON Schema for config type {tp!r}")


def dataclass_schema(cls: type) -> dict[str, Any]:
    """The JSON Schema of one config dataclass: its keys, nothing else."""
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        md = _metadata(f)
        s = _schema_of(hints[f.name], md)
        desc = " ".join(x for x in (md.get("doc", ""), f"Unit: {md['unit']}." if md.get("unit")
                                    else "") if x)
        if desc and not dataclasses.is_dataclass(hints[f.name]):
            s["description"] = desc
        d = _default(f)
        if d is not dataclasses.MISSING and not dataclasses.is_dataclass(hints[f.name]):
            s["default"] = to_dict(d)
        props[f.name] = s
    return {"type": "object", "description": " ".join((cls.__doc__ or "").split()),
            "properties": props, "additionalProperties": False}


def json_schema(cls: type = RigConfig) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a whole ``rig.yaml``."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "labrig rig configuration (rig.yaml)", **dataclass_schema(cls)}


def json_schema_text(cls: type = RigConfig) -> str:
    """The schema as the text of ``docs/rig-config.schema.json``."""
    return json.dumps(json_schema(cls), indent=2) + "\n"
