"""Fixtures of the SVD tests: camera, nominal and as-built target, the model side, and
synthetic images of the as-built target at known rig-like poses (built once)."""

from __future__ import annotations

import pytest
from scenekit import rig_pose, target_image

from poseinit.svd import SvdInitializer
from poseinit.svd.model import SvdModel

#: (elevation, azimuth, roll) of the test views, deg: two long faces and an end face seen
VIEWS = [(20.0, 35.0, 10.0), (-15.0, 130.0, -25.0), (25.0, 250.0, 40.0)]


@pytest.fixture(scope="session")
def svd_model(nominal):
    return SvdModel(nominal)


@pytest.fixture(scope="session")
def initializer(nominal, camera):
    return SvdInitializer(nominal, camera)


@pytest.fixture(scope="session")
def scenes(built, camera):
    """[(T_cam_model, BGR image)] of the as-built target at the test views."""
    out = []
    for i, (el, az, roll) in enumerate(VIEWS):
        T = rig_pose(el, az, roll)
        out.append((T, target_image(built, T, camera, seed=i)))
    return out
