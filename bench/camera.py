"""Simulated-camera frame times: what one simulated ZED frame costs to make.

Measures, at 1920 x 1080 with every effect on (materials, lamp and shadow map,
cluttered background, motion blur, optics blur, vignetting, distortion, noise):

* the left eye of the target scene, the stage turning at the sweep's 1.5 deg/s;
* the same with a fast stage (30 deg/s, 30 ms exposure), where the motion blur warps;
* the calibration scene (marker field, supersampled discs);
* a side-by-side frame taken through the ZED driver (``open_camera`` on the simulated
  rig: grabber, lazy frame, split), i.e. what the acquisition runner pays per frame;
* the first frame of a session (ray map and background built once);

and the peak memory of the process. Target: < 0.3 s per frame, so that a full 360 deg
sweep (429 frames) acquires in a few minutes.

Run: ``python bench/camera.py [--frames 20]``.
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import time

from drivers.camera import open_camera
from drivers.camera.sim import SimCameraSettings, SimRenderer
from drivers.world import ManualClock, SimWorld
from rigcore.config import CameraConfig

TARGET_S = 0.3
SWEEP_FRAMES = 429


def timed(fn, n: int) -> list[float]:
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return out


def report(name: str, times: list[float]) -> None:
    med = statistics.median(times)
    p90 = sorted(times)[int(0.9 * (len(times) - 1))]
    flag = "ok" if med < TARGET_S else "SLOW"
    print(f"{name:<46} median {med * 1e3:7.1f} ms   p90 {p90 * 1e3:7.1f} ms   "
          f"(target < {TARGET_S * 1e3:.0f} ms: {flag})")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args(argv)
    n = args.frames

    world = SimWorld.create(clock=ManualClock(0.0), seed=0)
    world.stage.move_velocity(math.radians(1.5))
    t0 = time.perf_counter()
    renderer = SimRenderer(world, SimCameraSettings())
    renderer.render_eye(renderer.snapshot(0.5, counter=1))
    cold = time.perf_counter() - t0
    print(f"{'first frame of a session (cold caches)':<46} {cold * 1e3:7.1f} ms")

    target = timed(lambda i: renderer.render_eye(renderer.snapshot(1.0 + 0.56 * i, counter=i + 2)), n)
    report("target scene, left eye, 1.5 deg/s", target)

    fast_world = SimWorld.create(clock=ManualClock(0.0), seed=0, stage_max_velocity_rad_s=math.radians(30),
                                 stage_acceleration_rad_s2=math.radians(1000))
    fast_world.stage.move_velocity(math.radians(30))
    fast = SimRenderer(fast_world, SimCameraSettings(exposure_s=0.03))
    fast.render_eye(fast.snapshot(0.5))
    report("target scene, 30 deg/s, 30 ms (motion blur)",
           timed(lambda i: fast.render_eye(fast.snapshot(1.0 + 0.1 * i, counter=i)), n))

    report("calibration scene, left eye",
           timed(lambda i: renderer.render_eye(renderer.snapshot(2.0 + i, counter=100 + i,
                                                                 scene="calibration")), n))

    # the runner's path: ZED driver in front of the simulated source, on a manual clock
    w2 = SimWorld.create(clock=ManualClock(0.0), seed=0)
    w2.stage.move_velocity(math.radians(1.5))
    cam = open_camera(CameraConfig(driver="simulated"), world=w2).device
    cam.start()
    try:
        w2.clock.advance(0.2)
        cam.frame_after(0.05, timeout_s=2.0)  # warm-up

        def take(i: int) -> None:
            t = 0.2 + 0.56 * (i + 1)
            while w2.clock.now() < t + 0.1:
                w2.clock.advance(0.01)
            cam.frame_after(t, timeout_s=2.0)

        zed = timed(take, n)
    finally:
        cam.close()
    report("side-by-side via ZED driver (frame_after)", zed)
    med = statistics.median(zed)
    print(f"{'full 360 deg sweep, rendering only':<46} {SWEEP_FRAMES} x {med * 1e3:.0f} ms = "
          f"{SWEEP_FRAMES * med:.0f} s (target: a few minutes)")
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{'peak memory (max RSS)':<46} {rss_mb:7.0f} MB")


if __name__ == "__main__":
    main()
