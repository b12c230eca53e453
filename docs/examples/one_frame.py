"""One frame of a session: run a pose initializer on it and draw its pose.

    python docs/examples/one_frame.py SESSION [--index 0] [--method svd|silhouette] [--out overlay.png]

Prints the estimate (or why there is none) and, when the session records a calibration
(``labrig process --calibration``) or one is given, its errors against the mocap ground
truth; writes the image with the nominal target's wireframe at the estimated pose (green)
and at the ground truth (blue).
"""

from __future__ import annotations

import argparse
import math

import cv2
import numpy as np

import labrig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session")
    ap.add_argument("--index", type=int, default=0, help="frame number")
    ap.add_argument("--method", default="svd", choices=["svd", "silhouette"])
    ap.add_argument("--calibration", default=None, help="calibration.yaml (default: recorded)")
    ap.add_argument("--out", default="overlay.png", help="the overlay image to write")
    a = ap.parse_args()

    s = labrig.open_session(a.session)
    row = s.frames.loc[s.frames["index"] == a.index].iloc[0]
    print(f"frame {a.index}: stage angle {row['angle_deg']:.2f} deg, image {row['image']}")
    r = labrig.estimate_frame(s, a.index, a.method)
    print(f"{a.method}: {labrig.pose_text(r.T_cam_model) if r.success else 'no pose: ' + r.reason}")
    image = labrig.overlay(s.image(a.index), s, r.T_cam_model, (0, 255, 0)) if r.success \
        else s.image(a.index)
    try:
        ev = labrig.evaluate_session(s.path, a.calibration, methods=[])
    except labrig.CalibrationError as e:
        print(f"no ground truth: {e}")
    else:
        k = int(np.flatnonzero(s.frames["index"].to_numpy() == a.index)[0])
        if ev.truth_valid[k]:
            T_true = ev.T_true[k]
            image = labrig.overlay(image, s, T_true, (255, 0, 0), thickness=1)
            if r.success:
                dt = np.linalg.norm(r.T_cam_model[:3, 3] - T_true[:3, 3])
                R = r.T_cam_model[:3, :3].T @ T_true[:3, :3]
                dr = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))
                print(f"error against the ground truth: {dt * 100:.2f} cm, {dr:.2f} deg")
    cv2.imwrite(a.out, image)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
