"""``labrig sim mocap``: serve a simulated NatNet stream until interrupted.

A thin shell over :func:`drivers.mocap.sim.run_standalone`: the simulated lab's
target (on a stage turning at ``--spin`` deg/s) and camera support as rigid
bodies, the calibration markers as labeled markers, so that any NatNet client
(labrig's, the NatNet SDK samples, Motive plug-ins) can connect to it.
"""

from __future__ import annotations

import signal
import threading

import click

from rigcore.errors import DeviceError


@click.command("mocap", short_help="Serve a simulated NatNet stream.")
@click.option("--natnet-version", "version", default="4.1", show_default=True,
              help="NatNet protocol version streamed (3.0, 3.1, 4.0, 4.1).")
@click.option("--rate", "rate_hz", type=click.FloatRange(min=1.0, max=1000.0), default=120.0,
              show_default=True, help="Frame rate, Hz.")
@click.option("--port", "command_port", type=click.IntRange(0, 65535), default=1510,
              show_default=True, help="Command port (0: a free one).")
@click.option("--data-port", type=click.IntRange(0, 65535), default=1511, show_default=True,
              help="Data port (multicast destination port).")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to serve on.")
@click.option("--multicast/--unicast", default=False, show_default=True,
              help="Stream to a multicast group, or to each connected client.")
@click.option("--group", "multicast_group", default="239.255.42.99", show_default=True,
              help="Multicast group.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the simulated lab.")
@click.option("--spin", "spin_deg_s", type=float, default=1.5, show_default=True,
              help="Turn the stage at this speed, deg/s (0: still).")
@click.option("--duration", "duration_s", type=click.FloatRange(min=0.0), default=None,
              help="Stop after this many seconds (default: serve until Ctrl-C).")
def mocap(version: str, rate_hz: float, command_port: int, data_port: int, host: str,
          multicast: bool, multicast_group: str, seed: int, spin_deg_s: float,
          duration_s: float | None) -> None:
    """Serve a simulated NatNet (OptiTrack) stream of the simulated lab."""
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from drivers.mocap import natnet
    from drivers.mocap.sim import run_standalone

    try:  # a bad version is a usage error before any socket
        natnet.parse_version(version)
    except DeviceError as e:
        raise click.BadParameter(str(e), param_hint="--natnet-version") from None

    def ready(sim) -> None:
        names = ", ".join(f"{b.name} (id {b.id})" for b in sim.bodies)
        where = (f"multicast {sim.multicast_group}:{sim.data_port}" if sim.multicast
                 else "unicast to each connected client")
        click.echo(f"NatNet {version} simulator serving on {sim.host}:{sim.command_port} "
                   f"(commands), {where}, {rate_hz:g} Hz")
        click.echo(f"rigid bodies: {names}; {len(sim.fixed_markers)} calibration markers")
        click.echo("press Ctrl-C to stop" if duration_s is None
                   else f"stopping after {duration_s:g} s")

    # Ctrl-C and SIGTERM stop the server, even when started from a shell that ignores
    # SIGINT for background jobs (the disposition a child inherits)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        stats = run_standalone(
            version=version, rate_hz=rate_hz, command_port=command_port, data_port=data_port,
            host=host, multicast=multicast, multicast_group=multicast_group, seed=seed,
            spin_deg_s=spin_deg_s, duration_s=duration_s, on_ready=ready, stop=stop,
        )
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    click.echo(f"stopped: {stats.frames_built} frames built, {stats.datagrams_sent} datagrams "
               f"sent, {stats.commands} commands answered")
