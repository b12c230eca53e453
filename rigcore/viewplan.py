"""The views of a calibration plan: where the marker field should sit in each image.

A calibration of ``T_support_cam`` that also corrects the camera model
(:func:`calibration.solve.solve_joint`) can tell a principal-point error from a turn of
the camera only through how the two move the image points differently: a turn by
``delta`` shifts a point at normalised position ``x`` by ``f delta (1 + x^2)``, a
principal-point error shifts every point alike. With the marker field always in the
middle of the image the two look the same, and the camera model's error goes straight
into the rotation. So the plan's views put the field in different parts of the image
(centre, corners, edges), at different distances (the focal length against the
distance) and seen from different directions and rolled about the optical axis (the
distortion and the two focal lengths separately).

Once the camera model is corrected, what limits ``T_support_cam`` is the mocap's error of
each placement of the support that no dwell averages out (0.1 mm and 0.01 deg per view in
the simulated lab, independent between views that differ by more than ~0.2 m or ~10 deg):
its rotation part enters the angle as its mean over the views (``0.01 deg / sqrt(n)`` per
axis), its position part through the resection, where a camera shifted sideways and one
turned look alike. Rolls over a wider range (to 90 deg: the camera on its side, which a
tripod head's notch gives) and views nearer, further and further aside separate the two:
on the joint adjustment's covariance over tuning worlds 0-19 (noise-free centres at
0.015 px, the factory prior, the dwell means), rolls 0/+-15/30 deg, distances 0.8-1.25 and
directions +-20 deg give 95.45 % bounds of 0.165 mm and 0.0104 deg with 30 views (0.256 mm,
0.0166 deg with 12); rolls 0/+-45/90 deg, distances 0.7-1.3 and directions +-30 deg give
0.123 mm and 0.0088 deg (0.196 mm, 0.0145 deg). With no systematic mocap error at all the
same views give 0.048 mm and 0.0041 deg, with its rotation part alone 0.0066 deg, with its
position part alone 0.0064 deg (30 views): the mocap's repeatability is the floor.

:func:`calibration_views` gives the plan as :class:`CalibrationView` records (what the
operator is asked to do on the real rig, :meth:`CalibrationView.instruction`);
:func:`view_camera_pose` turns a view into a camera pose for the simulated rig.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore import geometry as g
from rigcore.optics import CameraModel

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: where the field's centre sits, as fractions of the half-width and half-height from the
#: image centre (right and down positive): the centre, the four corners, the four edges
IMAGE_POSITIONS = ((0.0, 0.0), (-1.0, -1.0), (1.0, 1.0), (1.0, -1.0), (-1.0, 1.0),
                   (0.0, -1.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))
#: distance from the field as a multiple of the nominal one
DEPTHS = (1.0, 0.7, 1.3)
#: viewing direction turned about the field (azimuth, elevation), degrees
DIRECTIONS_DEG = ((0.0, 0.0), (30.0, 8.0), (-30.0, -8.0), (15.0, -15.0), (-15.0, 15.0))
#: roll about the optical axis, degrees (90: the camera on its side, a tripod head's notch)
ROLLS_DEG = (0.0, 45.0, -45.0, 90.0)


@dataclass(frozen=True)
class CalibrationView:
    """One view of a calibration plan.

    Attributes
    ----------
    image_x, image_y : where the marker field's centre should be in the image, as a
        fraction of the way from the image centre to the right (x) and lower (y) edge
        (-1 .. 1; 0, 0 is the middle). The field stays inside the image.
    depth : distance from the field over the nominal distance.
    azimuth_deg, elevation_deg : the direction the field is seen from, turned from the
        nominal one about the vertical and the horizontal.
    roll_deg : the camera turned about its optical axis.
    """

    image_x: float
    image_y: float
    depth: float
    azimuth_deg: float
    elevation_deg: float
    roll_deg: float

    def instruction(self) -> str:
        """The view in words, for the operator of a real rig."""
        def side(v: float, neg: str, pos: str) -> str:
            return "" if abs(v) < 0.3 else (pos if v > 0 else neg)

        where = " ".join(s for s in (side(self.image_y, "upper", "lower"),
                                     side(self.image_x, "left", "right")) if s) or "middle"
        dist = ("closer than the nominal distance" if self.depth < 0.9 else
                "further than the nominal distance" if self.depth > 1.1 else "at the nominal distance")
        parts = [f"marker field in the {where} of the image", dist]
        if abs(self.azimuth_deg) >= 3 or abs(self.elevation_deg) >= 3:
            parts.append(f"seen from {abs(self.azimuth_deg):.0f} deg "
                         f"{'right' if self.azimuth_deg > 0 else 'left'} and "
                         f"{abs(self.elevation_deg):.0f} deg "
                         f"{'above' if self.elevation_deg > 0 else 'below'}")
        if abs(self.roll_deg) >= 3:
            parts.append(f"camera rolled {self.roll_deg:+.0f} deg")
        return ", ".join(parts)


def calibration_views(n: int, rng: np.random.Generator | int | None = None,
                      jitter: float = 0.0) -> list[CalibrationView]:
    """``n`` views spread across the image, the depth and the viewing direction.

    The first nine put the field's centre once in the middle, in each corner and at each
    edge; directions and rolls cycle with periods 5 and 4, depths with period 3 shifted by
    one every nine views (3 divides 9: unshifted, each image position would always come at
    the same depth), so that no two of them go together (every 12 views hold every image
    position and every depth, direction and roll at least once; 27 views every pair of
    image position and depth). ``jitter`` (0 .. 1) scatters the views by that fraction of
    their spacing (``rng``), as an operator would place them.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not 0.0 <= jitter <= 1.0:
        raise ValueError(f"jitter must be within 0 .. 1, got {jitter}")
    r = np.random.default_rng(rng)
    out = []
    for k in range(n):
        ix, iy = IMAGE_POSITIONS[k % len(IMAGE_POSITIONS)]
        az, el = DIRECTIONS_DEG[k % len(DIRECTIONS_DEG)]
        j = r.uniform(-1.0, 1.0, 6) * jitter
        out.append(CalibrationView(
            image_x=float(np.clip(ix * 0.85 + 0.15 * j[0], -1, 1)),
            image_y=float(np.clip(iy * 0.85 + 0.15 * j[1], -1, 1)),
            depth=float(DEPTHS[(k + k // len(IMAGE_POSITIONS)) % len(DEPTHS)] * (1.0 + 0.05 * j[2])),
            azimuth_deg=float(az + 5.0 * j[3]), elevation_deg=float(el + 3.0 * j[4]),
            roll_deg=float(ROLLS_DEG[k % len(ROLLS_DEG)] + 5.0 * j[5])))
    return out


def view_camera_pose(view: CalibrationView, T_world_cam_nominal: ArrayLike, field_world: ArrayLike,
                     camera: CameraModel, margin_px: float = 40.0) -> Array:
    """``T_world_cam`` that realises ``view`` for a marker field (M, 3) in the world.

    The camera is moved on a sphere about the field's centre (the nominal distance times
    ``view.depth``, the nominal direction turned by the view's azimuth about the world's
    z axis and its elevation), looks at the centre, is rolled about its optical axis and
    then turned so that the centre lands at the view's place in the image; that place is
    pulled towards the middle until every marker is ``margin_px`` inside the image. Where
    even the middle does not hold the whole field (a near view rolled onto the image's
    short side), the camera steps back by 5 % at a time until it does, as an operator
    would (at most 50 %; beyond, the last try is returned with a logged warning).
    """
    T0 = np.asarray(T_world_cam_nominal, dtype=float)
    X = np.asarray(field_world, dtype=float).reshape(-1, 3)
    centre = X.mean(axis=0)
    back = T0[:3, 3] - centre
    dist = float(np.linalg.norm(back)) * view.depth
    back /= np.linalg.norm(back)
    # turn the direction the field is seen from: azimuth about world z, elevation about the
    # horizontal axis perpendicular to it
    R_az = g.from_rotvec([0.0, 0.0, math.radians(view.azimuth_deg)])[:3, :3]
    back = R_az @ back
    side = np.cross([0.0, 0.0, 1.0], back)
    if np.linalg.norm(side) > 1e-9:
        side /= np.linalg.norm(side)
        back = g.from_rotvec(side * -math.radians(view.elevation_deg))[:3, :3] @ back
    R_roll = g.from_rotvec([0.0, 0.0, math.radians(view.roll_deg)])[:3, :3]
    half_w, half_h = camera.width / 2.0, camera.height / 2.0
    for step_back in range(11):
        eye = centre + dist * (1.0 + 0.05 * step_back) * back
        T_cw = g.look_at(eye, centre)
        frac = 1.0
        for _ in range(12):
            a = view.image_x * frac * half_w / camera.fx
            b = view.image_y * frac * half_h / camera.fy
            v = np.array([a, b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
            axis = np.cross([0.0, 0.0, 1.0], v)
            s = np.linalg.norm(axis)
            R_shift = np.eye(3) if s < 1e-12 else g.from_rotvec(axis / s * math.atan2(s, v[2]))[:3, :3]
            T = g.make_transform(R_shift @ R_roll) @ T_cw
            uv = camera.project(g.transform_points(T, X))
            if np.all(np.isfinite(uv)) and bool(camera.in_image(uv, margin_px).all()):
                return g.invert(T)
            frac *= 0.85
    log.warning("calibration view %s: the marker field does not fit %g px inside the image "
                "even 50 %% farther back and centred; the pose of the last try is used (some "
                "markers will be near or past the border)", view, margin_px)
    return g.invert(T)
