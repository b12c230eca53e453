"""rigcore.config: every bad key, type or value names its key path and what is allowed."""

from __future__ import annotations

import dataclasses
import typing

import pytest
import yaml

from rigcore import config
from rigcore.config import (
    AcquisitionConfig,
    CameraConfig,
    ConfigError,
    RigConfig,
    StageConfig,
    dump_yaml,
    from_dict,
    load,
    load_rig,
    to_dict,
)

SECTIONS = [f for f in dataclasses.fields(RigConfig)
            if dataclasses.is_dataclass(typing.get_type_hints(RigConfig)[f.name])]


def ranged_fields():
    """(section, field, metadata, type) of every field that declares a numeric range."""
    hints = typing.get_type_hints(RigConfig)
    for sec in SECTIONS:
        cls = hints[sec.name]
        sub = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            md = dict(f.metadata)
            if any(md.get(k) is not None for k in ("ge", "gt", "le", "lt")):
                yield sec.name, f.name, md, sub[f.name]


RANGED = list(ranged_fields())


def test_defaults_are_valid_and_load_rig_none_is_the_simulated_rig():
    assert load_rig(None) == RigConfig()
    assert from_dict(RigConfig, None) == RigConfig()
    assert from_dict(RigConfig, to_dict(RigConfig())) == RigConfig()


def test_unknown_key_names_the_path_and_the_allowed_keys():
    with pytest.raises(ConfigError) as e:
        from_dict(RigConfig, {"acquisition": {"sped_deg_s": 2.0}})
    assert e.value.key_path == "acquisition.sped_deg_s"
    msg = str(e.value)
    assert msg.startswith("acquisition.sped_deg_s: unknown key 'sped_deg_s'")
    assert "speed_deg_s" in msg and "step_deg" in msg  # the allowed keys are listed
    with pytest.raises(ConfigError, match="allowed keys at top level") as e:
        from_dict(RigConfig, {"stages": {}})
    assert e.value.key_path == "stages"


@pytest.mark.parametrize("data, path, text", [
    ({"acquisition": {"speed_deg_s": "fast"}}, "acquisition.speed_deg_s", "expected a number, got 'fast'"),
    ({"camera": {"fps": 29.97}}, "camera.fps", "expected an integer, got 29.97"),
    ({"camera": {"fps": True}}, "camera.fps", "expected an integer, got True"),
    ({"stage": {"allow_homing": "yes"}}, "stage.allow_homing", "expected true or false"),
    ({"stage": {"driver": "usb"}}, "stage.driver", "allowed: one of 'apt', 'zaber', 'simulated'"),
    ({"stage": {"port": 5}}, "stage.port", "expected a string"),
    ({"camera": {"device": 1.5}}, "camera.device", "expected an integer or a string"),
    ({"mocap": "natnet"}, "mocap", "expected a mapping"),
    ({"acquisition": {"speed_deg_s": float("nan")}}, "acquisition.speed_deg_s", "must be finite"),
    ({"name": None}, "name", "expected a string, got None"),
    ({"camera": {"device": None}}, "camera.device", "must not be null; expected an integer or a string"),
    ({"camera": {"intrinsics_sigma": [1, 2]}}, "camera.intrinsics_sigma",
     "'zed-factory', 'exact' or a list of 6 numbers"),
])
def test_wrong_type_names_the_path_and_what_is_expected(data, path, text):
    with pytest.raises(ConfigError) as e:
        from_dict(RigConfig, data)
    assert e.value.key_path == path
    assert str(e.value).startswith(f"{path}: ") and text in str(e.value)


def test_union_and_optional_types_accept_each_alternative():
    assert from_dict(CameraConfig, {"device": 0}).device == 0
    assert from_dict(CameraConfig, {"device": "/dev/video2"}).device == "/dev/video2"
    assert from_dict(StageConfig, {"port": None}).port is None
    assert from_dict(StageConfig, {"port": "/dev/ttyUSB0"}).port == "/dev/ttyUSB0"
    assert from_dict(AcquisitionConfig, {"speed_deg_s": 2}).speed_deg_s == 2.0  # ints are numbers


@pytest.mark.parametrize("section, name, md, tp", RANGED, ids=[f"{s}.{n}" for s, n, _, _ in RANGED])
def test_every_declared_range_is_enforced_with_its_bounds_in_the_message(section, name, md, tp):
    tp = int if tp is int else float
    lo = md["gt"] if md.get("gt") is not None else md.get("ge")
    hi = md["lt"] if md.get("lt") is not None else md.get("le")
    step = 1 if tp is int else 1e-6 * max(1.0, abs(lo or 0), abs(hi or 0))
    bad = []
    if md.get("gt") is not None:
        bad.append(tp(md["gt"]))
    if md.get("ge") is not None:
        bad.append(tp(md["ge"] - step))
    if md.get("lt") is not None:
        bad.append(tp(md["lt"]))
    if md.get("le") is not None:
        bad.append(tp(md["le"] + step))
    for v in bad:
        with pytest.raises(ConfigError) as e:
            from_dict(RigConfig, {section: {name: v}})
        assert e.value.key_path == f"{section}.{name}"
        assert "allowed:" in str(e.value) and config._range_text(md) in str(e.value)
    for v in (x for x in (lo, hi) if x is not None):
        inside = tp(v) if (v == md.get("ge") or v == md.get("le")) else (
            tp(v + step) if v == md.get("gt") else tp(v - step))
        got = from_dict(RigConfig, {section: {name: inside}})
        assert getattr(getattr(got, section), name) == inside


