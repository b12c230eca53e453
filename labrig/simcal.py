"""Calibration sets from the simulated rig, as arrays: the simulated ZED's images of the
calibration scene at the plan's support poses and the simulated mocap's measurements (the
calibration tests' and ``bench/calibrate.py``'s "simulated camera" rig).

It lives in the application layer because it joins a device simulator
(:mod:`drivers.camera.sim`, :mod:`drivers.mocap.sim`) with the calibration's synthetic
measurement model (:mod:`calibration.synthetic`): drivers know no algorithms.
"""

from __future__ import annotations

import numpy as np

from calibration.synthetic import NoiseModel, SyntheticCalibration, measure_support_poses
from drivers.camera.sim import SimRenderer
from drivers.mocap.sim import SystematicField
from drivers.world import ManualClock, SimWorld
from rigcore import geometry as g

__all__ = ["simulated_calibration"]


def simulated_calibration(seed: int, n_images: int, noise: NoiseModel | None = None,
                          ) -> tuple[SyntheticCalibration, SimWorld]:
    """A calibration set from the simulated ZED, as arrays (the calibration tests' and
    ``bench/calibrate.py``'s "simulated camera" rig).

    The camera renders the seeded world's calibration scene (the retro-reflective marker
    field, the dimmed target with its own markers, the lab behind) at the support poses of
    :meth:`SimWorld.calibration_support_poses`; the mocap measurements are the true support
    poses and marker positions with ``noise``'s errors (seeded by ``seed + 2000``), the
    systematic part of each support pose from the NatNet simulator's field
    (:class:`drivers.mocap.sim.SystematicField` over the support's pose, seeded by ``seed +
    2001``), as the simulated rig's mocap measures it.
    ``truth_centres_uv`` holds the projections of the field's marker centres (distorted
    pixels). Returns (the set, with the world's TRUE camera; the world).
    """
    noise = noise or NoiseModel()
    world = SimWorld.create(seed=seed, clock=ManualClock())
    renderer = SimRenderer(world)
    poses = np.stack(world.calibration_support_poses(n_images))
    X = world.geometry.marker_field_world
    T_support_cam = world.geometry.T_support_cam
    images, centres = [], []
    for i, T in enumerate(poses):
        t = 100.0 + i
        world.move_support(T, at_s=t)
        images.append(renderer.render_eye(renderer.snapshot(t, counter=i, scene="calibration")).image)
        centres.append(renderer.camera.project(g.transform_points(g.invert(T @ T_support_cam), X)))
    r = np.random.default_rng(seed + 2000)
    sys_t, sys_r = noise.mocap_position_systematic_m, noise.mocap_rotation_systematic_rad
    field = (SystematicField(np.random.default_rng(seed + 2001), sys_t, sys_r).error
             if sys_t or sys_r else None)
    Tws, sup = measure_support_poses(poses, noise, r, field)
    rig = SyntheticCalibration(renderer.camera, Tws, X + r.normal(0, noise.marker_position_m, X.shape),
                               images, T_support_cam.copy(), poses, X.copy(), centres,
                               support_sigma=sup)
    return rig, world
