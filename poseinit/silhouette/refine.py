"""The measured edges, the model's rendered silhouette, and how well one fits the other.

The pieces the verification stage (:mod:`poseinit.silhouette.wireframe`) and the final
quality signals share:

* :class:`MeasuredEdges`: the image's thin edges in the ROI (sub-pixel points and their
  gradient directions) with a k-d tree, and the measured silhouette;
* :func:`pair_edges`: each predicted edge point paired with the nearest image edge whose
  direction agrees, and the signed point-to-line distance along that edge's normal (the
  point-to-plane pairing of Chen and Medioni);
* :func:`render_contour`: the nominal model rendered at a pose (pinhole camera, depth
  buffer): its silhouette, outer contour, outward normals and the model point behind every
  contour pixel;
* :func:`score_pose`: quality without ground truth: the overlap (IoU) of the rendered and
  measured silhouettes, the oriented chamfer distance of the rendered contour to the image
  edges, and the contour support and coverage.

References
----------
Chen and Medioni, "Object Modelling by Registration of Multiple Range Images", Image and
Vision Computing 10(3), 1992 (point-to-plane pairing); Chiodini et al., Fig. 3c (rendered
vs measured silhouette).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from poseinit.edges import pair_edges
from poseinit.silhouette.contour import contour_normals, outer_contour
from poseinit.silhouette.database import rendered_silhouette
from rigcore import geometry as g
from rigcore.optics import CameraModel
from rigcore.render import render
from rigcore.target import TargetModel

__all__ = ["MeasuredEdges", "RenderedContour", "render_contour", "score_pose", "pair_edges"]

Box = tuple[int, int, int, int]


@dataclass
class MeasuredEdges:
    """What the model is aligned with, prepared once per image.

    Attributes
    ----------
    points : (N, 2) thin image edges in the ROI, sub-pixel, pixels
        (:func:`poseinit.silhouette.extract.thin_edges`).
    normals : (N, 2) their unit gradient directions (the sign, brighter side, is unknown
        for a silhouette: the target can be brighter or darker than what is behind it).
    mask : (h, w) bool measured silhouette over ``box``.
    box : ``(u0, v0, w, h)``.
    contour : (K, 2) the measured silhouette's sub-pixel edge contour.
    """

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    mask: NDArray[np.bool_]
    box: Box
    contour: NDArray[np.float64]
    tree: cKDTree = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.tree = cKDTree(self.points if len(self.points) else np.zeros((1, 2)) + 1e9)


@dataclass
class RenderedContour:
    """The model's silhouette at a pose: contour, normals, rim points, mask."""

    edges: NDArray[np.float64]  # (K, 2) contour pixels moved half a pixel out
    normals: NDArray[np.float64]  # (K, 2)
    points_model: NDArray[np.float64]  # (K, 3), NaN where no depth
    mask: NDArray[np.bool_]
    box: Box


def render_contour(model: TargetModel, T: NDArray, camera: CameraModel,
                   closing_px: int = 2, margin_px: int = 8) -> RenderedContour | None:
    """Render the model at T (pinhole) and take its silhouette's contour and rim points.

    None when the model is not (entirely) in front of the camera or sees nothing; contour
    points on the border of the image are dropped (the render is cut there).
    """
    W, H = camera.size
    P = g.transform_points(T, model.vertices)
    if np.any(P[:, 2] <= 1e-3):
        return None
    uv = camera.project(P, distort=False)
    lo = np.floor(uv.min(axis=0)).astype(int) - margin_px
    hi = np.ceil(uv.max(axis=0)).astype(int) + margin_px
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [W - 1, H - 1])
    if np.any(hi <= lo):
        return None
    box = (int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))
    res = render(model.vertices, model.faces, T, camera, outputs=("depth",), roi=box,
                 distort=False, cull_backfaces=model.closed)
    if not res.mask.any():
        return None
    sil = rendered_silhouette(res, closing_px)
    c = outer_contour(sil, offset=box[:2])
    if len(c) < 8:
        return None
    n = contour_normals(c)
    keep = (c[:, 0] > 0) & (c[:, 1] > 0) & (c[:, 0] < W - 1) & (c[:, 1] < H - 1)
    X = res.points_model(c)
    return RenderedContour(edges=(c + 0.5 * n)[keep], normals=n[keep], points_model=X[keep],
                           mask=sil, box=box)


def score_pose(rendered: RenderedContour, meas: MeasuredEdges, cap_px: float,
               agreement: float = 0.8) -> dict[str, float]:
    """Quality of a rendered silhouette against the image, without ground truth.

    Returns a dict: ``chamfer_px`` (mean over the rendered contour of the distance to the
    nearest parallel image edge, capped at ``cap_px``), ``support`` (fraction of the
    rendered contour with a parallel image edge within 1.5 px), ``iou`` (overlap with the
    measured silhouette) and ``coverage`` (fraction of the measured silhouette's contour
    within 2 px of the rendered one).
    """
    pts = rendered.edges
    ok, _, _, dist = pair_edges(pts, rendered.normals, meas, cap_px, agreement)
    dist = np.where(ok, dist, cap_px)
    chamfer = float(np.minimum(dist, cap_px).mean()) if len(pts) else cap_px
    support = float(np.mean(dist <= 1.5)) if len(pts) else 0.0
    if len(meas.contour) and len(pts):
        d_mr, _ = cKDTree(pts).query(meas.contour, k=1)
        coverage = float(np.mean(d_mr <= 2.0))
    else:
        coverage = 0.0
    # IoU over the union of the two boxes
    (a0, b0, aw, ah), (c0, d0, cw, ch) = meas.box, rendered.box
    u0, v0 = min(a0, c0), min(b0, d0)
    u1, v1 = max(a0 + aw, c0 + cw), max(b0 + ah, d0 + ch)
    A = np.zeros((v1 - v0, u1 - u0), dtype=bool)
    B = np.zeros_like(A)
    A[b0 - v0:b0 - v0 + ah, a0 - u0:a0 - u0 + aw] = meas.mask
    B[d0 - v0:d0 - v0 + ch, c0 - u0:c0 - u0 + cw] = rendered.mask
    union = np.count_nonzero(A | B)
    iou = np.count_nonzero(A & B) / union if union else 0.0
    return {"chamfer_px": chamfer, "support": support, "iou": float(iou),
            "coverage": coverage}
