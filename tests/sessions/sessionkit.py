"""Helpers of the session-format tests: plausible rows and images, written with the real writer."""

from __future__ import annotations

import numpy as np

from rigcore import geometry as g
from rigcore.optics import CameraModel
from sessions import SessionWriter

W, H = 32, 24
CAMERA = CameraModel(fx=40.0, fy=40.0, cx=15.5, cy=11.5, width=W, height=H, k1=-0.1)


def pose_cols(prefix: str, T: np.ndarray) -> dict[str, float]:
    t, q = g.to_quat_xyzw(T)
    p = f"{prefix}_" if prefix else ""
    names = ["x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"]
    return {p + n: float(v) for n, v in zip(names, [*t, *q], strict=True)}


def frame_row(k: int, rel: str = "", rng: np.random.Generator | None = None) -> dict:
    """A plausible frame row: the stage turning 0.84 deg per frame, both bodies tracked."""
    r = np.random.default_rng(k) if rng is None else rng
    T_wt = g.from_rotvec(r.normal(0, 1, 3), r.normal(0, 0.1, 3) + [0, 0, 1.0])
    T_ws = g.from_rotvec(r.normal(0, 0.1, 3), [1.6, 0.0, 1.0])
    return {
        "index": k,
        "nominal_angle_deg": 0.84 * k,
        "angle_deg": 0.84 * k + 0.003,
        "trigger_host_time_s": 100.0 + 0.56 * k,
        "exposure_host_time_s": 100.0 + 0.56 * k + 0.017,
        "camera_frame_counter": 17 * k,
        "image": rel,
        **pose_cols("target", T_wt),
        "target_valid": True,
        **pose_cols("support", T_ws),
        "support_valid": True,
        "flags": "dropped_frames" if k == 2 else "",
    }


def image_for(k: int) -> np.ndarray:
    return np.random.default_rng(1000 + k).integers(0, 256, (H, W), dtype=np.uint8)


def write_frames(w: SessionWriter, indices, streams: bool = True) -> None:
    stage = w.stream("stage") if streams else None
    mocap = w.stream("mocap") if streams else None
    for k in indices:
        rel = w.write_image(k, image_for(k))
        row = frame_row(k, rel)
        w.append_frame(row)
        if streams:
            t = row["trigger_host_time_s"]
            stage.append({"host_time_s": t, "position_deg": row["angle_deg"], "velocity_deg_s": 1.5,
                          "moving": True, "homed": True})
            for body, prefix in (("cubesat", "target"), ("camera_support", "support")):
                pose = {n[len(prefix) + 1:]: v for n, v in row.items() if n.startswith(prefix + "_")
                        and n != f"{prefix}_valid"}
                mocap.append({"host_time_s": t, "server_time_s": t - 99.0, "frame_number": 10 * k,
                              "body": body, **pose, "mean_error_m": 2e-4, "tracked": True})


