"""Camera intrinsics from chessboard or ChArUco images (for a camera without a factory file).

Corners are found (``cv2.findChessboardCornersSB``, or the ChArUco detector for
``board.kind == "charuco"``), then ``cv2.calibrateCamera`` fits the pinhole model
with OpenCV's 5-coefficient distortion. Returns a
:class:`rigcore.optics.CameraModel` and the reprojection statistics.

References
----------
Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000;
OpenCV, "Camera Calibration" and "ChArUco" tutorials.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from rigcore.optics import CameraModel


def aruco_dictionaries() -> list[str]:
    """The names of the predefined ArUco dictionaries of this OpenCV (``DICT_5X5_100``...)."""
    # OpenCV's own list: its builds differ (the AprilTag ones came later), so none is hard-coded
    return sorted(n for n in dir(cv2.aruco)
                  if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Attributes
    ----------
    kind : "chessboard" or "charuco".
    columns, rows : inner corners (chessboard) or squares (ChArUco) along x and y.
    square_m : side of a square, metres.
    marker_m : side of a ChArUco marker, metres.
    dictionary : ArUco dictionary name of a ChArUco board (``cv2.aruco`` constant name).
    """

    kind: Literal["chessboard", "charuco"] = "chessboard"
    columns: int = 9
    rows: int = 6
    square_m: float = 0.025
    marker_m: float = 0.018
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.kind not in ("chessboard", "charuco"):
            raise ValueError(f"board kind must be 'chessboard' or 'charuco', got {self.kind!r}")
        if self.columns < 2 or self.rows < 2 or not self.square_m > 0:
            raise ValueError("board needs columns, rows >= 2 and square_m > 0")
        if self.kind == "charuco" and not (0 < self.marker_m < self.square_m):
            raise ValueError("a ChArUco marker must be smaller than its square")
        if self.kind == "charuco" and self.dictionary not in aruco_dictionaries():
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}; OpenCV has: "
                             + ", ".join(aruco_dictionaries()))

    def object_points(self) -> NDArray[np.float32]:
        """(K, 3) chessboard inner-corner positions on the board plane, metres."""
        g = np.mgrid[0:self.columns, 0:self.rows].T.reshape(-1, 2)
        return np.column_stack([g * self.square_m, np.zeros(len(g))]).astype(np.float32)


@dataclass
class IntrinsicsResult:
    """Outcome of :func:`calibrate_intrinsics`.

    success : a model was fitted; otherwise ``problems`` says why.
    camera : the fitted model (None on failure).
    rms_px : RMS reprojection error over all corners, pixels.
    per_image_rms_px : per used image.
    used : indices of the images whose board was found.
    problems : one sentence each.
    """

    success: bool
    camera: CameraModel | None = None
    rms_px: float = float("nan")
    per_image_rms_px: list[float] = field(default_factory=list)
    used: list[int] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def _gray(img: NDArray) -> NDArray[np.uint8]:
    a = np.asarray(img)
    if a.ndim == 3:
        a = cv2.cvtColor(a[..., :3], cv2.COLOR_BGR2GRAY)
    if a.dtype != np.uint8:
        a = cv2.normalize(a, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return a


def find_board(image: NDArray, board: BoardSpec) -> tuple[NDArray[np.float32], NDArray[np.float32]] | None:
    """(object points (K, 3), image points (K, 2)) of the board in one image, or None."""
    gray = _gray(image)
    if board.kind == "chessboard":
        ok, corners = cv2.findChessboardCornersSB(gray, (board.columns, board.rows),
                                                  cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        return board.object_points(), corners.reshape(-1, 2).astype(np.float32)
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    cb = cv2.aruco.CharucoBoard((board.columns, board.rows), board.square_m, board.marker_m, d)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    obj = cb.getChessboardCorners()[ids.reshape(-1)]
    return obj.astype(np.float32), corners.reshape(-1, 2).astype(np.float32)


def calibrate_intrinsics(images: list[NDArray], board: BoardSpec, min_images: int = 5) -> IntrinsicsResult:
    """Fit a :class:`CameraModel` to board images (Zhang's method, ``cv2.calibrateCamera``).

    Parameters
    ----------
    images : board images of one camera mode (same size), grey or BGR.
    board : the board.
    min_images : fewest images with a detected board.
    """
    if not images:
        return IntrinsicsResult(False, problems=["no images given"])
    sizes = {np.asarray(im).shape[:2] for im in images}
    if len(sizes) != 1:
        return IntrinsicsResult(False, problems=[f"images have different sizes {sorted(sizes)}: "
                                                 "calibrate one camera mode at a time"])
    h, w = sizes.pop()
    objs, imgs, used = [], [], []
    for i, im in enumerate(images):
        found = find_board(im, board)
        if found is not None:
            objs.append(found[0])
            imgs.append(found[1])
            used.append(i)
    missing = [i for i in range(len(images)) if i not in used]
    problems = []
    if len(used) < min_images:
        problems.append(f"the {board.kind} board was found in {len(used)} of {len(images)} images, "
                        f"need {min_images}; check the board size ({board.columns}x{board.rows}) "
                        "and take more images")
        return IntrinsicsResult(False, used=used, problems=problems)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objs, imgs, (w, h), None, None)
    per = []
    for o, p, rv, tv in zip(objs, imgs, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, rv, tv, K, dist)
        per.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, axis=1)))))
    d = np.asarray(dist, dtype=float).reshape(-1)[:5]
    cam = CameraModel(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                      width=int(w), height=int(h), k1=float(d[0]), k2=float(d[1]), p1=float(d[2]),
                      p2=float(d[3]), k3=float(d[4]))
    if missing:
        problems.append(f"board not found in images {missing} (left out)")
    return IntrinsicsResult(True, cam, float(rms), per, used, problems)
