"""The machine-speed reference of the benchmarks (``bench/_speed.py``): a fixed workload,
timed in CPU seconds, that benchmarks print beside their frame times."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2

BENCH = Path(__file__).resolve().parents[2] / "bench"


def load_speed():
    # the benchmarks find it beside them (bench/ on sys.path), as here
    if str(BENCH) not in sys.path:
        sys.path.append(str(BENCH))
    import _speed

    return _speed


def test_reference_times_each_part_and_restores_the_thread_pool():
    speed = load_speed()
    threads = cv2.getNumThreads()
    ref = speed.measure(repeats=1)
    assert cv2.getNumThreads() == threads  # measured on one thread, the pool given back
    parts = (ref.numpy_s, ref.opencv_s, ref.kdtree_s)
    assert all(math.isfinite(p) and p > 0 for p in parts)
    assert math.isclose(ref.total_s, sum(parts))
    line = speed.describe(ref, "before")
    assert line.startswith("machine speed reference (before): ")
    assert f"{ref.total_s:.3f} CPU-s" in line


def test_least_of_the_repetitions_is_kept(monkeypatch):
    speed = load_speed()
    clock = iter([0.0, 3.0, 5.0, 6.0,  # first run: 3, 2, 1
                  10.0, 11.0, 15.0, 15.5])  # second run: 1, 4, 0.5
    monkeypatch.setattr(speed.time, "process_time", lambda: next(clock))
    for name in ("_numpy_part", "_opencv_part", "_kdtree_part"):
        monkeypatch.setattr(speed, name, lambda *a: None)
    ref = speed.measure(repeats=2)
    assert (ref.numpy_s, ref.opencv_s, ref.kdtree_s) == (1.0, 2.0, 0.5)
