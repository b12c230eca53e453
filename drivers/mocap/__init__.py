"""Motion capture: the NatNet codec, client, clock model and a NatNet server simulator.

:func:`open_mocap` is what the acquisition runner calls: it returns an
:class:`~drivers.opened.Opened` record holding a started
:class:`~drivers.mocap.client.NatNetClient` (a :class:`~drivers.mocap.base.Mocap`)
for a ``MocapConfig``. With ``driver: simulated`` it first starts
:class:`~drivers.mocap.sim.NatNetSimulator` on loopback (ephemeral ports, so
parallel runs do not clash) and connects the real client to it; the record's
``simulator`` is that server, and its ``close()`` closes the client, then the server.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from drivers.opened import Opened, closer
from rigcore.clock import Clock

if TYPE_CHECKING:  # keep `import drivers.mocap` cheap (the codec alone needs no numpy/scipy)
    from drivers.mocap.base import Mocap
    from drivers.mocap.clock import ClockModel


def open_mocap(
    cfg,
    world=None,
    clock: Clock | None = None,
    on_sample: Callable[[dict], object] | None = None,
    simulation=None,
    clock_model: ClockModel | None = None,
    **client_options: Any,
) -> Opened[Mocap]:
    """A started NatNet client for ``cfg`` (:class:`rigcore.config.MocapConfig`).

    Parameters
    ----------
    cfg : the mocap section of the rig configuration.
    world : the simulated world (:class:`drivers.world.SimWorld`) for
        ``driver: simulated``; a default reference world when None.
    clock : the host clock of the client; default the world's clock when
        simulated, else :data:`rigcore.clock.MONOTONIC`.
    on_sample : the sink of the raw stream (one row dict per body per frame),
        e.g. the session writer's ``mocap`` stream ``append``.
    simulation : :class:`rigcore.config.SimulationConfig` (mocap noise) when simulated.
    clock_model : the client's server-to-host clock model (default a new one).
    client_options : :class:`~drivers.mocap.client.NatNetOptions` fields that win over ``cfg``.

    Raises
    ------
    DeviceNotFound, DeviceTimeout, ProtocolError : see ``NatNetClient.start``.
    """
    from drivers.mocap.client import NatNetClient

    if cfg.driver != "simulated":
        client = NatNetClient.from_config(cfg, clock=clock, on_sample=on_sample,
                                          clock_model=clock_model, **client_options)
        client.start()
        return Opened(client, closer(client))

    from drivers.mocap.sim import NatNetSimulator, make_world

    world = world if world is not None else make_world(getattr(simulation, "seed", 0))
    noise = {}
    if simulation is not None:
        noise = dict(position_noise_m=simulation.mocap_position_noise_mm / 1000.0,
                     rotation_noise_rad=math.radians(simulation.mocap_rotation_noise_deg),
                     systematic_position_m=simulation.mocap_position_systematic_mm / 1000.0,
                     systematic_rotation_rad=math.radians(simulation.mocap_rotation_systematic_deg))
    sim = NatNetSimulator.from_world(
        world, target_body=cfg.target_body, support_body=cfg.support_body,
        version=cfg.version, rate_hz=cfg.rate_hz, host="127.0.0.1", command_port=0,
        data_port=0, multicast=cfg.multicast, multicast_group=cfg.multicast_group, **noise,
    )
    sim.start()
    try:
        client = NatNetClient.from_config(
            cfg, clock=clock if clock is not None else world.clock, on_sample=on_sample,
            clock_model=clock_model,
            **{"server_address": "127.0.0.1", "local_address": "127.0.0.1",
               "command_port": sim.command_port, "data_port": sim.data_port, **client_options},
        )
        client.start()
    except BaseException:
        sim.close()
        raise
    return Opened(client, closer(client, sim), simulator=sim)


__all__ = ["open_mocap"]
