"""The result every pose initializer returns (shared by SVD and silhouette matching).

An initializer that finds no pose does not raise: it returns
``PoseInitResult(success=False, reason=...)``. Quality signals are the ones
available without ground truth (inlier counts, reprojection RMS, shape distance,
edge support...), as plain floats, so offline processing can store them as
columns and the confidence model can learn from them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass
class PoseInitResult:
    """Outcome of one pose initialization on one image.

    Attributes
    ----------
    method : ``"svd"`` or ``"silhouette"``.
    success : a pose was found (says nothing about its accuracy).
    T_cam_model : (4, 4) pose of the model frame in the camera frame (metres), or None.
    reason : why there is no pose (empty on success); short, human-readable.
    quality : quality signals available without ground truth (name -> float).
    debug : debug images (name -> uint8 image, BGR or grey), filled when asked for.
    timings_s : seconds spent per stage (name -> float).
    """

    method: str
    success: bool
    T_cam_model: NDArray[np.float64] | None = None
    reason: str = ""
    quality: dict[str, float] = field(default_factory=dict)
    debug: dict[str, NDArray] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)

    @classmethod
    def failure(cls, method: str, reason: str, **quality: float) -> PoseInitResult:
        """A result with no pose and the reason."""
        return cls(method=method, success=False, reason=reason, quality=dict(quality))


def reason_kind(reason: str) -> str:
    """The kind of a failure reason, without the frame's own figures: its text before the
    first ``": "`` or ``" ("`` (the reasons say what failed first, then the numbers), so
    that a summary counts "the best pose lies far from the image edges for its size" once
    whatever its ``q_chamfer_rel``."""
    return re.split(r" \(|: ", str(reason or ""), maxsplit=1)[0].strip()
