"""The silhouette-matching pose initializer (Chiodini et al., Sec. II-B).

:class:`SilhouetteInitializer` estimates ``T_cam_model`` from one raw camera image, the
camera's intrinsics, the nominal target model (through its view database) and, optionally,
a coarse range prior: never from ground truth. The stages, each in its own module:

1. **Pre-processing.** The weak-gradient-elimination ROI (:func:`poseinit.roi.weak_gradient_roi`)
   is found on the grey image; the ROI is undistorted (the camera model's remap, only
   over the ROI: the rest of the frame is never needed), and the silhouette extracted
   from it (:mod:`poseinit.silhouette.extract`: Sobel edges, dilation, flood fill,
   removal of the structures touching the border, erosion). The candidate silhouettes
   are ranked by how much they look like a view (polar-signature correlation, area at
   the range) and then by how well their best views, placed at their centroids, lie on
   the image edges (directional chamfer): a blob of clutter can look like a view, it
   rarely has the target's edges around it.
2. **Matching.** Its contour is described like the database views (arc-length samples,
   moments, polar signature) and matched: range and moment pre-selection, roll by
   signature correlation, shape-context matching (:mod:`.matching`).
3. **Resection.** Each of the best matches gives 2D-3D correspondences (measured contour
   sample to the model point behind the matched view sample), and P3P-RANSAC with
   Levenberg-Marquardt (:func:`rigcore.pnp.estimate_pose_ransac`) gives a pose. A resection
   that fails, or disagrees with its match (rotation, range prior), is replaced by the
   pose the match implies directly (:func:`similarity_pose`).
4. **Verification and refinement** (:mod:`.wireframe`, :mod:`.symmetry`, :mod:`.refine`).
   More hypotheses come from the edge ranking: every pre-selected view at its best rolls,
   at the range, scored by the directional chamfer of its contour on the image edges.
   Every hypothesis is moved to the best nearby pose by directional chamfer matching of
   the body's wireframe against the image edges (a search over small shifts and
   rotations), the best few are aligned on the image edges by LM, the symmetric variant
   of the body that the antennas and markers support best is chosen, the hypothesis that
   explains most of the wireframe (:func:`~poseinit.silhouette.wireframe.wireframe_scores`:
   the mean chamfer would reward hiding a face with faint edges) is aligned once more,
   and searches around it (one of them scoring each pose by what it shows) keep what
   explains more.
5. **Second chances.** When the best pose fails the quality gates, every view at every
   roll is placed where that pose put the target and the best of them are verified; if
   that fails too, the ROI step's next clusters get their silhouettes, and the ones with
   the best edge evidence go through stages 2 to 4.
6. **Result.** Accepted if the fit passes the quality gates (oriented chamfer distance,
   edge support, antenna and marker support); the quality signals (resection inliers and
   ratio, reprojection RMS, shape distance, overlap of the rendered and measured
   silhouettes, chamfer, support, the regions tried) are reported either way.

The pose is in the camera's optical frame (undistortion keeps the frame and ``K``), metres.

References
----------
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for Relative
Navigation Between Non-Cooperative Satellites", Sec. II-B (silhouette matching), Sec. III,
eq. (1) (P3P-RANSAC + LM), Sec. IV (view grid, range from the ROI size).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from poseinit.base import InitializerBase, check_image, parse_range_prior, pose_quality
from poseinit.edges import NearestEdgeMap, sobel_gradients
from poseinit.result import PoseInitResult
from poseinit.roi import RoiResult, roi_of_candidate, to_gray, weak_gradient_roi
from poseinit.silhouette import debug as dbg
from poseinit.silhouette.database import (
    ViewDatabase,
    database_key,
    describe_contour,
    model_for_database,
)
from poseinit.silhouette.extract import ExtractionOptions, Silhouette, extract_in_roi
from poseinit.silhouette.matching import MatchOptions, ViewMatch, match_views, roll_hypotheses
from poseinit.silhouette.refine import MeasuredEdges, render_contour, score_pose
from poseinit.silhouette.shape_context import rotate_points
from poseinit.silhouette.signature import roll_correlation
from poseinit.silhouette.symmetry import (
    appendage_samples,
    appendage_score,
    appendage_support,
    body_symmetries,
)
from poseinit.silhouette.wireframe import (
    DirectionalChamfer,
    WireframeOptions,
    explained_search,
    fit_wireframe,
    local_search,
    wireframe_of,
    wireframe_scores,
    with_rail_edges,
)
from rigcore import geometry as g
from rigcore.config import check_limits, limits
from rigcore.optics import CameraModel
from rigcore.pnp import RansacOptions, estimate_pose_ransac
from rigcore.target import TargetModel

__all__ = ["SilhouetteOptions", "SilhouetteInitializer", "similarity_pose"]

METHOD = "silhouette"
Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class SilhouetteOptions:
    """Options of :class:`SilhouetteInitializer`.

    Attributes
    ----------
    extraction : silhouette extraction (ROI, edges, morphology).
    matching : view matching (pre-selection, roll search, shape context).
    ransac : resection options (P3P-RANSAC + LM); the inlier threshold is set per image
        from ``pnp_threshold_fraction`` unless ``fixed_pnp_threshold``.
    pnp_threshold_fraction : resection inlier threshold as a fraction of the silhouette's
        linear size (sqrt of its area): the correspondences of a view up to 5 deg away
        are a few pixels off.
    fixed_pnp_threshold : use ``ransac.max_reproj_error_px`` as given.
    range_tolerance : relative tolerance of a range prior: the prior is a hint, off by at
        most this fraction of the true range, so the range is searched in
        ``[prior / (1 + tol), prior / (1 - tol)]`` (no gate or candidate filter is
        tighter), and a pose outside that window is not a success.
    roi_range_spread : without a prior, the range window is the ROI-size estimate times and
        divided by this factor (the ROI box holds antennas, shadows and padding), within
        ``range_limits_m``.
    range_limits_m : the ranges the initializer searches at all (the rig's 1-4 m and a
        margin), metres.
    range_step, range_search_span : the edge ranking places each (view, roll) at the range
        its silhouette area implies, at the window's centre, and at the window's ranges in
        geometric steps of ``1 + range_step`` within ``1 +- range_search_span`` of the
        implied one; the best range of each goes on.
    pnp_range_tolerance : a resection whose range differs from its match's similarity pose
        by more than this fraction is rejected (the similarity pose is used).
    n_pose_hypotheses : shape-context matches turned into pose hypotheses (resected and
        searched).
    n_edge_hypotheses : more hypotheses from the edge ranking: every pre-selected view at
        its ``edge_rank_peaks`` best rolls, placed at the range (prior) and scored by the
        directional chamfer of its contour against the image edges over shifts of
        ``+-edge_rank_shift_px``; the best go on (a silhouette merged with clutter misleads
        the shape context, the image edges still hold the target's outline).
    n_edge_silhouettes : candidate silhouettes (best first) whose views, rolls and centroids
        feed the edge ranking (one that is clutter misplaces them all; on the simulated
        sweep more than one finds a few more targets but lets in more false positives).
    n_refined : hypotheses aligned by LM after the search (the best-scoring ones), at least.
    n_refined_max, good_chamfer_px : more are aligned, up to ``n_refined_max``, while none
        reaches an oriented chamfer distance of ``good_chamfer_px`` (effort where needed).
    search_step_deg, search_shift_px : the local search's rotation step and shift range.
    search_range_steps : the local search's relative range changes when the range is
        searched (the edge ranking's range grid is a few per cent apart; the alignment's
        gates need the range closer); none when a prior is tried as the range.
    body_fit, final_fit : wireframe alignments before and after the symmetric variant is
        chosen (:class:`poseinit.silhouette.wireframe.WireframeOptions`).
    final_fit_margin : after the body alignment and the choice of the symmetric variant,
        the hypothesis that explains most of the wireframe gets the final alignment, and
        the runner-up too when it explains at most this much less (in samples, see
        :func:`~poseinit.silhouette.wireframe.wireframe_scores`).
    polish_steps_deg : rotation steps of the final searches around the best pose (each
        followed by an alignment, kept when the fit improves).
    reveal_steps_deg : rotation steps of the searches that score every pose by the
        wireframe it shows (:func:`~poseinit.silhouette.wireframe.explained_search`), each
        followed by an alignment, kept when the explained edge grows: they bring back a
        face with faint edges that the fit turned out of view.
    refine_enabled : run stage 4; without it the best match's resection is the answer.
    roi_range_tolerance : range tolerance of the pre-selection when the range comes from
        the ROI size rather than from a prior (it is coarser).
    max_chamfer_px : largest oriented chamfer distance of the wireframe for a success.
    min_support : smallest fraction of the wireframe within 1.5 px of an image edge.
    min_appendage_support : smallest fraction of the antenna and marker test points with an
        image edge (a body fitted in the wrong one of its symmetric poses puts them where
        the image has none).
    max_silhouette_candidates : candidate silhouettes compared with the database.
    n_exhaustive_hypotheses, exhaustive_roll_deg : when the best pose fails the quality
        gates, every view of the range shell at every roll (this step) is placed with the
        model origin where that pose put it and ranked by the directional chamfer of its
        contour; this many of the best are verified in turn (0: no second round). A
        silhouette merged with clutter misleads the roll and view search, the image edges
        around the located target do not.
    max_roi_candidates, max_roi_verified : when the best cluster of strong gradients
        found by the ROI step gives no pose that passes the quality gates (or no
        silhouette), the next clusters, up to ``max_roi_candidates`` in all, get their
        silhouettes, and the ``max_roi_verified`` whose silhouettes have the target's
        edges around them best are verified in turn (``max_roi_candidates`` 1: the best
        cluster only); the first cluster's reason is reported when none succeeds.
    choice_templates : the candidate silhouettes are told apart by how well their best
        (view, roll) pairs by signature, this many, lie on the image edges around them
        (0: by the signature and the area alone).
    area_weight : weight of the area's log-ratio to the expected area in that choice.
    prior_modes : with a range prior, the two searches run: the prior taken as the range,
        and the range searched over the prior's window. ``"both"`` runs both and keeps the
        success closer to the image edges; ``"fixed_first"`` stops after the first when it
        succeeds, ``"window_first"`` runs the window first and the fixed range only when
        it fails: each about twice as fast with a prior. Measured on the tuning labs
        (seeds 0-4, every 16th frame): with the exact prior (seed 0) both 92.6 % (2 wrong
        poses of 27), fixed_first 88.9 % (3), window_first 85.2 % (4); with priors 20 %
        off (six labs) both 38.9 % (10 wrong of 162), fixed_first 35.8 % (15),
        window_first 39.5 % (9). Neither shortcut is as good on both, so the default runs
        both.
    seed : seed of the RANSAC sampling (results are reproducible).
    """

    extraction: ExtractionOptions = field(default_factory=ExtractionOptions)
    matching: MatchOptions = field(default_factory=MatchOptions)
    ransac: RansacOptions = field(default_factory=lambda: RansacOptions(
        max_reproj_error_px=8.0, min_inliers=8, max_iterations=100, lo_iterations=2))
    pnp_threshold_fraction: float = field(default=0.05, metadata=limits(gt=0, lt=1))
    fixed_pnp_threshold: bool = False
    range_tolerance: float = field(default=0.25, metadata=limits(gt=0, lt=1))
    roi_range_spread: float = field(default=1.6, metadata=limits(ge=1))
    range_limits_m: tuple[float, float] = (0.8, 5.0)
    range_step: float = 0.05
    range_search_span: float = 0.2
    pnp_range_tolerance: float = 0.1
    n_pose_hypotheses: int = field(default=2, metadata=limits(ge=1))
    n_edge_hypotheses: int = field(default=14, metadata=limits(ge=0))
    n_edge_silhouettes: int = field(default=1, metadata=limits(ge=0))
    edge_rank_peaks: int = 4
    edge_rank_shift_px: int = field(default=20, metadata=limits(ge=0, unit='px'))
    n_refined: int = field(default=2, metadata=limits(ge=1))
    n_refined_max: int = 4
    good_chamfer_px: float = 1.0
    search_step_deg: float = 5.0
    search_shift_px: int = 12
    search_range_steps: tuple[float, ...] = (-0.06, -0.03, 0.03, 0.06)
    body_fit: WireframeOptions = field(default_factory=lambda: WireframeOptions(
        gates_px=(6.0, 4.0, 2.5), iterations_per_gate=1))
    final_fit: WireframeOptions = field(default_factory=lambda: WireframeOptions(
        gates_px=(3.0, 2.0, 1.5), iterations_per_gate=2))
    final_fit_margin: float = 40.0
    polish_steps_deg: tuple[float, ...] = (2.0,)
    reveal_steps_deg: tuple[float, ...] = (6.0,)
    refine_enabled: bool = True
    roi_range_tolerance: float = 0.6
    max_chamfer_px: float = field(default=1.45, metadata=limits(gt=0, unit='px'))
    min_support: float = field(default=0.6, metadata=limits(ge=0, le=1))
    min_appendage_support: float = 0.6
    max_silhouette_candidates: int = field(default=4, metadata=limits(ge=1))
    max_roi_candidates: int = field(default=6, metadata=limits(ge=1))
    max_roi_verified: int = field(default=2, metadata=limits(ge=1))
    choice_templates: int = field(default=48, metadata=limits(ge=0))
    n_exhaustive_hypotheses: int = field(default=10, metadata=limits(ge=0))
    exhaustive_roll_deg: float = field(default=10.0, metadata=limits(gt=0, unit='deg'))
    area_weight: float = 0.1
    prior_modes: str = "both"
    seed: int = 0

    def __post_init__(self) -> None:
        # ranges declared with the fields; what relates two fields is checked here
        check_limits(self)
        if self.prior_modes not in ("both", "window_first", "fixed_first"):
            raise ValueError(f"prior_modes must be 'both', 'window_first' or 'fixed_first', "
                             f"got {self.prior_modes!r}")
        if int(self.n_refined_max) < int(self.n_refined):
            raise ValueError("n_refined_max must be >= n_refined")
        lo, hi = self.range_limits_m
        if not (0 < lo < hi):
            raise ValueError(f"range_limits_m must be 0 < lo < hi, got {self.range_limits_m}")


@dataclass(frozen=True)
class RangeWindow:
    """The ranges (metres) a region is searched over: from a prior and its tolerance, or
    from the ROI size (Chiodini et al., Sec. IV) when there is none.

    Attributes
    ----------
    lo_m, hi_m : the window, metres.
    centre_m : the best single guess (the prior, or the ROI estimate), metres.
    from_prior : whether a prior set it (only then is the window a success gate).
    """

    lo_m: float
    hi_m: float
    centre_m: float
    from_prior: bool

    @classmethod
    def fixed(cls, range_m: float) -> RangeWindow:
        """One range (an attempt that takes the range as known)."""
        return cls(float(range_m), float(range_m), float(range_m), False)

    @classmethod
    def make(cls, options: SilhouetteOptions, range_prior_m: float | None,
             roi_range_m: float | None) -> RangeWindow:
        lim_lo, lim_hi = (float(x) for x in options.range_limits_m)
        if range_prior_m is not None:
            # the prior is off by at most ``tol`` of the true range r: p = r (1 + e),
            # |e| <= tol, so r lies in [p / (1 + tol), p / (1 - tol)]
            p, t = float(range_prior_m), float(options.range_tolerance)
            return cls(p / (1 + t), p / (1 - t), p, True)
        if roi_range_m is not None and math.isfinite(roi_range_m) and roi_range_m > 0:
            c = min(max(float(roi_range_m), lim_lo), lim_hi)
            k = float(options.roi_range_spread)
            return cls(max(lim_lo, c / k), min(lim_hi, c * k), c, False)
        return cls(lim_lo, lim_hi, math.sqrt(lim_lo * lim_hi), False)

    def clamp(self, range_m: NDArray | float) -> NDArray:
        """Ranges brought into the window (metres)."""
        return np.clip(np.asarray(range_m, dtype=float), self.lo_m, self.hi_m)

    def grid(self, step: float) -> NDArray[np.float64]:
        """Ranges from ``lo_m`` to ``hi_m`` in geometric steps of ``1 + step`` (metres)."""
        n = max(1, int(math.ceil(math.log(self.hi_m / self.lo_m) / math.log1p(step))))
        return self.lo_m * (self.hi_m / self.lo_m) ** (np.arange(n + 1) / n)

    def contains(self, range_m: float) -> bool:
        return bool(self.lo_m <= range_m <= self.hi_m)


def similarity_pose(db: ViewDatabase, match: ViewMatch, centroid_uv: NDArray,
                    camera: CameraModel, range_m: float | None = None) -> NDArray[np.float64]:
    """The pose a (view, roll) hypothesis implies without resection.

    The view's pose turned about the optical axis by the roll, moved away by the scale
    ratio, and turned so that the model origin projects where the similarity (roll, scale,
    centroid shift) that maps the view's silhouette onto the measured one puts it.
    ``camera`` is the pinhole camera of the undistorted image. ``range_m`` replaces the
    range the silhouette areas imply (a silhouette that lost or gained parts misleads it).
    """
    v = match.view
    Tv = db.T_cam_model[v]
    o_view = camera.project(Tv[:3, 3][None], distort=False)[0]
    o_meas = rotate_points((o_view - db.centroid[v])[None] * match.scale, match.roll_rad,
                           (0.0, 0.0))[0] + np.asarray(centroid_uv, dtype=float)
    ray = np.array([(o_meas[0] - camera.cx) / camera.fx, (o_meas[1] - camera.cy) / camera.fy,
                    1.0])
    ray /= np.linalg.norm(ray)
    axis = np.cross([0.0, 0.0, 1.0], ray)
    s = np.linalg.norm(axis)
    R_align = (Rotation.from_rotvec(axis / s * math.asin(min(s, 1.0))).as_matrix()
               if s > 1e-12 else np.eye(3))
    R = R_align @ g.rot_z(match.roll_rad)[:3, :3] @ Tv[:3, :3]
    dist = float(np.linalg.norm(Tv[:3, 3])) / match.scale if range_m is None else float(range_m)
    return g.make_transform(R, ray * dist)


def _samples_and_normals(db: ViewDatabase, V: NDArray | slice) -> tuple[NDArray, NDArray]:
    """Contour samples (M, n, 2) of views V, in order along the contour, and their unit
    normals (central differences turned by 90 deg)."""
    full = db.samples_uv[V].astype(float)
    t = np.roll(full, -1, axis=1) - np.roll(full, 1, axis=1)
    nrm = np.stack([t[..., 1], -t[..., 0]], axis=-1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    return full, nrm


@dataclass(eq=False)
class _Hypothesis:
    match: ViewMatch
    T: NDArray
    pnp_ok: bool
    inliers: int
    inlier_ratio: float
    rms_px: float
    inlier_mask: NDArray
    search_score: float = float("inf")
    chamfer_px: float = float("inf")
    support: float = 0.0
    explained: float = float("-inf")
    appendage_support: float = float("nan")


@dataclass
class _Stages:
    reason: str = ""
    roi: object = None
    box: Box | None = None
    crop: NDArray | None = None
    silhouette: Silhouette | None = None
    description: object = None
    matches: list = field(default_factory=list)
    quality: dict = field(default_factory=dict)
    descriptions: list = field(default_factory=list)
    pairs: list = field(default_factory=list)
    match_options: MatchOptions | None = None
    chamfer: DirectionalChamfer | None = None
    measured: MeasuredEdges | None = None
    window: RangeWindow | None = None


class SilhouetteInitializer(InitializerBase):
    """Pose initialization by silhouette matching (see the module docstring).

    The input checks (image, range prior, model) are the shared ones
    (:class:`poseinit.base.InitializerBase`): a bad frame or prior gives a failed result with
    its reason, never an exception; a model without a wireframe gives that reason per frame.

    Parameters
    ----------
    model : the NOMINAL target model.
    camera : the camera's intrinsics (with its distortion: the image is raw).
    database : the view database of this model and camera
        (:func:`poseinit.silhouette.database.build_database`).
    options : :class:`SilhouetteOptions`.

    Raises ``ValueError`` when the database was built for another model, camera, or with
    incompatible options (rebuild it; its key says what it was made from).
    """

    method = METHOD

    def __init__(self, model: TargetModel, camera: CameraModel, database: ViewDatabase,
                 options: SilhouetteOptions | None = None) -> None:
        self.options = options or SilhouetteOptions()
        super().__init__(model, camera, self.options.range_tolerance)
        if not isinstance(database, ViewDatabase):
            raise ValueError(f"database must be a ViewDatabase, got {type(database).__name__}")
        self.model = model
        self.database = database
        if self.problem:
            return  # reported per frame by estimate()
        key = database_key(model, camera, database.grid, database.options)
        if database.key != key:
            raise ValueError(
                f"the view database (key {database.key}) was not built for this model and "
                f"camera (key {key}): rebuild it with build_database(model, camera, ...)")
        self._render_model = model_for_database(model, database.options)
        self._typical_extent_m = database.typical_extent_m()
        self._symmetries = body_symmetries(model.body_size_m)
        self._appendages = appendage_samples(self._render_model)
        railed = with_rail_edges(model)
        self._wireframe = wireframe_of(railed)
        # the search scores many poses: a sparser sampling is as discriminative there
        self._search_wireframe = wireframe_of(railed, spacing_m=0.008)
        self._maps: tuple[NDArray, NDArray] | None = None
        self._shell: NDArray | None = None
        self._rolls_cache: dict = {}
        self._contours: tuple[NDArray, NDArray] | None = None
        # the results of the frame being estimated that both searches of a prior use, per
        # thread (one initializer may serve several threads, e.g. a Dask worker's): the
        # frame's memo by thread id, present only while that thread estimates a frame
        self._frame_memos: dict[int, dict] = {}

    # ------------------------------------------------------------------ helpers
    @property
    def _frame_memo(self) -> dict | None:
        return self._frame_memos.get(threading.get_ident())

    @_frame_memo.setter
    def _frame_memo(self, memo: dict | None) -> None:
        if memo is None:
            self._frame_memos.pop(threading.get_ident(), None)
        else:
            self._frame_memos[threading.get_ident()] = memo

    def _memo(self, key: tuple, make):
        """``make()``, or its value already computed for this frame under ``key`` (the two
        searches of a prior repeat the steps that do not depend on the range window)."""
        memo = self._frame_memo
        if memo is None:
            return make()
        if key not in memo:
            memo[key] = make()
        return memo[key]

    def _roll_pairs(self, desc, mopts: MatchOptions, range_m: float, peaks: int) -> list:
        """:func:`roll_hypotheses` of a candidate's description, once per frame."""
        return self._memo(("rolls", id(desc), float(range_m), float(mopts.range_tolerance),
                           int(peaks)),
                          lambda: roll_hypotheses(desc, self.database, mopts, range_m,
                                                  peaks=int(peaks)))

    def _view_contours(self, V: NDArray, every: int = 1) -> tuple[NDArray, NDArray]:
        """Contour samples and unit normals (M, n / every, 2) of views ``V``, every
        ``every``-th (:func:`_samples_and_normals`), computed once for the whole database:
        every frame places thousands of view contours."""
        if self._contours is None:
            self._contours = _samples_and_normals(self.database, slice(None))
        full, nrm = self._contours
        return full[:, ::every][V], nrm[:, ::every][V]

    def expected_area_px(self, range_m: float) -> float:
        """Median silhouette area (pixels) of the database views moved to ``range_m``."""
        db = self.database
        return float(np.median(db.area * (db.params[:, 0] / float(range_m)) ** 2))

    def _shell_spectra(self) -> NDArray:
        """Signature spectra of one range shell of the database (the signatures are scale
        free: the other shells repeat the same directions)."""
        if self._shell is None:
            rho = self.database.params[:, 0]
            mid = np.unique(rho)[len(np.unique(rho)) // 2]
            self._shell = self.database.signature_spectra()[np.abs(rho - mid) < 1e-9]
        return self._shell

    def _undistort_maps(self) -> tuple[NDArray, NDArray]:
        if self._maps is None:
            cam = self.camera
            mx, my = cv2.initUndistortRectifyMap(cam.K, cam.dist, None, cam.K, cam.size,
                                                 cv2.CV_32FC1)
            self._maps = (mx, my)
        return self._maps

    def undistorted_box(self, box: Box, margin_px: int = 4) -> Box:
        """The box of the undistorted image that holds a box of the raw image."""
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
        mx, my = self._undistort_maps()
        sx = mx[v0:v0 + h, u0:u0 + w]
        sy = my[v0:v0 + h, u0:u0 + w]
        W, H = self.camera.size
        crop = cv2.remap(np.asarray(gray, np.float32), sx, sy, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = (sx >= 0) & (sx <= W - 1) & (sy >= 0) & (sy <= H - 1)
        return crop, valid

    def _choose_silhouette(self, sil: Silhouette, expected_area: float | None):
        """The candidate silhouettes ranked by how much they look like a view of the target
        (polar-signature correlation with the database at the best roll, and area
        plausibility): ``[(score, silhouette, description)]``, best first."""
        db = self.database
        o = self.options
        ranked = []
        for i in range(min(len(sil.candidates), int(o.max_silhouette_candidates))):
            s_i = sil.select(i) if i else sil
            if len(s_i.contour) < 8:
                continue
            try:
                desc = describe_contour(s_i.contour, db.options)
            except ValueError:
                continue
            corr = roll_correlation(desc.signature, spectra=self._shell_spectra()).max()
            score = 1.0 - float(corr)
            if expected_area:
                score += o.area_weight * abs(math.log(desc.moments.area / expected_area))
            ranked.append((score, i, s_i, desc))
        if not ranked:
            return []
        ranked.sort(key=lambda r: (r[0], r[1]))
        return [(r[0], r[2], r[3]) for r in ranked]

    def _view_scales(self, V: NDArray, area_px: NDArray | float,
                     window: RangeWindow) -> NDArray[np.float64]:
        """Scale of views ``V`` to a measured silhouette of ``area_px``: the range its area
        implies for each view, brought into the range window, over the view's range."""
        rho = self.database.params[V, 0]
        implied = rho * np.sqrt(self.database.area[V] / np.asarray(area_px, dtype=float))
        return rho / window.clamp(implied)

    def _edge_evidence(self, desc, dc: DirectionalChamfer, window: RangeWindow,
                       mopts: MatchOptions) -> tuple[float, list]:
        """How well the best views of a candidate silhouette, at their rolls, lie on the
        image edges near it: the smallest mean capped directional chamfer of the
        ``choice_templates`` best (view, roll) pairs by signature, over shifts of
        ``+-edge_rank_shift_px`` (lower is better), and the candidate's roll hypotheses."""
        o = self.options
        pairs = self._roll_pairs(desc, mopts, window.centre_m,
                                 max(int(mopts.roll_peaks), int(o.edge_rank_peaks)))
        top = pairs[: int(o.choice_templates)]
        if not top:
            return float("inf"), pairs
        V = np.array([p[1] for p in top])
        R = np.array([p[2] for p in top])
        scale = self._view_scales(V, float(desc.moments.area), window)
        centre = np.repeat(np.asarray(desc.moments.centroid, dtype=float)[None], len(V), 0)
        pts, _, bins = self._placed_templates(V, R, centre, scale, dc, 6)
        sh = np.arange(-int(o.edge_rank_shift_px), int(o.edge_rank_shift_px) + 1, 10,
                       dtype=float)
        grid = np.stack(np.meshgrid(sh, sh), axis=-1).reshape(-1, 2)
        sc = dc.score_shifted(pts, None, grid, bins=bins).mean(axis=-1)
        return float(sc.min()), pairs

    def _hypothesis(self, match: ViewMatch, meas_uv: NDArray, centroid: NDArray,
                    area: float, rng: np.random.Generator,
                    window: RangeWindow) -> _Hypothesis:
        """A pose for one match: the resection of its correspondences, or its similarity."""
        db = self.database
        o = self.options
        X = db.samples_xyz[match.view][match.cols].astype(float)
        uv = meas_uv[match.rows]
        fin = np.isfinite(X).all(axis=1)
        X, uv = X[fin], uv[fin]
        ropts = o.ransac
        if not o.fixed_pnp_threshold:
            thr = max(2.0, o.pnp_threshold_fraction * math.sqrt(area))
            ropts = replace(ropts, max_reproj_error_px=thr)
        T_sim = similarity_pose(db, match, centroid, self.pinhole,
                                float(window.clamp(match.implied_range_m)))
        pnp = estimate_pose_ransac(X, uv, self.pinhole, ropts, rng=rng)
        ok = bool(pnp.success)
        if ok:
            # a resection that flips the model far from the match, or puts it far from the
            # match's range or outside the range window, is not this view's
            d = g.rotation_error_rad(pnp.T_cam_model, T_sim)
            tol = 1 + float(o.pnp_range_tolerance)
            z = float(pnp.T_cam_model[2, 3])
            r = float(np.linalg.norm(pnp.T_cam_model[:3, 3]))
            ok = (d < math.radians(35.0) and 1 / tol < z / T_sim[2, 3] < tol
                  and window.lo_m / tol <= r <= window.hi_m * tol)
        n_in = int(pnp.num_inliers) if ok else 0
        return _Hypothesis(match=match, T=pnp.T_cam_model if ok else T_sim, pnp_ok=ok,
                           inliers=n_in, inlier_ratio=n_in / max(len(X), 1),
                           rms_px=float(pnp.rms_px) if ok else float("nan"),
                           inlier_mask=pnp.inliers if ok else np.zeros(len(X), dtype=bool))

    def _placed_templates(self, V: NDArray, R: NDArray, centre: NDArray, scale: NDArray,
                          dc: DirectionalChamfer, every: int
                          ) -> tuple[NDArray, NDArray, NDArray]:
        """Contour samples of views ``V`` (every ``every``-th) turned by rolls ``R``, scaled
        by ``scale`` and put at ``centre`` (M, 2): points (M, K, 2), normals (M, K, 2),
        their orientation bins (M, K)."""
        db = self.database
        q, nr = self._view_contours(V, every)
        d = (q - db.centroid[V][:, None]) * np.asarray(scale)[:, None, None]
        c, s_ = np.cos(R)[:, None], np.sin(R)[:, None]
        pts = np.stack([c * d[..., 0] - s_ * d[..., 1], s_ * d[..., 0] + c * d[..., 1]],
                       -1) + np.asarray(centre)[:, None]
        nn = np.stack([c * nr[..., 0] - s_ * nr[..., 1], s_ * nr[..., 0] + c * nr[..., 1]], -1)
        return pts, nn, dc.bins(nn)

    def _edge_ranked(self, descs: list, dc: DirectionalChamfer, window: RangeWindow,
                     mopts: MatchOptions, first_pairs: list | None = None
                     ) -> list[_Hypothesis]:
        """Hypotheses from the views whose contour, placed by the roll and the range, lies
        best on the image edges (see ``SilhouetteOptions.n_edge_hypotheses``).

        ``descs`` are the descriptions of the candidate silhouettes: each proposes its
        views and rolls, placed at its centroid, and the best placements of all compete (a
        silhouette that is clutter, or merged with it, still leaves the target's outline
        on the image edges near another candidate). ``first_pairs`` are the roll
        hypotheses of ``descs[0]`` if already computed.

        Two passes: every (view, roll) at coarse shifts with a sparse sampling of its
        contour, then the best of them with a denser one and a finer shift."""
        o = self.options
        db = self.database
        if int(o.n_edge_hypotheses) < 1:
            return []
        V_, R_, S_, C_, A_ = [], [], [], [], []
        for i, desc in enumerate(descs):
            pairs = first_pairs if (i == 0 and first_pairs is not None) else roll_hypotheses(
                desc, db, mopts, window.centre_m, peaks=int(o.edge_rank_peaks))
            V_ += [p[1] for p in pairs]
            R_ += [p[2] for p in pairs]
            S_ += [p[0] for p in pairs]
            C_ += [desc.moments.centroid] * len(pairs)
            A_ += [float(desc.moments.area)] * len(pairs)
        if not V_:
            return []
        V, R, sig = np.array(V_), np.array(R_), np.array(S_)
        centre = np.array(C_, dtype=float)
        # the range is searched too: each (view, roll) at the range its silhouette area
        # implies, at the window's centre, and at the window's grid ranges near the implied
        # one (a silhouette merged with clutter, or missing a part, misleads its area)
        rho = db.params[V, 0]
        implied = window.clamp(rho * np.sqrt(db.area[V] / np.array(A_)))
        ranges = window.grid(float(o.range_step))
        near = np.abs(np.log(ranges[None] / implied[:, None])) <= math.log(
            1.0 + float(o.range_search_span))
        cand = np.column_stack([implied, np.full(len(V), window.centre_m),
                                np.where(near, ranges[None], np.nan)])
        pair, col = np.nonzero(np.isfinite(cand))
        V, R, sig, centre = V[pair], R[pair], sig[pair], centre[pair]
        scale = db.params[V, 0] / cand[pair, col]

        def placed(sel: NDArray, every: int) -> tuple[NDArray, NDArray, NDArray]:
            return self._placed_templates(V[sel], R[sel], centre[sel], scale[sel], dc, every)

        coarse = 10
        sh = np.arange(-int(o.edge_rank_shift_px), int(o.edge_rank_shift_px) + 1, coarse,
                       dtype=float)
        grid = np.stack(np.meshgrid(sh, sh), axis=-1).reshape(-1, 2)
        # pass 1: every template, coarse shifts, a sixth of its samples
        everyone = np.arange(len(V))
        keep = max(8 * int(o.n_edge_hypotheses), 64)
        if len(V) > keep:
            pts, _, bins = placed(everyone, 6)
            sc = dc.score_shifted(pts, None, grid, bins=bins).mean(axis=-1)
            sel = np.argsort(sc.min(axis=1), kind="stable")[:keep]
        else:
            sel = everyone
        # pass 2: the best, a third of the samples, coarse then finer shifts around the best
        pts, _, bins = placed(sel, 3)
        sc = dc.score_shifted(pts, None, grid, bins=bins).mean(axis=-1)
        g0 = grid[np.argmin(sc, axis=1)]  # (K, 2)
        f = np.arange(-coarse // 2, coarse // 2 + 1, coarse // 2, dtype=float)
        fine = np.stack(np.meshgrid(f, f), axis=-1).reshape(-1, 2)
        offs = g0[:, None] + fine[None]  # (K, 9, 2)
        sc = dc.score_shifted(pts, None, offs, bins=bins).mean(axis=-1)
        gi = np.argmin(sc, axis=1)
        best = np.full(len(V), np.inf)
        best[sel] = sc[np.arange(len(sel)), gi]
        shift = np.zeros((len(V), 2))
        shift[sel] = offs[np.arange(len(sel)), gi]
        # one range per (view, roll): its best
        order = np.lexsort((best, pair))
        first = np.ones(len(order), dtype=bool)
        first[1:] = pair[order[1:]] != pair[order[:-1]]
        uniq = order[first]
        out = []
        for m in uniq[np.argsort(best[uniq], kind="stable")][: int(o.n_edge_hypotheses)]:
            v = int(V[m])
            mt = ViewMatch(view=v, roll_rad=float(R[m]), scale=float(scale[m]),
                           implied_range_m=float(db.params[v, 0] / scale[m]),
                           signature_score=float(sig[m]), distance=float("nan"),
                           rows=np.zeros(0, np.intp), cols=np.zeros(0, np.intp),
                           costs=np.zeros(0, np.float32))
            T = similarity_pose(db, mt, centre[m] + shift[m], self.pinhole,
                                float(db.params[v, 0] / scale[m]))
            out.append(_Hypothesis(match=mt, T=T, pnp_ok=False, inliers=0, inlier_ratio=0.0,
                                   rms_px=float("nan"), inlier_mask=np.zeros(0, bool)))
        return out

    def _passes(self, h: _Hypothesis) -> bool:
        """Whether a verified hypothesis passes the quality gates of a success."""
        o = self.options
        return bool(h.chamfer_px <= o.max_chamfer_px and h.support >= o.min_support
                    and h.appendage_support >= o.min_appendage_support)

    def _roll_templates(self, range_m: float) -> tuple[NDArray, ...]:
        """Every view of the range shell nearest ``range_m`` at every roll of
        ``exhaustive_roll_deg``: (views, rolls, contour samples about the projected model
        origin, their normals), the samples every sixth and rotated by the roll, unscaled."""
        o = self.options
        db = self.database
        rho = db.params[:, 0]
        shell = np.unique(rho)[np.argmin(np.abs(np.unique(rho) - range_m))]
        key = (float(shell), float(o.exhaustive_roll_deg))
        if self._rolls_cache.get("key") != key:
            V = np.nonzero(np.abs(rho - shell) < 1e-9)[0]
            rolls = np.radians(np.arange(0.0, 360.0, float(o.exhaustive_roll_deg)))
            full, nrm = self._view_contours(V)
            origin = self.pinhole.project(db.T_cam_model[V, :3, 3], distort=False)
            q = full[:, ::6] - origin[:, None]
            nr = nrm[:, ::6]
            c, s_ = np.cos(rolls)[None, :, None], np.sin(rolls)[None, :, None]
            pts = np.stack([c * q[:, None, :, 0] - s_ * q[:, None, :, 1],
                            s_ * q[:, None, :, 0] + c * q[:, None, :, 1]], -1)
            nn = np.stack([c * nr[:, None, :, 0] - s_ * nr[:, None, :, 1],
                           s_ * nr[:, None, :, 0] + c * nr[:, None, :, 1]], -1)
            self._rolls_cache = {"key": key, "value": (V, rolls, pts, nn)}
        return self._rolls_cache["value"]

    def _exhaustive(self, T_ref: NDArray, dc: DirectionalChamfer,
                    window: RangeWindow) -> list[_Hypothesis]:
        """Hypotheses from every view at every roll with the model origin where ``T_ref``
        projects it, at T_ref's range (brought into the window): the best
        ``n_exhaustive_hypotheses`` by the directional chamfer of their contours over small
        shifts. For an image whose silhouette misled the view and roll search."""
        o = self.options
        db = self.database
        rng = float(window.clamp(np.linalg.norm(T_ref[:3, 3])))
        V, rolls, pts, nn = self._roll_templates(rng)
        o_ref = self.pinhole.project(T_ref[:3, 3][None], distort=False)[0]
        scale = (db.params[V, 0] / rng)[:, None, None, None]
        P = pts * scale + o_ref  # (V, R, K, 2)
        bins = dc.bins(nn)
        sh = np.arange(-6.0, 7.0, 6.0)
        grid = np.stack(np.meshgrid(sh, sh), axis=-1).reshape(-1, 2)
        sc = dc.score_shifted(P, None, grid, bins=bins).mean(axis=-1)  # (V, R, G)
        best = sc.min(axis=-1).reshape(-1)  # (V * R)
        gi = sc.reshape(len(best), -1).argmin(axis=1)
        out = []
        for m in np.argsort(best)[: int(o.n_exhaustive_hypotheses)]:
            vi, ri = divmod(int(m), len(rolls))
            v = int(V[vi])
            roll = float(rolls[ri])
            mt = ViewMatch(view=v, roll_rad=roll, scale=float(db.params[v, 0] / rng),
                           implied_range_m=rng, signature_score=float("nan"),
                           distance=float("nan"), rows=np.zeros(0, np.intp),
                           cols=np.zeros(0, np.intp), costs=np.zeros(0, np.float32))
            # the centroid that puts the view's origin at o_ref (+ the best shift)
            o_view = self.pinhole.project(db.T_cam_model[v, :3, 3][None], distort=False)[0]
            off = rotate_points((o_view - db.centroid[v])[None] * mt.scale, roll, (0.0, 0.0))[0]
            T = similarity_pose(db, mt, o_ref + grid[gi[m]] - off, self.pinhole, rng)
            out.append(_Hypothesis(match=mt, T=T, pnp_ok=False, inliers=0, inlier_ratio=0.0,
                                   rms_px=float("nan"), inlier_mask=np.zeros(0, bool)))
        return out

    def _verify(self, hyps: list[_Hypothesis], meas: MeasuredEdges,
                dc: DirectionalChamfer, window: RangeWindow) -> _Hypothesis:
        """Stage 4: search, align, choose the symmetric variant, align again; the best."""
        o = self.options
        wf = self._wireframe
        body = ~wf.antenna
        sw = self._search_wireframe
        for h in hyps:
            h.T, h.search_score = local_search(h.T, sw, self.pinhole, dc, use=~sw.antenna,
                                               step_deg=o.search_step_deg,
                                               shift_px=int(o.search_shift_px),
                                               range_steps=(o.search_range_steps
                                                            if window.hi_m > window.lo_m
                                                            else ()))
        ranked = sorted(hyps, key=lambda h: h.search_score)
        done: list[_Hypothesis] = []
        for h in ranked:
            # adaptive effort: the first hypotheses always, more only while none fits well
            if len(done) >= int(o.n_refined) and (
                    len(done) >= int(o.n_refined_max)
                    or min(d.chamfer_px for d in done) <= o.good_chamfer_px):
                break
            fb = fit_wireframe(h.T, wf, self.pinhole, meas, o.body_fit, use=body)
            variants = [fb.T_cam_model @ g.make_transform(S) for S in self._symmetries]
            app = [appendage_score(Tv, self._appendages, self.pinhole, dc) for Tv in variants]
            k = int(np.argmin(app))
            h.T = variants[k]
            h.chamfer_px, h.support, h.explained = wireframe_scores(
                h.T, wf, self.pinhole, meas, o.final_fit.cap_px, o.final_fit.agreement)
            done.append(h)
        # the explained edge, not the mean chamfer, decides: a pose that hides a face with
        # faint edges has the lower mean (see wireframe_scores); the final alignment, the
        # costly one, is for the best alone (and the runner-up, when it is close)
        done.sort(key=lambda h: -h.explained)
        for h in done[: 1 + (len(done) > 1 and done[1].explained
                             >= done[0].explained - o.final_fit_margin)]:
            ff = fit_wireframe(h.T, wf, self.pinhole, meas, o.final_fit)
            h.T, h.chamfer_px, h.support = ff.T_cam_model, ff.chamfer_px, ff.support
            h.explained = ff.explained
        best = max(done[:2], key=lambda h: h.explained)
        # polish: the LM stops in the nearest minimum; a finer search around it (rotations
        # of a few degrees, shifts of a few pixels) with the whole wireframe finds deeper ones
        for step in o.polish_steps_deg:
            Ts, _ = local_search(best.T, sw, self.pinhole, dc, step_deg=step, shift_px=4,
                                 shift_step_px=2)
            ff = fit_wireframe(Ts, wf, self.pinhole, meas, o.final_fit)
            if ff.explained > best.explained:
                best.T, best.chamfer_px, best.support = ff.T_cam_model, ff.chamfer_px, ff.support
                best.explained = ff.explained
        # a face that the fit turned out of view (its edges faint) comes back only through a
        # search that scores every pose by what it shows (see explained_search)
        for step in o.reveal_steps_deg:
            Ts, _ = explained_search(best.T, sw, self.pinhole, dc, step_deg=step)
            if np.allclose(Ts, best.T):
                continue
            ff = fit_wireframe(Ts, wf, self.pinhole, meas, o.final_fit)
            if ff.explained > best.explained:
                best.T, best.chamfer_px, best.support = ff.T_cam_model, ff.chamfer_px, ff.support
                best.explained = ff.explained
        best.appendage_support = appendage_support(best.T, self._appendages, self.pinhole, meas)
        return best

    def _roi(self, gray: NDArray, range_prior_m: float | None) -> RoiResult:
        f = math.sqrt(self.pinhole.fx * self.pinhole.fy)
        expected = (f * self._typical_extent_m / range_prior_m) if range_prior_m else None
        return weak_gradient_roi(gray, self.options.extraction.roi, expected_extent_px=expected,
                                 focal_px=f, target_size_m=self._typical_extent_m)

    def _silhouette_and_matches(self, image: NDArray, range_prior_m: float | None,
                                timings: dict[str, float], roi: RoiResult | None = None,
                                gray: NDArray | None = None,
                                fixed_range_m: float | None = None) -> _Stages:
        """Stages 1 and 2: ROI (or the given one), undistorted crop, silhouette, its
        description, matches."""
        o = self.options
        db = self.database
        t0 = time.perf_counter()
        gray = to_gray(image) if gray is None else gray
        if roi is None:
            roi = self._roi(gray, range_prior_m)
        if not roi.ok:
            timings["extract"] = time.perf_counter() - t0
            return _Stages(reason=f"no region of interest: {roi.reason}", roi=roi)
        box = self.undistorted_box(roi.box)
        window = (RangeWindow.fixed(fixed_range_m) if fixed_range_m is not None
                  else RangeWindow.make(o, range_prior_m, roi.range_m))
        rng_ref = window.centre_m
        exp_area = self.expected_area_px(rng_ref)
        # the two searches of a prior (its range, its window) extract the same region with
        # the same expected area: the second takes the first's silhouettes (one frame's)
        memo = self._frame_memo if self._frame_memo is not None else {}
        key = (tuple(int(x) for x in box), float(exp_area))
        hit = key in memo
        if not hit:
            crop, valid = self.undistort_crop(gray, box)
            sil = extract_in_roi(crop, box, self.camera.size, o.extraction, valid=valid,
                                 expected_area_px=exp_area, roi=roi)
            memo[key] = (crop, sil, self._choose_silhouette(sil, exp_area) if sil.ok else [])
        crop, sil, ranked = memo[key]
        ranked = list(ranked)
        # a frame's extraction time is that of the search that did it
        if not hit or "extract" not in timings:
            timings["extract"] = time.perf_counter() - t0
        if not sil.ok:
            return _Stages(reason=sil.reason, roi=roi, box=box, crop=crop, silhouette=sil,
                           window=window)
        t0 = time.perf_counter()
        if not ranked:
            timings["match"] = time.perf_counter() - t0
            return _Stages(reason="no candidate silhouette has a contour that can be described "
                                  "(too few points or degenerate): no target outline in the ROI",
                           roi=roi, box=box, crop=crop, silhouette=sil, window=window)
        mopts = o.matching
        # the view pre-selection is never tighter than the range window
        tol = o.roi_range_tolerance if range_prior_m is None else o.range_tolerance
        mopts = replace(mopts, range_tolerance=max(float(mopts.range_tolerance), float(tol)))
        ie = sil.image_edges
        me = MeasuredEdges(points=ie.points, normals=ie.normals, mask=sil.mask, box=sil.box,
                           contour=sil.edges)
        dc = (self._memo(("chamfer",) + key,
                         lambda: DirectionalChamfer(me, cap_px=o.body_fit.cap_px + 2.0))
              if len(ie) >= 20 else None)
        # the candidate whose best views lie best on the image edges is the target: a
        # clutter blob can look like a view, it rarely has the target's edges around it
        # (one roll search per candidate also serves the matching and the edge ranking)
        edge_scores: list[float] = []
        pairs = None
        if dc is not None and len(ranked) > 1 and o.choice_templates > 0:
            ev = [self._edge_evidence(r[2], dc, window, mopts) for r in ranked]
            edge_scores = [e[0] for e in ev]
            k = int(np.argmin(edge_scores))
            ranked = [ranked[k]] + ranked[:k] + ranked[k + 1:]
            pairs = ev[k][1]
        cand_score, sil, desc = ranked[0]
        # the image edges are the ROI's, whichever candidate: only the silhouette changes
        me.mask, me.contour = sil.mask, sil.edges
        descs = [r[2] for r in ranked]
        peaks = max(int(mopts.roll_peaks), int(o.edge_rank_peaks))
        if pairs is None:
            pairs = self._roll_pairs(desc, mopts, rng_ref, peaks)
        # the shape-context matches depend on the pairs alone: memoised with them when they
        # are the candidate's own at rng_ref (they are whenever the window's centre is it)
        if pairs is self._roll_pairs(desc, mopts, rng_ref, peaks):
            matches = self._memo(("matches", id(desc), float(rng_ref),
                                  float(mopts.range_tolerance), peaks),
                                 lambda: match_views(desc, db, mopts, rng_ref, pairs=pairs))
        else:
            matches = match_views(desc, db, mopts, rng_ref, pairs=pairs)
        timings["match"] = time.perf_counter() - t0
        quality: dict[str, float] = {"silhouette_area_px": float(desc.moments.area),
                                     "range_roi_m": float(roi.range_m or float("nan")),
                                     "candidates": float(len(matches)),
                                     "silhouette_score": cand_score,
                                     "silhouette_edge_score": (min(edge_scores) if edge_scores
                                                               else float("nan"))}
        reason = "" if matches else ("no database view is compatible with the silhouette's "
                                     "size and range")
        return _Stages(reason=reason, roi=roi, box=box, crop=crop, silhouette=sil,
                       description=desc, matches=matches, quality=quality,
                       descriptions=descs, pairs=pairs, match_options=mopts, chamfer=dc,
                       measured=me, window=window)

    def match(self, image: NDArray, range_prior_m: float | None = None
              ) -> tuple[object, list[ViewMatch], str]:
        """Stages 1 and 2 alone: ``(description, matches, reason)`` of an image.

        The measured silhouette's :class:`~poseinit.silhouette.database.ContourDescription`
        (None on failure) and its best (view, roll) matches, best first; ``reason`` says why
        there are none. For benchmarks and diagnostics (the shape-context comparison).
        """
        hint, why = parse_range_prior(range_prior_m, self.prior_tolerance)
        why = self.problem or why or check_image(image, self.camera)
        if why:
            return None, [], why
        self._frame_memo = {}
        try:
            st = self._silhouette_and_matches(image, None if hint is None else hint.range_m, {})
        finally:
            self._frame_memo = None
        return st.description, st.matches, st.reason

    # ------------------------------------------------------------------ the method
    def _estimate(self, image: NDArray, hint, debug: bool = False) -> PoseInitResult:
        self._frame_memo = {}
        try:
            return self._estimate_frame(image, hint, debug)
        finally:
            self._frame_memo = None  # one frame's images: not kept between frames

    def _estimate_frame(self, image: NDArray, hint, debug: bool = False) -> PoseInitResult:
        """Estimate ``T_cam_model`` from one raw (distorted) grey or BGR image (checked by
        :meth:`poseinit.base.InitializerBase.estimate`, which calls this).

        Parameters
        ----------
        image : (H, W) grey or (H, W, 3) BGR image of the camera's size, any numeric dtype.
        hint : :class:`poseinit.base.RangeHint` (the coarse range, metres, within
            ``options.range_tolerance`` of the true one) or None (from the ROI size).
        debug : fill ``result.debug`` with the debug images.

        Returns
        -------
        PoseInitResult (``method="silhouette"``). ``success=False`` with a reason for an
        empty or black image, no target in view, a target cut by the image border, no
        view that matches, or a fit below the quality gates.
        """
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        range_prior_m = None if hint is None else float(hint.range_m)
        o = self.options
        dbg_imgs: dict[str, NDArray] = {}

        def failed(reason: str, quality: dict | None = None) -> PoseInitResult:
            r = PoseInitResult.failure(METHOD, reason, **(quality or {}))
            r.debug, r.timings_s = dbg_imgs, timings
            timings["total"] = time.perf_counter() - t_start
            return r

        gray = to_gray(image)
        roi = self._roi(gray, range_prior_m)
        prior_window = (RangeWindow.make(o, range_prior_m, None) if range_prior_m is not None
                        else None)
        # a prior is tried as the range (when it is right, the fit needs nothing else), and
        # the range is searched over the prior's window, as over the ROI's without one
        window_first = o.prior_modes == "window_first"
        modes: list[float | None] = (([None, range_prior_m] if window_first
                                      else [range_prior_m, None]) if range_prior_m else [None])
        result = None
        for k, fixed in enumerate(modes):
            r = self._regions(image, gray, roi, range_prior_m, fixed, timings, dbg_imgs,
                              debug and k == 0, failed, t_start)
            rng_fit = r.quality.get("range_fit_m", float("nan"))
            if r.success and prior_window is not None and not prior_window.contains(rng_fit):
                r = failed(f"the best pose is at {rng_fit:.2f} m, outside the range prior's "
                           f"window {prior_window.lo_m:.2f}-{prior_window.hi_m:.2f} m "
                           f"(tolerance {o.range_tolerance:.0%}): the prior is off by more, "
                           "or the fit is wrong", r.quality)
            r.quality["range_mode"] = float(k)
            if o.prior_modes != "both" and r.success:
                return r
            # both modes run: a prior that is off still lets the fit at its range pass the
            # gates at times (the panels' grid lines parallel the outline); the fit that
            # lies closer to the image edges wins
            if r.success and result is not None and result.success:
                return r if r.quality["chamfer_px"] < result.quality["chamfer_px"] else result
            if result is None or (r.success and not result.success):
                result = r
        return result

    def _regions(self, image: NDArray, gray: NDArray, roi: RoiResult,
                 range_prior_m: float | None, fixed_range_m: float | None, timings: dict,
                 dbg_imgs: dict, debug: bool, failed, t_start: float) -> PoseInitResult:
        """Stages 1 to 5 on the best ROI cluster, then on the next ones when it fails."""
        o = self.options
        first = self._attempt(image, gray, roi, range_prior_m, timings, dbg_imgs, debug,
                              failed, fixed_range_m=fixed_range_m)
        # a fit that fails may have looked at clutter: the next clusters of strong
        # gradients get their turn (the target's own cluster can rank below a dense patch
        # of clutter of about its size)
        tried = 1
        if not first.success and roi.ok and int(o.max_roi_candidates) > 1:
            f = math.sqrt(self.pinhole.fx * self.pinhole.fy)
            # each stage's time summed over the regions tried
            rt: dict[str, float] = {}

            def add_times() -> None:
                for k, v in rt.items():
                    timings[k] = timings.get(k, 0.0) + v
                rt.clear()

            staged = []
            for i in range(1, min(len(roi.candidates), int(o.max_roi_candidates))):
                roi_i = roi_of_candidate(roi, i, o.extraction.roi, self.camera.size,
                                         focal_px=f, target_size_m=self._typical_extent_m)
                if roi_i.touches_border:
                    continue
                st = self._silhouette_and_matches(image, range_prior_m, rt, roi=roi_i,
                                                  gray=gray, fixed_range_m=fixed_range_m)
                add_times()
                if st.reason or st.chamfer is None:
                    continue
                ev = st.quality.get("silhouette_edge_score", float("nan"))
                if not math.isfinite(ev):
                    ev = self._edge_evidence(st.description, st.chamfer, st.window,
                                             st.match_options or o.matching)[0]
                staged.append((ev, i, roi_i, st))
            # the regions whose silhouettes have the target's edges around them first;
            # the costly verification for the most promising ones only
            staged.sort(key=lambda x: (x[0], x[1]))
            for _, i, roi_i, st in staged[: max(1, int(o.max_roi_verified))]:
                tried += 1
                r = self._attempt(image, gray, roi_i, range_prior_m, rt, {}, False,
                                  failed, stages=st, fixed_range_m=fixed_range_m)
                add_times()
                if r.success:
                    r.timings_s = timings
                    r.quality["roi_rank"] = float(i)
                    r.quality["regions_tried"] = float(tried)
                    if debug:
                        r.debug = {**dbg_imgs, **r.debug}
                    timings["total"] = time.perf_counter() - t_start
                    return r
        first.quality["regions_tried"] = float(tried)
        timings["total"] = time.perf_counter() - t_start
        return first

    def _attempt(self, image: NDArray, gray: NDArray, roi: RoiResult,
                 range_prior_m: float | None, timings: dict, dbg_imgs: dict, debug: bool,
                 failed, stages: _Stages | None = None,
                 fixed_range_m: float | None = None) -> PoseInitResult:
        """Stages 1 to 5 on one region of interest (``stages``: 1 and 2 already done)."""
        o = self.options
        db = self.database
        st = stages or self._silhouette_and_matches(image, range_prior_m, timings, roi=roi,
                                                    gray=gray, fixed_range_m=fixed_range_m)
        sil, crop, box, roi = st.silhouette, st.crop, st.box, st.roi
        if debug and roi is not None and roi.ok:
            dbg_imgs["roi"] = dbg.draw_roi(gray, roi.box, roi.candidates)
        if debug and crop is not None:
            dbg_imgs["silhouette"] = dbg.draw_silhouette(crop, (0, 0, box[2], box[3]),
                                                         sil.mask if sil else None, None)
        if st.reason:
            return failed(st.reason, st.quality)
        desc, matches, quality = st.description, st.matches, st.quality
        window = st.window
        area = float(desc.moments.area)

        # 3. resection of the best matches
        t0 = time.perf_counter()
        gen = np.random.default_rng(o.seed)
        hyps = []
        for m in matches[: int(o.n_pose_hypotheses)]:
            h = self._hypothesis(m, desc.samples, desc.moments.centroid, area, gen,
                                 window)
            hyps.append(h)
            if h.pnp_ok:
                # the match's own pose competes with its resection (wrong correspondences
                # can pull a resection off)
                T_sim = similarity_pose(db, m, desc.moments.centroid, self.pinhole,
                                        float(window.clamp(m.implied_range_m)))
                hyps.append(replace(h, T=T_sim, pnp_ok=False, inliers=0, inlier_ratio=0.0,
                                    rms_px=float("nan"),
                                    inlier_mask=np.zeros_like(h.inlier_mask)))
        timings["pose"] = time.perf_counter() - t0

        # 4. verification and refinement on the image edges
        t0 = time.perf_counter()
        ie = sil.image_edges
        meas = st.measured or MeasuredEdges(points=ie.points, normals=ie.normals,
                                            mask=sil.mask, box=sil.box, contour=sil.edges)
        if o.refine_enabled and len(ie) >= 20:
            dc = st.chamfer or DirectionalChamfer(meas, cap_px=o.body_fit.cap_px + 2.0)
            hyps += self._edge_ranked(st.descriptions[: max(1, int(o.n_edge_silhouettes))], dc,
                                      window, st.match_options or o.matching, st.pairs)
            best = self._verify(hyps, meas, dc, window)
            if o.n_exhaustive_hypotheses > 0 and not self._passes(best):
                # every view at every roll, placed where the best pose put the target
                alt = self._exhaustive(best.T, dc, window)
                if alt:
                    b2 = self._verify(alt, meas, dc, window)
                    hyps += alt
                    if self._passes(b2) or b2.explained > best.explained:
                        best = b2
        else:
            best = hyps[0]
        T = best.T
        rc = render_contour(self._render_model, T, self.pinhole, db.options.closing_px)
        sc = score_pose(rc, meas, 5.0) if rc is not None else {}
        timings["refine"] = time.perf_counter() - t0
        m = best.match
        quality.update({
            "inliers": float(best.inliers), "inlier_ratio": best.inlier_ratio,
            "reprojection_rms_px": best.rms_px, "shape_distance": m.distance,
            "signature_score": m.signature_score, "view_index": float(m.view),
            "roll_deg": math.degrees(m.roll_rad), "implied_range_m": m.implied_range_m,
            "hypothesis_rank": float(next(i for i, h in enumerate(hyps) if h is best)), "resection_ok": float(best.pnp_ok),
            "chamfer_px": best.chamfer_px, "edge_support": best.support, "explained": best.explained,
            "appendage_support": best.appendage_support, "search_score": best.search_score,
            "iou": float(sc.get("iou", 0.0)), "contour_coverage": float(sc.get("coverage", 0.0)),
            "range_fit_m": float(np.linalg.norm(T[:3, 3])),
            "range_window_lo_m": window.lo_m, "range_window_hi_m": window.hi_m,
        })
        quality.update(self._shared_quality(T, best, hyps, crop, box, sil, roi))
        if debug:
            self._debug_matches(dbg_imgs, crop, box, sil, desc, best, rc, T)
        reason = ""
        if rc is None:
            reason = "the best pose puts the model out of the image or behind the camera"
        elif o.refine_enabled and len(ie) < 20:
            reason = (f"too few image edges in the ROI ({len(ie)}) to verify the pose: the "
                      "target is too small, too dim or blurred")
        elif o.refine_enabled and (best.chamfer_px > o.max_chamfer_px
                                   or best.support < o.min_support):
            reason = (f"the best pose fits the image edges poorly (chamfer "
                      f"{best.chamfer_px:.2f} px, max {o.max_chamfer_px:.2f}; support "
                      f"{best.support:.2f}, min {o.min_support:.2f}): wrong view, clutter "
                      "merged with the target, or no target")
        elif o.refine_enabled and best.appendage_support < o.min_appendage_support:
            reason = (f"the antennas and markers find too few edges at the best pose "
                      f"(support {best.appendage_support:.2f}, min "
                      f"{o.min_appendage_support:.2f}): the body fits, but which of its "
                      "symmetric poses it is stays uncertain")
        elif not o.refine_enabled and not best.pnp_ok:
            reason = "the resection of the best view's correspondences failed"
        return PoseInitResult(method=METHOD, success=not reason,
                              T_cam_model=None if reason else T, reason=reason,
                              quality=quality, debug=dbg_imgs, timings_s=timings)

    def _shared_quality(self, T: NDArray, best: _Hypothesis, hyps: list[_Hypothesis],
                        crop: NDArray, box: Box, sil: Silhouette, roi: RoiResult
                        ) -> dict[str, float]:
        """The scene-independent quality keys (:func:`poseinit.base.pose_quality`) of the
        final pose: the wireframe samples visible at T against the ROI's thin image edges.
        The margin is the best pose's edge support minus the best support of a verified
        hypothesis more than 10 deg away from it (up to the body's symmetries)."""
        ie = sil.image_edges
        gx, gy = sobel_gradients(np.asarray(crop, np.float32), self.options.extraction.edge_sigma_px)
        em = np.zeros(crop.shape[:2], np.uint8)
        if len(ie):
            c = np.clip(np.rint(ie.points[:, 0] - box[0]).astype(np.intp), 0, crop.shape[1] - 1)
            r = np.clip(np.rint(ie.points[:, 1] - box[1]).astype(np.intp), 0, crop.shape[0] - 1)
            em[r, c] = 255
        nem = NearestEdgeMap.build(box, em, gx, gy)
        wf = self._wireframe
        others = [h.support for h in hyps if h is not best and h.support > 0
                  and min(g.rotation_error_rad(h.T @ g.make_transform(S), T)
                          for S in self._symmetries) > math.radians(10.0)]
        margin = best.support - (max(others) if others else 0.0)
        return pose_quality(T, wf.points, wf.dirs, wf.visible(T).astype(float), self.pinhole,
                            nem, fit_rms_px=float("nan"), margin=margin,
                            range_roi_m=roi.range_m if roi is not None else None,
                            symmetries=self._symmetries,
                            visible=lambda Ta: wf.visible(Ta).astype(float))

    def _debug_matches(self, out: dict, crop: NDArray, box: Box, sil: Silhouette, desc,
                       best: _Hypothesis, rc, T: NDArray) -> None:
        db = self.database
        m = best.match
        local = (0, 0, box[2], box[3])
        off = np.array(box[:2], dtype=float)
        out["silhouette"] = dbg.draw_silhouette(crop, local, sil.mask, sil.edges - off)
        vs = db.samples_uv[m.view][m.cols].astype(float)
        # view samples brought into the image by the similarity of the match
        vs = rotate_points((vs - db.centroid[m.view]) * m.scale, m.roll_rad, (0.0, 0.0))
        vs = vs + desc.moments.centroid
        inl = np.zeros(len(m.rows), dtype=bool)
        fin = np.isfinite(db.samples_xyz[m.view][m.cols]).all(axis=1)
        if best.pnp_ok:
            inl[np.nonzero(fin)[0][best.inlier_mask]] = True
        out["matches"] = dbg.draw_matches(crop, local, desc.samples[m.rows] - off, vs - off, inl)
        cam = replace(self.pinhole, cx=self.pinhole.cx - box[0], cy=self.pinhole.cy - box[1])
        out["model"] = dbg.draw_model(crop, local, cam, T, self.model.segments,
                                      rc.edges - off if rc is not None else None)
