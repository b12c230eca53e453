"""labrig: satellite relative-navigation test rig.

The front door for Python users: the objects a notebook needs, loaded on first use
(``import labrig`` itself imports no CLI, no drivers, no OpenCV, no pandas)::

    import labrig

    s = labrig.open_session("sweep1")          # frames, streams: pandas DataFrames
    model = labrig.load_target("cubesat_2u")   # the nominal target model
    r = labrig.estimate_frame(s, 42, "svd")    # or "silhouette": a PoseInitResult
    df = labrig.errors_table(s, calibration="cal/calibration.yaml")
    cal = labrig.load_calibration("cal/calibration.yaml")

See ``docs/examples/`` (one frame with its overlay; a whole session into a DataFrame).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: name -> "module:attribute", imported when first used
_LAZY: dict[str, str] = {
    # sessions: recorded folders as pandas tables
    "open_session": "sessions:open_session",
    "validate_session": "sessions:validate_session",
    "Session": "sessions:Session",
    # the target model, camera model and a calibration file
    "load_target": "rigcore.target:load_target",
    "CameraModel": "rigcore.optics:CameraModel",
    "load_calibration": "sessions.calibration_file:load_calibration",
    # one frame, either initializer
    "initializer": "labrig.api:initializer",
    "estimate_frame": "labrig.api:estimate_frame",
    "overlay": "labrig.api:overlay",
    "pose_text": "labrig.api:pose_text",
    # evaluation and reports
    "errors_table": "labrig.api:errors_table",
    "evaluate_session": "labrig.process:evaluate_session",
    "SuccessRule": "rigcore.evaluate:SuccessRule",
    "process_session": "labrig.process:process_session",
    "build_report": "labrig.report:build_report",
    # the errors a user may catch
    "LabrigError": "rigcore.errors:LabrigError",
    "CalibrationError": "rigcore.errors:CalibrationError",
    "SessionError": "rigcore.errors:SessionError",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> object:
    spec = _LAZY.get(name)
    if spec is None:
        raise AttributeError(f"module 'labrig' has no attribute {name!r}")
    module, attr = spec.split(":")
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
