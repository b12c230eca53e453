"""Rotary stage drivers: one interface (:mod:`.base`), two wire protocols, their simulators.

* :mod:`drivers.stage.base`  the :class:`~drivers.stage.base.Stage` interface (degrees).
* :mod:`drivers.stage.apt`   Thorlabs APT binary protocol (K10CR1, HDR50, DDR100, PRM1-Z8).
* :mod:`drivers.stage.zaber` Zaber ASCII protocol (X-RSW60C, X-RSW60A).
* :mod:`drivers.stage.sim`   both controllers in miniature on a pty.

:func:`open_stage` is what the acquisition runner calls.
"""

from __future__ import annotations

from typing import Any

from drivers.opened import Opened, closer
from drivers.stage.base import Stage
from rigcore.clock import Clock, as_clock
from rigcore.errors import ConfigError

__all__ = ["open_stage"]


def open_stage(cfg: Any, world: Any = None, clock: Clock | None = None, *,
               trigger_step_deg: float | None = None, sim_options: dict | None = None,
               ) -> Opened[Stage]:
    """Open the stage that ``cfg`` (a :class:`rigcore.config.StageConfig`) describes.

    ``driver: apt`` / ``zaber`` opens the real driver on ``cfg.port``.
    ``driver: simulated`` starts the ``cfg.protocol`` simulator on a pty, bound
    to ``world.stage`` when a :class:`drivers.world.SimWorld` is given (else a
    standalone axis at real time), and opens the real driver on that pty; its
    host clock is then the world clock (unless ``clock`` is given). Returns an
    :class:`~drivers.opened.Opened` record: the stage, ``close()`` (closes the
    driver and stops the simulator) and the running simulator (None on a real rig).

    ``trigger_step_deg``: the frame step, checked against the stage's counts
    (a :class:`~drivers.stage.base.TriggerStepWarning` when not whole).
    """
    sim = None
    protocol = cfg.protocol if cfg.driver == "simulated" else cfg.driver
    if cfg.driver == "simulated":
        from .sim import standalone_axis, start_simulator

        axis = world.stage if world is not None else standalone_axis()
        if clock is None:
            clock = axis.clock
        opts = dict(status_rate_hz=cfg.status_rate_hz)
        if protocol == "zaber":
            opts["device"] = cfg.zaber_device
        opts.update(sim_options or {})
        sim = start_simulator(protocol, axis, cfg.model, **opts)
        port = sim.link_path
        purge = {"purge_dwell_s": 0.0} if protocol == "apt" else {}
    else:
        if not cfg.port:
            raise ConfigError(f"stage.driver {cfg.driver!r} needs stage.port (e.g. /dev/ttyUSB0); "
                              "run 'labrig devices' to list the connected controllers", "stage.port")
        port = cfg.port
        purge = {}
    clock = as_clock(clock)
    try:
        if protocol == "apt":
            from .apt import AptStage

            stage: Stage = AptStage(port, model=cfg.model, clock=clock, timeout_s=cfg.timeout_s,
                                    allow_homing=cfg.allow_homing,
                                    trigger_step_deg=trigger_step_deg, **purge)
        elif protocol == "zaber":
            from .zaber import ZaberStage

            stage = ZaberStage(port, model=cfg.model, device=cfg.zaber_device, axis=cfg.zaber_axis,
                               clock=clock, timeout_s=cfg.timeout_s,
                               allow_homing=cfg.allow_homing, status_rate_hz=cfg.status_rate_hz,
                               trigger_step_deg=trigger_step_deg)
        else:
            raise ConfigError(f"unknown stage protocol {protocol!r}", "stage.protocol")
    except BaseException:
        if sim is not None:
            sim.stop()
        raise
    return Opened(stage, closer(stage, sim, "stop"), simulator=sim)
