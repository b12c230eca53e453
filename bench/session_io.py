"""Benchmark of the session format at the size of a real sweep.

Writes a session like a full 360 deg sweep (429 frames of 1920x1080 colour PNG,
a 10 Hz stage stream and a 120 Hz two-body mocap stream over the sweep's 240 s),
then opens, reads and validates it. Prints each figure beside what the rig needs
and the peak memory.

Run: ``python bench/session_io.py [--frames 429] [--keep DIR]``
"""

from __future__ import annotations

import argparse
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from rigcore.config import RigConfig
from rigcore.optics import zed_hd1080_nominal
from sessions import SessionWriter, open_session, validate_session


def scene_image(rng: np.random.Generator, k: int) -> np.ndarray:
    """A 1080p BGR image with smooth shading, a bright box and 2 DN noise (compresses like a photo)."""
    h, w = 1080, 1920
    y, x = np.mgrid[0:h, 0:w]
    base = (40 + 30 * np.sin(x / 300.0 + k * 0.01) + 20 * np.cos(y / 200.0)).astype(np.float32)
    img = np.repeat(base[:, :, None], 3, axis=2)
    img[440:640, 860:1060] += 120
    img += rng.normal(0, 2.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def pose(prefix: str) -> dict[str, float]:
    return dict(zip([f"{prefix}_{c}" for c in ("x_m", "y_m", "z_m", "qx", "qy", "qz", "qw")],
                    [0.1, 0.2, 1.0, 0.0, 0.0, 0.0, 1.0], strict=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=429)
    ap.add_argument("--keep", type=Path, default=None, help="write the session here and keep it")
    args = ap.parse_args()
    n = args.frames
    sweep_s = n * 0.84 / 1.5  # 1.5 deg/s, one frame per 0.84 deg
    root = args.keep or Path(tempfile.mkdtemp()) / "bench_session"
    rng = np.random.default_rng(0)
    images = [scene_image(rng, k) for k in range(4)]  # rendering is not what is measured

    t_img = t_row = 0.0
    n_stage = int(sweep_s * 10)
    n_mocap = int(sweep_s * 120) * 2
    t0 = time.perf_counter()
    w = SessionWriter.create(root, {"kind": "sweep", "rig": RigConfig(), "camera": zed_hd1080_nominal(),
                                    "target": "cubesat_2u"})
    stage, mocap = w.stream("stage"), w.stream("mocap")
    for k in range(n):
        a = time.perf_counter()
        rel = w.write_image(k, images[k % 4])
        b = time.perf_counter()
        w.append_frame({"index": k, "nominal_angle_deg": 0.84 * k, "angle_deg": 0.84 * k + 1e-3,
                        "trigger_host_time_s": 0.56 * k, "exposure_host_time_s": 0.56 * k + 0.017,
                        "camera_frame_counter": 17 * k, "image": rel, **pose("target"),
                        "target_valid": True, **pose("support"), "support_valid": True})
        t_img += b - a
    a = time.perf_counter()
    for j in range(n_stage):
        stage.append({"host_time_s": j * 0.1, "position_deg": j * 0.15, "velocity_deg_s": 1.5,
                      "moving": True, "homed": True})
    for j in range(n_mocap):
        mocap.append({"host_time_s": (j // 2) / 120.0, "server_time_s": (j // 2) / 120.0,
                      "frame_number": j // 2, "body": "cubesat" if j % 2 else "camera_support",
                      "x_m": 0.1, "y_m": 0.2, "z_m": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0, "qw": 1.0,
                      "mean_error_m": 2e-4, "tracked": True})
    t_row = time.perf_counter() - a
    w.close()
    t_write = time.perf_counter() - t0
    size_mb = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 1e6

    a = time.perf_counter()
    s = open_session(root)
    t_open = time.perf_counter() - a
    a = time.perf_counter()
    m = s.stream("mocap")
    t_mocap = time.perf_counter() - a
    a = time.perf_counter()
    checksum = 0
    for _, img in s.iter_frames():
        checksum += int(img[540, 960, 0])
    t_iter = time.perf_counter() - a
    a = time.perf_counter()
    rep_fast = validate_session(root, decode_images=False)
    t_val_fast = time.perf_counter() - a
    a = time.perf_counter()
    rep = validate_session(root)
    t_val = time.perf_counter() - a
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    rows = n_stage + n_mocap
    print(f"session: {n} frames 1920x1080 BGR PNG, {n_stage} stage rows, {n_mocap} mocap rows, "
          f"{size_mb:.0f} MB on disk")
    print(f"write image (encode + atomic rename): {1000 * t_img / n:7.1f} ms/frame   "
          f"(rig needs < {1000 * 0.84 / 1.5:.0f} ms/frame at 1.5 deg/s, 0.84 deg/frame)")
    print(f"append stream rows (format + flush):  {rows / t_row:9.0f} rows/s    "
          f"(rig needs {(n_stage + n_mocap) / sweep_s:.0f} rows/s)")
    print(f"whole recording, wall:                {t_write:7.1f} s        (sweep lasts {sweep_s:.0f} s)")
    print(f"open_session (meta + frames.csv):     {1000 * t_open:7.1f} ms")
    print(f"read mocap stream ({len(m)} rows):     {1000 * t_mocap:7.1f} ms")
    print(f"iter_frames over all images:          {t_iter:7.1f} s        ({1000 * t_iter / n:.1f} ms/frame)")
    print(f"validate, existence only:             {t_val_fast:7.2f} s        (ok={rep_fast.ok})")
    print(f"validate, decoding every image:       {t_val:7.2f} s        (ok={rep.ok})")
    print(f"peak memory (ru_maxrss):              {peak_mb:7.0f} MB       "
          f"(all images at once would be {n * 1920 * 1080 * 3 / 1e6:.0f} MB)")
    if args.keep is None:
        shutil.rmtree(root.parent)
    assert checksum >= 0


if __name__ == "__main__":
    main()
