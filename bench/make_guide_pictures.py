"""Pictures of the simulated rig for the operator guide (docs/operator-guide.md).

Writes, in ``docs/images/``:

* ``guide_rig_layout.png``: the rig seen from above and from the side, drawn from the
  simulated lab's geometry (the reference set-up): the stage, the target's long
  axis tilted from the rotation axis, the camera on its tracked support 1630 mm
  away, the calibration marker field, the mocap world axes;
* ``guide_target_markers.png``: the target as the camera sees it, with its five
  mocap markers named as in ``targets/cubesat_2u.yaml``;
* ``guide_calibration_views.png``: the calibration plan's first four views of the marker
  field (2 x 2, halved), as a calibration session records them, each labelled with what
  the operator is asked for.

Run: ``python bench/make_guide_pictures.py [--seed 0] [--out docs/images]``.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _pictures import label, picture_args, reference_world  # noqa: E402 - bench/ is the script's folder

from drivers.camera.sim import SimRenderer  # noqa: E402
from drivers.world import SimWorld  # noqa: E402
from rigcore import geometry as g  # noqa: E402
from rigcore import viewplan  # noqa: E402


def layout(world: SimWorld, path: Path) -> None:
    """Top and side views of the rig (mm), from the world's geometry."""
    G = world.geometry
    T_world_target = world.T_world_target(0.0)
    T_world_cam = G.T_world_support @ G.T_support_cam
    stage_w = G.T_world_stage[:3, 3]
    target_w = T_world_target[:3, 3]
    long_axis = T_world_target[:3, :3] @ world.target_nominal.T_target_model[:3, 2]
    cam_w = T_world_cam[:3, 3]
    view = T_world_cam[:3, 2]
    sup_w = G.T_world_support[:3, 3]
    field_w = G.marker_field_world
    mm = 1000.0
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    for ax, (i, j), title in ((axes[0], (0, 1), "from above (world x, y)"),
                              (axes[1], (1, 2), "from the side (world y, z)")):
        ax.set_title(title)
        ax.scatter(field_w[:, i] * mm, field_w[:, j] * mm, s=14, c="tab:orange",
                   label="calibration markers (fixed)")
        ax.scatter([stage_w[i] * mm], [stage_w[j] * mm], s=300, marker="s", c="0.4",
                   label="rotary stage (platter)")
        a = target_w - 0.12 * long_axis
        b = target_w + 0.12 * long_axis
        ax.plot([a[i] * mm, b[i] * mm], [a[j] * mm, b[j] * mm], lw=6, c="tab:blue",
                label="2U CubeSat (long axis)")
        if j == 2:
            ax.plot([stage_w[i] * mm] * 2, [stage_w[j] * mm, stage_w[j] * mm + 500], ls=":",
                    c="0.3", label="rotation axis")
        ax.scatter([cam_w[i] * mm], [cam_w[j] * mm], s=120, marker="^", c="tab:green",
                   label="ZED (left eye)")
        ax.annotate("", xy=((cam_w + 0.35 * view)[i] * mm, (cam_w + 0.35 * view)[j] * mm),
                    xytext=(cam_w[i] * mm, cam_w[j] * mm),
                    arrowprops=dict(arrowstyle="->", color="tab:green"))
        ax.scatter([sup_w[i] * mm], [sup_w[j] * mm], s=40, marker="x", c="k",
                   label="camera support (tracked)")
        d = np.linalg.norm(cam_w - target_w) * mm
        mid = 0.5 * (cam_w + target_w)
        ax.text(mid[i] * mm + 30, mid[j] * mm + 30, f"{d:.0f} mm", fontsize=9)
        ax.set_xlabel(f"{'xyz'[i]} (mm)")
        ax.set_ylabel(f"{'xyz'[j]} (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    tilt = math.degrees(math.acos(abs(float(long_axis @ [0.0, 0.0, 1.0]))))
    axes[1].text(target_w[1] * mm - 900, target_w[2] * mm + 250,
                 f"long axis {tilt:.0f} deg from the rotation axis", fontsize=9)
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=9, frameon=False)
    fig.suptitle("The simulated rig (reference set-up); the mocap world frame is z up")
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def target_markers(world: SimWorld, renderer: SimRenderer, path: Path) -> None:
    """A crop of the target with its mocap markers named."""
    t = 0.5
    snap = renderer.snapshot(t, counter=1)
    eye = renderer.render_eye(snap).image.copy()
    T_cam_target = g.invert(world.geometry.T_world_support @ world.geometry.T_support_cam) \
        @ world.T_world_target(t)
    tgt = world.target_as_built
    uv = renderer.camera.project(g.transform_points(T_cam_target, tgt.markers_target))
    centre = renderer.camera.project(T_cam_target[:3, 3][None])[0]
    w, h = 480, 360
    u0 = int(np.clip(centre[0] - w / 2, 0, eye.shape[1] - w))
    v0 = int(np.clip(centre[1] - h / 2, 0, eye.shape[0] - h))
    crop = np.ascontiguousarray(eye[v0:v0 + h, u0:u0 + w])
    crop = cv2.resize(crop, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    # a marker faces the camera when its post (base -> sphere) points towards it
    R_cam_model = (T_cam_target @ tgt.T_target_model)[:3, :3]
    pos_cam = g.transform_points(T_cam_target, tgt.markers_target)
    for k, ((u, v), m) in enumerate(zip(uv, world.target_nominal.spec.markers.markers,
                                        strict=True)):
        post = R_cam_model @ (np.subtract(m.position_mm, m.post_base_mm))
        seen = float(post @ -pos_cam[k]) > 0
        p = (int(2 * (u - u0)), int(2 * (v - v0)))
        cv2.circle(crop, p, 18, (0, 200, 255) if seen else (120, 120, 120), 2, cv2.LINE_AA)
        label(crop, m.name + ("" if seen else " (behind)"), (p[0] + 20, p[1] - 12), 0.8)
    cv2.rectangle(crop, (0, crop.shape[0] - 40), (crop.shape[1], crop.shape[0]), (0, 0, 0), -1)
    label(crop, "target markers m1..m5 (targets/cubesat_2u.yaml), 2x zoom",
          (12, crop.shape[0] - 12), 0.7)
    cv2.imwrite(str(path), crop)


def calibration_views(world: SimWorld, renderer: SimRenderer, path: Path) -> None:
    """The first four views of the calibration plan (:mod:`rigcore.viewplan`)."""
    tiles = []
    plan = viewplan.calibration_views(4)
    for k, pose in enumerate(world.calibration_support_poses(4)):
        t = 10.0 + k
        world.move_support(pose, at_s=t - 0.5)
        img = renderer.render_eye(renderer.snapshot(t, counter=10 + k, scene="calibration")).image
        img = cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        parts = plan[k].instruction().split(", ")
        label(img, f"view {k + 1}: " + ", ".join(parts[:2]), scale=0.6)
        if parts[2:]:  # the direction and the roll, on a second line
            label(img, ", ".join(parts[2:]), (12, 56), scale=0.6)
        tiles.append(img)
    cv2.imwrite(str(path), np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])]))


def main(argv: list[str] | None = None) -> None:
    args, out = picture_args(__doc__, argv)
    world, renderer = reference_world(args.seed)
    layout(world, out / "guide_rig_layout.png")
    target_markers(world, renderer, out / "guide_target_markers.png")
    calibration_views(world, renderer, out / "guide_calibration_views.png")
    for name in ("guide_rig_layout.png", "guide_target_markers.png", "guide_calibration_views.png"):
        print(out / name)


if __name__ == "__main__":
    main()
