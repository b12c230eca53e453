"""Fixtures of the silhouette tests: the nominal and as-built target, a reduced view
database (built once per session), and synthetic images at known poses."""

from __future__ import annotations

import pytest
from scenekit import TEST_LOOK, rig_pose, target_image
from silkit import TEST_GRID

from poseinit.silhouette.database import DatabaseOptions, build_database


@pytest.fixture(scope="session")
def database(nominal, camera):
    return build_database(nominal, camera, TEST_GRID, DatabaseOptions())


@pytest.fixture(scope="session")
def scene(built, camera):
    """A function (elevation, azimuth, roll, seed) -> (image, T_cam_model)."""

    def make(elevation_deg, azimuth_deg, roll_deg, seed=0, look=TEST_LOOK, **kw):
        T = rig_pose(elevation_deg, azimuth_deg, roll_deg, **kw)
        return target_image(built, T, camera, seed, look, color=False), T

    return make
