"""Stage link benchmark: command round trip and status-update rate over a pty, both protocols.

Runs the real drivers against their simulators at real time (time scale 1)
and prints, for Thorlabs APT (K10CR1 stepper, PRM1-Z8 DC servo) and Zaber
ASCII (X-RSW60C):

* command round trip: ``position()`` request to reply, median / p95 / max, ms;
* status updates at the nominal rate (APT streams 10 Hz on Thorlabs hardware;
  Zaber is polled by the driver at ``status_rate_hz``) and the most the link
  sustains (simulator streaming / driver polling as fast as it can);
* the reference figures beside them: the acquisition needs >= 1.79 frames/s
  (1.5 deg/s over 0.84 deg steps) and a stage sample every frame or better;
  real controllers sit behind an FTDI USB-serial chip whose latency timer
  defaults to 16 ms, which a pty does not have;
* peak resident memory of the process.

Run: ``python bench/stage.py`` (about 15 s; ``--quick`` for about 5 s).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time

from drivers.stage.apt import AptStage
from drivers.stage.sim import running, standalone_axis
from drivers.stage.zaber import ZaberStage
from rigcore.clock import MONOTONIC, MonotonicClock


class _NoSleep(MonotonicClock):
    """The host clock with a poller that never sleeps: the Zaber link polled as fast as it can."""

    def sleep(self, dt_s: float) -> None:
        pass


def _open(protocol: str, model: str, sim, **kw):
    if protocol == "apt":
        return AptStage(sim.link_path, model=model, timeout_s=1.0, purge_dwell_s=0.0, **kw)
    return ZaberStage(sim.link_path, model=model, timeout_s=1.0, **kw)


def round_trip(protocol: str, model: str, n: int) -> list[float]:
    axis = standalone_axis(1.0, homed=True)
    with running(protocol, axis, model, status_rate_hz=10.0) as sim:
        stage = _open(protocol, model, sim, **({"status_rate_hz": 0.0} if protocol == "zaber" else {}))
        try:
            for _ in range(20):  # warm up
                stage.position()
            rtt = []
            for _ in range(n):
                t0 = time.perf_counter()
                stage.position()
                rtt.append((time.perf_counter() - t0) * 1e3)
            return rtt
        finally:
            stage.close()


def update_rate(protocol: str, model: str, rate_hz: float, seconds: float) -> float:
    """Status samples per real second reaching the driver's stream at the asked rate."""
    axis = standalone_axis(1.0, homed=True)
    sim_kw = {"status_rate_hz": rate_hz, "max_real_rate_hz": max(rate_hz, 1.0)}
    with running(protocol, axis, model, **sim_kw) as sim:
        kw = {} if protocol == "apt" else {"status_rate_hz": rate_hz,
                                           "clock": _NoSleep() if rate_hz > 1000 else MONOTONIC}
        stage = _open(protocol, model, sim, **kw)
        try:
            stage.enable()
            stage.move_velocity(1.5)
            stream = stage.status_stream()
            time.sleep(seconds)
            samples = [s for s in stream.drain() if s.source in ("update", "reply")]
            stream.close()
            stage.stop(wait=False)
            if len(samples) < 2:
                return 0.0
            return (len(samples) - 1) / (samples[-1].host_time_s - samples[0].host_time_s)
        finally:
            stage.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples")
    args = ap.parse_args(argv)
    n = 200 if args.quick else 1000
    secs = 1.0 if args.quick else 2.0
    cases = [("apt", "K10CR1"), ("apt", "PRM1-Z8"), ("zaber", "X-RSW60C")]
    print("stage link over a pty, real drivers against the simulators (time scale 1)")
    print(f"{'protocol/stage':22s} {'RTT median':>11s} {'p95':>8s} {'max':>8s}   "
          f"{'updates @10 Hz':>14s} {'max updates':>12s}")
    for protocol, model in cases:
        rtt = round_trip(protocol, model, n)
        q = statistics.quantiles(rtt, n=20)
        nominal = update_rate(protocol, model, 10.0, secs)
        fastest = update_rate(protocol, model, 5000.0, secs)
        print(f"{protocol + ' ' + model:22s} {statistics.median(rtt):9.3f}ms {q[18]:6.3f}ms "
              f"{max(rtt):6.2f}ms   {nominal:12.1f}Hz {fastest:10.0f}Hz")
    print("reference: Thorlabs APT streams status at 10 Hz; the sweep needs >= 1.79 frames/s "
          "(1.5 deg/s / 0.84 deg) with a stage sample per frame; an FTDI link adds up to its "
          "16 ms latency timer per reply, a pty none")
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory: {rss_mb:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
