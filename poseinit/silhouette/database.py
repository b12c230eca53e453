"""The view database: silhouettes of the nominal target seen from a sphere of viewpoints.

Each view is the nominal target model rendered (pinhole camera: the measured images are
undistorted first) from a camera on a sphere centred on the model origin, at range ``rho``,
elevation ``beta`` (above the model's xy plane) and azimuth ``alpha`` (about the model's z
axis, from +x towards +y), looking at the origin with the model's +z axis up in the image:
the views share one roll. For each view the database keeps

* the outer contour, sampled at ``n_samples`` regular arc-length positions (pixels) with the
  3D model point behind every sample (from the depth buffer; NaN where there is none),
* image moments (:class:`poseinit.silhouette.contour.ShapeMoments`: Hu invariants,
  normalised central moments, orientation, elongation, area, perimeter),
* shape contexts of the samples (counts, :func:`shape_context`), and the polar signature
  used for the roll search (:mod:`poseinit.silhouette.signature`).

The database is plain arrays; :meth:`ViewDatabase.to_bytes` / :meth:`ViewDatabase.from_bytes`
serialise it (an ``.npz`` archive in memory: no file I/O here). :func:`database_key` is a
hash of everything the content depends on (model geometry, grid, camera, options, format),
so a cache keyed by it (``labrig.dbcache.load_or_build``) rebuilds when any of them changes.

References
----------
Chiodini et al., Sec. II-B (synthetic views on a sphere ``(alpha_i, beta_i, rho_i)``, image
moments per silhouette, Fig. 3a) and Sec. IV (grid: r = 1500, 1600, 1700 mm, beta = -30 ..
30 deg every 10 deg, delta alpha = 10 deg).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from poseinit.silhouette.contour import arc_length_samples, outer_contour, shape_moments
from poseinit.silhouette.shape_context import ShapeContextParams, shape_context
from poseinit.silhouette.signature import SignatureParams, polar_signature
from rigcore import geometry as g
from rigcore.config import check_limits, limits
from rigcore.optics import CameraModel
from rigcore.render import render
from rigcore.target import TargetModel

__all__ = [
    "FORMAT_VERSION",
    "ViewGrid",
    "DatabaseOptions",
    "ViewDatabase",
    "ContourDescription",
    "describe_contour",
    "closing_kernel",
    "rendered_silhouette",
    "build_database",
    "database_key",
    "view_pose",
    "model_for_database",
]

#: bump when the content or the layout of the database changes (invalidates caches)
FORMAT_VERSION = 2  # 2: shape contexts binned as Belongie's sc_compute.m / OpenCV


@dataclass(frozen=True)
class ViewGrid:
    """The viewpoints of the database (metres, radians).

    Attributes
    ----------
    ranges_m : camera distances from the model origin.
    elevations_rad : camera elevations above the model's xy plane.
    azimuths_rad : camera azimuths about the model's z axis (from +x towards +y).

    The default is scale-normalised: one range (the silhouettes of the 1-4 m the rig sees
    differ from these by their scale, which the matching takes from the silhouette's area
    and searches), elevations -50..50 deg every 10 deg, azimuth every 10 deg: 11 x 36 = 396
    views. The reference grid (Chiodini et al., Sec. IV: 1500/1600/1700 mm, -30..30 deg,
    756 views) is ``ViewGrid.from_deg()`` with its defaults.
    """

    ranges_m: tuple[float, ...] = (1.6,)
    elevations_rad: tuple[float, ...] = tuple(math.radians(b) for b in range(-50, 51, 10))
    azimuths_rad: tuple[float, ...] = tuple(math.radians(a) for a in range(0, 360, 10))

    def __post_init__(self) -> None:
        for name in ("ranges_m", "elevations_rad", "azimuths_rad"):
            v = tuple(float(x) for x in getattr(self, name))
            if not v or not all(math.isfinite(x) for x in v):
                raise ValueError(f"{name} must be a non-empty tuple of finite numbers")
            object.__setattr__(self, name, v)
        if min(self.ranges_m) <= 0:
            raise ValueError(f"ranges_m must be > 0, got {self.ranges_m}")
        if max(abs(b) for b in self.elevations_rad) >= math.pi / 2 - 1e-6:
            raise ValueError("elevations must lie strictly between -90 and 90 deg (the up "
                             "direction of the views is the model's z axis)")

    @classmethod
    def from_deg(cls, ranges_mm: tuple[float, ...] = (1500.0, 1600.0, 1700.0),
                 elevations_deg: tuple[float, ...] = (-30, -20, -10, 0, 10, 20, 30),
                 azimuth_step_deg: float = 10.0) -> ViewGrid:
        """A grid from the people's units (mm, deg), azimuths every ``azimuth_step_deg``."""
        if not azimuth_step_deg > 0:
            raise ValueError(f"azimuth_step_deg must be > 0, got {azimuth_step_deg}")
        n = max(1, int(round(360.0 / azimuth_step_deg)))
        return cls(ranges_m=tuple(r / 1000.0 for r in ranges_mm),
                   elevations_rad=tuple(math.radians(b) for b in elevations_deg),
                   azimuths_rad=tuple(math.radians(k * 360.0 / n) for k in range(n)))

    @property
    def size(self) -> int:
        return len(self.ranges_m) * len(self.elevations_rad) * len(self.azimuths_rad)

    def parameters(self) -> NDArray[np.float64]:
        """(V, 3) ``(range_m, elevation_rad, azimuth_rad)`` of every view, range-major."""
        r, b, a = np.meshgrid(self.ranges_m, self.elevations_rad, self.azimuths_rad,
                              indexing="ij")
        return np.column_stack([r.ravel(), b.ravel(), a.ravel()])


