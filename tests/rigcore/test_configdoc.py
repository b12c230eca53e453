"""The configuration reference and JSON Schema: generated from the validator, current, in agreement."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from rigcore import config as cfgmod
from rigcore.configdoc import iter_keys, json_schema, json_schema_text, reference_markdown
from rigcore.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]
REGENERATE = ("regenerate it: labrig config --reference > docs/configuration.md && "
              "labrig config --schema > docs/rig-config.schema.json")


def test_the_generated_files_are_current():
    assert (REPO / "docs" / "configuration.md").read_text(encoding="utf-8") == \
        reference_markdown(), REGENERATE
    assert (REPO / "docs" / "rig-config.schema.json").read_text(encoding="utf-8") == \
        json_schema_text(), REGENERATE


def test_every_key_is_listed_with_its_meaning():
    keys = list(iter_keys())
    paths = {k.path for k in keys}
    default = cfgmod.to_dict(cfgmod.RigConfig())
    flat = {f"{s}.{k}" for s, v in default.items() if isinstance(v, dict) for k in v}
    flat |= {k for k, v in default.items() if not isinstance(v, dict)}
    assert paths == flat
    assert [k.path for k in keys if not k.doc] == [], "give each key a doc= in its limits()"
    text = reference_markdown()
    for k in keys:
        assert f"| `{k.path}` |" in text


def _set(data: dict, path: str, value) -> dict:
    d = copy.deepcopy(data)
    *head, last = path.split(".")
    node = d
    for h in head:
        node = node[h]
    node[last] = value
    return d


def _mutations():
    """Values the validator refuses: just outside each range, a wrong type, an unknown key."""
    numeric = ("a number", "an integer", "a number or null", "an integer or null")
    for k in iter_keys():
        integer = k.type_text.startswith("an integer")
        if k.allowed and k.type_text in numeric:
            for part in k.allowed.split(" and "):
                op, v = part.split()[:2]
                v = float(v)
                step = 1 if integer else 1e-6 * max(1.0, abs(v))
                bad = {">": v, ">=": v - step, "<": v, "<=": v + step}[op]
                yield k.path, int(bad) if integer else bad
        elif k.allowed:  # a choice
            yield k.path, "not-a-choice"
        if k.type_text == "true or false":
            yield k.path, "yes"
        if k.type_text in numeric:
            yield k.path, "ten"
    yield "stage.spead_deg_s", 1.0
    yield "colour", "red"


MUTATIONS = list(_mutations())


def test_the_schema_accepts_the_defaults_and_what_the_validator_accepts():
    jsonschema = pytest.importorskip("jsonschema")
    v = jsonschema.Draft202012Validator(json_schema())
    jsonschema.Draft202012Validator.check_schema(json_schema())
    assert not list(v.iter_errors(cfgmod.to_dict(cfgmod.RigConfig())))
    assert not list(v.iter_errors({}))  # every key is optional
    example = {"stage": {"driver": "apt", "port": "/dev/ttyUSB0"}, "camera": {"device": "/dev/video0"},
               "acquisition": {"range_prior_mm": None}}
    cfgmod.from_dict(cfgmod.RigConfig, example)
    assert not list(v.iter_errors(example))


@pytest.mark.parametrize("path,value", MUTATIONS, ids=[f"{p}={v!r}" for p, v in MUTATIONS])
def test_the_schema_refuses_what_the_validator_refuses(path, value):
    jsonschema = pytest.importorskip("jsonschema")
    data = _set(cfgmod.to_dict(cfgmod.RigConfig()), path, value)
    with pytest.raises(ConfigError) as e:
        cfgmod.from_dict(cfgmod.RigConfig, data)
    assert path in str(e.value)
    assert list(jsonschema.Draft202012Validator(json_schema()).iter_errors(data)), (path, value)


def test_the_command_prints_both(capsys):
    from labrig.cli import main

    assert main(["config"]) == 0 and capsys.readouterr().out == reference_markdown()
    assert main(["config", "--schema"]) == 0
    assert json.loads(capsys.readouterr().out) == json_schema()
