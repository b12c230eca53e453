"""What the documentation-picture scripts (``bench/make_*_pictures.py``) share: the command
line and the simulated world they draw, a crop around a point, a readable label."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from drivers.camera.sim import SimCameraSettings, SimRenderer
from drivers.world import ManualClock, SimWorld

#: where the pictures go by default
IMAGES_DIR = Path(__file__).resolve().parents[1] / "docs" / "images"


def picture_args(doc: str, argv: list[str] | None = None,
                 extra: dict[str, dict] | None = None) -> tuple[argparse.Namespace, Path]:
    """``--seed`` and ``--out`` (and ``extra`` options: name -> add_argument keywords); the
    output folder, created."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    for name, kw in (extra or {}).items():
        ap.add_argument(name, **kw)
    ap.add_argument("--out", default=str(IMAGES_DIR))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return args, out


def reference_world(seed: int) -> tuple[SimWorld, SimRenderer]:
    """The reference simulated lab of ``seed`` on a manual clock, and its camera's renderer."""
    world = SimWorld.create(clock=ManualClock(0.0), seed=seed)
    return world, SimRenderer(world, SimCameraSettings(seed=seed))


def crop(img: np.ndarray, centre_uv: tuple[float, float], w: int = 640, h: int = 480) -> np.ndarray:
    """The ``w`` x ``h`` window of ``img`` centred on ``centre_uv`` (px), kept inside it (a view)."""
    H, W = img.shape[:2]
    u0 = int(np.clip(centre_uv[0] - w / 2, 0, W - w))
    v0 = int(np.clip(centre_uv[1] - h / 2, 0, H - h))
    return img[v0:v0 + h, u0:u0 + w]


def label(img: np.ndarray, text: str, at: tuple[int, int] = (12, 30), scale: float = 0.8) -> np.ndarray:
    """Draw ``text`` on ``img`` in place (dark outline, light fill: readable on any
    background) and return it."""
    for colour, thick in (((0, 0, 0), 4), ((235, 235, 235), 1)):
        cv2.putText(img, text, at, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)
    return img
