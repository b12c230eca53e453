"""Fixtures shared by both pose initializers' tests: the rig's camera and the target,
nominal (what the algorithms get) and as-built (what the images show)."""

from __future__ import annotations

import pytest

from rigcore.optics import zed_hd1080_nominal
from rigcore.target import as_built, load_target


@pytest.fixture(scope="session")
def camera():
    return zed_hd1080_nominal()


@pytest.fixture(scope="session")
def nominal():
    return load_target("cubesat_2u")


@pytest.fixture(scope="session")
def built(nominal):
    return as_built(nominal, 3)
