"""The host clock every driver and simulator takes: one shape, :class:`Clock`.

A clock gives the host time in seconds (:meth:`Clock.now`), sleeps host seconds
(:meth:`Clock.sleep`) and converts host seconds into the real seconds they take
(:meth:`Clock.real_seconds`), so a driver can bound a wait in real time (a
communication timeout) while its deadlines are on the host clock (a motion that
takes host time). On the real rig it is :class:`MonotonicClock`
(``time.monotonic``, the clock Linux V4L2 stamps its buffers with); in a simulated
rig it is the simulated world's clock (:class:`drivers.world.SimClock`, K times
faster than real time, or :class:`drivers.world.ManualClock`, which only moves
when told to and whose ``real_seconds`` is 0).

The protocol lives in the base layer so that the drivers, the simulated world
and the application all import it without crossing a layer.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "MonotonicClock", "MONOTONIC", "as_clock", "pace"]


@runtime_checkable
class Clock(Protocol):
    """A host clock: ``now()`` seconds, ``sleep(dt_s)`` host seconds, ``real_seconds(dt_s)``."""

    def now(self) -> float:
        """Host time, seconds (monotonic: never steps back)."""
        ...

    def sleep(self, dt_s: float) -> None:
        """Sleep ``dt_s`` host seconds (nothing for ``dt_s <= 0``)."""
        ...

    def real_seconds(self, dt_s: float) -> float:
        """Real (wall-clock) seconds that ``dt_s`` host seconds take; 0 for a clock that
        does not run by itself (a manual test clock)."""
        ...


class MonotonicClock:
    """The host's monotonic clock (``time.monotonic``): the real rig's clock."""

    time_scale = 1.0

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            time.sleep(dt_s)

    def real_seconds(self, dt_s: float) -> float:
        return dt_s

    def __repr__(self) -> str:
        return "MonotonicClock()"


MONOTONIC = MonotonicClock()
"""The one :class:`MonotonicClock` (it holds no state)."""


def as_clock(clock: Clock | None) -> Clock:
    """``clock``, or :data:`MONOTONIC` for None; a clear TypeError for anything else.

    A bare function (e.g. ``time.monotonic`` or a bound ``SimClock.now``) is refused:
    a driver also needs to sleep and to bound waits in real time on its clock.
    """
    if clock is None:
        return MONOTONIC
    if isinstance(clock, Clock):
        return clock
    raise TypeError(
        f"clock must be a Clock object with now(), sleep() and real_seconds() (e.g. "
        f"rigcore.clock.MONOTONIC, or the simulated world's clock), got {clock!r}; pass the "
        "clock itself, not its now function"
    )


def pace(clock: Clock, dt_s: float) -> None:
    """Wait ``dt_s`` host seconds between the steps of a polling loop.

    On a clock that runs (real or accelerated) this is ``clock.sleep``; on one that
    does not run by itself (``real_seconds`` 0, a manual test clock) sleeping would
    move that clock, so a poller waits ``dt_s`` real seconds instead.
    """
    if dt_s <= 0:
        return
    if clock.real_seconds(dt_s) > 0:
        clock.sleep(dt_s)
    else:
        time.sleep(dt_s)
