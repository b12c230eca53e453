"""What every device factory returns: the device, how to close it, its simulator.

:func:`drivers.stage.open_stage`, :func:`drivers.camera.open_camera` and
:func:`drivers.mocap.open_mocap` all return an :class:`Opened`. On a simulated
rig ``simulator`` is the simulator the real driver talks to (the controller on a
pty, the simulated ZED source, the NatNet server on loopback), for the runner's
simulator-only steps (the camera's scene) and for tests; on a real rig it is None.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

D = TypeVar("D")

__all__ = ["Opened"]


@dataclass
class Opened(Generic[D]):
    """An open device (``device``), its closer and its simulator (None on a real rig).

    ``close()`` closes the device and then stops its simulator (idempotent). Usable
    as a context manager: ``with open_stage(cfg) as opened: opened.device.home()``.
    """

    device: D
    close: Callable[[], None]
    simulator: Any = None

    def __enter__(self) -> Opened[D]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def closer(device: Any, simulator: Any = None, stop_simulator: str = "close") -> Callable[[], None]:
    """A once-only closer: ``device.close()``, then the simulator's ``stop_simulator`` method."""
    done = False

    def close() -> None:
        nonlocal done
        if done:
            return
        done = True
        try:
            device.close()
        finally:
            if simulator is not None:
                getattr(simulator, stop_simulator)()

    return close
