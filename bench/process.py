"""Benchmark of offline processing (labrig.process) and the demo's full comparison table.

1. The demo (``labrig.demo.run_demo``): calibration session, calibration, full 360 deg
   sweep, processing with both initializers, report; its wall time beside the target
   (15 min on 2 cores) and its full table (ours beside Chiodini et al., Table I).
   ``--demo-out DIR`` reuses a demo folder made before instead of running it again.
2. Processing throughput on the first ``--frames`` frames of the demo's sweep (copied
   into a new session through ``sessions``), with the local executor at 1 and at 2
   worker processes, and the scaling ratio (ideal: 2.0 on 2 free cores). The silhouette
   view database is built once beforehand (it is cached), so the figures are per-frame
   work plus the workers' start-up. Each worker's OpenCV and BLAS threads are capped to
   its share of the cores (one worker: all of them), as ``labrig process`` does; the best
   of ``--repeat`` alternating runs is kept, and the load average is printed, since on a
   shared machine other users' work takes cores from the second worker.

Peak memory: this process and its worker processes (``ru_maxrss``).

Run: ``python bench/process.py [--frames 40] [--methods all] [--demo-out DIR]``
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

TARGET_DEMO_S = 15 * 60.0


def subset_session(src: Path, dst: Path, n: int) -> Path:
    """A new session holding the first ``n`` frames of ``src`` (through sessions' API)."""
    from sessions import SessionWriter, open_session

    s = open_session(src)
    meta = {k: getattr(s.meta, k) for k in ("kind", "rig", "camera", "target", "image_format",
                                            "metadata")}
    with SessionWriter.create(dst, meta) as w:
        for _, row in s.frames.head(n).iterrows():
            d = {k: v for k, v in row.to_dict().items()}
            k = int(d["index"])
            if d.get("image"):
                d["image"] = w.write_image(k, s.image(k))
            w.append_frame(d)
    return dst


def throughput(session: Path, methods: str, workers: int) -> tuple[float, float, int, float]:
    """Processing every frame with ``workers``: (frames/s, wall s, frames, mean s per frame
    inside a worker)."""
    from labrig.process import process_session

    t0 = time.perf_counter()
    runs = process_session(session, methods, workers=workers, executor="local", force=True,
                           progress=False)
    dt = time.perf_counter() - t0
    n = sum(r.processed for r in runs.values())
    per = sum(r.frame_time_s for r in runs.values()) / max(n, 1)
    return n / dt, dt, n, per


def warm_caches(session: Path, methods: str) -> None:
    """Build what the initializers build once (the silhouette view database) before timing."""
    from labrig.process import METHODS, FrameTask, _build_state, resolve_methods

    for m in resolve_methods(methods):
        _build_state(FrameTask(str(session), m, METHODS[m], "{}", 0, None))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="frames of the throughput test")
    ap.add_argument("--methods", default="all", help="methods (svd, silhouette, all)")
    ap.add_argument("--demo-out", type=Path, default=None,
                    help="a demo folder made before (default: run the demo now)")
    ap.add_argument("--out", type=Path, default=None, help="where to run the demo")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each throughput set-up")
    args = ap.parse_args()

    from labrig.demo import run_demo

    work = Path(tempfile.mkdtemp(prefix="bench-process-"))
    if args.demo_out is None:
        out = args.out or work / "demo"
        t0 = time.perf_counter()
        res = run_demo(out, methods=args.methods, workers=2, quiet=True,
                       echo=lambda s: print(s, flush=True))
        demo_s = time.perf_counter() - t0
        sweep, table = res.sweep_session, res.table
        print(f"\ndemo wall time: {demo_s:.0f} s (target: < {TARGET_DEMO_S:.0f} s on 2 cores)")
        for k, v in res.timings_s.items():
            print(f"  {k:20s} {v:7.1f} s")
    else:
        sweep = args.demo_out / "sweep"
        table = (args.demo_out / "report" / "table.txt").read_text()
        print(f"demo folder {args.demo_out} (made before)")

    sub = subset_session(sweep, work / "subset", args.frames)
    warm_caches(sub, args.methods)
    # alternate the two set-ups and keep the best of each: other users of the machine come
    # and go, and the best run is the one they disturbed least
    best: dict[int, tuple] = {}
    load0 = os.getloadavg()[0]
    for _ in range(args.repeat):
        for w in (1, 2):
            r = throughput(sub, args.methods, w)
            if w not in best or r[0] > best[w][0]:
                best[w] = r
    load1 = os.getloadavg()[0]
    print(f"\nprocessing throughput ({args.methods}, {args.frames} frames of the demo sweep, "
          f"local executor, best of {args.repeat}; a frame of each method counts once):")
    for w in (1, 2):
        fps, dt, n, per = best[w]
        threads = max(1, (os.cpu_count() or 1) // w)
        print(f"  {w} worker{'s' if w > 1 else ' '} x {threads} thread{'s' if threads > 1 else ''}: "
              f"{fps:6.2f} frames/s  ({n} frames in {dt:.1f} s, {per:.2f} s per frame inside "
              "a worker)")
    print(f"  scaling 2 vs 1 workers: {best[2][0] / best[1][0]:.2f}x (ideal 2.0 on 2 free cores; "
          f"{os.cpu_count()} cores, load average {load0:.1f} before, {load1:.1f} after)")
    self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"peak memory: this process {self_mb:.0f} MB, largest worker {child_mb:.0f} MB")
    print("\nthe demo's full table:")
    print(table)


if __name__ == "__main__":
    main()
