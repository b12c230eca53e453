"""Scenes of both pose initializers' tests: rig-like poses and camera images of the
as-built target drawn by the one image synthesizer (:mod:`rigcore.synth`, the simulated
camera's), so the initializers are tested on the images the simulated rig gives them."""

from __future__ import annotations

import math

import numpy as np

from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.synth import SceneLook, render_target_image
from rigcore.target import TargetModel

#: the tests' scene: the simulated lab's lamp, a quarter of its clutter (the tests check
#: the method; the benchmarks and the lab tests the full clutter and the other lightings)
TEST_LOOK = SceneLook(clutter=0.25, motion_blur=False)
#: the same lab with its clutter taken away: a plain dark wall behind the target
EMPTY_LOOK = SceneLook(clutter=0.0, motion_blur=False)


def rig_pose(elevation_deg: float, azimuth_deg: float, roll_deg: float = 0.0,
             range_m: float = 1.63, offset_px: tuple[float, float] = (15.0, -10.0),
             f_px: float = 1400.0) -> np.ndarray:
    """``T_cam_model`` of a camera at ``range_m`` from the model centre, at the given
    elevation / azimuth around it (deg), rolled about its optical axis (deg), with the
    model ``offset_px`` (pixels at focal length ``f_px``) off the image centre."""
    cb = math.cos(math.radians(elevation_deg))
    a = math.radians(azimuth_deg)
    eye = range_m * np.array([cb * math.cos(a), cb * math.sin(a),
                              math.sin(math.radians(elevation_deg))])
    T = g.rot_z(math.radians(roll_deg)) @ g.look_at(eye, np.zeros(3), (0.0, 0.0, 1.0))
    T[:3, 3] += np.array([offset_px[0] / f_px, offset_px[1] / f_px, 0.0]) * range_m
    return T


def target_image(target: TargetModel, T_cam_model: np.ndarray, camera: CameraModel,
                 seed: int = 0, look: SceneLook = TEST_LOOK, color: bool = True) -> np.ndarray:
    """A raw (distorted) 8-bit image of ``target`` (the as-built one: what the rig's camera
    sees) at ``T_cam_model``, BGR or grey (:func:`rigcore.synth.render_target_image`)."""
    return render_target_image(target, T_cam_model, camera, look, seed, color=color)


def lab_image(target: TargetModel, T_cam_model: np.ndarray, camera: CameraModel,
              lighting: str = "lamp", background: str = "clutter", seed: int = 0,
              clutter: float = 0.5) -> np.ndarray:
    """:func:`target_image` under the given lighting and background (``SceneLook``'s)."""
    look = SceneLook(lighting=lighting, background=background, clutter=clutter,
                     motion_blur=False)
    return target_image(target, T_cam_model, camera, seed, look)


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation error deg)."""
    return (float(g.position_error(T_est[:3, 3], T_true[:3, 3])),
            float(np.degrees(g.rotation_error_rad(T_est[:3, :3], T_true[:3, :3]))))


def lab_scene(lab: tuple, target: TargetModel, camera: CameraModel,
              seed: int = 7) -> tuple[float, np.ndarray, np.ndarray]:
    """(range m, ``T_cam_model``, image) of a lab test case ``(range m, lighting,
    background, (elevation, azimuth, roll) deg)``: the view at that range, drawn by
    :func:`lab_image`."""
    range_m, lighting, background, view = lab
    T = rig_pose(*view, range_m=range_m)
    return range_m, T, lab_image(target, T, camera, lighting, background, seed=seed)


def lab_id(lab: tuple) -> str:
    """The test id of a lab test case (see :func:`lab_scene`)."""
    return f"{lab[0]}m-{lab[1]}-{lab[2]}"
