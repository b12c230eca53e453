"""Debug images of the SVD initializer, as in the reference paper's Fig. 2b.

Three BGR uint8 pictures of the ROI crop of the undistorted image: the line segments of
both streams (WGE red, Sobel green, merged blue), the matched groups of the winning
hypothesis (one colour per group, its points as dots), and the model's visible edges
drawn at the estimate (body yellow, antennas magenta).

References
----------
Chiodini et al., Fig. 2b ("the detected lines, the couple of polygonal triad and antennas
that produce the optimal solution and the model projected on the image").
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.edges import project_pinhole
from poseinit.svd.features import FeatureResult
from poseinit.svd.hypotheses import Hypothesis
from poseinit.svd.model import SvdModel
from poseinit.svd.preprocess import Preprocessed
from poseinit.svd.segments import Segments
from rigcore.optics import CameraModel

_COLOURS = [(0, 200, 255), (255, 120, 0), (0, 255, 120), (200, 0, 255), (255, 255, 0),
            (0, 120, 255), (120, 255, 255)]


def _base(pre: Preprocessed) -> NDArray[np.uint8]:
    u0, v0, w, h = pre.box
    g = np.clip(pre.gray[v0:v0 + h, u0:u0 + w], 0, 255).astype(np.uint8)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)


def _pt(p, off) -> tuple[int, int]:
    return int(round(p[0] - off[0])), int(round(p[1] - off[1]))


def _draw_segments(img: NDArray[np.uint8], segs: Segments, off, colour, thickness=1) -> None:
    for e in segs.ends:
        cv2.line(img, _pt(e[0], off), _pt(e[1], off), colour, thickness, cv2.LINE_AA)


def draw_streams(pre: Preprocessed, feats: FeatureResult) -> NDArray[np.uint8]:
    """Both streams' segments and the merged ones over the crop."""
    img = _base(pre)
    off = pre.box[:2]
    _draw_segments(img, feats.wge, off, (0, 0, 255))
    _draw_segments(img, feats.sobel, off, (0, 255, 0))
    _draw_segments(img, feats.merged, off, (255, 0, 0))
    return img


def draw_groups(pre: Preprocessed, hyp: Hypothesis) -> NDArray[np.uint8]:
    """The matched groups of a hypothesis: their points joined in order, labelled."""
    img = _base(pre)
    off = pre.box[:2]
    for i, m in enumerate(hyp.matches):
        c = _COLOURS[i % len(_COLOURS)]
        P = m.image.points
        for a, b in zip(P[:-1], P[1:], strict=True):
            cv2.line(img, _pt(a, off), _pt(b, off), c, 2, cv2.LINE_AA)
        for p in P:
            cv2.circle(img, _pt(p, off), 3, c, -1, cv2.LINE_AA)
        cv2.putText(img, m.image.kind, _pt(P[0], off), cv2.FONT_HERSHEY_SIMPLEX, 0.4, c, 1,
                    cv2.LINE_AA)
    return img


def draw_model(pre: Preprocessed, model: SvdModel, camera: CameraModel,
               T_cam_model: NDArray[np.float64]) -> NDArray[np.uint8]:
    """The model's visible wireframe segments at ``T_cam_model`` over the crop."""
    img = _base(pre)
    off = pre.box[:2]
    R, t = T_cam_model[:3, :3], T_cam_model[:3, 3]
    face = model.facing(R, t)
    for i in np.nonzero(model.used & face)[0]:
        uv = project_pinhole(model.segments[i] @ R.T + t, camera)
        if not np.all(np.isfinite(uv)):
            continue
        c = (255, 0, 255) if model.is_antenna[i] else (0, 255, 255)
        cv2.line(img, _pt(uv[0], off), _pt(uv[1], off), c, 1, cv2.LINE_AA)
    return img
