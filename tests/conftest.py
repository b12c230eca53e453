"""Shared test fixtures and options."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import settings

os.environ.setdefault("MPLBACKEND", "Agg")

# The property tests draw the same examples on every run ("ci", the default): a suite
# that passes passes again, and a failure found once is found again. Exploring new
# examples is asked for: HYPOTHESIS_PROFILE=explore python -m pytest
settings.register_profile("ci", derandomize=True, deadline=None)
settings.register_profile("explore", deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--stage-port", default=None, help="serial port of a real stage (opt-in hardware test)")
    parser.addoption("--camera-device", default=None, help="V4L2 device of a real ZED (opt-in)")
    parser.addoption("--mocap-server", default=None, help="address of a real NatNet server (opt-in)")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
