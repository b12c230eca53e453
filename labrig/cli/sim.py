"""``labrig sim``: run a device simulator standalone, for other software to connect to.

Each simulator's command lives in its own module (``labrig/cli/sim_<device>.py``)
and is attached to this group below.
"""

from __future__ import annotations

import click

from labrig.cli.sim_mocap import mocap
from labrig.cli.sim_stage import stage


@click.group("sim", short_help="Run a simulated device standalone.")
def sim() -> None:
    """Run a simulated device (mocap, stage) standalone until interrupted."""


sim.add_command(mocap)
sim.add_command(stage)