def view_pose(range_m: float, elevation_rad: float, azimuth_rad: float) -> NDArray[np.float64]:
    """``T_cam_model`` of the view at ``(range, elevation, azimuth)``: camera on the sphere
    looking at the model origin, the model's +z axis up in the image."""
    cb = math.cos(elevation_rad)
    eye = range_m * np.array([cb * math.cos(azimuth_rad), cb * math.sin(azimuth_rad),
                              math.sin(elevation_rad)])
    return g.look_at(eye, np.zeros(3), up_w=(0.0, 0.0, 1.0))


@dataclass(frozen=True)
class DatabaseOptions:
    """How views are described (shared by the database and the measured silhouettes).

    Attributes
    ----------
    n_samples : contour samples per silhouette (Belongie et al. use about 100).
    shape_context : the shape-context binning (5 radial x 12 angular).
    signature : the polar signature's binning (roll search).
    include_markers : render the nominal mocap markers and their posts with the body (the
        camera sees them; their nominal places are part of the target description).
    closing_px : radius of the morphological closing applied to rendered silhouettes, the
        same as the measured silhouettes get from the dilation and erosion of their edges.
    """

    # ranges declared with the fields, checked by rigcore.config.check_limits
    n_samples: int = field(default=100, metadata=limits(ge=8, le=256))
    shape_context: ShapeContextParams = field(default_factory=ShapeContextParams)
    signature: SignatureParams = field(default_factory=SignatureParams)
    include_markers: bool = True
    closing_px: int = field(default=1, metadata=limits(ge=0, unit="px"))

    def __post_init__(self) -> None:
        check_limits(self)


def closing_kernel(radius_px: int) -> NDArray[np.uint8]:
    """Elliptic structuring element of the given radius (a 1 x 1 kernel for radius 0)."""
    k = 2 * int(radius_px) + 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


@dataclass(frozen=True)
class ContourDescription:
    """A silhouette's contour and its descriptors (a database view or a measurement).

    Attributes
    ----------
    contour : (K, 2) dense outer contour, pixels.
    sample_index : (n,) indices of the arc-length samples into ``contour``.
    moments : :class:`ShapeMoments`.
    signature : (n_radial, n_angular) polar signature.
    """

    contour: NDArray[np.float64]
    sample_index: NDArray[np.intp]
    moments: object
    signature: NDArray[np.float32]

    @property
    def samples(self) -> NDArray[np.float64]:
        return self.contour[self.sample_index]


