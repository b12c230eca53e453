"""The one host-clock shape: the real rig's clock, the simulated world's clocks, the adapter."""

from __future__ import annotations

import time

import pytest

from drivers.world import ManualClock, SimClock
from rigcore.clock import MONOTONIC, Clock, MonotonicClock, as_clock, pace


def test_every_clock_of_the_rig_has_the_one_shape():
    for clock in (MONOTONIC, MonotonicClock(), SimClock(10.0), ManualClock(5.0)):
        assert isinstance(clock, Clock)
        assert as_clock(clock) is clock
    assert as_clock(None) is MONOTONIC


def test_a_bare_function_is_refused_with_the_fix():
    for fn in (time.monotonic, SimClock(2.0).now, lambda: 0.0):
        with pytest.raises(TypeError, match="not its now function"):
            as_clock(fn)


def test_monotonic_clock_is_real_time():
    t0 = time.monotonic()
    now = MONOTONIC.now()
    assert t0 <= now <= time.monotonic()
    assert MONOTONIC.real_seconds(0.25) == 0.25
    t0 = time.monotonic()
    MONOTONIC.sleep(0.02)
    MONOTONIC.sleep(-1.0)  # nothing
    assert time.monotonic() - t0 >= 0.02


class _RecordingClock:
    """A running clock (50x) that records what it is asked to sleep, and sleeps not at all."""

    def __init__(self) -> None:
        self.slept: list[float] = []

    def now(self) -> float:
        return 0.0

    def sleep(self, dt_s: float) -> None:
        self.slept.append(dt_s)

    def real_seconds(self, dt_s: float) -> float:
        return dt_s / 50.0


def test_pace_sleeps_host_seconds_on_a_running_clock_and_real_ones_on_a_manual_clock(monkeypatch):
    # which sleep pace takes is checked on recording clocks (a bound on the wall time it took
    # fails on a loaded machine, where a 20 ms sleep can last a second)
    running = _RecordingClock()
    real: list[float] = []
    with monkeypatch.context() as m:
        m.setattr(time, "sleep", real.append)
        pace(running, 1.0)
        pace(running, 0.0)  # nothing
        pace(ManualClock(3.0), 0.02)
    assert running.slept == [1.0] and real == [0.02]
    fast = SimClock(50.0)
    s0 = fast.now()
    pace(fast, 1.0)  # one simulated second (20 ms real)
    assert fast.now() - s0 >= 1.0
    manual = ManualClock(3.0)
    t0 = time.monotonic()
    pace(manual, 0.02)
    assert manual.now() == 3.0  # pacing a poller must not move a manual clock
    assert time.monotonic() - t0 >= 0.02
