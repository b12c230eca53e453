"""Import an external data set into a session (``labrig import``), to evaluate the
initializers on images from other rigs.

The data set layout (a folder)::

    DATASET/
      camera.yaml   the camera model: fx, fy, cx, cy (pixels), width, height (pixels) and
                    optionally k1, k2, p1, p2, k3 (OpenCV distortion; default 0); the keys
                    may also sit under a top-level ``camera:`` key
      poses.csv     one row per image, header line first:
                      image,x_m,y_m,z_m,qx,qy,qz,qw[,angle_deg]
                    image: path of the image relative to DATASET (any format OpenCV reads:
                    PNG, JPEG, TIFF, BMP; grey or colour, 8 or 16 bit);
                    x_m..qw: the ground-truth T_cam_model of that image (model frame in the
                    camera frame: translation in metres, unit quaternion x, y, z, w), or
                    all seven cells empty when the image has no ground truth;
                    angle_deg (optional): an angle to plot the errors against
      images/...    the images (any sub-folder: the paths in poses.csv say where)

The camera frame is OpenCV's (x right, y down, z forward) and the model frame is the CAD
frame of the target model named with ``target`` (``cubesat_2u`` or a YAML/mesh file).

How the ground truth is stored (so that the usual evaluation applies): a session's ground
truth is ``T_cam_model = inv(T_support_cam) inv(T_world_support) T_world_target
T_target_model``. The import records the camera support at the world origin
(``T_world_support = I``, valid on every frame), the camera at its support
(``T_support_cam = I``, recorded in ``session.yaml: metadata.calibration``) and the target
body at ``T_world_target = T_cam_model inv(T_target_model)``, with the target model's own
``T_target_model``, so that the chain gives back exactly the data set's ``T_cam_model``. A
row without a pose is recorded with ``target_valid: false`` (flag ``target_untracked``).

The host times of the frames are their numbers (0, 1, 2, ... s): imported images carry no
clock. The images are stored losslessly (PNG by default): a JPEG's decoded pixels are kept as
they are. The rig configuration records ``acquisition.range_prior_mm``, the coarse range
hint given to the initializers: the ``range_prior_mm`` given (a distance measured on the
rig), else none (``null``). It is never derived from the data set's poses: those are the
ground truth the initializers are evaluated against, and a prior made from them would tell
the initializers the answer.

Everything is checked before anything is written: a bad row is reported with its line, all
at once; the data set itself is only read. An image that turns out, while importing, not to
decode or to have another size than camera.yaml's stops the import and removes what it
wrote: a failed import imports nothing.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rigcore import geometry as g
from rigcore.config import AcquisitionConfig, RigConfig, load_yaml
from rigcore.errors import ConfigError, DataError
from rigcore.optics import CameraModel
from rigcore.target import load_target
from sessions import SessionWriter
from sessions.writer import remove_new_session

CAMERA_FILE = "camera.yaml"
POSES_FILE = "poses.csv"
POSE_COLUMNS = ("x_m", "y_m", "z_m", "qx", "qy", "qz", "qw")
REQUIRED_COLUMNS = ("image", *POSE_COLUMNS)
OPTIONAL_COLUMNS = ("angle_deg",)


@dataclass
class DatasetRow:
    """One image of the data set: its file, its T_cam_model (None: no truth), its angle."""

    line: int
    image: Path
    T_cam_model: np.ndarray | None
    angle_deg: float


@dataclass
class Dataset:
    """A data set as read and checked (see the module docstring)."""

    root: Path
    camera: Any
    rows: list[DatasetRow]


@dataclass
class ImportSummary:
    """What :func:`import_dataset` wrote."""

    session: Path
    frames: int
    with_truth: int
    range_prior_mm: float | None


#: what camera.yaml holds, for the messages
CAMERA_KEYS = ("fx, fy, cx, cy (pixels), width, height (pixels) and optionally k1, k2, p1, p2, k3 "
               "(OpenCV distortion), at the top level or under camera:")


def read_camera(path: Path) -> Any:
    """The camera model of ``camera.yaml`` (DataError naming the file and the problem)."""
    if not path.is_file():
        # a data set's file, not labrig's configuration: a bad data set (exit 1)
        raise DataError(f"the data set has no {CAMERA_FILE}; it must hold the camera model of "
                        f"the images: {CAMERA_KEYS} (see 'labrig import --help')",
                        source=str(path))
    try:
        data = load_yaml(path)
    except ConfigError as e:  # unreadable, a YAML syntax error, a key given twice
        raise DataError(f"{e}; it must hold the camera model: {CAMERA_KEYS}") from None
    if isinstance(data, dict) and isinstance(data.get("camera"), dict):
        data = data["camera"]
    if not isinstance(data, dict):
        raise DataError("expected a mapping with fx, fy, cx, cy, width, height "
                          "(and optionally k1, k2, p1, p2, k3)", source=str(path))
    try:
        return CameraModel.from_dict(data)
    except (ValueError, TypeError) as e:
        raise DataError(f"{e}", source=str(path)) from None


def read_dataset(root: str | Path) -> Dataset:
    """Read and check a data set folder; every problem is listed in one DataError."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"data set folder {root} does not exist or is not a folder")
    camera = read_camera(root / CAMERA_FILE)
    path = root / POSES_FILE
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError(f"the data set has no {POSES_FILE}: see 'labrig import --help' for "
                          "the layout", source=str(path)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read it: {e}", source=str(path)) from None
    reader = csv.reader(text.splitlines())
    header = [h.strip() for h in next(reader, [])]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise DataError(f"line 1: the header lacks {', '.join(missing)}; expected "
                          f"{','.join(REQUIRED_COLUMNS)}[,angle_deg]", source=str(path))
    unknown = [c for c in header if c not in REQUIRED_COLUMNS + OPTIONAL_COLUMNS]
    if unknown:
        raise DataError(f"line 1: unknown column(s) {', '.join(unknown)}", source=str(path))
    col = {c: header.index(c) for c in header}
    rows: list[DatasetRow] = []
    problems: list[str] = []
    seen: dict[str, int] = {}
    resolved_root = root.resolve()
    for line, cells in enumerate(reader, start=2):
        if not any(c.strip() for c in cells):
            continue
        if len(cells) != len(header):
            problems.append(f"line {line}: {len(cells)} cells for {len(header)} columns")
            continue
        name = cells[col["image"]].strip()
        img = (root / name)
        if not name:
            problems.append(f"line {line}: no image given")
            continue
        if name in seen:
            problems.append(f"line {line}: image {name} is already on line {seen[name]}")
            continue
        seen[name] = line
        try:
            img.resolve().relative_to(resolved_root)
        except ValueError:
            problems.append(f"line {line}: image {name} lies outside the data set folder")
            continue
        if not img.is_file():
            problems.append(f"line {line}: image {name} not found")
            continue
        vals = [cells[col[c]].strip() for c in POSE_COLUMNS]
        T = None
        if any(vals):
            try:
                x = np.array([float(v) for v in vals])
            except ValueError:
                problems.append(f"line {line}: the pose must be seven numbers or seven empty cells")
                continue
            if not np.isfinite(x).all():
                problems.append(f"line {line}: the pose has a non-finite value")
                continue
            nq = float(np.linalg.norm(x[3:]))
            if abs(nq - 1.0) > 1e-3:
                problems.append(f"line {line}: the quaternion (x, y, z, w) has norm {nq:.6g}, "
                                "not 1 (is it in w, x, y, z order?)")
                continue
            T = g.from_quat_xyzw(x[3:] / nq, x[:3])
            if T[2, 3] <= 0:
                problems.append(f"line {line}: the model is behind the camera (z_m <= 0): the "
                                "pose must be T_cam_model, camera frame x right, y down, z forward")
                continue
        angle = float("nan")
        if "angle_deg" in col and cells[col["angle_deg"]].strip():
            try:
                angle = float(cells[col["angle_deg"]])
            except ValueError:
                problems.append(f"line {line}: angle_deg is not a number")
                continue
        rows.append(DatasetRow(line, img, T, angle))
    if not rows and not problems:
        problems.append("it lists no image")
    if problems:
        more = f"\n  ... and {len(problems) - 50} more" if len(problems) > 50 else ""
        raise DataError(f"{len(problems)} problem(s), nothing was imported:\n  "
                          + "\n  ".join(problems[:50]) + more, source=str(path))
    return Dataset(root, camera, rows)


def import_dataset(src: str | Path, out: str | Path, *, target: str = "cubesat_2u",
                   range_prior_mm: float | None = None, image_format: str = "png",
                   progress: Any = None) -> ImportSummary:
    """Convert the data set ``src`` into a new session folder ``out`` (kind ``imported``).

    Parameters
    ----------
    src : the data set folder (module docstring).
    out : the new session folder (absent or empty).
    target : the target model the poses refer to (name or file).
    range_prior_mm : the coarse range prior to record, mm (default: none, see the module
        docstring).
    image_format : ``png`` or ``tiff``.
    progress : optional ``progress(done, total)``.

    Raises
    ------
    DataError : a bad data set (every problem listed; nothing written).
    SessionError : ``out`` exists and is not empty.
    DataError : also an image that cannot be decoded or whose size is not camera.yaml's,
        found while importing: the session folder this import made is removed again
        (it held copies of the data set's images only), so that nothing was imported.
    """
    ds = read_dataset(src)
    model = load_target(target)
    T_model_target = g.invert(model.T_target_model)
    prior = range_prior_mm
    if prior is not None and not (math.isfinite(prior) and prior > 0):
        raise ConfigError(f"the range prior must be a positive distance in mm, got {prior}")
    rig = RigConfig(name=f"imported: {Path(src).name}", target=target,
                    acquisition=dataclasses.replace(AcquisitionConfig(), range_prior_mm=prior))
    meta = {
        "kind": "imported", "rig": rig, "camera": ds.camera, "target": target,
        "image_format": image_format,
        "metadata": {
            "source": str(Path(src).resolve()),
            "layout": "labrig import data set (camera.yaml, poses.csv of T_cam_model, images)",
            "calibration": {
                "T_support_cam": {"matrix": np.eye(4).tolist()},
                "note": ("imported data: the poses are given in the camera frame, so the "
                         "support is the camera (T_support_cam = identity) and the world is "
                         "the camera frame (T_world_support = identity)"),
            },
        },
    }
    W, H = ds.camera.size
    out_path = Path(out)
    made_folder = not out_path.exists()
    created = False
    try:
        with SessionWriter.create(out, meta) as w:
            created = True  # create() refuses a folder that is not empty: before, nothing to undo
            _write_frames(w, ds, T_model_target, W, H, progress)
    except Exception:
        # like every other problem of a data set, one found in an image imports nothing: the
        # folder holds only this import's copies (the data set is untouched), and a rerun
        # after the fix must not find it "not empty". (Ctrl-C keeps the interrupted session.)
        if created:
            remove_new_session(out_path, keep_folder=not made_folder)
        raise
    n_truth = sum(row.T_cam_model is not None for row in ds.rows)
    return ImportSummary(out_path, len(ds.rows), n_truth, prior)


def _write_frames(w: Any, ds: Dataset, T_model_target: np.ndarray, W: int, H: int,
                  progress: Any) -> None:
    """Write the data set's images and rows into the session writer ``w``.

    Raises DataError for an image that cannot be decoded or is not ``W`` x ``H`` pixels.
    """
    where = str(ds.root / POSES_FILE)
    src_stream = w.stream("source_images", {"index": "int", "line": "int", "file": "str"})
    for k, row in enumerate(ds.rows):
        name = row.image.relative_to(ds.root).as_posix()
        img = cv2.imread(str(row.image), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DataError(f"line {row.line}: image {name} cannot be decoded (OpenCV reads "
                            "PNG, JPEG, TIFF, BMP): nothing was imported", source=where)
        if img.shape[:2] != (H, W):
            raise DataError(
                f"line {row.line}: image {name} is {img.shape[1]}x{img.shape[0]} but "
                f"{CAMERA_FILE} says {W}x{H}: give the camera model of these images; "
                "nothing was imported", source=where)
        if img.dtype not in (np.uint8, np.uint16):
            img = cv2.normalize(img, None, 0, 65535, cv2.NORM_MINMAX).astype(np.uint16)
        rel = w.write_image(k, img)
        has = row.T_cam_model is not None
        fr: dict[str, Any] = {
            # no clock behind the images: the frame number stands for the time
            "index": k, "image": rel, "angle_deg": row.angle_deg,
            "trigger_host_time_s": float(k), "exposure_host_time_s": float(k),
            "nominal_angle_deg": row.angle_deg,
            "target_valid": has, "support_valid": True,
            "flags": [] if has else ["target_untracked"],
        }
        fr.update(_pose_row("support", np.eye(4)))
        if has:
            fr.update(_pose_row("target", row.T_cam_model @ T_model_target))
        w.append_frame(fr)
        src_stream.append({"index": k, "line": row.line, "file": name})
        if progress is not None:
            progress(k + 1, len(ds.rows))


def _pose_row(prefix: str, T: np.ndarray) -> dict[str, float]:
    t, q = g.to_quat_xyzw(T)
    return {f"{prefix}_{c}": float(v) for c, v in zip(POSE_COLUMNS, [*t, *q], strict=True)}