def describe_contour(contour: NDArray, options: DatabaseOptions) -> ContourDescription:
    """Samples, moments and polar signature of a dense closed contour (K, 2), pixels."""
    mom = shape_moments(contour)
    idx = arc_length_samples(contour, options.n_samples)
    sig = polar_signature(contour, mom.centroid, mom.area, options.signature)
    return ContourDescription(contour=np.asarray(contour, dtype=float), sample_index=idx,
                              moments=mom, signature=sig)


def model_for_database(model: TargetModel, options: DatabaseOptions) -> TargetModel:
    """The nominal model as the database renders it (with its marker spheres if asked)."""
    if options.include_markers and len(model.markers_target) and "marker" not in model.materials:
        return model.with_markers()
    return model


@dataclass
class ViewDatabase:
    """The views (arrays, V views, n samples each) and what they were made from.

    Attributes
    ----------
    params : (V, 3) ``(range_m, elevation_rad, azimuth_rad)``.
    T_cam_model : (V, 4, 4) pose of every view.
    samples_uv : (V, n, 2) float32 contour samples, pixels of the pinhole camera.
    samples_xyz : (V, n, 3) float32 model points behind the samples, metres (NaN: none).
    sc_counts : (V, n, B) uint8 shape-context counts (B = n_radial * n_angular).
    signature : (V, R, A) float32 polar signatures.
    hu, nu : (V, 7) Hu invariants and normalised central moments.
    area, perimeter, orientation, elongation : (V,) moments' scalars (px^2, px, rad, 1).
    centroid : (V, 2) region centroids, pixels.
    extent_px : (V,) larger side of each silhouette's bounding box, pixels.
    camera : the camera (pinhole part) the views were rendered with.
    grid, options : how they were made.
    model_name : the target's name; key : :func:`database_key` of the content.
    """

    params: NDArray[np.float64]
    T_cam_model: NDArray[np.float64]
    samples_uv: NDArray[np.float32]
    samples_xyz: NDArray[np.float32]
    sc_counts: NDArray[np.uint8]
    signature: NDArray[np.float32]
    hu: NDArray[np.float64]
    nu: NDArray[np.float64]
    area: NDArray[np.float64]
    perimeter: NDArray[np.float64]
    orientation: NDArray[np.float64]
    elongation: NDArray[np.float64]
    centroid: NDArray[np.float64]
    extent_px: NDArray[np.float64]
    camera: CameraModel
    grid: ViewGrid
    options: DatabaseOptions
    model_name: str = ""
    key: str = ""
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.params)

    # ------------------------------------------------------------------ derived arrays
    def shape_contexts(self) -> NDArray[np.float32]:
        """(V, n, B) normalised shape-context histograms (computed once from the counts)."""
        h = self._cache.get("sc")
        if h is None:
            c = self.sc_counts.astype(np.float32)
            h = c / np.maximum(c.sum(axis=2, keepdims=True), 1.0)
            self._cache["sc"] = h
        return h

    def signature_spectra(self) -> NDArray[np.complex128]:
        """(V, R, A // 2 + 1) conjugate spectra of the polar signatures along the angle, for
        :func:`poseinit.silhouette.signature.roll_correlation` (computed once)."""
        f = self._cache.get("sig_fft")
        if f is None:
            f = np.conj(np.fft.rfft(self.signature.astype(np.float64), axis=-1))
            self._cache["sig_fft"] = f
        return f

    def features(self) -> NDArray[np.float64]:
        """(V, 3) rotation-invariant moment features (see ``ShapeMoments.features``)."""
        f = self._cache.get("features")
        if f is None:
            f = np.column_stack([
                np.log(np.maximum(self.hu[:, 0], 1e-12)),
                self.elongation,
                np.log(np.maximum(self.perimeter**2 / np.maximum(self.area, 1e-12), 1e-12)),
            ])
            self._cache["features"] = f
        return f

    def typical_extent_m(self) -> float:
        """Median over the views of the silhouette's larger side times range / focal, metres
        (the target size that turns an ROI extent into a first range estimate)."""
        f = math.sqrt(self.camera.fx * self.camera.fy)
        return float(np.median(self.extent_px * self.params[:, 0] / f))

    # ------------------------------------------------------------------ serialisation
    def to_bytes(self) -> bytes:
        """The database as an ``.npz`` archive in memory (arrays plus JSON metadata)."""
        meta = {
            "format_version": FORMAT_VERSION,
            "camera": self.camera.to_dict(),
            "grid": {k: list(v) for k, v in asdict(self.grid).items()},
            "options": _options_dict(self.options),
            "model_name": self.model_name,
            "key": self.key,
        }
        buf = io.BytesIO()
        np.savez_compressed(
            buf, meta=np.array(json.dumps(meta)), params=self.params,
            T_cam_model=self.T_cam_model, samples_uv=self.samples_uv,
            samples_xyz=self.samples_xyz, sc_counts=self.sc_counts, signature=self.signature,
            hu=self.hu, nu=self.nu, area=self.area, perimeter=self.perimeter,
            orientation=self.orientation, elongation=self.elongation, centroid=self.centroid,
            extent_px=self.extent_px,
        )
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> ViewDatabase:
        """Inverse of :meth:`to_bytes`. Raises ``ValueError`` for data that is not a
        database of this format version (the caller rebuilds)."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in z.files if k != "meta"}
        except Exception as e:  # zipfile, KeyError, JSON: all mean "not a database"
            raise ValueError(f"not a view database archive: {e}") from None
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"view database format {meta.get('format_version')} is not "
                             f"{FORMAT_VERSION}: rebuild it")
        try:
            opts = meta["options"]
            options = DatabaseOptions(
                n_samples=opts["n_samples"],
                shape_context=ShapeContextParams(**opts["shape_context"]),
                signature=SignatureParams(**{**opts["signature"], "radial_edges": tuple(
                    opts["signature"]["radial_edges"])}),
                include_markers=opts["include_markers"], closing_px=opts["closing_px"],
            )
            grid = ViewGrid(**{k: tuple(v) for k, v in meta["grid"].items()})
            db = cls(camera=CameraModel.from_dict(meta["camera"]), grid=grid, options=options,
                     model_name=meta.get("model_name", ""), key=meta.get("key", ""), **arrays)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            # a damaged archive of the right version: missing or malformed entries
            raise ValueError(f"view database archive is damaged ({type(e).__name__}: {e}): "
                             "rebuild it") from None
        V, n = len(db.params), int(options.n_samples)
        if db.samples_uv.shape != (V, n, 2) or db.samples_xyz.shape != (V, n, 3) \
                or len(db.area) != V or len(db.T_cam_model) != V:
            raise ValueError(f"view database archive is damaged: arrays do not hold {V} views "
                             f"of {n} samples: rebuild it")
        return db


def _options_dict(options: DatabaseOptions) -> dict:
    d = asdict(options)
    d["signature"]["radial_edges"] = list(d["signature"]["radial_edges"])
    return d


def database_key(model: TargetModel, camera: CameraModel, grid: ViewGrid | None = None,
                 options: DatabaseOptions | None = None) -> str:
    """Hex digest (16 characters) of everything a database's content depends on.

    The rendered geometry (vertices and faces of the model as the database renders it,
    markers included when asked), the pinhole camera, the grid, the options and
    :data:`FORMAT_VERSION`. Two equal keys mean interchangeable databases.
    """
    grid = grid or ViewGrid()
    options = options or DatabaseOptions()
    m = model_for_database(model, options)
    h = hashlib.sha256()
    h.update(f"silhouette-db-v{FORMAT_VERSION}".encode())
    h.update(np.ascontiguousarray(m.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(m.faces, dtype=np.int64).tobytes())
    cam = camera.without_distortion().to_dict()
    h.update(json.dumps(cam, sort_keys=True).encode())
    h.update(json.dumps({k: list(v) for k, v in asdict(grid).items()}, sort_keys=True).encode())
    h.update(json.dumps(_options_dict(options), sort_keys=True).encode())
    return h.hexdigest()[:16]


def _render_view(model: TargetModel, T: NDArray, cam: CameraModel, margin_px: int = 6):
    """Depth render of the model over its projected box (plus a margin) at pose T; None when
    the model is not entirely in front of the camera and inside the image."""
    P = g.transform_points(T, model.vertices)
    if np.any(P[:, 2] <= 1e-2):
        return None
    uv = cam.project(P, distort=False)
    W, H = cam.size
    lo = np.floor(uv.min(axis=0)).astype(int) - margin_px
    hi = np.ceil(uv.max(axis=0)).astype(int) + margin_px
    if np.any(lo < 0) or np.any(hi > [W - 1, H - 1]):
        return None
    roi = (int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))
    return render(model.vertices, model.faces, T, cam, outputs=("depth",), roi=roi,
                  distort=False, cull_backfaces=model.closed)


def rendered_silhouette(res, closing_px: int) -> NDArray[np.bool_]:
    """The silhouette mask of a render, closed like the measured silhouettes are."""
    m = res.mask.astype(np.uint8)
    if closing_px > 0:
        k = closing_kernel(closing_px)
        p = int(closing_px) + 1
        m = cv2.morphologyEx(cv2.copyMakeBorder(m, p, p, p, p, cv2.BORDER_CONSTANT, value=0),
                             cv2.MORPH_CLOSE, k)[p:-p, p:-p]
    return m.astype(bool)


def build_database(model: TargetModel, camera: CameraModel, grid: ViewGrid | None = None,
                   options: DatabaseOptions | None = None) -> ViewDatabase:
    """Render and describe every view of ``grid`` (see the module docstring).

    Parameters
    ----------
    model : the NOMINAL target model (metres, model frame).
    camera : the camera; its pinhole part is used (measured images are undistorted).
    grid : the viewpoints (:class:`ViewGrid`, its scale-normalised 396 views by default).
    options : :class:`DatabaseOptions`.

    Raises ``ValueError`` when a view sees nothing of the model (a grid whose ranges put
    the model outside the image or behind the camera).
    """
    grid = grid or ViewGrid()
    options = options or DatabaseOptions()
    if not isinstance(camera, CameraModel):
        raise ValueError(f"camera must be a CameraModel, got {type(camera).__name__}")
    cam = camera.without_distortion()
    m = model_for_database(model, options)
    params = grid.parameters()
    V, n = len(params), int(options.n_samples)
    B = options.shape_context.n_bins
    sig_shape = (options.signature.n_radial, int(options.signature.n_angular))
    out = {
        "T_cam_model": np.zeros((V, 4, 4)), "samples_uv": np.zeros((V, n, 2), np.float32),
        "samples_xyz": np.zeros((V, n, 3), np.float32), "sc_counts": np.zeros((V, n, B), np.uint8),
        "signature": np.zeros((V, *sig_shape), np.float32), "hu": np.zeros((V, 7)),
        "nu": np.zeros((V, 7)), "area": np.zeros(V), "perimeter": np.zeros(V),
        "orientation": np.zeros(V), "elongation": np.zeros(V), "centroid": np.zeros((V, 2)),
        "extent_px": np.zeros(V),
    }
    for i, (rho, beta, alpha) in enumerate(params):
        T = view_pose(rho, beta, alpha)
        res = _render_view(m, T, cam)
        if res is None or not res.mask.any():
            raise ValueError(f"view {i} (range {rho:.3f} m, elevation {math.degrees(beta):.1f} "
                             f"deg, azimuth {math.degrees(alpha):.1f} deg) does not see the "
                             "whole model inside the image: check the grid's ranges against "
                             "the camera")
        sil = rendered_silhouette(res, options.closing_px)
        contour = outer_contour(sil, offset=res.roi[:2])
        desc = describe_contour(contour, options)
        S = desc.samples
        out["T_cam_model"][i] = T
        out["samples_uv"][i] = S
        out["samples_xyz"][i] = res.points_model(S)
        out["sc_counts"][i] = shape_context(S, options.shape_context, counts=True)
        out["signature"][i] = desc.signature
        mo = desc.moments
        out["hu"][i], out["nu"][i] = mo.hu, mo.nu
        out["area"][i], out["perimeter"][i] = mo.area, mo.perimeter
        out["orientation"][i], out["elongation"][i] = mo.orientation_rad, mo.elongation
        out["centroid"][i] = mo.centroid
        span = contour.max(axis=0) - contour.min(axis=0) + 1
        out["extent_px"][i] = float(span.max())
    return ViewDatabase(params=params, camera=cam, grid=grid, options=options,
                        model_name=model.name, key=database_key(model, camera, grid, options),
                        **out)
