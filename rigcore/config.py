"""Typed configuration loaded from YAML.

Each section is a frozen dataclass; :func:`from_dict` builds one from plain data
and rejects an unknown key, a wrong type or an out-of-range value with a
:class:`~rigcore.errors.ConfigError` that names the key path
(``acquisition.speed_deg_s``) and what is allowed. Ranges and choices are
declared next to the field::

    speed_deg_s: float = field(default=1.5, metadata=limits(gt=0, le=20, unit="deg/s"))

Units at this edge are the people's units (mm, deg), named in the key; the code
converts them once when it uses them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import yaml

from rigcore.errors import ConfigError

C = TypeVar("C")


#: 1-sigma errors of a ZED factory calibration (``SN<serial>.conf``) at 1080p, as
#: ``(fx px, fy px, cx px, cy px, k1, k2)``: the camera model's uncertainty the camera-to-support
#: calibration assumes by default, and the size the simulated factory file
#: (``drivers.camera.sim.sim_factory_calibration``) draws
ZED_FACTORY_SIGMA = (1.5, 1.5, 1.0, 1.0, 0.002, 0.0005)


def parse_intrinsics_sigma(spec: Any) -> tuple[float, float, float, float, float, float] | None:
    """The camera model's 1-sigma errors ``(fx, fy, cx, cy px, k1, k2)`` from a setting.

    ``"zed-factory"``: :data:`ZED_FACTORY_SIGMA`; ``"exact"`` (or None): None, the model is
    taken as exact; six numbers >= 0 (a sequence, or a comma-separated string such as
    ``"0.3,0.3,0.2,0.2,0.0005,0"``) for a better-known camera, 0 holding that value fixed.

    Raises
    ------
    ValueError : anything else (the message lists what is allowed).
    """
    if spec is None:
        return None
    if isinstance(spec, str):
        word = spec.strip().lower()
        if word == "zed-factory":
            return ZED_FACTORY_SIGMA
        if word == "exact":
            return None
        parts = word.split(",")
    else:
        parts = list(spec)
    try:
        vals = tuple(float(x) for x in parts)
    except (TypeError, ValueError):
        vals = ()
    if len(vals) != 6 or not all(math.isfinite(v) and v >= 0 for v in vals):
        raise ValueError("the camera model's uncertainty must be 'zed-factory', 'exact' or six "
                         f"numbers >= 0: fx,fy,cx,cy,k1,k2 (px, px, px, px, -, -), got {spec!r}")
    return vals  # type: ignore[return-value]


def limits(
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    unit: str = "",
    doc: str = "",
) -> dict[str, Any]:
    """Field metadata declaring an allowed numeric range (and unit, for messages).

    (Called ``rng`` before; in this code base ``rng`` is a numpy Generator.)
    """
    return {"ge": ge, "gt": gt, "le": le, "lt": lt, "unit": unit, "doc": doc}


def _range_text(md: dict[str, Any]) -> str:
    parts = []
    if md.get("gt") is not None:
        parts.append(f"> {md['gt']}")
    if md.get("ge") is not None:
        parts.append(f">= {md['ge']}")
    if md.get("lt") is not None:
        parts.append(f"< {md['lt']}")
    if md.get("le") is not None:
        parts.append(f"<= {md['le']}")
    unit = f" {md['unit']}" if md.get("unit") else ""
    return " and ".join(parts) + unit


_PLURAL = {float: "numbers", int: "integers", str: "strings"}


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin in (list, tuple):
        args = get_args(tp)
        if not args:
            return "a list"
        if origin is tuple and Ellipsis not in args and len(set(args)) == 1 and len(args) > 1:
            # a fixed-length tuple, e.g. the six intrinsics sigmas
            return f"a list of {len(args)} {_PLURAL.get(args[0], _type_name(args[0]))}"
        return f"a list of {_type_name(args[0])}"
    if origin is dict:
        return "a mapping"
    if tp is type(None):
        return "null"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _convert(tp: Any, value: Any, path: str, md: dict[str, Any] | None = None) -> Any:
    origin = get_origin(tp)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"got {value!r}, allowed: {_type_name(tp)}", path)
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise ConfigError(f"must not be null; expected {_type_name(tp)}", path)
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, path, md)
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]
        raise ConfigError(f"got {value!r}, expected {_type_name(tp)}", path)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"expected a mapping, got {type(value).__name__} {value!r}", path)
        return from_dict(tp, value, path)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected {_type_name(tp)}, got {value!r}", path)
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"expected {len(args)} values, got {len(value)}", path)
            return tuple(_convert(a, v, f"{path}[{i}]", md) for i, (a, v) in enumerate(zip(args, value, strict=True)))
        item = args[0] if args else Any
        out = [_convert(item, v, f"{path}[{i}]", md) for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"expected a mapping, got {value!r}", path)
        return dict(value)
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", path)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"expected an integer, got {value!r}", path)
        _check_range(value, path, md)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r}", path)
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            allowed = f" {_range_text(md)}" if md and _range_text(md) else ""
            raise ConfigError(f"must be finite, got {value!r} (YAML's .nan and .inf are not "
                              f"numbers to use here): give a number{allowed}", path)
        _check_range(value, path, md)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}", path)
        return value
    raise TypeError(f"unsupported config type {tp!r} at {path}")


def _check_range(value: float, path: str, md: dict[str, Any] | None) -> None:
    if not md:
        return
    bad = (
        (md.get("gt") is not None and not value > md["gt"])
        or (md.get("ge") is not None and not value >= md["ge"])
        or (md.get("lt") is not None and not value < md["lt"])
        or (md.get("le") is not None and not value <= md["le"])
    )
    if bad:
        raise ConfigError(f"got {value!r}, allowed: {_range_text(md)}", path)


def check_limits(obj: Any) -> None:
    """Check the fields of dataclass ``obj`` that declare a range with :func:`limits`.

    The one range check of the configuration (:func:`from_dict` applies it key by key)
    and of the options records that declare their ranges the same way (``SceneLook``,
    ``RansacOptions``, ...). A field set to None passes (not set); anything else must be
    a finite real number within the range. Raises :class:`ConfigError` (a ValueError)
    that names the record and the field (``SceneLook.clutter: got 2.0, allowed: ...``).
    """
    where = type(obj).__name__
    for name, md in _limited_fields(type(obj)):
        value = getattr(obj, name)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ConfigError(f"expected a finite number, got {value!r}, allowed: {_range_text(md)}",
                              f"{where}.{name}")
        _check_range(value, f"{where}.{name}", md)


@functools.cache
def _limited_fields(cls: type) -> tuple[tuple[str, dict[str, Any]], ...]:
    """(name, limits) of the fields of dataclass ``cls`` that declare a range, once per class
    (options records are made per frame and per candidate: :func:`check_limits` runs often)."""
    return tuple((f.name, dict(f.metadata)) for f in dataclasses.fields(cls)
                 if f.metadata and any(f.metadata.get(k) is not None for k in ("ge", "gt", "le", "lt")))


def from_dict(cls: type[C], data: dict[str, Any] | None, path: str = "") -> C:
    """Build dataclass ``cls`` from plain data, validating keys, types and ranges."""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping, got {type(data).__name__}", path)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        where = path or "top level"
        raise ConfigError(
            f"unknown key {unknown[0]!r}; allowed keys at {where}: {', '.join(sorted(fields))}",
            f"{path}.{unknown[0]}" if path else str(unknown[0]),
        )
    kwargs = {}
    for name, f in fields.items():
        sub = f"{path}.{name}" if path else name
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], sub, dict(f.metadata))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"required key is missing (expected {_type_name(hints[name])})", sub)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e), path) from None


def to_dict(obj: Any) -> Any:
    """Plain data (for YAML) from a config dataclass; the inverse of :func:`from_dict`."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def read_text_file(path: str | Path, what: str, error: Callable[[str], Exception] = ConfigError,
                   hint: str = "") -> str:
    """The UTF-8 text of the file ``path``, or ``error`` saying that the ``what`` (e.g.
    "configuration file") is not found (followed by ``hint``) or cannot be read."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{what} not found: {p}{hint}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"cannot read {what} {p}: {e}") from None


# PyYAML's float rule (YAML 1.1's) wants a dot and a signed exponent: 1.63e3, 1e-9 and 1E5
# would be strings. The usual fix: the same rule with the dot and the exponent's sign optional.
_FLOAT_RE = re.compile(r"""^(?:
     [-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9][0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+\.[0-9_]*
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""", re.X)


class ConfigLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` for configuration files: exponents without a dot are floats
    (``1.63e3``, ``1e-9``, ``1E5``); duplicate keys are refused by :func:`load_yaml`."""


ConfigLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789."))

_MERGE_TAG = "tag:yaml.org,2002:merge"


def _refuse_duplicate_keys(node: yaml.Node, path: str, source: str, seen: set[int]) -> None:
    """A ConfigError naming the key path and the lines of a key given twice in one mapping.

    YAML says keys are unique, but PyYAML keeps the last silently: a setting typed twice
    would be half-ignored. Keys merged in with ``<<`` may be overridden, as YAML intends.
    """
    if id(node) in seen:  # an alias: checked where its anchor is
        return
    seen.add(id(node))
    if isinstance(node, yaml.MappingNode):
        first: dict[Any, yaml.Node] = {}
        for key_node, value_node in node.value:
            if key_node.tag == _MERGE_TAG:
                _refuse_duplicate_keys(value_node, path, source, seen)
                continue
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else id(key_node)
            sub = f"{path}.{key}" if path else str(key)
            if key in first:
                was = first[key].start_mark
                now = key_node.start_mark
                raise ConfigError(
                    f"duplicate key at line {now.line + 1}, column {now.column + 1} (first at "
                    f"line {was.line + 1}, column {was.column + 1}): give each key once",
                    sub, source)
            first[key] = key_node
            _refuse_duplicate_keys(value_node, sub, source, seen)
    elif isinstance(node, yaml.SequenceNode):
        for k, item in enumerate(node.value):
            _refuse_duplicate_keys(item, f"{path}[{k}]", source, seen)


def load_yaml(path: str | Path) -> Any:
    """Read a configuration file's YAML (:class:`ConfigLoader`: safe, exponents are floats).

    A syntax error is a ConfigError with line and column; a key given twice in one mapping
    is a ConfigError with its key path and lines.
    """
    p = Path(path)
    text = read_text_file(p, "configuration file")
    loader = ConfigLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _refuse_duplicate_keys(node, "", str(p), set())
        return loader.construct_document(node)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(f"YAML syntax error{where}: {getattr(e, 'problem', e)}", source=str(p)) from None
    finally:
        loader.dispose()


def load(cls: type[C], path: str | Path) -> C:
    """Load and validate a config dataclass from a YAML file."""
    data = load_yaml(path)
    try:
        return from_dict(cls, data)
    except ConfigError as e:
        raise ConfigError(str(e), source=str(path)) from None


def dump_yaml(obj: Any) -> str:
    """YAML text of a config dataclass, accepted back by :func:`load`."""
    return yaml.safe_dump(to_dict(obj), sort_keys=False, default_flow_style=False)


# =========================================================================== rig configuration


@dataclass(frozen=True)
class StageConfig:
    """The rotary stage. ``driver: simulated`` runs the real ``protocol`` driver against its pty simulator."""

    driver: Literal["apt", "zaber", "simulated"] = field(default="simulated", metadata=limits(doc=(
        "apt or zaber: a real controller on stage.port; simulated: the stage.protocol simulator on a pty, behind the real driver")))
    protocol: Literal["apt", "zaber"] = field(default="apt", metadata=limits(doc=(
        "wire protocol of the simulated controller (with driver: simulated)")))
    port: str | None = field(default=None, metadata=limits(doc=(
        "serial port of a real controller (/dev/ttyUSB0); 'labrig devices' lists them")))
    model: str = field(default="K10CR1", metadata=limits(doc=(
        "stage model, for its scaling: APT K10CR1, HDR50, DDR100, PRM1-Z8; Zaber X-RSW60C, X-RSW60A")))
    timeout_s: float = field(default=2.0, metadata=limits(gt=0, le=60, unit="s",
        doc="longest wait for a reply or a status update of the controller"))
    allow_homing: bool = field(default=True, metadata=limits(doc=(
        "labrig acquire may home a stage that is not homed (the platter turns)")))
    zaber_device: int = field(default=1, metadata=limits(ge=1, le=99,
        doc="Zaber device number on the daisy chain"))
    zaber_axis: int = field(default=1, metadata=limits(ge=1, le=9,
        doc="axis number within the Zaber device"))
    status_rate_hz: float = field(default=10.0, metadata=limits(gt=0, le=1000, unit="Hz",
        doc="rate of the controller's status updates (Thorlabs APT hardware: 10 Hz)"))


@dataclass(frozen=True)
class CameraConfig:
    """The camera. ``driver: simulated`` renders the simulated world."""

    driver: Literal["zed", "simulated"] = field(default="simulated", metadata=limits(doc=(
        "zed: a ZED over UVC (OpenCV/V4L2, no SDK); simulated: the simulated ZED rendering the simulated lab")))
    device: int | str = field(default=0, metadata=limits(doc=(
        "V4L2 device of the ZED: an index (0) or a path (/dev/video0)")))
    mode: Literal["HD2K", "HD1080", "HD720", "VGA"] = field(default="HD1080", metadata=limits(doc=(
        "ZED resolution per eye: HD2K 2208x1242, HD1080 1920x1080, HD720 1280x720, VGA 672x376")))
    fps: int = field(default=30, metadata=limits(ge=1, le=100, unit="fps",
        doc="frame rate asked of the camera"))
    eye: Literal["left", "right"] = field(default="left", metadata=limits(doc=(
        "eye of the side-by-side frame that is recorded")))
    calibration_file: str | None = field(default=None, metadata=limits(doc=(
        "the camera's factory calibration SN<serial>.conf (intrinsics)")))
    calibration_dir: str | None = field(default=None, metadata=limits(doc=(
        "folder of SN<serial>.conf files: the one of the ZED found on USB is used")))
    intrinsics_sigma: Literal["zed-factory", "exact"] | tuple[float, float, float, float, float, float] = field(
        default="zed-factory", metadata=limits(doc=(
            "1-sigma errors of the camera model (the factory file's), the prior of the corrections "
            "labrig calibrate estimates and part of its bounds: zed-factory (a ZED factory "
            "calibration's: 1.5, 1.5, 1.0, 1.0 px, 0.002, 0.0005), [fx, fy, cx, cy, k1, k2] "
            "(px at 1920 px wide, -, -) for a better-known camera (e.g. from labrig calibrate "
            "--intrinsics; 0 holds a value fixed), or exact")))
    image_format: Literal["png", "tiff"] = field(default="png", metadata=limits(doc=(
        "lossless format of the recorded images")))
    frame_timeout_s: float = field(default=2.0, metadata=limits(gt=0, le=60, unit="s",
        doc="longest wait for a camera frame"))
    exposure_ms: float | None = field(default=None, metadata=limits(gt=0, le=1000, unit="ms",
                                      doc="exposure time; null: the camera's (else half a frame period)"))
    buffer_frames: int = field(default=8, metadata=limits(ge=1, le=1000, doc="ring buffer of a real camera"))

    def __post_init__(self) -> None:
        try:
            parse_intrinsics_sigma(self.intrinsics_sigma)
        except ValueError as e:
            raise ValueError(f"intrinsics_sigma: {e}") from None


@dataclass(frozen=True)
class MocapConfig:
    """The motion-capture stream (NatNet)."""

    driver: Literal["natnet", "simulated"] = field(default="simulated", metadata=limits(doc=(
        "natnet: an OptiTrack Motive server; simulated: the NatNet simulator of the simulated lab over loopback UDP")))
    server_address: str = field(default="127.0.0.1", metadata=limits(doc=(
        "address of the NatNet server (Motive)")))
    local_address: str = field(default="127.0.0.1", metadata=limits(doc=(
        "this computer's address on the motion-capture network (where the stream arrives)")))
    multicast: bool = field(default=False, metadata=limits(doc=(
        "receive the data stream by multicast (false: unicast)")))
    multicast_group: str = field(default="239.255.42.99", metadata=limits(doc=(
        "multicast group of the data stream (Motive's default)")))
    command_port: int = field(default=1510, metadata=limits(ge=0, le=65535,
        doc="NatNet command port (Motive's default 1510)"))
    data_port: int = field(default=1511, metadata=limits(ge=0, le=65535,
        doc="NatNet data port (Motive's default 1511)"))
    version: str = field(default="4.1", metadata=limits(doc=(
        "NatNet protocol version asked of the server (3.0, 3.1, 4.0, 4.1)")))
    target_body: str = field(default="cubesat", metadata=limits(doc=(
        "name of the target's rigid body in Motive")))
    support_body: str = field(default="camera_support", metadata=limits(doc=(
        "name of the camera support's rigid body in Motive")))
    rate_hz: float = field(default=120.0, metadata=limits(gt=0, le=1000, unit="Hz",
        doc="frame rate of the stream (Motive's setting; the simulator's rate)"))
    max_gap_s: float = field(default=0.05, metadata=limits(gt=0, le=10, unit="s",
        doc="longest gap between samples across which a pose is interpolated; beyond it the pose is invalid"))
    timeout_s: float = field(default=2.0, metadata=limits(gt=0, le=60, unit="s",
        doc="longest wait for the server's answers and for tracked bodies"))
    systematic_position_mm: float = field(default=0.1, metadata=limits(gt=0, le=10, unit="mm",
        doc=("the mocap's systematic position error of a static body (1 sigma per axis), "
             "which averaging over a calibration view's dwell does not remove; the calibration's "
             "bounds assume it: state your system's (from repeated placements of a body)")))
    systematic_rotation_deg: float = field(default=0.01, metadata=limits(gt=0, le=5, unit="deg",
        doc=("the mocap's systematic rotation error of a static body (1 sigma per axis); "
             "as systematic_position_mm")))

    def __post_init__(self) -> None:
        # one rigid body cannot be both: the ground truth is the pose of one relative to the other
        if self.target_body == self.support_body:
            raise ValueError(f"target_body and support_body are both {self.target_body!r}: the "
                             "target and the camera support are two rigid bodies, each with its "
                             "own name in Motive")


@dataclass(frozen=True)
class AcquisitionConfig:
    """The sweep: continuous rotation, one frame each ``step_deg``."""

    speed_deg_s: float = field(default=1.5, metadata=limits(gt=0, le=30, unit="deg/s",
        doc="stage speed during the sweep"))
    step_deg: float = field(default=0.84, metadata=limits(gt=0, le=90, unit="deg",
        doc="stage angle between two frames (the reference: 0.84)"))
    sweep_deg: float = field(default=360.0, metadata=limits(gt=0, le=3600, unit="deg",
        doc="angle swept"))
    start_deg: float = field(default=0.0, metadata=limits(ge=-360, le=360, unit="deg",
        doc="stage angle of the first frame"))
    acceleration_deg_s2: float = field(default=10.0, metadata=limits(gt=0, le=1000, unit="deg/s^2",
        doc="stage acceleration"))
    settle_s: float = field(default=0.0, metadata=limits(ge=0, le=60, unit="s",
        doc="wait at the run-up angle before the sweep starts"))
    calibration_dwell_s: float = field(default=1.0, metadata=limits(gt=0, le=60, unit="s",
        doc="a calibration view's support pose is the robust mean of the mocap samples over "
            "this long around its exposure (the camera held still), with their spread; "
            "100 samples at 100 Hz take the mocap's jitter down tenfold"))
    range_prior_mm: float | None = field(default=1630.0, metadata=limits(
        gt=0, le=100000, unit="mm",
        doc="coarse camera-to-target range given to the pose initializers, a hint they take "
            "within +-25 % (the rig's nominal set-up, a tape measure); null: none, the "
            "initializers estimate the range from the images"))


@dataclass(frozen=True)
class SimulationConfig:
    """The simulated lab (used when any device is ``simulated``). Reference geometry by default.

    Everything random in the lab (the as-built target, the camera bracket, the clutter,
    the curtain's folds, the noise) is drawn from ``seed``: tuning uses seeds 0-4, the
    held-out benchmark (``bench/generalization.py``) seeds 100 and up.
    """

    seed: int = field(default=0, metadata=limits(ge=0, doc=(
        "seeds the whole simulated lab; tune on 0-4, report on 100 and up")))
    # a floor, not just > 0: at 1e-9 a one-frame run would take years and look hung
    time_scale: float = field(default=1.0, metadata=limits(ge=0.01, le=10000, doc=(
        "simulated seconds per real second")))
    target_distance_mm: float = field(default=1630.0, metadata=limits(gt=100, le=20000, unit="mm", doc=(
        "range: camera to the target's centre")))
    axis_tilt_deg: float = field(default=30.0, metadata=limits(ge=-90, le=90, unit="deg", doc=(
        "tilt of the target's long axis from the stage's rotation axis")))
    camera_height_mm: float = field(default=0.0, metadata=limits(ge=-2000, le=2000, unit="mm", doc=(
        "camera raised above the target's centre (still looking at it)")))
    camera_elevation_deg: float = field(default=0.0, metadata=limits(ge=-60, le=60, unit="deg", doc=(
        "camera elevation: it looks down at the target from this angle above the "
        "horizontal, at target_distance_mm")))
    lighting: Literal["lamp", "sun", "dim"] = field(default="lamp", metadata=limits(doc=(
        "lamp: a lamp beside the camera, soft shadows; sun: a hard, sun-like light, sharp "
        "shadows, specular glints on the solar panels; dim: the lamp at 30 % power, room "
        "lights off")))
    lamp_azimuth_deg: float | None = field(default=None, metadata=limits(ge=-90, le=90, unit="deg", doc=(
        "key light's direction seen from the target, right of the line to the camera; "
        "null: the lighting's own (lamp: its place beside the camera; sun: 30)")))
    lamp_elevation_deg: float | None = field(default=None, metadata=limits(ge=-90, le=90, unit="deg", doc=(
        "key light's direction seen from the target, above the line to the camera; "
        "null: the lighting's own (sun: 10)")))
    lamp_power: float | None = field(default=None, metadata=limits(ge=0, le=100, doc=(
        "key light's power relative to the lighting's own; null: 1")))
    background: Literal["clutter", "curtain", "wall"] = field(default="clutter", metadata=limits(doc=(
        "clutter: a cluttered dark lab; curtain: a black velvet curtain (as behind the "
        "reference experiment); wall: a bright painted wall")))
    exposure_ev: float = field(default=0.0, metadata=limits(ge=-6, le=6, unit="EV", doc=(
        "camera exposure relative to the nominal, stops: -1 under-exposed (half the "
        "signal), +1 over-exposed (twice, saturating)")))
    pixel_noise: float = field(default=2.0, metadata=limits(ge=0, le=50, unit="DN", doc=(
        "sensor read noise (shot noise comes on top)")))
    mocap_position_noise_mm: float = field(default=0.1, metadata=limits(ge=0, le=10, unit="mm",
        doc="noise of the simulated mocap positions, 1 sigma"))
    mocap_rotation_noise_deg: float = field(default=0.03, metadata=limits(ge=0, le=5, unit="deg",
        doc="noise of the simulated mocap rotations, 1 sigma"))
    mocap_position_systematic_mm: float = field(default=0.1, metadata=limits(
        ge=0, le=10, unit="mm", doc=(
            "systematic error of a simulated mocap position, 1 sigma per axis: the same while "
            "a body stays put, another after it moved (a volume calibration's residual); "
            "averaging samples does not reduce it")))
    mocap_rotation_systematic_deg: float = field(default=0.01, metadata=limits(
        ge=0, le=5, unit="deg", doc=(
            "systematic error of a simulated mocap rotation, 1 sigma per axis, as "
            "mocap_position_systematic_mm: a 0.1 mm volume error that varies over ~0.5 m "
            "differs by ~0.03 mm across a 0.15 m rigid body, which turns it by ~0.01 deg")))
    clutter: bool = field(default=True, metadata=limits(doc=(
        "draw the lab's clutter (background: clutter); false: a plain dark wall")))
    motion_blur: bool = field(default=True, metadata=limits(doc=(
        "blur the simulated frames by the target's motion during the exposure")))
    stage_homed: bool = field(default=False, metadata=limits(doc=(
        "the simulated stage starts homed")))


@dataclass(frozen=True)
class LiveConfig:
    """Pose initializers run while the sweep is recorded (``labrig acquire --live``).

    A separate worker process runs them on each frame once its row and image are written,
    into ``results/<method>/`` exactly as ``labrig process`` would; triggering never waits
    for it (frames it cannot take now are done after the sweep).
    """

    methods: tuple[Literal["svd", "silhouette", "all"], ...] = field(default=(), metadata=limits(doc=(
        "initializers run live on every frame of a sweep: a list of svd, silhouette or all; "
        "[] (default): none (--live on the command line overrides it)")))
    calibration: str | None = field(default=None, metadata=limits(doc=(
        "camera-to-support calibration file (labrig calibrate): with it the progress line "
        "shows the running success rate and the last frame's errors against the mocap "
        "ground truth; null: none (--calibration overrides it)")))
    confidence: str | None = field(default=None, metadata=limits(doc=(
        "folder with confidence_<method>.yaml models (labrig report --train): with it the "
        "progress line shows the share of confident poses; null: none")))
    queue_frames: int = field(default=32, metadata=limits(ge=1, le=10000, unit="frames", doc=(
        "frames that may wait for the live worker; a frame recorded while the queue is full "
        "goes to the backlog, which the worker finishes when idle and after the sweep")))
    backlog_workers: int = field(default=2, metadata=limits(ge=1, le=512, doc=(
        "processes that finish the backlog after the sweep (labrig process's pool, the "
        "cores the acquisition no longer needs); 1: the live worker alone")))
    nice: int = field(default=10, metadata=limits(ge=0, le=19, doc=(
        "niceness added to the live worker's process, so that the acquisition keeps the "
        "CPU it needs for triggering")))
    idle_helpers: int = field(default=1, metadata=limits(ge=0, le=64, doc=(
        "helper processes of the live worker at the idle CPU priority (SCHED_IDLE): they "
        "take frames with the CPU that the acquisition and the worker leave unused, and "
        "cannot delay triggering; 0: the worker alone")))


@dataclass(frozen=True)
class RigConfig:
    """The whole rig: one section per device, the sweep, and the simulated lab."""

    name: str = field(default="simulated-rig", metadata=limits(doc=(
        "the rig's name, recorded in every session")))
    target: str = field(default="cubesat_2u", metadata=limits(doc=(
        "target model: a bundled name (targets/<name>.yaml) or a YAML or mesh (STL/OBJ/PLY) file")))
    stage: StageConfig = field(default_factory=StageConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    mocap: MocapConfig = field(default_factory=MocapConfig)
    acquisition: AcquisitionConfig = field(default_factory=AcquisitionConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    live: LiveConfig = field(default_factory=LiveConfig)


def load_rig(path: str | Path | None) -> RigConfig:
    """The rig configuration in ``path``, or the built-in simulated rig when ``path`` is None."""
    if path is None:
        return RigConfig()
    return load(RigConfig, path)
