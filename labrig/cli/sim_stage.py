"""``labrig sim stage``: a simulated rotary-stage controller on a pty, until interrupted.

A thin shell over :func:`drivers.stage.sim.serve`. The first line of standard
output is the pty's device path, alone, so a script can read it and connect any
APT or Zaber client program (labrig's drivers, Kinesis-compatible tools, a
terminal for Zaber ASCII) as if to the real controller. Everything else goes to
standard error.
"""

from __future__ import annotations

import signal
import sys
import threading

import click


@click.command("stage", short_help="Serve a simulated stage controller on a pty.")
@click.option("--protocol", type=click.Choice(["apt", "zaber"]), required=True,
              help="Wire protocol of the simulated controller.")
@click.option("--model", default=None,
              help="Stage model (apt: K10CR1, HDR50, DDR100, PRM1-Z8; zaber: X-RSW60C, X-RSW60A).")
@click.option("--time-scale", type=click.FloatRange(min=0.0, min_open=True, max=10000.0), default=1.0,
              show_default=True, help="Run the simulated clock this many times faster than real time.")
@click.option("--status-rate", "status_rate_hz", type=click.FloatRange(min=0.1, max=1000.0),
              default=10.0, show_default=True,
              help="APT status-update rate, Hz of simulated time (Thorlabs hardware: 10).")
@click.option("--initial-deg", type=float, default=0.0, show_default=True,
              help="Mechanical angle of the platter at start, deg.")
@click.option("--homed/--not-homed", default=False, show_default=True,
              help="Start with a valid home reference.")
@click.option("--fault", "faults", multiple=True,
              type=click.Choice(["no_homed_message", "zero_velocity", "stall", "no_reply"]),
              help="Start with a fault (repeatable; APT only: no_homed_message, zero_velocity). "
                   "See the operator guide, 'Stage faults'.")
def stage(protocol: str, model: str | None, time_scale: float, status_rate_hz: float,
          initial_deg: float, homed: bool, faults: tuple[str, ...]) -> None:
    """Serve a simulated Thorlabs APT or Zaber ASCII stage controller on a pty."""
    # imported when run: `labrig --help` imports every command module (see labrig/cli/__init__.py)
    from drivers.stage.sim import serve

    apt_only = {"no_homed_message", "zero_velocity"} & set(faults)
    if apt_only and protocol != "apt":
        raise click.UsageError(f"--fault {', '.join(sorted(apt_only))} is a fault of the APT "
                               "simulator; use --protocol apt")

    stop = threading.Event()

    def on_signal(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    def ready(sim) -> None:
        click.echo(sim.device_path)
        sys.stdout.flush()
        click.echo(f"{protocol} controller simulating a {sim.spec.name} on {sim.device_path} "
                   f"(stable link {sim.link_path}), time scale {time_scale:g}; Ctrl-C stops",
                   err=True)

    sim = serve(protocol, model, time_scale=time_scale, status_rate_hz=status_rate_hz,
                initial_deg=initial_deg, homed=homed, on_ready=ready, stop=stop, faults=faults)
    click.echo(f"stopped: {sim.commands} commands, {sim.bytes_in} bytes in, {sim.bytes_out} "
               f"bytes out", err=True)
