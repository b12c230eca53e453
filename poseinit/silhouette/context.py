"""What every stage of the silhouette initializer reads: :class:`SilhouetteContext`.

The model, the camera, the view database and the options, what is derived from them once
per initializer (the wireframes, the body's symmetries, the appendage test points, the
undistortion maps, the database's contour normals) and the memo of the frame being
estimated. The stage functions (:mod:`.regions`, :mod:`.hypotheses`, :mod:`.verify`) take
it as their first argument; they keep no state of their own.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.silhouette.database import ViewDatabase, model_for_database
from poseinit.silhouette.matching import MatchOptions, roll_hypotheses
from poseinit.silhouette.options import SilhouetteOptions
from poseinit.silhouette.symmetry import appendage_samples, body_symmetries
from poseinit.silhouette.wireframe import Wireframe, wireframe_of, with_rail_edges
from rigcore.optics import CameraModel
from rigcore.target import TargetModel

__all__ = ["Box", "SilhouetteContext", "samples_and_normals"]

Box = tuple[int, int, int, int]


def samples_and_normals(db: ViewDatabase, V: NDArray | slice) -> tuple[NDArray, NDArray]:
    """Contour samples (M, n, 2) of views V, in order along the contour, and their unit
    normals (central differences turned by 90 deg), pixels."""
    full = db.samples_uv[V].astype(float)
    t = np.roll(full, -1, axis=1) - np.roll(full, 1, axis=1)
    nrm = np.stack([t[..., 1], -t[..., 0]], axis=-1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    return full, nrm


@dataclass(eq=False)
class SilhouetteContext:
    """The inputs of the stages and what is derived from them once (see the module
    docstring).

    Attributes
    ----------
    model : the NOMINAL target model.
    camera : the camera's intrinsics with their distortion (the image is raw).
    pinhole : the same camera without distortion (the undistorted image's).
    database : the view database of this model and camera.
    options : the initializer's options.
    render_model : the model as the database renders it.
    typical_extent_m : the target's typical extent (m), for the ROI's range estimate.
    symmetries : the body's symmetries (3x3 rotations, model frame).
    appendages : antenna and marker test points.
    wireframe : the wireframe the alignments and scores use.
    search_wireframe : a sparser sampling of it for the searches (they score many poses).
    """

    model: TargetModel
    camera: CameraModel
    pinhole: CameraModel
    database: ViewDatabase
    options: SilhouetteOptions
    render_model: Any = None
    typical_extent_m: float = float("nan")
    symmetries: list = field(default_factory=list)
    appendages: Any = None
    wireframe: Wireframe | None = None
    search_wireframe: Wireframe | None = None
    _maps: tuple[NDArray, NDArray] | None = field(default=None, repr=False)
    _shell: NDArray | None = field(default=None, repr=False)
    _contours: tuple[NDArray, NDArray] | None = field(default=None, repr=False)
    _rolls: dict = field(default_factory=dict, repr=False)
    # the results of the frame being estimated that both searches of a prior use, per
    # thread (one initializer may serve several threads, e.g. a Dask worker's): the
    # frame's memo by thread id, present only while that thread estimates a frame
    _frame_memos: dict[int, dict] = field(default_factory=dict, repr=False)

    @classmethod
    def build(cls, model: TargetModel, camera: CameraModel, pinhole: CameraModel,
              database: ViewDatabase, options: SilhouetteOptions) -> SilhouetteContext:
        """The context of a model with a wireframe (what the stages derive from it once)."""
        render_model = model_for_database(model, database.options)
        railed = with_rail_edges(model)
        return cls(model=model, camera=camera, pinhole=pinhole, database=database,
                   options=options, render_model=render_model,
                   typical_extent_m=database.typical_extent_m(),
                   symmetries=body_symmetries(model.body_size_m),
                   appendages=appendage_samples(render_model),
                   wireframe=wireframe_of(railed),
                   # the search scores many poses: a sparser sampling is as discriminative
                   search_wireframe=wireframe_of(railed, spacing_m=0.008))

    # ------------------------------------------------------------------ the frame memo
    @property
    def frame_memo(self) -> dict | None:
        """This thread's memo of the frame being estimated (None between frames)."""
        return self._frame_memos.get(threading.get_ident())

    @frame_memo.setter
    def frame_memo(self, memo: dict | None) -> None:
        if memo is None:
            self._frame_memos.pop(threading.get_ident(), None)
        else:
            self._frame_memos[threading.get_ident()] = memo

    def memo(self, key: tuple, make: Callable[[], Any]) -> Any:
        """``make()``, or its value already computed for this frame under ``key`` (the two
        searches of a prior repeat the steps that do not depend on the range window)."""
        memo = self.frame_memo
        if memo is None:
            return make()
        if key not in memo:
            memo[key] = make()
        return memo[key]

    def roll_pairs(self, desc: Any, mopts: MatchOptions, range_m: float, peaks: int) -> list:
        """:func:`~poseinit.silhouette.matching.roll_hypotheses` of a candidate's
        description, once per frame."""
        return self.memo(("rolls", id(desc), float(range_m), float(mopts.range_tolerance),
                          int(peaks)),
                         lambda: roll_hypotheses(desc, self.database, mopts, range_m,
                                                 peaks=int(peaks)))

    # ------------------------------------------------------------------ derived once
    def view_contours(self, V: NDArray, every: int = 1) -> tuple[NDArray, NDArray]:
        """Contour samples and unit normals (M, n / every, 2) of views ``V``, every
        ``every``-th (:func:`samples_and_normals`), computed once for the whole database:
        every frame places thousands of view contours."""
        if self._contours is None:
            self._contours = samples_and_normals(self.database, slice(None))
        full, nrm = self._contours
        return full[:, ::every][V], nrm[:, ::every][V]

    def expected_area_px(self, range_m: float) -> float:
        """Median silhouette area (pixels) of the database views moved to ``range_m`` (m)."""
        db = self.database
        return float(np.median(db.area * (db.params[:, 0] / float(range_m)) ** 2))

    def shell_spectra(self) -> NDArray:
        """Signature spectra of one range shell of the database (the signatures are scale
        free: the other shells repeat the same directions)."""
        if self._shell is None:
            rho = self.database.params[:, 0]
            mid = np.unique(rho)[len(np.unique(rho)) // 2]
            self._shell = self.database.signature_spectra()[np.abs(rho - mid) < 1e-9]
        return self._shell

    def roll_templates(self, range_m: float, chamfer: Any = None) -> tuple[NDArray, ...]:
        """Every view of the range shell nearest ``range_m`` (m) at every roll of
        ``edge_ranking.exhaustive_roll_deg``: (views, rolls, contour samples about the
        projected model origin, their normals), the samples every sixth and rotated by the
        roll, unscaled (pixels); with a ``chamfer`` (a
        :class:`~poseinit.silhouette.wireframe.DirectionalChamfer`) also the normals'
        orientation bins (``chamfer.bins``, which depend on its bin count alone). Made once
        per shell and kept, read-only; every exhaustive search needs them."""
        entry = self._roll_entry(range_m)
        if chamfer is None:
            return entry["value"]
        key = ("bins", int(chamfer.n_bins))
        bins = entry.get(key)
        if bins is None:
            bins = chamfer.bins(entry["value"][3])
            bins.setflags(write=False)
            entry[key] = bins
        return (*entry["value"], bins)

    def _roll_entry(self, range_m: float) -> dict:
        """The cache entry of the shell nearest ``range_m``: one dict read once, so that a
        thread working at another shell, which replaces ``self._rolls``, never mixes its
        templates or bins with this one's."""
        db = self.database
        step = float(self.options.edge_ranking.exhaustive_roll_deg)
        rho = db.params[:, 0]
        shell = np.unique(rho)[np.argmin(np.abs(np.unique(rho) - range_m))]
        key = (float(shell), step)
        entry = self._rolls
        if entry.get("key") != key:
            V = np.nonzero(np.abs(rho - shell) < 1e-9)[0]
            rolls = np.radians(np.arange(0.0, 360.0, step))
            full, nrm = self.view_contours(V)
            origin = self.pinhole.project(db.T_cam_model[V, :3, 3], distort=False)
            q = full[:, ::6] - origin[:, None]
            nr = nrm[:, ::6]
            c, s_ = np.cos(rolls)[None, :, None], np.sin(rolls)[None, :, None]
            pts = np.stack([c * q[:, None, :, 0] - s_ * q[:, None, :, 1],
                            s_ * q[:, None, :, 0] + c * q[:, None, :, 1]], -1)
            nn = np.stack([c * nr[:, None, :, 0] - s_ * nr[:, None, :, 1],
                           s_ * nr[:, None, :, 0] + c * nr[:, None, :, 1]], -1)
            for a in (V, rolls, pts, nn):
                a.setflags(write=False)
            entry = {"key": key, "value": (V, rolls, pts, nn)}
            self._rolls = entry
        return entry

    # ------------------------------------------------------------------ undistortion
    def undistort_maps(self) -> tuple[NDArray, NDArray]:
        """The camera's undistortion maps (raw pixel of each undistorted pixel), once."""
        if self._maps is None:
            cam = self.camera
            mx, my = cv2.initUndistortRectifyMap(cam.K, cam.dist, None, cam.K, cam.size,
                                                 cv2.CV_32FC1)
            self._maps = (mx, my)
        return self._maps

    def undistorted_box(self, box: Box, margin_px: int = 4) -> Box:
        """The box of the undistorted image that holds a box of the raw image (pixels)."""
        W, H = self.camera.size
        u0, v0, w, h = box
        t = np.linspace(0.0, 1.0, 9)
        edge = np.concatenate([
            np.column_stack([u0 + t * (w - 1), np.full(9, v0)]),
            np.column_stack([u0 + t * (w - 1), np.full(9, v0 + h - 1)]),
            np.column_stack([np.full(9, u0), v0 + t * (h - 1)]),
            np.column_stack([np.full(9, u0 + w - 1), v0 + t * (h - 1)]),
        ])
        uv = self.camera.undistort_points(edge) if self.camera.has_distortion else edge
        lo = np.maximum(np.floor(uv.min(axis=0)).astype(int) - margin_px, 0)
        hi = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + margin_px, [W - 1, H - 1])
        return int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)

    def undistort_crop(self, gray: NDArray, box: Box) -> tuple[NDArray, NDArray[np.bool_]]:
        """The undistorted image over ``box`` (undistorted pixels) and its data mask."""
        u0, v0, w, h = box
        if not self.camera.has_distortion:
            return (np.asarray(gray, np.float32)[v0:v0 + h, u0:u0 + w],
                    np.ones((h, w), dtype=bool))
        mx, my = self.undistort_maps()
        sx = mx[v0:v0 + h, u0:u0 + w]
        sy = my[v0:v0 + h, u0:u0 + w]
        W, H = self.camera.size
        crop = cv2.remap(np.asarray(gray, np.float32), sx, sy, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = (sx >= 0) & (sx <= W - 1) & (sy >= 0) & (sy <= H - 1)
        return crop, valid
