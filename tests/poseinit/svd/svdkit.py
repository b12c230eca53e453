"""Helpers of the SVD tests: rig-like poses and synthetic images of the as-built target."""

from __future__ import annotations

import math

import numpy as np

from poseinit.silhouette.synthetic import SceneStyle, render_target_image
from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.target import TargetModel

#: a dim, lightly cluttered lab (the tests check the method, the benchmark the hard scene)
STYLE = SceneStyle(clutter=10, noise_sigma_dn=2.0)


def rig_pose(elevation_deg: float, azimuth_deg: float, roll_deg: float = 0.0,
             range_m: float = 1.63, offset_px: tuple[float, float] = (12.0, -8.0),
             f_px: float = 1400.0) -> np.ndarray:
    """``T_cam_model`` of a camera at ``range_m`` from the model centre, at the given
    elevation / azimuth around it, rolled about its optical axis, the model slightly off
    the image centre."""
    cb = math.cos(math.radians(elevation_deg))
    a = math.radians(azimuth_deg)
    eye = range_m * np.array([cb * math.cos(a), cb * math.sin(a),
                              math.sin(math.radians(elevation_deg))])
    T = g.rot_z(math.radians(roll_deg)) @ g.look_at(eye, np.zeros(3), (0.0, 0.0, 1.0))
    T[:3, 3] += np.array([offset_px[0] / f_px, offset_px[1] / f_px, 0.0]) * range_m
    return T


def image_of(target: TargetModel, T_cam_model: np.ndarray, camera: CameraModel,
             seed: int = 0, style: SceneStyle = STYLE, color: bool = True) -> np.ndarray:
    """A raw (distorted) image of ``target`` (as built) at ``T_cam_model``."""
    return render_target_image(target.vertices, target.faces, target.face_material,
                               target.materials, T_cam_model, camera, seed, style,
                               color=color)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation error deg)."""
    return (float(g.position_error(T_est[:3, 3], T_true[:3, 3])),
            float(np.degrees(g.rotation_error_rad(T_est[:3, :3], T_true[:3, :3]))))


def lab_image(target: TargetModel, T_cam_model: np.ndarray, camera: CameraModel,
              lighting: str = "lamp", background: str = "clutter", seed: int = 0,
              clutter: float = 0.5) -> np.ndarray:
    """A raw image of ``target`` (as built) at ``T_cam_model`` drawn by the simulated
    camera's synthesizer (:class:`rigcore.synth.SceneRenderer`) under the given lighting
    and background (no motion blur: one pose)."""
    from rigcore.synth import SceneLook, SceneRenderer, SceneView

    look = SceneLook(lighting=lighting, background=background, clutter=clutter,
                     motion_blur=False)
    r = SceneRenderer(camera, target, look, seed=seed)
    T_cam_target = T_cam_model @ g.invert(target.T_target_model)
    return r.render(SceneView(np.eye(4), (T_cam_target,), counter=seed)).image
