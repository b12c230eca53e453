"""Debug images of the silhouette initializer (drawn only when asked for).

All images are uint8 BGR: the undistorted image with the ROI, the silhouette, the matched
contour samples and the model at the estimated pose drawn over it. Pure OpenCV drawing:
nothing is written to disk here.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from rigcore import geometry as g
from rigcore.optics import CameraModel

__all__ = ["to_bgr8", "draw_roi", "draw_silhouette", "draw_matches", "draw_model"]

Box = tuple[int, int, int, int]
_SHIFT = 2  # sub-pixel drawing: coordinates are multiplied by 2**_SHIFT


def to_bgr8(gray: NDArray, gain: float | None = None) -> NDArray[np.uint8]:
    """A grey float or uint8 image as BGR uint8, stretched so that dark scenes are visible."""
    gimg = np.asarray(gray, dtype=np.float32)
    if gain is None:
        hi = float(np.percentile(gimg[::4, ::4], 99.5)) if gimg.size else 1.0
        gain = 255.0 / max(hi, 1.0)
    u8 = np.clip(gimg * gain, 0, 255).astype(np.uint8)
    return cv2.cvtColor(u8, cv2.COLOR_GRAY2BGR)


def _pts(p: NDArray, origin: tuple[int, int]) -> NDArray[np.int32]:
    q = (np.asarray(p, dtype=float) - origin) * (1 << _SHIFT)
    return np.round(q).astype(np.int32).reshape(-1, 1, 2)


def draw_roi(gray: NDArray, box: Box | None, candidates: list[Box] = (),
             scale: float = 0.5) -> NDArray[np.uint8]:
    """The whole image (scaled) with the ROI (green) and the other candidates (yellow)."""
    img = to_bgr8(gray)
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    for b in list(candidates)[1:]:
        u0, v0, w, h = (int(round(x * scale)) for x in b)
        cv2.rectangle(img, (u0, v0), (u0 + w, v0 + h), (0, 220, 220), 1)
    if box is not None:
        u0, v0, w, h = (int(round(x * scale)) for x in box)
        cv2.rectangle(img, (u0, v0), (u0 + w, v0 + h), (0, 255, 0), 2)
    return img


def _crop(gray: NDArray, box: Box) -> NDArray[np.uint8]:
    u0, v0, w, h = box
    return to_bgr8(np.asarray(gray)[v0:v0 + h, u0:u0 + w])


def draw_silhouette(gray: NDArray, box: Box, mask: NDArray | None,
                    edges: NDArray | None) -> NDArray[np.uint8]:
    """The ROI with the silhouette tinted (blue) and its sub-pixel edge contour (red)."""
    img = _crop(gray, box)
    if mask is not None:
        tint = img.copy()
        tint[mask] = (0.5 * tint[mask] + [120, 40, 0]).astype(np.uint8)
        img = tint
    if edges is not None and len(edges):
        cv2.polylines(img, [_pts(edges, box[:2])], True, (0, 0, 255), 1, cv2.LINE_AA, _SHIFT)
    return img


def draw_matches(gray: NDArray, box: Box, measured: NDArray, matched: NDArray,
                 inliers: NDArray | None = None) -> NDArray[np.uint8]:
    """Measured samples (circles) joined to the matched view samples (brought into the
    image by the hypothesis' similarity); green for resection inliers, red otherwise."""
    img = _crop(gray, box)
    inl = np.ones(len(measured), dtype=bool) if inliers is None else np.asarray(inliers)
    for a, b, ok in zip(_pts(measured, box[:2]), _pts(matched, box[:2]), inl, strict=True):
        col = (0, 200, 0) if ok else (0, 0, 230)
        cv2.line(img, tuple(a[0]), tuple(b[0]), col, 1, cv2.LINE_AA, _SHIFT)
        cv2.circle(img, tuple(a[0]), 2 << _SHIFT, col, 1, cv2.LINE_AA, _SHIFT)
    return img


def draw_model(gray: NDArray, box: Box, camera: CameraModel, T_cam_model: NDArray,
               segments: NDArray, rendered_edges: NDArray | None) -> NDArray[np.uint8]:
    """The model at the estimate: its rendered silhouette contour (green) and wireframe
    segments (cyan) over the ROI (``camera`` is the undistorted image's pinhole camera)."""
    img = _crop(gray, box)
    if rendered_edges is not None and len(rendered_edges):
        cv2.polylines(img, [_pts(rendered_edges, box[:2])], True, (0, 230, 0), 1, cv2.LINE_AA,
                      _SHIFT)
    if len(segments):
        P = g.transform_points(T_cam_model, np.asarray(segments).reshape(-1, 3))
        if np.all(P[:, 2] > 0):
            uv = camera.project(P, distort=False).reshape(-1, 2, 2)
            for s in uv:
                a, b = _pts(s, box[:2])
                cv2.line(img, tuple(a[0]), tuple(b[0]), (230, 230, 0), 1, cv2.LINE_AA, _SHIFT)
    return img
