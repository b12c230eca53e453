"""A fixed CPU workload that tells how fast this machine is running right now.

The time targets of the pose initializers (median and 95th percentile seconds per frame on
one core) are judged on a virtual machine whose speed varies 10-15 % between sessions on
unchanged code (README, "SVD time noise"). A benchmark that prints its times beside the
time of a fixed workload lets two runs be compared: the same code gives about the same
ratio of frame time to reference time, while the raw times move with the machine.

The workload is the kind of work the initializers do, but none of their code, so it does
not change when they do: small-array numpy arithmetic and gathers (Python-overhead
bound, like the pose scorings), OpenCV image filters and a Hough transform on a fixed
synthetic image, and k-d tree queries (the edge pairing). Its size is fixed; it takes
about one second of CPU on the machine this project is developed on. Single-threaded:
OpenCV's thread pool is set to one thread for the measurement and restored after.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

__all__ = ["SpeedReference", "measure", "describe"]


@dataclass(frozen=True)
class SpeedReference:
    """CPU seconds (``time.process_time``) of each part of the workload (the least over
    the repetitions) and their sum."""

    numpy_s: float
    opencv_s: float
    kdtree_s: float

    @property
    def total_s(self) -> float:
        return self.numpy_s + self.opencv_s + self.kdtree_s


def _numpy_part(rng: np.random.Generator) -> None:
    R = rng.standard_normal((27, 3, 3))
    X = rng.standard_normal((400, 3))
    flat = rng.random(6 * 300 * 300).astype(np.float32)
    idx = rng.integers(0, len(flat), size=(27, 400))
    acc = 0.0
    for _ in range(1500):
        P = np.matmul(X, np.swapaxes(R, -1, -2))
        uv = P[..., :2] / np.maximum(np.abs(P[..., 2:]), 1e-3)
        acc += float(np.add.reduce(flat.take(idx), axis=1).sum()) + float(uv.mean())
    if not np.isfinite(acc):
        raise RuntimeError("speed reference: numpy workload gave a non-finite sum")


def _opencv_part(img: np.ndarray) -> None:
    for _ in range(6):
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
        mag = cv2.magnitude(gx, gy)
        edges = (mag > 40).astype(np.uint8)
        cv2.distanceTransform(1 - edges, cv2.DIST_L2, 3)
        cv2.HoughLinesP(edges * 255, 1, np.pi / 180, 30, minLineLength=20, maxLineGap=3)
        cv2.connectedComponentsWithStats(1 - edges, connectivity=4)


def _kdtree_part(rng: np.random.Generator) -> None:
    pts = rng.random((4000, 2)) * 400
    q = rng.random((1500, 2)) * 400
    for _ in range(80):
        tree = cKDTree(pts)
        tree.query(q, k=6, distance_upper_bound=6.0)


def _image(rng: np.random.Generator) -> np.ndarray:
    img = np.full((480, 640), 60, np.uint8)
    for _ in range(40):
        p = rng.integers(0, [640, 480], size=(2, 2))
        cv2.line(img, tuple(int(v) for v in p[0]), tuple(int(v) for v in p[1]),
                 int(rng.integers(120, 255)), 2)
    for _ in range(8):
        c = rng.integers(40, [600, 440])
        cv2.rectangle(img, (int(c[0]) - 30, int(c[1]) - 20), (int(c[0]) + 30, int(c[1]) + 20),
                      int(rng.integers(0, 255)), -1)
    noise = rng.normal(0.0, 4.0, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def measure(repeats: int = 5) -> SpeedReference:
    """Run the workload ``repeats`` times; the least CPU seconds of each part (the run
    least disturbed by other processes sharing the core's caches)."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        parts: list[tuple[float, float, float]] = []
        for _ in range(max(1, int(repeats))):
            rng = np.random.default_rng(12345)
            img = _image(rng)
            c0 = time.process_time()
            _numpy_part(rng)
            c1 = time.process_time()
            _opencv_part(img)
            c2 = time.process_time()
            _kdtree_part(rng)
            c3 = time.process_time()
            parts.append((c1 - c0, c2 - c1, c3 - c2))
    finally:
        cv2.setNumThreads(threads)
    low = np.min(np.asarray(parts), axis=0)
    return SpeedReference(float(low[0]), float(low[1]), float(low[2]))


def describe(ref: SpeedReference, when: str) -> str:
    """One line for a benchmark's output."""
    return (f"machine speed reference ({when}): {ref.total_s:.3f} CPU-s for the fixed workload "
            f"(numpy {ref.numpy_s:.3f}, OpenCV {ref.opencv_s:.3f}, k-d tree {ref.kdtree_s:.3f}); "
            "compare frame times between runs as ratios to it")
