"""Cameras: the ZED over UVC (:mod:`.zed`), its factory calibration (:mod:`.zed_calibration`),
USB discovery (:mod:`.discovery`) and the simulated ZED (:mod:`.sim`).

:func:`open_camera` is the factory the acquisition runner uses: it always opens the
ZED driver (:class:`~drivers.camera.zed.ZedCamera`), in front of either a real
``cv2.VideoCapture`` (V4L2) or the simulated source, so the side-by-side splitting,
grabbing and triggering code is the same on the real and the simulated rig. It returns
an :class:`~drivers.opened.Opened` record whose ``simulator`` is the simulated source
(:class:`~drivers.camera.sim.SimulatedZedSource`: scene and fault controls) or None.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from drivers.camera.base import Camera, CameraInfo, Frame
from drivers.opened import Opened, closer
from rigcore.clock import Clock
from rigcore.config import CameraConfig, SimulationConfig
from rigcore.errors import ConfigError, DeviceNotFound

__all__ = ["Camera", "CameraInfo", "Frame", "Opened", "open_camera", "load_calibration"]

#: Lazy frames of the simulated camera are small: keep ten minutes of them, so a reader
#: that lags behind an accelerated clock still finds the frame after any time it asks for.
SIM_BUFFER_SECONDS = 600.0


def load_calibration(cfg: CameraConfig, find: Any = None):
    """The factory calibration named by ``cfg`` (a file, or the folder plus USB discovery).

    Returns a :class:`~drivers.camera.zed_calibration.ZedCalibration`, or None when
    neither ``calibration_file`` nor ``calibration_dir`` is set.
    """
    from drivers.camera.discovery import calibration_file_for
    from drivers.camera.zed_calibration import load_zed_conf

    if cfg.calibration_file:
        return load_zed_conf(cfg.calibration_file)
    if cfg.calibration_dir:
        return load_zed_conf(calibration_file_for(cfg.calibration_dir, find=find))
    return None


def open_camera(cfg: CameraConfig, world: Any = None, clock: Clock | None = None,
                simulation: SimulationConfig | None = None, source: Any = None) -> Opened[Camera]:
    """Open the camera that ``cfg`` describes, ready to :meth:`~Camera.start`.

    Parameters
    ----------
    cfg : the ``camera`` section of the rig configuration.
    world : the :class:`~drivers.world.SimWorld` (required for ``driver: simulated``).
    clock : host clock (default: the world's clock when simulated, else
        :data:`rigcore.clock.MONOTONIC`).
    simulation : the ``simulation`` section (the look: lighting, background, exposure,
        noise, clutter, motion blur; the seed).
    source : a capture source to use instead of opening ``cfg.device`` (tests).

    Returns
    -------
    Opened[Camera] : the :class:`~drivers.camera.zed.ZedCamera`, its closer, and the
    simulated source (``set_scene``) on a simulated rig, else None.
    """
    from drivers.camera.zed import ZedCamera

    exposure_s = None if cfg.exposure_ms is None else cfg.exposure_ms / 1000.0
    if cfg.driver == "simulated":
        if world is None:
            raise ConfigError("a simulated camera needs the simulated world (pass world=...)",
                              "camera.driver")
        from drivers.camera.sim import (
            SimCameraSettings,
            SimulatedZedSource,
            look_from_simulation,
            sim_factory_calibration,
        )

        sim = simulation or SimulationConfig()
        settings = SimCameraSettings(mode=cfg.mode, fps=cfg.fps, exposure_s=exposure_s,
                                     look=look_from_simulation(sim), seed=sim.seed)
        src = source or SimulatedZedSource(world, settings)
        calibration = load_calibration(cfg) or sim_factory_calibration(world, settings)
        cam = ZedCamera(
            src, mode=cfg.mode, fps=cfg.fps, eye=cfg.eye, calibration=calibration,
            clock=world.clock if clock is None else clock, exposure_s=settings.exposure,
            buffer_frames=max(cfg.buffer_frames, int(SIM_BUFFER_SECONDS * cfg.fps)),
            stamp_latency_s=0.0, arrival_latency_s=settings.transfer_s,
            serial=calibration.serial if hasattr(calibration, "serial") else None,
            model_name="ZED (simulated)",
        )
        return Opened(cam, closer(cam), simulator=src)
    if cfg.driver == "zed":
        calibration = load_calibration(cfg)
        if source is None:
            import cv2

            dev = cfg.device
            if isinstance(dev, str) and dev.isdigit():
                dev = int(dev)
            source = cv2.VideoCapture(dev, cv2.CAP_V4L2)
            if not source.isOpened():
                where = dev if isinstance(dev, int) else Path(dev)
                raise DeviceNotFound(
                    f"cannot open the ZED at {where!s} through V4L2: check that it is plugged "
                    "into a USB 3 port, that camera.device names its video node (v4l2-ctl "
                    "--list-devices) and that you may read it (group 'video')"
                )
        cam = ZedCamera(
            source, mode=cfg.mode, fps=cfg.fps, eye=cfg.eye, calibration=calibration,
            clock=clock, exposure_s=exposure_s, buffer_frames=cfg.buffer_frames,
            serial=getattr(calibration, "serial", None),
        )
        return Opened(cam, closer(cam))
    raise ConfigError(f"unknown camera driver {cfg.driver!r}", "camera.driver")
