"""Synthetic camera images of the target at a known pose, for tests and benchmarks.

A stand-in for the simulated camera (``drivers/camera/sim.py``) that the silhouette tests
can run without the simulated world: the (as-built) target is rasterized with
:func:`rigcore.render.render` (pinhole, supersampled 2 x 2 for anti-aliased edges) and
distorted through the full camera model (each output pixel samples where its undistorted
ray lands), shaded with a per-material albedo under a
directional lamp (diffuse plus ambient), laid over a dim cluttered lab background, blurred,
vignetted, noised and quantised to 8 bits.

Pure numpy/OpenCV: no files. The pose and the camera are the caller's truth; the image is
what an initializer gets.

Pixels are ``(u, v)`` = (column, row), pixel centres at integer coordinates; images are
indexed ``[row, col]``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.render import render

__all__ = ["SceneStyle", "lab_background", "render_target_image", "MATERIAL_ALBEDO"]

#: albedo (0..1) of the target's materials; unknown materials get ``default``
MATERIAL_ALBEDO = {
    "solar_panel": 0.30,
    "rail": 0.70,
    "end_plate": 0.55,
    "antenna": 0.85,
    "structure": 0.35,
    "marker": 0.95,
    "default": 0.5,
}


@dataclass(frozen=True)
class SceneStyle:
    """How a synthetic image looks.

    Attributes
    ----------
    background_level : mean background brightness (DN, 8-bit scale).
    clutter : number of clutter objects (furniture, cables) in the background.
    lamp_dir_cam : direction the lamp light travels, camera frame (normalised inside).
    lamp_dn : brightness of a white surface facing the lamp (DN).
    ambient : ambient light, fraction of ``lamp_dn``.
    blur_sigma_px : Gaussian point-spread function, pixels.
    noise_sigma_dn : sensor noise, DN.
    vignetting : relative brightness loss at the image corners.
    """

    background_level: float = 18.0
    clutter: int = 30
    lamp_dir_cam: tuple[float, float, float] = (0.45, 0.35, 1.0)
    lamp_dn: float = 230.0
    ambient: float = 0.18
    blur_sigma_px: float = 0.7
    noise_sigma_dn: float = 2.0
    vignetting: float = 0.25


def lab_background(height: int, width: int, rng: np.random.Generator | int | None = None,
                   level: float = 18.0, clutter: int = 30) -> NDArray[np.float32]:
    """A dim lab scene (H, W) float32 DN: smooth illumination, dark furniture, cables, posts."""
    r = np.random.default_rng(rng)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    gx, gy = r.uniform(-8, 8, 2)
    img = (level + gx * (xx / width - 0.5) + gy * (yy / height - 0.5)).astype(np.float32)
    s = max(height, width) / 1920.0
    for _ in range(clutter):
        kind = r.random()
        if kind < 0.5:  # furniture: dark polygons, a little brighter or darker than the wall
            c = r.uniform([0, 0], [width, height])
            pts = (c + r.normal(0, 150 * s, (4, 2))).astype(np.int32)
            cv2.fillConvexPoly(img, pts, float(level + r.uniform(-10, 30)), cv2.LINE_AA)
        elif kind < 0.85:  # cables and edges
            p1 = r.uniform([0, 0], [width, height])
            p2 = p1 + r.normal(0, 350 * s, 2)
            cv2.line(img, (int(p1[0]), int(p1[1])), (int(p2[0]), int(p2[1])),
                     float(level + r.uniform(5, 60)), int(r.integers(1, 5)), cv2.LINE_AA)
        else:  # a few brighter objects far from everything (a monitor, a label)
            c = r.uniform([0, 0], [width, height]).astype(int)
            wh = (r.uniform(10, 80, 2) * s).astype(int)
            cv2.rectangle(img, (int(c[0]), int(c[1])), (int(c[0] + wh[0]), int(c[1] + wh[1])),
                          float(level + r.uniform(40, 110)), -1)
    return img


def _target_layer(V, F, fm, materials, T, P, camera: CameraModel, st: SceneStyle):
    """The target's coverage and shading over its box of the distorted image.

    Rendered (z-buffer) at twice the resolution with the pinhole camera, averaged over
    2 x 2 blocks (anti-aliased edges, as a sensor integrates over its pixels), then
    distorted: each distorted pixel of the box samples the pinhole layer where its
    undistorted ray lands (the camera model's exact inverse, computed for the box only).
    """
    W, H = camera.size
    uv_d = camera.project(P)  # distorted: where the target lands in the output
    lo = np.maximum(np.floor(np.nanmin(uv_d, axis=0)).astype(int) - 4, 0)
    hi = np.minimum(np.ceil(np.nanmax(uv_d, axis=0)).astype(int) + 4, [W - 1, H - 1])
    if np.any(hi < lo):
        return None
    pin = camera.without_distortion()
    uv_p = pin.project(P, distort=False)
    plo = np.floor(uv_p.min(axis=0)).astype(int) - 4
    phi = np.ceil(uv_p.max(axis=0)).astype(int) + 4
    # the pinhole layer may extend beyond the image: render it in its own frame
    pw, ph = int(phi[0] - plo[0] + 1), int(phi[1] - plo[1] + 1)
    cam2 = replace(pin, cx=2 * (pin.cx - plo[0]) + 0.5, cy=2 * (pin.cy - plo[1]) + 0.5,
                   fx=2 * pin.fx, fy=2 * pin.fy, width=2 * pw, height=2 * ph)
    res = render(V, F, T, cam2, outputs=("face_id", "normal"), distort=False)
    albedo = np.array([MATERIAL_ALBEDO.get(m, MATERIAL_ALBEDO["default"]) for m in materials]
                      + [0.0], dtype=np.float32)
    fid = res.face_id
    a = albedo[np.where(fid >= 0, fm[np.maximum(fid, 0)], len(materials))]
    light = -np.asarray(st.lamp_dir_cam, dtype=np.float32)
    light /= np.linalg.norm(light)
    lam = np.clip(res.normal @ light, 0.0, None)
    shade = (a * st.lamp_dn * (st.ambient + (1 - st.ambient) * lam)).astype(np.float32)
    cov = res.mask.astype(np.float32)
    cov = cov.reshape(ph, 2, pw, 2).mean(axis=(1, 3))
    shade = shade.reshape(ph, 2, pw, 2).sum(axis=(1, 3)) / 4.0
    # distort: output pixel (u, v) of the box looks up the pinhole layer
    uu, vv = np.meshgrid(np.arange(lo[0], hi[0] + 1, dtype=float),
                         np.arange(lo[1], hi[1] + 1, dtype=float))
    xy = camera.normalize(np.column_stack([uu.ravel(), vv.ravel()]))
    mx = (pin.fx * xy[:, 0] + pin.cx - plo[0]).reshape(uu.shape).astype(np.float32)
    my = (pin.fy * xy[:, 1] + pin.cy - plo[1]).reshape(uu.shape).astype(np.float32)
    cov_d = cv2.remap(cov, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    shade_d = cv2.remap(shade, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return (int(lo[0]), int(lo[1])), cov_d, shade_d


def render_target_image(
    vertices: ArrayLike,
    faces: ArrayLike,
    face_material: ArrayLike,
    materials: tuple[str, ...],
    T_cam_model: ArrayLike,
    camera: CameraModel,
    rng: np.random.Generator | int | None = None,
    style: SceneStyle | None = None,
    *,
    background: NDArray | None = None,
    color: bool = False,
) -> NDArray[np.uint8]:
    """A synthetic 8-bit camera image of a mesh at ``T_cam_model``.

    Parameters
    ----------
    vertices, faces, face_material, materials : the mesh (model frame, metres) and its
        materials, e.g. from a :class:`rigcore.target.TargetModel` (``as_built`` for the
        physical mock-up).
    T_cam_model : (4, 4) pose of the model in the camera frame.
    camera : the camera; the image is distorted by its lens model.
    rng : seed or generator of the background and the noise.
    style : look of the scene (:class:`SceneStyle`).
    background : (H, W) float DN to draw over instead of :func:`lab_background`.
    color : return BGR (H, W, 3) (grey copied to three channels, slightly tinted) instead
        of grey (H, W).
    """
    st = style or SceneStyle()
    r = np.random.default_rng(rng)
    W, H = camera.size
    img = (lab_background(H, W, r, st.background_level, st.clutter) if background is None
           else np.array(background, dtype=np.float32))
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces)
    fm = np.asarray(face_material)
    T = np.asarray(T_cam_model, dtype=float)
    P = g.transform_points(T, V)
    if np.all(P[:, 2] > 1e-3):
        layer = _target_layer(V, F, fm, materials, T, P, camera, st)
        if layer is not None:
            (u0, v0), cov, shade = layer
            h, w = cov.shape
            sub = img[v0:v0 + h, u0:u0 + w]
            sub[:] = sub * (1.0 - cov) + shade
    if st.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), st.blur_sigma_px)
    if st.vignetting > 0:
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        rr2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
        img *= 1.0 - st.vignetting * rr2
    if st.noise_sigma_dn > 0:
        img += r.normal(0.0, st.noise_sigma_dn, img.shape).astype(np.float32)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if color:
        out = np.dstack([out, np.clip(out * 0.97, 0, 255).astype(np.uint8),
                         np.clip(out * 1.03, 0, 255).astype(np.uint8)])
    return out
