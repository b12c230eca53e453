"""Frames of a simulated 360 deg stage sweep, for the pose-initializer benchmarks.

Shared by ``bench/svd.py`` and ``bench/silhouette.py``: one simulated lab
(:class:`drivers.world.SimWorld` on a :class:`drivers.world.ManualClock`), the stage
turning at a constant rate (the reference experiment's 1.5 deg/s), and the simulated ZED
(:class:`drivers.camera.sim.SimRenderer`) rendering the left eye at the instants where the
stage has turned by whole multiples of the step (0.84 deg: 429 frames for 360 deg, see
ARCHITECTURE.md "facts"). Each frame carries the raw (distorted) image that an
initializer gets and the true ``T_cam_model``, which only the benchmark's scoring reads.

The camera model handed to the initializers is the simulated factory calibration
(:func:`drivers.camera.sim.sim_factory_calibration`), as on the rig, not the world's
hidden true intrinsics; the range prior is the rig's nominal set-up distance.

A ``simulation`` section (:class:`rigcore.config.SimulationConfig`) sets the lab as the
simulated rig does (``drivers.world.SimWorld.from_config`` and the simulated camera's
look: range, axis tilt, camera elevation, lighting, background, exposure, noise; the
camera seeded with the world's seed, as :func:`drivers.camera.open_camera` does); without
one the sweep is the built-in one (the camera's own seed 0 whatever the world's).

References
----------
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for Relative
Navigation Between Non-Cooperative Satellites", Sec. III (1630 mm, 1.5 deg/s, a frame
every 0.84 deg, rotation axis 30 deg from the CubeSat's long side).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.camera.sim import (
    SimCameraSettings,
    SimRenderer,
    look_from_simulation,
    sim_factory_calibration,
)
from drivers.world import ManualClock, SimWorld
from rigcore.config import RigConfig, SimulationConfig
from rigcore.optics import CameraModel

__all__ = ["SweepFrame", "SimSweep", "frame_count"]


def frame_count(sweep_deg: float = 360.0, step_deg: float = 0.84) -> int:
    """Frames of a sweep: one every ``step_deg`` over ``[0, sweep_deg)`` (429 for 360 / 0.84)."""
    return int(math.ceil(sweep_deg / step_deg - 1e-9))


@dataclass
class SweepFrame:
    """One frame of the sweep.

    Attributes
    ----------
    index : frame number, 0-based.
    stage_angle_deg : platter angle turned since the sweep started, degrees.
    t_s : mid-exposure time on the world clock, seconds.
    image : (H, W, 3) uint8 BGR left-eye image, raw (distorted), as the camera gives it.
    T_cam_model_true : (4, 4) the true pose of the nominal model frame (scoring only).
    """

    index: int
    stage_angle_deg: float
    t_s: float
    image: NDArray[np.uint8]
    T_cam_model_true: NDArray[np.float64]


class SimSweep:
    """A seeded simulated lab and its stage sweep (see the module docstring).

    Parameters
    ----------
    seed : seeds the world (as-built target, camera bracket, clutter, noise).
    sweep_deg, step_deg : the sweep's extent and the angle between frames, degrees.
    velocity_deg_s : stage rate during the sweep, deg/s.
    settings : the simulated camera's settings (defaults: a ZED at 1080p).
    simulation : the simulated lab (range, tilt, elevation, look; its ``seed`` replaces
        ``seed``); None: the built-in sweep.
    """

    def __init__(self, seed: int = 0, sweep_deg: float = 360.0, step_deg: float = 0.84,
                 velocity_deg_s: float = 1.5, settings: SimCameraSettings | None = None,
                 simulation: SimulationConfig | None = None) -> None:
        if not (step_deg > 0 and sweep_deg > 0 and velocity_deg_s > 0):
            raise ValueError("sweep_deg, step_deg and velocity_deg_s must be > 0")
        self.clock = ManualClock()
        if simulation is None:
            self.world = SimWorld.create(clock=self.clock, seed=seed, stage_homed=True)
        else:
            sim = dataclasses.replace(simulation, stage_homed=True)
            self.world = SimWorld.from_config(RigConfig(simulation=sim), clock=self.clock)
            settings = settings or SimCameraSettings(look=look_from_simulation(sim), seed=sim.seed)
        self.simulation = simulation
        self.renderer = SimRenderer(self.world, settings)
        self.sweep_deg, self.step_deg = float(sweep_deg), float(step_deg)
        self.velocity_deg_s = float(velocity_deg_s)
        self.n_frames = frame_count(sweep_deg, step_deg)
        # constant rate from here on: start turning and let the acceleration finish
        w = math.radians(self.velocity_deg_s)
        self.world.stage.move_velocity(w)
        self._t0 = self.clock.now() + 2.0 * w / self.world.stage.acceleration + 0.1
        self._angle0 = self.world.stage_angle_rad(self._t0)

    @property
    def camera(self) -> CameraModel:
        """The intrinsics the rig would use: the simulated factory calibration, left eye."""
        calib = sim_factory_calibration(self.world, self.renderer.settings)
        return calib.camera_model("HD1080", "left")

    @property
    def model(self):
        """The NOMINAL target model (what the algorithms know)."""
        return self.world.target_nominal

    @property
    def nominal_range_m(self) -> float:
        """The rig's nominal camera-to-target distance (the set-up, not a measurement)."""
        return 1.63

    def time_of(self, index: int) -> float:
        """World time (s) at which the stage has turned ``index * step_deg`` in the sweep."""
        return self._t0 + index * self.step_deg / self.velocity_deg_s

    def frame(self, index: int, noise: bool = True) -> SweepFrame:
        """Render frame ``index`` (0 <= index < n_frames)."""
        if not 0 <= index < self.n_frames:
            raise IndexError(f"frame {index} outside the sweep's 0..{self.n_frames - 1}")
        t = self.time_of(index)
        eye = self.renderer.render_eye(self.renderer.snapshot(t, counter=index), noise=noise,
                                       record=False)
        angle = math.degrees(self.world.stage_angle_rad(t) - self._angle0)
        return SweepFrame(index, angle, t, eye.image, self.world.T_cam_model(t))

    def frames(self, indices: range | list[int] | None = None,
               noise: bool = True) -> Iterator[SweepFrame]:
        """Render the frames one at a time (all of the sweep by default)."""
        for k in (range(self.n_frames) if indices is None else indices):
            yield self.frame(int(k), noise=noise)
