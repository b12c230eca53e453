"""Ground-truth pose of the target model in the camera frame, from motion capture.

The chain (frames as in ``docs/architecture.md``)::

    T_cam_model = inv(T_support_cam) @ inv(T_world_support) @ T_world_target @ T_target_model

* ``T_world_support``, ``T_world_target``: mocap poses of the camera support and
  of the target body at the exposure time (``frames.csv``);
* ``T_support_cam``: hand-eye calibration of the camera on its support
  (``calibration.yaml``);
* ``T_target_model``: where the CAD model sits in the tracked body frame (the
  target description).

References
----------
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for
Relative Navigation Between Non-Cooperative Satellites", Sec. III "Experimental
Setup" (mocap-tracked target and camera support; calibration of the optical frame
to the support frame).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore import geometry as g
from sessions.results import poses_from_table

if TYPE_CHECKING:
    from sessions.reader import Session


def ground_truth_T_cam_model(
    T_world_support: ArrayLike,
    T_world_target: ArrayLike,
    T_support_cam: ArrayLike,
    T_target_model: ArrayLike,
) -> NDArray[np.float64]:
    """``T_cam_model`` for each frame (see the module docstring for the chain).

    Parameters
    ----------
    T_world_support : (N, 4, 4) or (4, 4) support poses in the world, metres.
    T_world_target : (N, 4, 4) or (4, 4) target-body poses in the world, metres.
    T_support_cam : (4, 4) camera in the support frame.
    T_target_model : (4, 4) model frame in the target-body frame.

    Returns
    -------
    (N, 4, 4) T_cam_model (or (4, 4) when both poses are single).

    Raises
    ------
    ValueError : shapes that do not fit, or non-finite values.
    """
    Ws = np.asarray(T_world_support, dtype=float)
    Wt = np.asarray(T_world_target, dtype=float)
    single = Ws.ndim == 2 and Wt.ndim == 2
    Ws = Ws.reshape(-1, 4, 4) if Ws.shape[-2:] == (4, 4) else Ws
    Wt = Wt.reshape(-1, 4, 4) if Wt.shape[-2:] == (4, 4) else Wt
    if Ws.shape[-2:] != (4, 4) or Wt.shape[-2:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {Ws.shape} and {Wt.shape}")
    if len(Ws) != len(Wt) and 1 not in (len(Ws), len(Wt)):
        raise ValueError(f"{len(Ws)} support poses for {len(Wt)} target poses")
    T_cam_support = g.invert(np.asarray(T_support_cam, dtype=float).reshape(4, 4))
    T_tm = np.asarray(T_target_model, dtype=float).reshape(4, 4)
    out = g.compose(T_cam_support, g.invert(Ws), Wt, T_tm)
    return out[0] if single else out


def session_ground_truth(
    session: Session, T_support_cam: ArrayLike, T_target_model: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Ground-truth T_cam_model of every frame of an opened session.

    Parameters
    ----------
    session : a :class:`sessions.reader.Session` (its ``frames`` table).
    T_support_cam, T_target_model : (4, 4), as in :func:`ground_truth_T_cam_model`.

    Returns
    -------
    T_cam_model : (N, 4, 4), one per row of ``session.frames`` (identity where invalid).
    valid : (N,) both mocap poses are valid (``target_valid``, ``support_valid``, finite,
        non-zero quaternions).
    """
    frames = session.frames
    T_ws, ok_s = poses_from_table(frames, "support", "support_valid")
    T_wt, ok_t = poses_from_table(frames, "target", "target_valid")
    valid = ok_s & ok_t
    out = np.tile(np.eye(4), (len(frames), 1, 1))
    if valid.any():
        out[valid] = ground_truth_T_cam_model(T_ws[valid], T_wt[valid], T_support_cam, T_target_model)
    return out, valid
