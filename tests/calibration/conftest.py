"""Simulated calibration rigs for the calibration tests (the simulated world's geometry)."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.synthetic import NoiseModel, simulate_calibration
from drivers.world import ManualClock, SimWorld, calibration_truth


def sim_rig(seed: int, n_images: int, n_markers: int = 10, render: bool = True,
            noise: NoiseModel | None = None):
    """A calibration session of the simulated world (hidden T_support_cam) as arrays."""
    return simulate_calibration(*calibration_truth(seed, n_images, n_markers), noise,
                                render=render, rng=seed + 1000)


@pytest.fixture(scope="session")
def rendered_rig():
    return sim_rig(seed=5, n_images=8)


@pytest.fixture
def point_rig():
    return sim_rig(seed=7, n_images=20, render=False)


def noisy_centres(rig, sigma_px: float, rng):
    """Per image: (uv, marker indices) of the visible markers with Gaussian centre noise."""
    r = np.random.default_rng(rng)
    out = []
    for uv, vis in zip(rig.truth_centres_uv, rig.truth_visible, strict=True):
        idx = np.flatnonzero(vis)
        out.append((uv[idx] + r.normal(0, sigma_px, (len(idx), 2)), idx))
    return out


def simcam_rig(seed: int, n_images: int, noise: NoiseModel | None = None):
    """A calibration set from the simulated ZED (``drivers.camera.sim``), as arrays.

    The camera renders the world's calibration scene (the retro-reflective marker
    field, plus the dimmed target with its own markers, and the lab behind) at the
    support poses of ``world.calibration_support_poses``; the mocap measurements are
    the true support poses and marker positions with the noise model's errors.
    Returns (SyntheticCalibration with the world's TRUE camera, the world).
    """
    from calibration.synthetic import SyntheticCalibration, perturb_pose
    from drivers.camera.sim import SimRenderer

    noise = noise or NoiseModel()
    world = SimWorld.create(seed=seed, clock=ManualClock())
    renderer = SimRenderer(world)
    poses = np.stack(world.calibration_support_poses(n_images))
    images = []
    for i, T in enumerate(poses):
        t = 100.0 + i
        world.move_support(T, at_s=t)
        images.append(renderer.render_eye(renderer.snapshot(t, counter=i, scene="calibration")).image)
    r = np.random.default_rng(seed + 2000)
    X = world.geometry.marker_field_world
    Tws = np.stack([perturb_pose(T, noise.mocap_position_m, noise.mocap_rotation_rad, r) for T in poses])
    rig = SyntheticCalibration(renderer.camera, Tws, X + r.normal(0, noise.marker_position_m, X.shape),
                               images, world.geometry.T_support_cam.copy(), poses, X.copy())
    return rig, world
