"""The camera model: pinhole intrinsics with Brown-Conrady distortion, on OpenCV.

Pixels are ``(u, v)`` = (column, row) with pixel centres at integer
coordinates, as in OpenCV. Image arrays are indexed ``[row, col]``.
Distortion follows OpenCV's 5-term model ``(k1, k2, p1, p2, k3)``.

References
----------
OpenCV, "Camera Calibration and 3D Reconstruction" (pinhole model, distortion).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera (pixels) and its distortion, for one image size.

    Attributes
    ----------
    fx, fy : focal lengths in pixels.
    cx, cy : principal point in pixels (u, v).
    k1, k2, p1, p2, k3 : OpenCV distortion coefficients (dimensionless).
    width, height : image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    _maps: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        vals = [self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.p1, self.p2, self.k3]
        if not all(np.isfinite(v) for v in vals):
            raise ValueError("camera model values must be finite")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    # ------------------------------------------------------------------ basics
    @property
    def K(self) -> Array:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> Array:
        """Distortion vector (k1, k2, p1, p2, k3) in OpenCV order."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=float)

    @property
    def size(self) -> tuple[int, int]:
        """Image size (width, height) in pixels."""
        return int(self.width), int(self.height)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def without_distortion(self) -> CameraModel:
        """The same pinhole camera with zero distortion (the model of undistorted images)."""
        return replace(self, k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0)

    def scaled(self, width: int, height: int) -> CameraModel:
        """The model for the same sensor read out at another resolution (same aspect)."""
        sx, sy = width / self.width, height / self.height
        # pixel centres at integer coordinates: scale about the -0.5 pixel edge
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    def horizontal_fov_deg(self) -> float:
        """Horizontal field of view of the pinhole part, in degrees."""
        return float(np.degrees(2 * np.arctan2(self.width / 2, self.fx)))

    # ------------------------------------------------------------------ projection
    def distort_normalized(self, xy: ArrayLike) -> Array:
        """Apply lens distortion to normalized image coordinates (N, 2) -> (N, 2)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return np.column_stack([xd, yd])

    def project(self, points_cam: ArrayLike, distort: bool = True) -> Array:
        """Project camera-frame points (N, 3), metres, to pixels (N, 2).

        Points with z <= 0 project to NaN. Uses the same model as
        ``cv2.projectPoints`` (checked in the tests) but vectorised in numpy.
        """
        P = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = P[:, :2] / z[:, None]
        if distort and self.has_distortion:
            xy = self.distort_normalized(xy)
        uv = np.column_stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy])
        uv[z <= 0] = np.nan
        return uv

    def project_cv(self, points_cam: ArrayLike) -> Array:
        """Reference projection with ``cv2.projectPoints`` (camera-frame points, metres)."""
        P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def normalize(self, uv: ArrayLike) -> Array:
        """Undistorted normalized coordinates (x/z, y/z) of distorted pixels (N, 2)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if not self.has_distortion:
            out = (uv.reshape(-1, 2) - [self.cx, self.cy]) / [self.fx, self.fy]
            return out
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy = cv2.undistortPoints(uv, self.K, self.dist, None, None, None, crit)
        return xy.reshape(-1, 2)

    def undistort_points(self, uv: ArrayLike) -> Array:
        """Pixels of the same points in the undistorted image (same K, no distortion)."""
        xy = self.normalize(uv)
        return np.column_stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy])

    def bearing(self, uv: ArrayLike) -> Array:
        """Unit viewing rays (N, 3) in the camera frame for distorted pixels (N, 2)."""
        xy = self.normalize(uv)
        rays = np.column_stack([xy, np.ones(len(xy))])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def undistort_image(self, image: NDArray, interpolation: int = cv2.INTER_LINEAR) -> NDArray:
        """Undistort an image to the pinhole model :meth:`without_distortion` (same size, same K).

        The remap tables are computed once per model and cached.
        """
        if image.shape[0] != self.height or image.shape[1] != self.width:
            raise ValueError(
                f"image is {image.shape[1]}x{image.shape[0]} but the camera model is "
                f"{self.width}x{self.height}: use CameraModel.scaled() for another mode"
            )
        if not self.has_distortion:
            return image
        maps = self._maps.get("undistort")
        if maps is None:
            maps = cv2.initUndistortRectifyMap(
                self.K, self.dist, None, self.K, self.size, cv2.CV_16SC2
            )
            self._maps["undistort"] = maps
        return cv2.remap(image, maps[0], maps[1], interpolation)

    def in_image(self, uv: ArrayLike, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """Which pixels (N, 2) fall inside the image, at least ``margin_px`` from its border."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        m = margin_px
        return (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= -0.5 + m)
            & (uv[:, 0] <= self.width - 0.5 - m)
            & (uv[:, 1] >= -0.5 + m)
            & (uv[:, 1] <= self.height - 0.5 - m)
        )

    # ------------------------------------------------------------------ I/O as data
    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for YAML): fx, fy, cx, cy, width, height, k1, k2, p1, p2, k3."""
        d = asdict(self)
        d.pop("_maps", None)
        d["width"], d["height"] = int(self.width), int(self.height)
        return {k: (float(v) if k not in ("width", "height") else int(v)) for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraModel:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` naming a missing or bad key."""
        required = ("fx", "fy", "cx", "cy", "width", "height")
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"camera model is missing {', '.join(missing)}")
        unknown = set(d) - set(required) - {"k1", "k2", "p1", "p2", "k3"}
        if unknown:
            raise ValueError(f"camera model has unknown keys {sorted(unknown)}")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            try:
                kw[k] = int(v) if k in ("width", "height") else float(v)
            except (TypeError, ValueError):
                raise ValueError(f"camera model key {k!r} must be a number, got {v!r}") from None
        return cls(**kw)


def zed_hd1080_nominal() -> CameraModel:
    """A typical ZED left camera in HD1080 mode (values from ARCHITECTURE.md, "facts").

    fx = fy = 1400 px, principal point near the centre, k1 = -0.17, k2 = 0.027.
    Used as the default of the simulated rig; real rigs read the factory file.
    """
    return CameraModel(
        fx=1400.0, fy=1400.0, cx=962.3, cy=556.8, width=1920, height=1080,
        k1=-0.17, k2=0.027, p1=0.0002, p2=-0.0001, k3=0.0,
    )
