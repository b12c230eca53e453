"""A z-buffer rasterizer for triangle meshes, exact under lens distortion.

:func:`render` draws a mesh (model-frame vertices, pose ``T_cam_model``) into depth,
face-id, normal and mask images for a :class:`rigcore.optics.CameraModel`.

How it works, and the conventions
---------------------------------
* **Pixel centres at integer coordinates** ``(u, v)`` (OpenCV); arrays are indexed
  ``[row, col]`` = ``[v, u]``. A pixel is covered by a triangle when the viewing ray
  through its centre hits the triangle (centre-inside rule; pixels exactly on an edge
  count for both triangles that share it).
* **Rasterizing in ray space.** Every pixel centre has a viewing ray ``r = (x, y, 1)``
  (undistorted normalized coordinates). A triangle with camera-frame vertices
  ``V0, V1, V2`` covers the pixel when ``r . (Vi x Vj)`` has the sign of
  ``det[V0, V1, V2]`` for its three edges, and its depth there is
  ``z = det / (n . r)`` with ``n`` the face normal. Without distortion the rays are
  ``((u - cx) / fx, (v - cy) / fy, 1)``; with distortion they come from
  :meth:`CameraModel.normalize` (OpenCV's iterative undistortion, 1e-12 tolerance),
  computed once per camera and cached. So the distorted render is exact (the mask is
  the distorted projection of the mesh, curved edges and all), with no resampling and
  no half-pixel warping error; its cost is the same as the pinhole render's plus the
  one-off ray map (about 0.6 s for 1920 x 1080).
* Work is done per triangle over its pixel bounding box (vectorised in numpy), in the
  union box of the mesh only; the full-size output arrays are filled outside it with
  the background values.
* ``depth`` is the camera-frame z (metres, float32, ``inf`` on the background),
  ``face_id`` the index into ``faces`` (int32, -1 on the background), ``normal`` the
  face's unit normal in the camera frame (float32, the winding's outward side; zero on
  the background), ``mask`` whether any face covers the pixel.
* Triangles with a vertex closer than ``near_m`` to the camera plane are not drawn
  (no clipping): the rig's target is metres away.

References
----------
Pineda, "A Parallel Algorithm for Polygon Rasterization", SIGGRAPH 1988 (edge functions).
Olano and Greer, "Triangle Scan Conversion using 2D Homogeneous Coordinates", 1997
(edge functions on rays, no division by depth).
OpenCV, "Camera Calibration and 3D Reconstruction" (distortion model, undistortPoints).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore import geometry
from rigcore.optics import CameraModel

Array = NDArray[np.float64]
OUTPUTS = ("depth", "face_id", "normal", "mask")

# edge samples used to bound a triangle's distorted image, and the safety pad (pixels)
_EDGE_SAMPLES = 17
_DISTORTED_PAD_PX = 2
# triangles whose pixel box is at most this many pixels are rasterized together
_SMALL_BOX_PX = 400


@dataclass(frozen=True, eq=False)
class RenderResult:
    """The images of one render, over ``roi = (u0, v0, w, h)`` of the camera's image.

    ``depth`` (h, w) float32 metres along the camera z (``inf`` where nothing is hit),
    ``face_id`` (h, w) int32 (-1), ``normal`` (h, w, 3) float32 camera frame (0),
    ``mask`` (h, w) bool. Outputs that were not asked for are ``None`` (``mask`` is
    always there). Element ``[r, c]`` is the full-image pixel ``(u0 + c, v0 + r)``.
    """

    depth: NDArray[np.float32] | None
    face_id: NDArray[np.int32] | None
    normal: NDArray[np.float32] | None
    mask: NDArray[np.bool_]
    roi: tuple[int, int, int, int]
    camera: CameraModel
    T_cam_model: Array
    distort: bool

    def pixels(self) -> Array:
        """Full-image pixel coordinates (N, 2) ``(u, v)`` of the covered pixels, row-major."""
        r, c = np.nonzero(self.mask)
        return np.column_stack([c + self.roi[0], r + self.roi[1]]).astype(float)

    def _index(self, uv: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        c = np.rint(uv[:, 0]).astype(np.int64) - self.roi[0]
        r = np.rint(uv[:, 1]).astype(np.int64) - self.roi[1]
        inside = (c >= 0) & (c < self.roi[2]) & (r >= 0) & (r < self.roi[3])
        return np.where(inside, r, 0), np.where(inside, c, 0), inside

    def points_cam(self, uv: ArrayLike) -> Array:
        """Camera-frame points (N, 3), metres, seen at full-image pixels ``uv`` (N, 2).

        ``uv`` are rounded to the nearest pixel centre; pixels on the background or
        outside the ROI give NaN. Needs the ``depth`` output.
        """
        if self.depth is None:
            raise ValueError("points_cam needs a render with the 'depth' output")
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        r, c, inside = self._index(uv)
        d = np.where(inside, self.depth[r, c], np.inf).astype(float)
        return point_from_depth(np.rint(uv[:, 0]), np.rint(uv[:, 1]), d, self.camera,
                                distort=self.distort)

    def points_model(self, uv: ArrayLike) -> Array:
        """Model-frame points (N, 3), metres, behind full-image pixels ``uv`` (NaN: none).

        The silhouette database uses this for the 3D model point behind each contour
        pixel.
        """
        P = self.points_cam(uv)
        return geometry.transform_points(geometry.invert(self.T_cam_model), P).reshape(-1, 3)


def point_from_depth(u: ArrayLike, v: ArrayLike, depth: ArrayLike, camera: CameraModel,
                     *, distort: bool = True) -> Array:
    """Back-project pixels to camera-frame points.

    Parameters
    ----------
    u, v : (N,) pixel coordinates (column, row) in the (distorted if ``distort``) image.
    depth : (N,) depth along the camera z axis, metres (as in :attr:`RenderResult.depth`).
    camera : the camera model; ``distort=False`` treats the pixels as pinhole pixels.

    Returns
    -------
    (N, 3) camera-frame points, metres; NaN where the depth is not finite.
    """
    u = np.asarray(u, dtype=float).reshape(-1)
    v = np.asarray(v, dtype=float).reshape(-1)
    d = np.asarray(depth, dtype=float).reshape(-1)
    if not (len(u) == len(v) == len(d)):
        raise ValueError(f"u, v and depth must have the same length, got {len(u)}, {len(v)}, "
                         f"{len(d)}")
    uv = np.column_stack([u, v])
    if distort and camera.has_distortion:
        xy = camera.normalize(uv)
    else:
        xy = (uv - [camera.cx, camera.cy]) / [camera.fx, camera.fy]
    d = np.where(np.isfinite(d), d, np.nan)
    return np.column_stack([xy * d[:, None], d])


# ------------------------------------------------------------------ ray maps

_RAY_CACHE: OrderedDict = OrderedDict()
_RAY_CACHE_SIZE = 4
_RAY_LOCK = threading.Lock()  # simulators may render from threads


def ray_map(camera: CameraModel) -> tuple[Array, Array]:
    """Undistorted normalized coordinates ``(x, y)`` of every pixel centre, each (H, W).

    For a distorted camera this inverts the distortion with OpenCV (cached per camera,
    the few most recent ones); callers must not modify the arrays.
    """
    key = camera
    with _RAY_LOCK:
        hit = _RAY_CACHE.get(key)
        if hit is not None:
            _RAY_CACHE.move_to_end(key)
            return hit
    W, H = camera.size
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    xy = camera.normalize(np.column_stack([u.ravel(), v.ravel()]))
    X = np.ascontiguousarray(xy[:, 0].reshape(H, W))
    Y = np.ascontiguousarray(xy[:, 1].reshape(H, W))
    X.flags.writeable = False
    Y.flags.writeable = False
    with _RAY_LOCK:
        _RAY_CACHE[key] = (X, Y)
        while len(_RAY_CACHE) > _RAY_CACHE_SIZE:
            _RAY_CACHE.popitem(last=False)
    return X, Y


def _max_ray_r2(camera: CameraModel) -> float:
    """Squared normalized radius a little beyond the image's farthest pixel ray."""
    X, Y = ray_map(camera)
    return float(1.1 * (X[[0, 0, -1, -1], [0, -1, 0, -1]] ** 2
                        + Y[[0, 0, -1, -1], [0, -1, 0, -1]] ** 2).max())


