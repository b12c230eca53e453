"""Helpers of the processing tests: small sweep sessions rendered at known poses, and a real
(if simple) initializer that works on them.

The sessions are written with the real :class:`sessions.SessionWriter`: images of the
as-built target rendered with :func:`rigcore.render.render` in the reference geometry
(:func:`drivers.world.reference_geometry`), mocap poses with small noise, and the hidden
``T_support_cam`` returned to the test (never written where processing could read it).

:class:`MarkerInitializer` estimates ``T_cam_model`` from the image alone: it detects the
bright marker spheres, tries every assignment of the detections to the nominal model's
markers with PnP, keeps the one with the smallest reprojection error, and reports its
quality signals. It fails (with a reason) when fewer than four markers are seen.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from poseinit.result import PoseInitResult
from rigcore import geometry as g
from rigcore.config import RigConfig
from rigcore.optics import CameraModel, zed_hd1080_nominal
from rigcore.render import render
from rigcore.target import as_built, load_target
from sessions import SessionWriter

CAMERA = zed_hd1080_nominal().scaled(640, 360)


@contextlib.contextmanager
def extra_methods():
    """The test initializers registered as methods ``markers`` and ``broken`` (then removed)."""
    from labrig import process as P

    saved = dict(P.METHODS)
    P.register_method("markers", "processkit:make_marker_initializer")
    P.register_method("broken", "processkit:BrokenInitializer")
    P.register_method("camera_probe", "processkit:CameraProbe")
    try:
        yield
    finally:
        P.METHODS.clear()
        P.METHODS.update(saved)


@dataclass
class SweepData:
    path: Path
    T_support_cam: np.ndarray
    T_cam_model: np.ndarray  # (N, 4, 4) exact poses of the nominal model frame
    angles_deg: np.ndarray


def _shade(built, res, rng: np.random.Generator) -> np.ndarray:
    """Grey image: markers bright, body by material, dark noisy background."""
    H, W = res.mask.shape
    img = np.full((H, W), 25.0) + rng.normal(0, 2.0, (H, W))
    fid = res.face_id
    hit = fid >= 0
    part = built.face_part[np.where(hit, fid, 0)]
    mat = built.face_material[np.where(hit, fid, 0)]
    spheres = np.array([n in built.marker_names for n in built.part_names])
    level = np.array([{"solar_panel": 70.0, "rail": 150.0, "end_plate": 120.0,
                       "antenna": 170.0}.get(m, 100.0) for m in built.materials])
    img[hit] = level[mat[hit]]
    img[hit & spheres[part]] = 250.0
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def make_sweep_session(path: Path, n: int = 8, step_deg: float = 45.0, *, seed: int = 0,
                       camera: CameraModel = CAMERA, untracked: tuple[int, ...] = (),
                       no_image: tuple[int, ...] = (), mocap_noise_m: float = 2e-4,
                       kind: str = "sweep", close: str | None = "complete",
                       metadata: dict | None = None) -> SweepData:
    """A session of ``n`` frames ``step_deg`` apart, rendered in the reference geometry."""
    from drivers.world import reference_geometry

    rng = np.random.default_rng(seed)
    geom = reference_geometry(rng=seed)
    nominal = load_target("cubesat_2u")
    built = as_built(nominal, seed)
    T_world_cam = geom.T_world_support @ geom.T_support_cam
    w = SessionWriter.create(path, {"kind": kind, "rig": RigConfig(), "camera": camera,
                                    "target": "cubesat_2u", "metadata": metadata or {}})
    truths, angles = [], []
    for k in range(n):
        a = k * step_deg
        T_wt = geom.T_world_stage @ g.rot_z(math.radians(a)) @ geom.T_platter_target
        T_cm = g.invert(T_world_cam) @ T_wt @ nominal.T_target_model
        truths.append(T_cm)
        angles.append(a)
        rel = ""
        flags = []
        if k in no_image:
            flags.append("no_image")
        else:
            T_cb = g.invert(T_world_cam) @ T_wt @ built.T_target_model
            res = render(built.vertices, built.faces, T_cb, camera, outputs=("face_id",),
                         cull_backfaces=built.closed)
            rel = w.write_image(k, _shade(built, res, rng))
        noisy = [g.from_rotvec(rng.normal(0, 2e-4, 3), rng.normal(0, mocap_noise_m, 3)) @ T
                 for T in (T_wt, geom.T_world_support)]
        row = {"index": k, "nominal_angle_deg": a, "angle_deg": a + 0.01,
               "trigger_host_time_s": 10.0 + k, "exposure_host_time_s": 10.02 + k,
               "camera_frame_counter": 30 * k, "image": rel,
               "target_valid": k not in untracked, "support_valid": True, "flags": flags}
        for prefix, T in zip(("target", "support"), noisy, strict=True):
            t, q = g.to_quat_xyzw(T)
            for name, v in zip(("x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"), [*t, *q], strict=True):
                row[f"{prefix}_{name}"] = float(v)
        if k in untracked:
            row["flags"] = [*flags, "target_untracked"]
        w.append_frame(row)
    if close:
        w.close(close, "test" if close == "interrupted" else "")
    return SweepData(Path(path), geom.T_support_cam, np.array(truths), np.array(angles))


class MarkerInitializer:
    """``T_cam_model`` from the target's bright marker spheres (see the module docstring)."""

    def __init__(self, model, camera: CameraModel, min_markers: int = 4,
                 threshold: int = 200) -> None:
        self.model = model
        self.camera = camera
        self.min_markers = int(min_markers)
        self.threshold = int(threshold)
        self.points = np.asarray(model.markers_model, dtype=float)

    def estimate(self, image, range_prior_m=None, debug: bool = False) -> PoseInitResult:
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        n, _, stats, cent = cv2.connectedComponentsWithStats(
            (img >= self.threshold).astype(np.uint8), connectivity=8)
        keep = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= 3]
        uv = cent[keep].astype(float)
        q = {"n_markers": float(len(uv))}
        if len(uv) < self.min_markers or len(uv) > len(self.points):
            return PoseInitResult.failure("markers", f"{len(uv)} markers seen", **q)
        best = []
        K, dist = self.camera.K, self.camera.dist
        for perm in itertools.permutations(range(len(self.points)), len(uv)):
            X = self.points[list(perm)]
            ok, rvec, tvec = cv2.solvePnP(X, uv, K, dist, flags=cv2.SOLVEPNP_SQPNP)
            if not ok or tvec[2, 0] <= 0:
                continue
            best.append((self._rms(X, uv, rvec, tvec), rvec, tvec, X))
        if not best:
            return PoseInitResult.failure("markers", "no PnP solution", **q)
        best.sort(key=lambda b: b[0])
        _, rvec, tvec, X = best[0]
        rvec, tvec = cv2.solvePnPRefineLM(X, uv, K, dist, rvec, tvec)
        rms = self._rms(X, uv, rvec, tvec)
        rvec, tvec = rvec.ravel(), tvec.ravel()
        q["rms_px"] = rms
        q["ambiguity"] = rms / best[1][0] if len(best) > 1 and best[1][0] > 0 else 0.0
        if range_prior_m is not None and abs(np.linalg.norm(tvec) - range_prior_m) > 0.5 * range_prior_m:
            return PoseInitResult.failure("markers", "range far from the prior", **q)
        T = g.from_rotvec(rvec, tvec)
        dbg = {"blobs": (img >= self.threshold).astype(np.uint8) * 255} if debug else {}
        return PoseInitResult("markers", True, T, "", q, dbg)


    def _rms(self, X, uv, rvec, tvec) -> float:
        proj, _ = cv2.projectPoints(X, rvec, tvec, self.camera.K, self.camera.dist)
        return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv) ** 2, axis=1))))


