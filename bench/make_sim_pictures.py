"""Pictures of what the simulated ZED makes, for the documentation.

Writes, in ``docs/images/``:

* ``sim_target_montage.png``: the target at four stage angles (2 x 2), each a
  640 x 480 crop of the 1920 x 1080 left-eye frame at full resolution (the CubeSat
  is ~200 px across, as at 1630 mm on the rig), all effects on;
* ``sim_full_frame.png``: one whole left-eye frame, halved;
* ``sim_calibration.png``: the calibration scene (marker field), halved.

Run: ``python bench/make_sim_pictures.py [--seed 0] [--out docs/images]``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from _pictures import crop, label, picture_args, reference_world  # bench/ is the script's folder

from drivers.world import SimWorld


def at_angle(world: SimWorld, angle_deg: float) -> float:
    """Turn the stage to ``angle_deg`` (mechanical) and return a time when it is there, turning on slowly."""
    stage = world.stage
    offset = world.stage_angle_rad() - stage.state()[0]
    end = stage.move_to(math.radians(angle_deg) - offset)
    world.clock.t = end + 0.5
    stage.move_velocity(math.radians(1.5))  # the sweep's speed, so the frames have its blur
    return world.clock.now() + 0.2


def main(argv: list[str] | None = None) -> None:
    args, out = picture_args(__doc__, argv)
    world, renderer = reference_world(args.seed)
    tiles = []
    full = None
    for k, angle in enumerate((0.0, 75.0, 160.0, 250.0)):
        t = at_angle(world, angle)
        eye = renderer.render_eye(renderer.snapshot(t, counter=k + 1))
        centre = renderer.camera.project(renderer.T_cam_built(renderer.snapshot(t))[:3, 3][None])[0]
        tiles.append(label(crop(eye.image, centre).copy(), f"stage {angle:.0f} deg"))
        if full is None:
            full = eye.image
    montage = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
    cv2.imwrite(str(out / "sim_target_montage.png"), montage)
    cv2.imwrite(str(out / "sim_full_frame.png"), cv2.resize(full, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
    t = world.clock.now() + 1.0
    cal = renderer.render_eye(renderer.snapshot(t, counter=99, scene="calibration"))
    cv2.imwrite(str(out / "sim_calibration.png"),
                cv2.resize(cal.image, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
    for name in ("sim_target_montage.png", "sim_full_frame.png", "sim_calibration.png"):
        print(out / name)


if __name__ == "__main__":
    main()