def _roi_ray_rect(camera: CameraModel, roi: tuple[int, int, int, int]) -> tuple[float, ...]:
    """Bounds (x0, x1, y0, y1) of the normalized rays of the ROI's pixels.

    The distortion is a diffeomorphism over the image, so the extremes lie on the ROI's
    border: only its pixels are read.
    """
    X, Y = ray_map(camera)
    u0, v0, w, h = roi
    sl = [(slice(v0, v0 + h), u0), (slice(v0, v0 + h), u0 + w - 1),
          (v0, slice(u0, u0 + w)), (v0 + h - 1, slice(u0, u0 + w))]
    xs = np.concatenate([X[a] for a in sl])
    ys = np.concatenate([Y[a] for a in sl])
    return float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())


# ------------------------------------------------------------------ the rasterizer


def _check_inputs(vertices_model, faces, T_cam_model, camera, outputs, roi):
    V = np.asarray(vertices_model, dtype=float)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices_model must have shape (V, 3), got {V.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError("vertices_model contains non-finite values")
    F = np.asarray(faces)
    if F.size == 0:
        F = F.reshape(0, 3)
    if F.ndim != 2 or F.shape[1] != 3 or (F.size and F.dtype.kind not in "iu"):
        raise ValueError(f"faces must be an integer array of shape (F, 3), got {F.shape} {F.dtype}")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError(f"faces index vertices outside 0..{len(V) - 1}")
    T = geometry._check_T(T_cam_model, "T_cam_model")
    if not isinstance(camera, CameraModel):
        raise ValueError(f"camera must be a rigcore.optics.CameraModel, got {type(camera).__name__}")
    if isinstance(outputs, str):
        outputs = (outputs,)
    bad = [o for o in outputs if o not in OUTPUTS]
    if bad:
        raise ValueError(f"unknown outputs {bad}; choose from {OUTPUTS}")
    W, H = camera.size
    if roi is None:
        roi = (0, 0, W, H)
    if len(roi) != 4:
        raise ValueError(f"roi must be (u0, v0, w, h), got {roi!r}")
    u0, v0, w, h = (int(x) for x in roi)
    if w <= 0 or h <= 0 or u0 < 0 or v0 < 0 or u0 + w > W or v0 + h > H:
        raise ValueError(f"roi {roi!r} must be a non-empty (u0, v0, w, h) inside the "
                         f"{W}x{H} image")
    return V, F.astype(np.int64), T, tuple(outputs), (u0, v0, w, h)


@dataclass
class _Triangles:
    """The mesh in the camera frame: vertices ``tri`` (F, 3, 3), ``A, B, C`` (F, 3) of each face, ``det`` =
    ``A . (B x C)`` (F,) (its sign is the winding seen from the camera), face normals
    ``nf`` (F, 3) (unnormalised), and the faces to draw (``keep``, F bool)."""

    tri: Array  # (F, 3, 3)
    det: Array
    nf: Array
    keep: NDArray[np.bool_]

    @property
    def A(self) -> Array:
        return self.tri[:, 0]

    @property
    def B(self) -> Array:
        return self.tri[:, 1]

    @property
    def C(self) -> Array:
        return self.tri[:, 2]


def _camera_triangles(V: Array, F: NDArray[np.int64], T: Array, near_m: float,
                      cull_backfaces: bool) -> _Triangles:
    """Faces in the camera frame; those behind ``near_m``, degenerate or (if culling)
    facing away are not kept."""
    Vc = V @ T[:3, :3].T + T[:3, 3]
    tri = Vc[F]  # (F, 3, 3)
    A, B, C = tri[:, 0], tri[:, 1], tri[:, 2]
    det = np.einsum("ij,ij->i", A, np.cross(B, C))
    nf = np.cross(B - A, C - A)
    scale = np.linalg.norm(nf, axis=1) * np.linalg.norm(A, axis=1)
    keep = (tri[:, :, 2] >= near_m).all(axis=1) & (np.abs(det) > 1e-12 * np.maximum(scale, 1e-300))
    if cull_backfaces:
        keep &= det < 0
    return _Triangles(tri, det, nf, keep)


def _pixel_boxes(tri: Array, idx: NDArray[np.intp], camera: CameraModel, distorted: bool,
                 roi: tuple[int, int, int, int]) -> tuple[NDArray[np.intp], NDArray[np.int64],
                                                          NDArray[np.int64]]:
    """Inclusive pixel bounding boxes ``lo, hi`` (n, 2) (u, v) of faces ``idx``, clipped to
    the ROI; faces whose box is empty there are dropped. Returns ``idx, lo, hi``."""
    u0, v0, w, h = roi
    if distorted:
        s = np.linspace(0.0, 1.0, _EDGE_SAMPLES)[None, None, :, None]
        P0 = tri[idx][:, :, None, :]
        P1 = np.roll(tri[idx], -1, axis=1)[:, :, None, :]
        pts = (P0 + s * (P1 - P0)).reshape(-1, 3)
        uv = camera.project(pts, distort=True).reshape(len(idx), 3 * _EDGE_SAMPLES, 2)
        pad = _DISTORTED_PAD_PX
        # beyond the field of view the distortion polynomial can fold back into the
        # image, so a projected box is meaningless there: such triangles get the whole ROI
        # (their coverage is still exact, from the rays)
        r2 = ((pts[:, :2] / pts[:, 2:]) ** 2).sum(axis=1).reshape(len(idx), 3 * _EDGE_SAMPLES)
        r2 = r2.max(axis=1, initial=0.0)
        wide = r2 > _max_ray_r2(camera)
        if wide.any():
            # unless it lies wholly to one side of the ROI's ray rectangle (its pinhole
            # projection is a straight-edged triangle: exact rejection), then it is skipped
            xr0, xr1, yr0, yr1 = _roi_ray_rect(camera, (u0, v0, w, h))
            q = tri[idx[wide]]
            qx, qy = q[:, :, 0] / q[:, :, 2], q[:, :, 1] / q[:, :, 2]
            out = ((qx.max(axis=1) < xr0) | (qx.min(axis=1) > xr1)
                   | (qy.max(axis=1) < yr0) | (qy.min(axis=1) > yr1))
            full = np.nonzero(wide)[0][~out]
            gone = np.nonzero(wide)[0][out]
            uv[full, 0] = [u0, v0]
            uv[full, 1] = [u0 + w - 1, v0 + h - 1]
            uv[gone] = [u0 - 10.0, v0 - 10.0]  # an empty box: clipped away below
    else:
        uv = camera.project(tri[idx].reshape(-1, 3), distort=False).reshape(len(idx), 3, 2)
        pad = 0
    if len(idx) == 0:
        uv = np.zeros((0, 1, 2))
    lo = np.floor(uv.min(axis=1)).astype(np.int64) - pad  # (n, 2) (u, v)
    hi = np.ceil(uv.max(axis=1)).astype(np.int64) + pad
    lo = np.maximum(lo, [u0, v0])
    hi = np.minimum(hi, [u0 + w - 1, v0 + h - 1])
    ok = (hi >= lo).all(axis=1)
    return idx[ok], lo[ok], hi[ok]


@dataclass
class _Raster:
    """Working buffers over the union box of the faces to draw (``bv0:bv0+bh, bu0:bu0+bw``).

    ``X, Y``: the pixels' rays (full box arrays when distorted, else a row and a column);
    ``E`` (n, 3, 3) edge-plane normals signed so that inside means all three are >= 0;
    ``N`` (n, 3) face normals and ``D`` (n,) their ``det`` (depth ``z = D / (N . r)``);
    ``lo, hi`` (n, 2) the faces' boxes in box coordinates (``hi`` exclusive); ``cov`` the
    coverage, and with depth ``zbuf`` (nearest z) and ``fbuf`` (its face index, -1 none).
    """

    idx: NDArray[np.intp]
    X: Array
    Y: Array
    E: Array
    N: Array
    D: Array
    lo: NDArray[np.int64]
    hi: NDArray[np.int64]
    bu0: int
    bv0: int
    bw: int
    bh: int
    distorted: bool
    need_depth: bool
    cov: NDArray[np.bool_]
    zbuf: Array | None
    fbuf: NDArray[np.int32] | None


def _raster_setup(t: _Triangles, idx: NDArray[np.intp], lo: NDArray[np.int64],
                  hi: NDArray[np.int64], camera: CameraModel, distorted: bool,
                  need_depth: bool) -> _Raster:
    """The union box of the faces, its rays, the faces' edge planes and the empty buffers."""
    bu0, bv0 = lo.min(axis=0)
    bu1, bv1 = hi.max(axis=0) + 1
    if distorted:
        X, Y = ray_map(camera)
        X = X[bv0:bv1, bu0:bu1]
        Y = Y[bv0:bv1, bu0:bu1]
    else:
        X = ((np.arange(bu0, bu1, dtype=float) - camera.cx) / camera.fx)[None, :]
        Y = ((np.arange(bv0, bv1, dtype=float) - camera.cy) / camera.fy)[:, None]
    A, B, C = t.A[idx], t.B[idx], t.C[idx]
    # edge-plane normals, signed so that inside means all three are >= 0
    sgn = np.sign(t.det[idx])[:, None]
    E = np.stack([np.cross(A, B), np.cross(B, C), np.cross(C, A)], axis=1) * sgn[:, :, None]
    bh, bw = bv1 - bv0, bu1 - bu0
    return _Raster(
        idx=idx, X=X, Y=Y, E=E, N=t.nf[idx], D=t.det[idx],
        lo=lo - [bu0, bv0], hi=hi - [bu0, bv0] + 1, bu0=int(bu0), bv0=int(bv0),
        bw=int(bw), bh=int(bh), distorted=distorted, need_depth=need_depth,
        cov=np.zeros((bh, bw), dtype=bool),
        zbuf=np.full((bh, bw), np.inf) if need_depth else None,
        fbuf=np.full((bh, bw), -1, dtype=np.int32) if need_depth else None)


def _draw_each(r: _Raster, ks: NDArray[np.intp]) -> None:
    """Draw faces ``ks`` one at a time over their own boxes (large faces)."""
    for k in ks:
        cu0, cv0 = r.lo[k]
        cu1, cv1 = r.hi[k]
        if r.distorted:
            x = r.X[cv0:cv1, cu0:cu1]
            y = r.Y[cv0:cv1, cu0:cu1]
        else:
            x = r.X[:, cu0:cu1]
            y = r.Y[cv0:cv1, :]
        e = r.E[k]
        inside = (e[0, 0] * x + e[0, 1] * y + e[0, 2]) >= 0
        inside &= (e[1, 0] * x + e[1, 1] * y + e[1, 2]) >= 0
        inside &= (e[2, 0] * x + e[2, 1] * y + e[2, 2]) >= 0
        if not r.need_depth:
            r.cov[cv0:cv1, cu0:cu1] |= inside
            continue
        n = r.N[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = r.D[k] / (n[0] * x + n[1] * y + n[2])
        zsub = r.zbuf[cv0:cv1, cu0:cu1]
        upd = inside & (z < zsub)
        zsub[upd] = z[upd]
        r.fbuf[cv0:cv1, cu0:cu1][upd] = r.idx[k]


def _draw_together(r: _Raster, ks: NDArray[np.intp]) -> None:
    """Draw faces ``ks`` in one vectorised pass over all their candidate pixels, then a
    per-pixel nearest-depth reduction (many small faces: markers, fine meshes)."""
    size = r.hi - r.lo
    bwk, bhk = size[ks, 0], size[ks, 1]
    area = bwk * bhk
    t_of = np.repeat(np.arange(len(ks)), area)
    off = np.arange(len(t_of)) - np.repeat(np.cumsum(area) - area, area)
    pr = r.lo[ks, 1][t_of] + off // bwk[t_of]
    pc = r.lo[ks, 0][t_of] + off % bwk[t_of]
    if r.distorted:
        x, y = r.X[pr, pc], r.Y[pr, pc]
    else:
        x, y = r.X[0, pc], r.Y[pr, 0]
    Ek = r.E[ks][t_of]
    inside = np.ones(len(t_of), dtype=bool)
    for j in range(3):
        inside &= (Ek[:, j, 0] * x + Ek[:, j, 1] * y + Ek[:, j, 2]) >= 0
    t_of, pr, pc, x, y = t_of[inside], pr[inside], pc[inside], x[inside], y[inside]
    if not r.need_depth:
        r.cov[pr, pc] = True
        return
    Nk = r.N[ks][t_of]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = r.D[ks][t_of] / (Nk[:, 0] * x + Nk[:, 1] * y + Nk[:, 2])
    flat = pr * r.bw + pc
    order = np.lexsort((z, flat))
    flat, z, t_of = flat[order], z[order], t_of[order]
    first = np.ones(len(flat), dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    flat, z, t_of = flat[first], z[first], t_of[first]
    zf = r.zbuf.reshape(-1)
    upd = z < zf[flat]
    zf[flat[upd]] = z[upd]
    r.fbuf.reshape(-1)[flat[upd]] = r.idx[ks[t_of[upd]]]


def render(
    vertices_model: ArrayLike,
    faces: ArrayLike,
    T_cam_model: ArrayLike,
    camera: CameraModel,
    *,
    outputs: Sequence[str] = OUTPUTS,
    roi: tuple[int, int, int, int] | None = None,
    distort: bool = True,
    cull_backfaces: bool = False,
    near_m: float = 1e-3,
) -> RenderResult:
    """Rasterize a triangle mesh with a z-buffer.

    Parameters
    ----------
    vertices_model : (V, 3) vertices in the model frame, metres.
    faces : (F, 3) integer vertex indices.
    T_cam_model : (4, 4) pose of the model in the camera frame (``p_cam = T @ p_model``).
    camera : the camera; ``distort=False`` renders its pinhole part
        (:meth:`CameraModel.without_distortion`).
    outputs : any of ``"depth"``, ``"face_id"``, ``"normal"``, ``"mask"``; the mask is
        always computed. Asking for the mask only skips the depth test (a silhouette is
        the union of the triangles), the fastest mode.
    roi : ``(u0, v0, w, h)``: render only this crop of the image (must lie inside it);
        the result equals the same crop of the full render.
    cull_backfaces : skip triangles facing away from the camera (counter-clockwise
        outward winding assumed). Exact, and about twice as fast, for closed meshes
        (every :class:`rigcore.target.TargetModel` built from a YAML description); leave
        it off for open meshes.
    near_m : triangles with a vertex at z < ``near_m`` are not drawn.

    Returns
    -------
    RenderResult

    Steps: the faces in the camera frame (:func:`_camera_triangles`), their pixel boxes
    (:func:`_pixel_boxes`), the buffers over the union box (:func:`_raster_setup`), large
    faces one by one (:func:`_draw_each`) and small ones together (:func:`_draw_together`),
    then the full-size outputs.
    """
    V, F, T, outputs, (u0, v0, w, h) = _check_inputs(vertices_model, faces, T_cam_model,
                                                      camera, outputs, roi)
    need_depth = any(o in outputs for o in ("depth", "face_id", "normal"))
    distorted = bool(distort and camera.has_distortion)

    t = _camera_triangles(V, F, T, near_m, cull_backfaces)
    idx, lo, hi = _pixel_boxes(t.tri, np.nonzero(t.keep)[0], camera, distorted, (u0, v0, w, h))

    depth = np.full((h, w), np.inf, dtype=np.float32) if "depth" in outputs else None
    face_id = np.full((h, w), -1, dtype=np.int32) if ("face_id" in outputs or "normal" in outputs) else None
    mask = np.zeros((h, w), dtype=bool)
    normal = np.zeros((h, w, 3), dtype=np.float32) if "normal" in outputs else None

    if len(idx):
        r = _raster_setup(t, idx, lo, hi, camera, distorted, need_depth)
        size = r.hi - r.lo
        small = size[:, 0] * size[:, 1] <= _SMALL_BOX_PX
        _draw_each(r, np.nonzero(~small)[0])
        if small.any():
            _draw_together(r, np.nonzero(small)[0])
        r0, c0 = r.bv0 - v0, r.bu0 - u0
        box = (slice(r0, r0 + r.bh), slice(c0, c0 + r.bw))
        cov = r.cov
        if need_depth:
            cov = r.fbuf >= 0
            if depth is not None:
                depth[box] = r.zbuf.astype(np.float32)
            if face_id is not None:
                face_id[box] = r.fbuf
            if normal is not None:
                nn = t.nf / np.maximum(np.linalg.norm(t.nf, axis=1, keepdims=True), 1e-300)
                normal[box][cov] = nn[r.fbuf[cov]].astype(np.float32)
        mask[box] = cov

    if face_id is not None and "face_id" not in outputs:
        face_id = None
    return RenderResult(depth=depth, face_id=face_id, normal=normal, mask=mask,
                        roi=(u0, v0, w, h), camera=camera, T_cam_model=T, distort=bool(distort))


def project_mesh_silhouette(vertices_model: ArrayLike, faces: ArrayLike, T_cam_model: ArrayLike,
                            camera: CameraModel, *, roi: tuple[int, int, int, int] | None = None,
                            distort: bool = True, cull_backfaces: bool = False) -> NDArray[np.bool_]:
    """The mesh's silhouette mask (h, w) bool over ``roi`` (the whole image by default).

    Same coverage rule as :func:`render` (it is ``render(..., outputs=("mask",)).mask``).
    """
    return render(vertices_model, faces, T_cam_model, camera, outputs=("mask",), roi=roi,
                  distort=distort, cull_backfaces=cull_backfaces).mask


def mask_from_render(result: RenderResult) -> NDArray[np.bool_]:
    """The silhouette of a render: the pixels some face covers (h, w) bool."""
    return result.mask.copy()
