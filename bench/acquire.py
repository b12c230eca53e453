"""Benchmark: a full 360 deg sweep on the simulated rig.

Prints frames taken versus expected, the RMS and maximum difference between the
recorded and the true stage angle at exposure, and between the ground-truth
pose built from the recorded mocap poses (with the hidden T_support_cam) and
the world's exact pose, dropped frames, wall time and peak memory.

    python bench/acquire.py [--time-scale 2] [--sweep-deg 360] [--out DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from labrig.acquire import Acquisition, frame_count
from rigcore import config as cfgmod
from rigcore import geometry as g
from rigcore.target import load_target
from sessions import open_session, validate_session
from sessions.groundtruth import session_ground_truth
from sessions.truth import read_truth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--time-scale", type=float, default=2.0)
    ap.add_argument("--sweep-deg", type=float, default=360.0)
    ap.add_argument("--out", type=Path, default=None, help="keep the session here")
    args = ap.parse_args()

    cfg = cfgmod.RigConfig()
    cfg = dataclasses.replace(
        cfg,
        simulation=dataclasses.replace(cfg.simulation, time_scale=args.time_scale),
        acquisition=dataclasses.replace(cfg.acquisition, sweep_deg=args.sweep_deg),
    )
    tmp = None
    out = args.out
    if out is None:
        tmp = Path(tempfile.mkdtemp(prefix="labrig-bench-acquire-"))
        out = tmp / "sweep"
    expected = frame_count(cfg.acquisition.sweep_deg, cfg.acquisition.step_deg)
    t0 = time.perf_counter()
    summary = Acquisition(cfg, out).run()
    wall = time.perf_counter() - t0

    s = open_session(out)
    truth = read_truth(out)
    f = s.frames
    tf = truth.frames.set_index("index").loc[f["index"]]
    d_ang = (f["angle_deg"].to_numpy() - tf["angle_deg"].to_numpy() + 180.0) % 360.0 - 180.0
    T_gt, valid = session_ground_truth(s, truth.transform("T_support_cam"),
                                       load_target(cfg.target).T_target_model)
    _, T_true = truth.T_cam_model()
    dpos = np.array([np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(T_gt, T_true, strict=True)])
    drot = np.degrees([g.rotation_error_rad(a, b) for a, b in zip(T_gt, T_true, strict=True)])
    dpos, drot = dpos[valid], drot[valid]
    rep = validate_session(out)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")

    print(f"simulated sweep: {cfg.acquisition.sweep_deg:g} deg at {cfg.acquisition.speed_deg_s} "
          f"deg/s, step {cfg.acquisition.step_deg} deg, time scale {args.time_scale:g}")
    print(f"{'quantity':<44}{'value':>14}   reference / target")
    print(f"{'frames taken / expected':<44}{f'{len(f)} / {expected}':>14}   429 for 360 deg "
          "(paper: 475 images)")
    print(f"{'session status':<44}{summary.status:>14}   complete")
    print(f"{'session validation':<44}{('valid' if rep.ok else 'INVALID'):>14}   valid")
    print(f"{'stage angle at exposure: RMS error (deg)':<44}{rms(d_ang):>14.4f}")
    print(f"{'stage angle at exposure: max error (deg)':<44}{np.max(np.abs(d_ang)):>14.4f}")
    print(f"{'frames with both mocap poses valid':<44}{int(valid.sum()):>14d}")
    print(f"{'GT pose position: RMS error (mm)':<44}{1000 * rms(dpos):>14.3f}   "
          "mocap noise 0.1 mm, 0.03 deg")
    print(f"{'GT pose position: max error (mm)':<44}{1000 * np.max(dpos):>14.3f}")
    print(f"{'GT pose rotation: RMS error (deg)':<44}{rms(drot):>14.4f}")
    print(f"{'GT pose rotation: max error (deg)':<44}{np.max(drot):>14.4f}")
    print(f"{'dropped camera frames':<44}{summary.dropped_frames:>14d}")
    print(f"{'wall time (s)':<44}{wall:>14.1f}   sweep takes "
          f"{cfg.acquisition.sweep_deg / cfg.acquisition.speed_deg_s:.0f} s at 1x")
    print(f"{'peak memory, max RSS (MiB)':<44}{peak_mb:>14.0f}")
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
