"""Helpers of the silhouette tests: the reduced grid, the scene style, rig-like poses."""

from __future__ import annotations

import math

import numpy as np

from poseinit.silhouette.database import ViewGrid
from poseinit.silhouette.synthetic import SceneStyle
from rigcore import geometry as g

#: the reduced grid of the tests: one range, 7 elevations, azimuth every 10 deg (252 views)
TEST_GRID = ViewGrid.from_deg(ranges_mm=(1600.0,), elevations_deg=(-30, -20, -10, 0, 10, 20, 30),
                              azimuth_step_deg=10.0)
#: a dim, lightly cluttered lab (the tests check the method, the benchmark the hard scene)
TEST_STYLE = SceneStyle(clutter=8, noise_sigma_dn=2.0)


def rig_pose(elevation_deg: float, azimuth_deg: float, roll_deg: float,
             range_m: float = 1.63, offset_px: tuple[float, float] = (15.0, -10.0),
             f_px: float = 1400.0) -> np.ndarray:
    """``T_cam_model`` of a camera at the given elevation / azimuth around the model, rolled
    about its optical axis, with the model slightly off the image centre."""
    cb = math.cos(math.radians(elevation_deg))
    a = math.radians(azimuth_deg)
    eye = range_m * np.array([cb * math.cos(a), cb * math.sin(a),
                              math.sin(math.radians(elevation_deg))])
    T = g.rot_z(math.radians(roll_deg)) @ g.look_at(eye, np.zeros(3), (0.0, 0.0, 1.0))
    T[:3, 3] += np.array([offset_px[0] / f_px, offset_px[1] / f_px, 0.0]) * range_m
    return T




def lab_image(target, T_cam_model: np.ndarray, camera, lighting: str = "lamp",
              background: str = "clutter", seed: int = 0, clutter: float = 0.5) -> np.ndarray:
    """A raw image of ``target`` (as built) at ``T_cam_model`` by the simulated camera's
    synthesizer (:class:`rigcore.synth.SceneRenderer`), under the given lighting and
    background, without motion blur."""
    from rigcore.synth import SceneLook, SceneRenderer, SceneView

    look = SceneLook(lighting=lighting, background=background, clutter=clutter,
                     motion_blur=False)
    r = SceneRenderer(camera, target, look, seed=seed)
    T_cam_target = T_cam_model @ g.invert(target.T_target_model)
    return r.render(SceneView(np.eye(4), (T_cam_target,), counter=seed)).image
