"""Peer of bench/silhouette.py: OpenCV's shape-context distance on the same contour pairs.

Runs in its own virtual environment with opencv-contrib-python-headless (the shape module
is only in contrib, and contrib cannot share an environment with opencv-python-headless).
Reads an ``.npz`` with ``a`` (P, N, 2) and ``b`` (P, N, 2) float32 contour samples (pair p
is ``a[p]`` against ``b[p]``), writes JSON to stdout: the OpenCV version and, for two
configurations of ``cv2.ShapeContextDistanceExtractor`` with the same binning as ours (5
radial x 12 angular bins, radii 1/8 to 2 of the mean distance), the P distances and the
median seconds per comparison: ``default`` (OpenCV's 3 iterations of thin-plate-spline warping
and a bending-energy term) and ``aligned`` (1 iteration, no bending term: the plain
shape-context cost that ours is). Usage: ``python bench/_sc_contrib_peer.py pairs.npz``.
"""

from __future__ import annotations

import json
import sys
import time

import cv2
import numpy as np


def main() -> None:
    z = np.load(sys.argv[1])
    a, b = z["a"].astype(np.float32), z["b"].astype(np.float32)
    cv2.setNumThreads(1)
    result = {"opencv": cv2.__version__}
    for name, iterations, bending in (("default", 3, 0.3), ("aligned", 1, 0.0)):
        sc = cv2.createShapeContextDistanceExtractor(nAngularBins=12, nRadialBins=5,
                                                     innerRadius=0.125, outerRadius=2.0,
                                                     iterations=iterations)
        sc.setBendingEnergyWeight(bending)
        out = np.zeros(len(a))
        dts = np.zeros(len(a))
        for p in range(len(a)):
            t0 = time.perf_counter()
            out[p] = sc.computeDistance(a[p].reshape(-1, 1, 2), b[p].reshape(-1, 1, 2))
            dts[p] = time.perf_counter() - t0
        # the median per call, as the benchmark takes for ours
        result[name] = {"distances": out.tolist(),
                        "seconds_per_comparison": float(np.median(dts)) if len(a) else 0.0,
                        "iterations": iterations, "bending_energy_weight": bending}
    json.dump(result, sys.stdout)


if __name__ == "__main__":
    main()
