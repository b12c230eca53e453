"""Simulated calibration rigs for the calibration tests (the simulated world's geometry)."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.synthetic import NoiseModel, simulate_calibration
from drivers.world import calibration_truth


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
    """A calibration set from the simulated ZED (:func:`labrig.simcal.simulated_calibration`):
    (SyntheticCalibration with the world's TRUE camera, the world)."""
    from labrig.simcal import simulated_calibration

    return simulated_calibration(seed, n_images, noise)
