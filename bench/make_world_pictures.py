"""Pictures of the simulated world's variations (the ``simulation:`` keys), for the README.

Each picture is a row of tiles, each tile a crop of the 1920 x 1080 left-eye frame of the
simulated ZED (full resolution unless said), the same stage angle, one key changed from
the defaults at a time; the label says which. Written in ``docs/images/``:

* ``world_lighting.png``: ``lighting: lamp | sun | dim``, and the lamp moved
  (``lamp_azimuth_deg: -60``, ``lamp_elevation_deg: 30``) and at double power
  (``lamp_power: 2``);
* ``world_background.png``: ``background: clutter | curtain | wall`` (frames halved);
* ``world_exposure.png``: ``exposure_ev: -1.5 | 0 | +1.5``;
* ``world_geometry.png``: ``target_distance_mm: 1200 | 1630 | 2500``,
  ``axis_tilt_deg: 0`` and ``camera_elevation_deg: 20``.

Every world is seeded (``--seed``, default 0): the same seed gives the same pictures.

Run: ``python bench/make_world_pictures.py [--seed 0] [--angle 40] [--out docs/images]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np

_HERE = Path(__file__).resolve().parent

from drivers.camera.sim import SimCameraSettings, SimRenderer, look_from_simulation  # noqa: E402
from drivers.world import ManualClock, SimWorld  # noqa: E402
from rigcore.config import RigConfig, SimulationConfig  # noqa: E402


def render(sim: SimulationConfig, angle_deg: float) -> tuple[np.ndarray, tuple[float, float]]:
    """The left-eye frame of the world ``sim`` at stage angle ``angle_deg``, and the
    target's centre in it (pixels)."""
    world = SimWorld.from_config(RigConfig(simulation=sim), clock=ManualClock(0.0))
    renderer = SimRenderer(world, SimCameraSettings(look=look_from_simulation(sim), seed=sim.seed))
    stage = world.stage
    offset = world.stage_angle_rad() - stage.state()[0]
    end = stage.move_to(math.radians(angle_deg) - offset)
    world.clock.t = end + 0.5
    stage.move_velocity(math.radians(1.5))  # the sweep's speed, so the frame has its blur
    t = world.clock.now() + 0.2
    snap = renderer.snapshot(t, counter=1)
    eye = renderer.render_eye(snap)
    centre = renderer.camera.project(renderer.T_cam_built(snap)[:3, 3][None])[0]
    return eye.image, (float(centre[0]), float(centre[1]))


def crop(img: np.ndarray, centre_uv: tuple[float, float], w: int, h: int) -> np.ndarray:
    H, W = img.shape[:2]
    u0 = int(np.clip(centre_uv[0] - w / 2, 0, W - w))
    v0 = int(np.clip(centre_uv[1] - h / 2, 0, H - h))
    return img[v0:v0 + h, u0:u0 + w]


def label(img: np.ndarray, text: str) -> np.ndarray:
    out = np.ascontiguousarray(img)
    for colour, thick in (((0, 0, 0), 4), ((235, 235, 235), 1)):
        cv2.putText(out, text, (10, 26), cv2.FONT_HERSHEY_SIMPLEX, 0.65, colour, thick, cv2.LINE_AA)
    return out


def row(base: SimulationConfig, variants: list[tuple[str, dict]], angle: float,
        w: int = 420, h: int = 360, scale: float = 1.0) -> np.ndarray:
    """Tiles of ``base`` with each variant's keys changed, side by side."""
    tiles = []
    for text, keys in variants:
        img, c = render(dataclasses.replace(base, **keys), angle)
        if scale != 1.0:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            tile = img
        else:
            tile = crop(img, c, w, h)
        tiles.append(label(tile.copy(), text))
    return np.hstack(tiles)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--angle", type=float, default=40.0, help="stage angle, deg")
    ap.add_argument("--out", default=str(_HERE.parent / "docs" / "images"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = SimulationConfig(seed=args.seed)
    pictures = {
        "world_lighting.png": row(base, [
            ("lighting: lamp", {}), ("lighting: sun", {"lighting": "sun"}),
            ("lighting: dim", {"lighting": "dim"}),
            ("lamp_azimuth_deg: -60, elevation 30", {"lamp_azimuth_deg": -60.0, "lamp_elevation_deg": 30.0}),
            ("lamp_power: 2", {"lamp_power": 2.0})], args.angle),
        "world_background.png": row(base, [
            ("background: clutter", {}), ("background: curtain", {"background": "curtain"}),
            ("background: wall", {"background": "wall"})], args.angle, scale=0.4),
        "world_exposure.png": row(base, [
            ("exposure_ev: -1.5", {"exposure_ev": -1.5}), ("exposure_ev: 0", {}),
            ("exposure_ev: +1.5", {"exposure_ev": 1.5})], args.angle),
        "world_geometry.png": row(base, [
            ("target_distance_mm: 1200", {"target_distance_mm": 1200.0}),
            ("target_distance_mm: 1630", {}),
            ("target_distance_mm: 2500", {"target_distance_mm": 2500.0}),
            ("axis_tilt_deg: 0", {"axis_tilt_deg": 0.0}),
            ("camera_elevation_deg: 20", {"camera_elevation_deg": 20.0})], args.angle),
    }
    for name, img in pictures.items():
        cv2.imwrite(str(out / name), img)
        print(out / name)


if __name__ == "__main__":
    main()