def test_range_message_reads_like_the_declaration():
    with pytest.raises(ConfigError, match=r"acquisition\.speed_deg_s: got 100\.0, allowed: > 0 and <= 30 deg/s"):
        from_dict(RigConfig, {"acquisition": {"speed_deg_s": 100}})


def test_yaml_syntax_error_gives_file_line_and_column(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text("name: lab\nstage:\n  driver: apt\n  port: [/dev/ttyUSB0\ncamera: {}\n")
    with pytest.raises(ConfigError) as e:
        load(RigConfig, p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: YAML syntax error at line ") and "column" in msg
    line = int(msg.split("at line ")[1].split(",")[0])
    assert 4 <= line <= 5  # the unclosed bracket opens on line 4; the parser notices by line 5


def test_bad_value_in_a_file_names_file_and_key(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text("acquisition:\n  step_deg: -1\n")
    with pytest.raises(ConfigError) as e:
        load(RigConfig, p)
    assert str(e.value).startswith(f"{p}: acquisition.step_deg: got -1.0, allowed: > 0")
    p.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load(RigConfig, p)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="configuration file not found"):
        load_rig(tmp_path / "nope.yaml")
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(ConfigError, match="cannot read"):
        load_rig(tmp_path / "bin.yaml")


def test_dump_and_load_round_trip_of_a_non_default_rig(tmp_path):
    rig = RigConfig(
        name="lab-b",
        stage=StageConfig(driver="zaber", protocol="zaber", port="/dev/ttyUSB1", zaber_device=2,
                          timeout_s=0.5),
        camera=CameraConfig(driver="zed", device="/dev/video4", fps=15, calibration_file="SN123.conf"),
        acquisition=AcquisitionConfig(speed_deg_s=0.75, step_deg=0.84, sweep_deg=399.0),
    )
    text = dump_yaml(rig)
    assert "lab-b" in text and "sweep_deg: 399.0" in text
    p = tmp_path / "rig.yaml"
    p.write_text(text)
    assert load(RigConfig, p) == rig
    assert load_rig(p) == rig
    assert from_dict(RigConfig, yaml.safe_load(text)) == rig


def test_the_target_and_the_support_are_different_bodies(tmp_path):
    """One rigid body cannot be both (the simulated lab refused it with a ValueError, exit 1):
    a configuration error naming both keys."""
    p = tmp_path / "rig.yaml"
    p.write_text("mocap: {target_body: camera_support}\n")
    with pytest.raises(ConfigError) as e:
        load_rig(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: mocap: ") and "target_body" in msg and "support_body" in msg
    assert "'camera_support'" in msg
    assert load_rig(None).mocap.target_body != load_rig(None).mocap.support_body


def test_a_key_given_twice_is_refused_with_its_path_and_lines(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text("acquisition: {speed_deg_s: 1, speed_deg_s: 2}\n")
    with pytest.raises(ConfigError) as e:
        load_rig(p)
    assert str(e.value) == (f"{p}: acquisition.speed_deg_s: duplicate key at line 1, column 31 "
                            "(first at line 1, column 15): give each key once")
    p.write_text("name: a\nmocap:\n  rate_hz: 100\nname: b\n")
    with pytest.raises(ConfigError, match=r": name: duplicate key at line 4, column 1 \(first at line 1"):
        load_rig(p)
    # the same key in different mappings, and keys merged with << then overridden, are fine
    p.write_text("base: &b {timeout_s: 1.0, model: HDR50}\n")
    assert config.load_yaml(p) == {"base": {"timeout_s": 1.0, "model": "HDR50"}}
    p.write_text("x: &b {timeout_s: 1.0}\nstage: {<<: *b, timeout_s: 3.0}\ncamera: {timeout_s: 1}\n")
    assert config.load_yaml(p)["stage"] == {"timeout_s": 3.0}


@pytest.mark.parametrize("text,value", [("1.63e3", 1630.0), ("1e-9", 1e-9), ("1E5", 1e5),
                                        ("-2e+2", -200.0), ("1630", 1630), ("1.5", 1.5)])
def test_numbers_with_an_exponent_are_numbers(tmp_path, text, value):
    p = tmp_path / "rig.yaml"
    p.write_text(f"v: {text}\nw: '1e3'\nmodel: K10CR1\n")
    data = config.load_yaml(p)
    assert data["v"] == value and type(data["v"]) is type(value)
    assert data["w"] == "1e3" and data["model"] == "K10CR1"  # quoted: a string
    p.write_text(f"acquisition: {{range_prior_mm: {text.lstrip('-')}}}\n")
    if float(text.lstrip("-")) > 0.5:
        assert load_rig(p).acquisition.range_prior_mm == pytest.approx(float(text.lstrip("-")))


def test_text_that_only_looks_like_a_number_stays_text(tmp_path):
    # the float rule must not take these: '._' once crashed float() inside the loader
    p = tmp_path / "rig.yaml"
    p.write_text("a: ._\nb: .5\nc: 1_000.5\nd: e5\n")
    assert config.load_yaml(p) == {"a": "._", "b": 0.5, "c": 1000.5, "d": "e5"}


def test_nan_where_a_number_is_needed_says_so(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text("acquisition: {range_prior_mm: .nan}\n")
    with pytest.raises(ConfigError) as e:
        load_rig(p)
    assert "acquisition.range_prior_mm: must be finite, got nan" in str(e.value)
    assert "> 0 and <= 100000 mm" in str(e.value)