def make_marker_initializer(model, camera, **options) -> MarkerInitializer:
    return MarkerInitializer(model, camera, **options)


PREPARED: list[dict] = []


def _prepare_markers(model, camera, **options) -> None:
    PREPARED.append({"model": model.name, "width": camera.width, **options})


make_marker_initializer.prepare = _prepare_markers


class BrokenInitializer(MarkerInitializer):
    """Raises on frame images whose mean grey level is odd: a method with a bug."""

    def estimate(self, image, range_prior_m=None, debug: bool = False) -> PoseInitResult:
        if int(np.asarray(image).sum()) % 2:
            raise RuntimeError("bug")
        return super().estimate(image, range_prior_m, debug)


class CameraProbe:
    """Says which camera model it was built with (in each frame's reason), finds no pose."""

    def __init__(self, model, camera, **options) -> None:
        self.camera = camera

    def estimate(self, image, range_prior_m=None, debug: bool = False) -> PoseInitResult:
        c = self.camera
        return PoseInitResult.failure("camera_probe", f"fx={c.fx!r} cx={c.cx!r} {c.width}x{c.height}")


class SlowInitializer(MarkerInitializer):
    """The marker initializer taking half a second per frame (slower than a 3x frame period)."""

    def estimate(self, image, range_prior_m=None, debug: bool = False) -> PoseInitResult:
        time.sleep(0.5)
        return super().estimate(image, range_prior_m, debug)


def make_slow_initializer(model, camera, **options) -> SlowInitializer:
    return SlowInitializer(model, camera, **options)


class NicenessInitializer(SlowInitializer):
    """The slow initializer reporting the niceness and the scheduling policy (``os.SCHED_*``)
    of the process it ran in (qualities ``niceness``, ``sched_policy``): which process did a
    frame, the live worker, an idle helper or the backlog pool."""

    def estimate(self, image, range_prior_m=None, debug: bool = False) -> PoseInitResult:
        r = super().estimate(image, range_prior_m, debug)
        r.quality["niceness"] = float(os.nice(0))
        r.quality["sched_policy"] = float(os.sched_getscheduler(0))
        return r


def make_niceness_initializer(model, camera, **options) -> NicenessInitializer:
    return NicenessInitializer(model, camera, **options)

