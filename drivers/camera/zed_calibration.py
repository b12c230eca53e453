"""The ZED's factory calibration file ``SN<serial>.conf``.

Stereolabs ships one INI-style text file per camera (named after its serial
number; the SDK keeps it in ``/usr/local/zed/settings/``). One section per eye
and resolution, then the stereo extrinsics::

    [LEFT_CAM_2K]          # also _FHD (1080p), _HD (720p), _VGA; newer: _FHD1200, _SVGA
    fx=1399.35             # focal lengths, pixels
    fy=1399.35
    cx=1102.67             # principal point, pixels
    cy=612.153
    k1=-0.174318           # radial distortion (OpenCV model)
    k2=0.0277154
    p1=0.000...            # newer files: tangential terms and k3
    ...
    [RIGHT_CAM_2K]
    ...
    [STEREO]
    Baseline=119.907       # mm (also spelt BaseLine)
    TY=0.0 / TY_2K=...     # mm
    TZ=0.0 / TZ_2K=...     # mm
    CV_2K=0.0089           # rotation vector components (rad): RX_*, CV_* (about y), RZ_*
    ...
    [MISC]
    Sensor_ID=0

The files in the field vary by camera generation (Stereolabs support,
"calibration file"; the ZED Open Capture sample ``calibration.hpp`` reads them
case-insensitively, absent keys as 0): spaces around ``=``, key case,
``k1 k2`` only or no distortion, ``p1 p2 k3`` and beyond (``k4``...``k6``, and
``LEFT_DISTO`` sections with the 8-term model of newer cameras), extra
resolution sections. This parser accepts all of them: absent distortion terms
are 0 and unknown keys and sections are kept (see :attr:`ZedCalibration.sections`)
but unused. :class:`~rigcore.optics.CameraModel` holds the 5-term OpenCV model,
which is what the per-resolution sections give.

It rejects, with a :class:`~rigcore.errors.CalibrationError` naming the file,
the section, the key and the line: a line that is neither a section, a
``key = value`` nor a comment; a duplicate key; a missing section; a missing,
non-numeric or non-finite ``fx fy cx cy`` (or non-positive focal length);
a non-numeric distortion term.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigcore import geometry as g
from rigcore.errors import CalibrationError
from rigcore.optics import CameraModel

#: Image size (one eye) of each resolution suffix of the file's sections.
SECTION_SIZES: dict[str, tuple[int, int]] = {
    "2K": (2208, 1242),
    "FHD": (1920, 1080),
    "HD": (1280, 720),
    "VGA": (672, 376),
    "FHD1200": (1920, 1200),
    "SVGA": (960, 600),
}

#: ZED video modes (``drivers.camera.zed.ZED_MODES``) to section suffixes.
MODE_SUFFIX = {"HD2K": "2K", "HD1080": "FHD", "HD720": "HD", "VGA": "VGA",
               "HD1200": "FHD1200", "SVGA": "SVGA"}

_DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")
_REQUIRED_KEYS = ("fx", "fy", "cx", "cy")
_SERIAL_RE = re.compile(r"^SN(\d+)\.conf$", re.IGNORECASE)


@dataclass(frozen=True)
class _Value:
    text: str
    line: int


@dataclass(frozen=True)
class StereoExtrinsics:
    """The stereo pair's geometry for one resolution.

    ``T_right_left`` maps left-camera points into the right camera's optical
    frame (metres): rotation from the rotation vector (RX, CV, RZ) and
    translation (-Baseline, TY, TZ) mm, the OpenCV ``stereoRectify`` convention
    in which the right camera sits at +x of the left one.
    """

    baseline_m: float
    rotvec_rad: tuple[float, float, float]
    translation_m: tuple[float, float, float]

    @property
    def T_right_left(self) -> np.ndarray:
        return g.from_rotvec(np.asarray(self.rotvec_rad), np.asarray(self.translation_m))


@dataclass(frozen=True)
class ZedCalibration:
    """A parsed ``SN<serial>.conf`` (see the module docstring).

    Attributes
    ----------
    source : the file the values came from (for messages).
    serial : the serial number from the file name ``SN<serial>.conf`` (None if
        the name does not follow the pattern).
    sections : every section (upper case) -> key (lower case) -> value text, as read.
    """

    source: str
    serial: str | None
    sections: dict[str, dict[str, str]] = field(repr=False)
    _lines: dict[str, dict[str, int]] = field(repr=False, compare=False, default_factory=dict)

    # ---------------------------------------------------------------- lookup
    def section(self, name: str) -> dict[str, str]:
        """Keys of section ``name`` (case-insensitive); CalibrationError if it is absent."""
        key = name.upper()
        if key not in self.sections:
            have = ", ".join(sorted(s for s in self.sections if s)) or "none"
            raise CalibrationError(
                f"{self.source}: section [{key}] is missing (sections present: {have}): "
                "use the factory file of this camera's serial number, or another camera mode"
            )
        return self.sections[key]

    def _number(self, section: str, key: str, *, required: bool, default: float = 0.0) -> float:
        sec = self.section(section)
        if key not in sec:
            if required:
                raise CalibrationError(
                    f"{self.source}: [{section.upper()}] key {key!r} is missing: the file is "
                    "incomplete; download the factory calibration again"
                )
            return default
        text = sec[key]
        line = self._lines.get(section.upper(), {}).get(key)
        where = f" (line {line})" if line else ""
        try:
            v = float(text)
        except ValueError:
            v = math.nan
            bad = "is not a number"
        else:
            bad = "is not finite"
        if not math.isfinite(v):
            raise CalibrationError(
                f"{self.source}: [{section.upper()}] key {key!r} = {text!r}{where} {bad}: "
                "fix or replace the calibration file"
            )
        return v

    def has_section(self, name: str) -> bool:
        return name.upper() in self.sections

    @property
    def resolutions(self) -> list[str]:
        """Resolution suffixes with a LEFT_CAM section (e.g. ``['2K', 'FHD', 'HD', 'VGA']``)."""
        return [s[len("LEFT_CAM_"):] for s in self.sections if s.startswith("LEFT_CAM_")]

    # ---------------------------------------------------------------- models
    def camera_model(self, mode: str = "HD1080", eye: str = "left",
                     size: tuple[int, int] | None = None) -> CameraModel:
        """The intrinsics of one eye in one mode.

        Parameters
        ----------
        mode : a ZED mode (``HD2K``, ``HD1080``, ``HD720``, ``VGA``; also ``HD1200``,
            ``SVGA``) or a section suffix (``2K``, ``FHD``, ...).
        eye : ``left`` or ``right``.
        size : (width, height) of the images, for a suffix whose size is not known.
        """
        if eye not in ("left", "right"):
            raise ValueError(f"eye must be 'left' or 'right', got {eye!r}")
        suffix = MODE_SUFFIX.get(mode.upper(), mode.upper())
        name = f"{eye.upper()}_CAM_{suffix}"
        if size is None:
            if suffix not in SECTION_SIZES:
                raise ValueError(f"image size of section [{name}] is not known: pass size=(w, h)")
            size = SECTION_SIZES[suffix]
        vals = {k: self._number(name, k, required=True) for k in _REQUIRED_KEYS}
        for k in ("fx", "fy"):
            if vals[k] <= 0:
                raise CalibrationError(
                    f"{self.source}: [{name}] key {k!r} = {vals[k]} must be a positive focal "
                    "length in pixels: fix or replace the calibration file"
                )
        dist = {k: self._number(name, k, required=False) for k in _DISTORTION_KEYS}
        return CameraModel(width=int(size[0]), height=int(size[1]), **vals, **dist)

    def stereo(self, mode: str = "HD1080") -> StereoExtrinsics:
        """The stereo extrinsics for one mode (absent keys read as 0, as the SDK does)."""
        suffix = MODE_SUFFIX.get(mode.upper(), mode.upper()).lower()
        self.section("STEREO")

        def pick(*names: str) -> float:
            for n in names:
                if n in self.sections["STEREO"]:
                    return self._number("STEREO", n, required=True)
            return 0.0

        baseline_mm = pick("baseline")
        if baseline_mm <= 0:
            raise CalibrationError(
                f"{self.source}: [STEREO] key 'Baseline' is missing or not positive: "
                "fix or replace the calibration file"
            )
        ty = pick(f"ty_{suffix}", "ty")
        tz = pick(f"tz_{suffix}", "tz")
        rx = pick(f"rx_{suffix}", "rx")
        ry = pick(f"cv_{suffix}", "cv", "ry")
        rz = pick(f"rz_{suffix}", "rz")
        return StereoExtrinsics(
            baseline_m=baseline_mm / 1000.0,
            rotvec_rad=(rx, ry, rz),
            translation_m=(-baseline_mm / 1000.0, ty / 1000.0, tz / 1000.0),
        )

    @property
    def baseline_m(self) -> float:
        """The stereo baseline, metres."""
        return self.stereo().baseline_m


def parse_zed_conf(text: str, source: str = "<text>") -> ZedCalibration:
    """Parse the text of a ``SN<serial>.conf`` file (see the module docstring).

    Only the structure is checked here; values are checked when a model is
    asked for (:meth:`ZedCalibration.camera_model`), so a file whose VGA
    section is broken still serves HD1080.
    """
    sections: dict[str, dict[str, str]] = {}
    lines: dict[str, dict[str, int]] = {}
    current = ""
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            if not line.endswith("]") or len(line) < 3:
                raise CalibrationError(f"{source}: line {n}: malformed section header {raw!r}")
            current = line[1:-1].strip().upper()
            sections.setdefault(current, {})
            lines.setdefault(current, {})
            continue
        if "=" not in line:
            raise CalibrationError(
                f"{source}: line {n}: {raw!r} is neither a [SECTION], a key = value nor a "
                "comment: the file is damaged; download the factory calibration again"
            )
        key, value = line.split("=", 1)
        key = key.strip().lower()
        if not key:
            raise CalibrationError(f"{source}: line {n}: key missing before '=' in {raw!r}")
        sec = sections.setdefault(current, {})
        if key in sec:
            where = f"[{current}]" if current else "before the first section"
            raise CalibrationError(
                f"{source}: line {n}: key {key!r} appears twice in {where} (first on line "
                f"{lines[current][key]}): which value is meant is ambiguous; fix the file"
            )
        sec[key] = value.strip()
        lines.setdefault(current, {})[key] = n
    if not any(sections.values()):
        raise CalibrationError(f"{source}: no calibration values found: is this a ZED .conf file?")
    m = _SERIAL_RE.match(Path(source).name)
    return ZedCalibration(source, m.group(1) if m else None, sections, lines)


def load_zed_conf(path: str | Path) -> ZedCalibration:
    """Read and parse a ``SN<serial>.conf`` file."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise CalibrationError(
            f"calibration file not found: {p}: download SN<serial>.conf for this camera"
        ) from None
    except OSError as e:
        raise CalibrationError(f"cannot read calibration file {p}: {e}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # old Windows-written files; the values are ASCII anyway
    return parse_zed_conf(text, str(p))


def format_zed_conf(left: dict[str, CameraModel], right: dict[str, CameraModel],
                    baseline_mm: float, rotvec_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
                    ty_mm: float = 0.0, tz_mm: float = 0.0) -> str:
    """Write a calibration file in the vendor's format (for the simulated camera's factory file).

    ``left`` and ``right`` map section suffixes (``2K``, ``FHD``...) to models.
    """
    out: list[str] = []
    for eye, models in (("LEFT", left), ("RIGHT", right)):
        for suffix, m in models.items():
            out.append(f"[{eye}_CAM_{suffix}]")
            out += [f"{k}={getattr(m, k):.6g}" for k in ("fx", "fy", "cx", "cy")]
            out += [f"{k}={getattr(m, k):.6g}" for k in _DISTORTION_KEYS]
            out.append("")
    out.append("[STEREO]")
    out.append(f"Baseline={baseline_mm:.6g}")
    out.append(f"TY={ty_mm:.6g}")
    out.append(f"TZ={tz_mm:.6g}")
    suffixes = list(dict.fromkeys([*left, *right]))
    for key, v in (("CV", rotvec_rad[1]), ("RX", rotvec_rad[0]), ("RZ", rotvec_rad[2])):
        out += [f"{key}_{s}={v:.6g}" for s in suffixes]
    out += ["", "[MISC]", "Sensor_ID=0", ""]
    return "\n".join(out)
