"""The bodies the NatNet tests stream: a turning, swaying target and a fixed support."""

from __future__ import annotations

import math
import os

import numpy as np
from scipy.spatial.transform import Rotation

from rigcore import geometry as g

TARGET_RATE_RAD_S = 0.4  # the target turns about z at this rate
TARGET_SPEED_M_S = 0.05  # its largest speed (x sways 0.05 m at 1 rad/s)


def target_pose(t: float) -> np.ndarray:
    """T_world_target at time ``t`` (s): metres."""
    return g.make_transform(Rotation.from_rotvec([0.0, 0.0, TARGET_RATE_RAD_S * t]).as_matrix(),
                            [0.05 * math.sin(t), 0.2, 1.05])


def support_pose(t: float) -> np.ndarray:
    """T_world_support (fixed): metres."""
    return g.make_transform(np.eye(3), [0.0, -1.63, 1.05])


def own_group() -> str:
    """A multicast group of our own, so parallel runs on this machine do not hear each other."""
    r = np.random.default_rng()
    return f"239.255.{os.getpid() % 250}.{int(r.integers(1, 250))}"
