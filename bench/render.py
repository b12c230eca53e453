"""Benchmark of the rasterizer (rigcore.render) on the 2U CubeSat at the rig's range.

Renders the nominal ``cubesat_2u`` model (and its as-built variant with markers, as
the simulated camera does) at 1630 mm with the ZED HD1080 nominal camera, over a set
of random attitudes, and prints median and 95th-percentile times for:

* full 1920 x 1080 frames with all outputs (depth, face id, normal, mask),
  with and without distortion, with and without back-face culling;
* the mask only (silhouette);
* a 450 x 450 ROI around the target (the silhouette database's crop);

beside the target figure (full frame < 50 ms median), and the peak memory of one render
(traced separately: tracemalloc slows numpy's allocations several-fold).

Run: ``python bench/render.py [--n 40]``
"""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc

import numpy as np

from rigcore import geometry as g
from rigcore.optics import zed_hd1080_nominal
from rigcore.render import ray_map, render
from rigcore.target import as_built, load_target

TARGET_MS = 50.0


def poses(n: int, rng: np.random.Generator, range_m: float = 1.63) -> list[np.ndarray]:
    out = []
    for _ in range(n):
        R = g.from_rotvec(rng.normal(size=3) * 2.0)
        t = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), range_m]
        out.append(g.translation(t) @ R)
    return out


def timeit(fn, Ts) -> np.ndarray:
    times = []
    for T in Ts:
        t0 = time.perf_counter()
        fn(T)
        times.append(time.perf_counter() - t0)
    return np.array(times) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="poses per case")
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    cam = zed_hd1080_nominal()
    model = load_target("cubesat_2u")
    built = as_built(model, rng=2)
    Ts = poses(args.n, rng)

    t0 = time.perf_counter()
    ray_map(cam)
    print(f"one-off ray map for the distorted camera: {1e3 * (time.perf_counter() - t0):.0f} ms "
          "(cached per camera)")
    print(f"nominal model: {len(model.faces)} triangles; as built with markers: "
          f"{len(built.faces)} triangles; {args.n} random attitudes at 1630 mm\n")

    def roi_of(T):
        c = cam.project(T[:3, 3][None])[0]
        return (int(c[0]) - 225, int(c[1]) - 225, 450, 450)

    cases = [
        ("full frame, all outputs, distorted", model,
         dict(distort=True)),
        ("full frame, all outputs, pinhole", model, dict(distort=False)),
        ("full frame, all outputs, distorted, culled", model,
         dict(distort=True, cull_backfaces=True)),
        ("full frame, mask only, distorted, culled", model,
         dict(distort=True, cull_backfaces=True, outputs=("mask",))),
        ("full frame, depth+face_id, as built + markers", built,
         dict(distort=True, cull_backfaces=True, outputs=("depth", "face_id"))),
        ("450x450 ROI, all outputs, distorted", model, dict(distort=True, roi=True)),
        ("450x450 ROI, mask only, distorted, culled", model,
         dict(distort=True, roi=True, cull_backfaces=True, outputs=("mask",))),
    ]
    print(f"{'case':52s} {'median ms':>10s} {'p95 ms':>8s} {'peak MiB':>9s}   target")
    for name, m, kw in cases:
        kw = dict(kw)
        use_roi = kw.pop("roi", False)

        def fn(T, m=m, kw=kw, use_roi=use_roi):
            return render(m.vertices, m.faces, T, cam, roi=roi_of(T) if use_roi else None, **kw)

        fn(Ts[0])  # warm-up
        ms = timeit(fn, Ts)
        # memory of one render, traced separately (tracemalloc slows numpy allocation)
        tracemalloc.start()
        fn(Ts[0])
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        target = f"< {TARGET_MS:.0f} ms median" if name.startswith("full frame, all") else ""
        print(f"{name:52s} {np.median(ms):10.1f} {np.percentile(ms, 95):8.1f} "
              f"{peak / 2**20:9.1f}   {target}")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("\npeak MiB: memory allocated during one render (outputs included; the cached ray "
          f"map, 2 x 16 MiB, excluded); peak RSS of the process: {rss:.0f} MiB")


if __name__ == "__main__":
    main()
