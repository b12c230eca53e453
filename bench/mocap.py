"""Benchmark of the NatNet codec and client.

Prints:
1. frames parsed per second for a NatNet 4.1 frame with 10 rigid bodies (one
   core; target >= 20,000 /s), and for a fuller frame (10 bodies, 40 labeled
   markers, 3 marker sets);
2. end-to-end loopback latency: a frame's scheduled transmission -> its row
   handed to the sink (the session writer's place), simulator latency set to 0;
3. the receiver's CPU use while recording 2 bodies at 360 Hz from a standalone
   simulator in another process (``labrig sim mocap``), rows written as CSV;
4. peak memory (tracemalloc of the parse loop, and the process's max RSS).

Run: ``python bench/mocap.py [--seconds 5]``
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc

import numpy as np

from drivers.mocap import natnet as nn
from drivers.mocap.client import MOCAP_COLUMNS, NatNetClient, NatNetOptions
from drivers.mocap.sim import NatNetSimulator, SimBody
from rigcore import geometry as g


def _frame(n_bodies: int, n_markers: int = 0, marker_sets: int = 0) -> nn.FrameOfData:
    rbs = tuple(nn.RigidBody(i, 0.1 * i, 0.2, 0.3, 0.0, 0.0, 0.38268343, 0.92387953, 1.2e-4, 1)
                for i in range(1, n_bodies + 1))
    lms = tuple(nn.LabeledMarker(nn.marker_id(1 + i // 4, i % 4 + 1), 0.01 * i, 0.2, 0.3,
                                 0.014, 8, 1e-4) for i in range(n_markers))
    ms = tuple(nn.MarkerSet(f"set{k}", tuple((0.01 * i, 0.0, 0.0) for i in range(4)))
               for k in range(marker_sets))
    return nn.FrameOfData(123456, marker_sets=ms, rigid_bodies=rbs, labeled_markers=lms,
                          timestamp_s=1.0, stamp_camera_mid_exposure=10**10,
                          stamp_data_received=10**10 + 10, stamp_transmit=10**10 + 40,
                          precision_timestamp_s=1, precision_timestamp_frac=2)


def parse_rate(datagram: bytes, version=(4, 1), seconds: float = 1.0) -> float:
    """Frames parsed per second (process CPU time, so other load does not count)."""
    n = 0
    t0 = time.process_time()
    while True:
        for _ in range(2000):
            nn.decode_frame(datagram, version)
        n += 2000
        dt = time.process_time() - t0
        if dt >= seconds:
            return n / dt


def loopback_latency(seconds: float) -> np.ndarray:
    """Seconds from a frame's scheduled transmission (its mid-exposure: the simulator's
    latency is 0) to the sink call, per row: frame build, UDP, parse, queue, dispatch."""
    bodies = [SimBody(1, "cubesat", lambda t: g.translation([0.0, 0.0, 0.1 * t])),
              SimBody(2, "camera_support", lambda t: np.eye(4))]
    lat: list[float] = []
    with NatNetSimulator(bodies, rate_hz=360.0, latency_s=0.0, rng=1) as sim:

        def sink(row: dict) -> None:
            now = time.monotonic()
            if row["body"] == "cubesat":
                f_true = sim.frame_time(row["frame_number"])  # mid-exposure = transmit here
                if f_true is not None:
                    lat.append(now - f_true)

        with NatNetClient(NatNetOptions(command_port=sim.command_port,
                                        bodies=("cubesat", "camera_support")), on_sample=sink):
            time.sleep(seconds)
    return np.array(lat)


def recording_cpu(seconds: float, rate_hz: float = 360.0) -> dict:
    """CPU share of this process (receiver + sink threads) recording from another process."""
    p = subprocess.Popen([sys.executable, "-m", "labrig", "sim", "mocap", "--port", "0",
                          "--data-port", "0", "--rate", str(rate_hz)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        line = p.stdout.readline()
        m = re.search(r"serving on [\d.]+:(\d+)", line)
        if not m:
            raise RuntimeError(f"simulator did not start: {line}{p.stderr.read()}")
        with tempfile.TemporaryDirectory() as d:
            f = open(os.path.join(d, "mocap.csv"), "w", newline="")
            w = csv.DictWriter(f, fieldnames=MOCAP_COLUMNS)
            w.writeheader()
            with NatNetClient(NatNetOptions(command_port=int(m.group(1)),
                                            bodies=("cubesat", "camera_support")),
                              on_sample=w.writerow) as c:
                time.sleep(0.5)
                r0 = resource.getrusage(resource.RUSAGE_SELF)
                t0 = time.monotonic()
                n0 = c.stats().frames
                time.sleep(seconds)
                r1 = resource.getrusage(resource.RUSAGE_SELF)
                t1 = time.monotonic()
                st = c.stats()
            f.close()
            size = os.path.getsize(os.path.join(d, "mocap.csv"))
        cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        return {"cpu_percent": 100.0 * cpu / (t1 - t0), "frames": st.frames - n0,
                "rate_hz": (st.frames - n0) / (t1 - t0), "missing": st.missing,
                "malformed": st.malformed, "csv_bytes": size}
    finally:
        p.terminate()
        p.wait(10)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of the 360 Hz recording")
    args = ap.parse_args(argv)

    print("NatNet codec and client benchmark")
    d10 = nn.encode(_frame(10), (4, 1))
    rate10 = parse_rate(d10)
    tracemalloc.start()  # memory of the parse loop, measured apart: tracemalloc slows it
    for _ in range(10_000):
        nn.decode_frame(d10, (4, 1))
    _, peak_parse = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    dfull = nn.encode(_frame(10, 40, 3), (4, 1))
    rate_full = parse_rate(dfull)
    d31 = nn.encode(_frame(10), (3, 1))
    rate31 = parse_rate(d31, (3, 1))
    print(f"  parse 4.1 frame, 10 rigid bodies ({len(d10)} B): {rate10:10,.0f} frames/s "
          f"(target >= 20,000) {'OK' if rate10 >= 20_000 else 'BELOW TARGET'}")
    print(f"  parse 3.1 frame, 10 rigid bodies ({len(d31)} B): {rate31:10,.0f} frames/s")
    print(f"  parse 4.1 frame, 10 bodies + 40 labeled markers + 3 marker sets ({len(dfull)} B): "
          f"{rate_full:,.0f} frames/s")
    enc_t = time.process_time()
    for _ in range(5000):
        nn.encode(_FRAME10, (4, 1))
    enc_rate = 5000 / (time.process_time() - enc_t)
    print(f"  encode 4.1 frame, 10 rigid bodies: {enc_rate:,.0f} frames/s")

    lat = loopback_latency(min(2.0, args.seconds))
    print(f"  loopback latency transmit -> sink ({len(lat)} rows at 360 Hz): median "
          f"{1e3 * np.median(lat):.3f} ms, p95 {1e3 * np.percentile(lat, 95):.3f} ms, "
          f"max {1e3 * lat.max():.3f} ms (budget: the median well under one 360 Hz period, "
          "2.8 ms; simulator and client share this process)")

    cpu = recording_cpu(args.seconds)
    print(f"  recording 2 bodies at 360 Hz for {args.seconds:g} s from another process: "
          f"{cpu['cpu_percent']:.1f} % of one core (receiver + CSV sink), "
          f"{cpu['rate_hz']:.1f} frames/s received, {cpu['missing']} missing, "
          f"{cpu['malformed']} malformed, {cpu['csv_bytes'] / 1e6:.2f} MB CSV")
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak memory: parse loop {peak_parse / 1024:.1f} KiB (tracemalloc), "
          f"process max RSS {rss_mb:.0f} MiB")
    return 0


_FRAME10 = _frame(10)

if __name__ == "__main__":
    sys.exit(main())
