"""The record every device factory returns."""

from __future__ import annotations

import pytest

from drivers.opened import Opened, closer


class _Thing:
    def __init__(self, log: list[str], name: str) -> None:
        self.log, self.name = log, name

    def close(self) -> None:
        self.log.append(f"close {self.name}")

    def stop(self) -> None:
        self.log.append(f"stop {self.name}")


def test_close_closes_the_device_then_the_simulator_once():
    log: list[str] = []
    dev, sim = _Thing(log, "device"), _Thing(log, "sim")
    with Opened(dev, closer(dev, sim, "stop"), simulator=sim) as opened:
        assert opened.device is dev and opened.simulator is sim
    opened.close()
    assert log == ["close device", "stop sim"]


def test_the_simulator_stops_even_if_the_device_fails_to_close():
    log: list[str] = []
    sim = _Thing(log, "sim")

    class Broken:
        def close(self) -> None:
            raise OSError("port gone")

    close = closer(Broken(), sim)
    with pytest.raises(OSError, match="port gone"):
        close()
    assert log == ["close sim"]
