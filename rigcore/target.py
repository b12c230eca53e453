"""The target model: the CubeSat mock-up's mesh, wireframe, markers and tracked frame.

A :class:`TargetModel` holds everything the algorithms and the simulator know about
the target, in metres:

* a triangle mesh (``vertices`` in the **model** frame, ``faces``, one material per face),
* the wireframe ``segments`` an edge-based method (SVD) can match: the body's 12 outer
  edges (kind ``edge``; for the 2U CubeSat the rails' outer corners and the end plates'
  rims, a 100 x 100 x 221 mm box inside the 3 mm rail standoffs, all on the mesh), the
  antenna centre lines (kind ``antenna``), and optionally the rails' step edges (kind
  ``rail_edge``, off for the 2U CubeSat: the 1 mm step between a rail and its inset
  solar panel is a weak edge at 1.6 m),
* the mocap markers in the **target** (tracked body) frame, their radius, and
  ``T_target_model``, which maps model-frame points into the target frame.

The model frame has its origin at the body's geometric centre, z along the long axis,
the antennas at the +z end. Targets are described in YAML files (millimetres and
degrees, the people's units) built from named parts; see ``targets/cubesat_2u.yaml``.
:func:`load_target` reads one by name (from the installed ``targets`` package), by
path, or reads a mesh file (STL/OBJ/PLY, through trimesh) whose wireframe is taken
from its sharp edges.

:func:`as_built` makes the slightly different geometry of the physical mock-up
(dimension tolerances, a bent antenna, marker placement errors) for the simulator;
the algorithms use the nominal model.

References
----------
CubeSat Design Specification rev. 14 (Cal Poly, 2022), Sec. 3.2 and Fig. 5 (2U:
100 x 100 x 227 mm, rails at least 8.5 mm wide).
Chiodini et al., "Experimental Evaluation of Pose Initialization Methods for
Relative Navigation Between Non-Cooperative Satellites", Fig. 2a (wireframe model),
Sec. III-A (SVD features: edges and antennas).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from rigcore import geometry
from rigcore.config import from_dict, limits, load_yaml
from rigcore.errors import ConfigError

Array = NDArray[np.float64]

MM = 1e-3  # metres per millimetre: the YAML edge is in mm, the code in metres
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb", ".gltf")

Vec3 = tuple[float, float, float]

#: Material names every target may use (the simulator's shading table knows them).
MATERIALS = ("solar_panel", "rail", "end_plate", "antenna", "structure", "marker", "body",
             "cable")


# =========================================================================== YAML schema
# Typed, frozen dataclasses validated by rigcore.config.from_dict: a malformed file
# raises ConfigError naming the file and the key path (``parts[3].size_mm``).


@dataclass(frozen=True)
class BodySpec:
    """The body envelope: a box centred on the model origin, long axis along z.

    Its 12 edges are the wireframe's ``edge`` segments.
    """

    size_mm: Vec3


@dataclass(frozen=True)
class BoxSpec:
    """One box part: centre and size in the model frame (mm), orientation, material.

    ``euler_xyz_deg`` rotates the box about its centre (scipy ``"xyz"`` extrinsic Euler
    angles, degrees).
    """

    name: str
    material: str
    centre_mm: Vec3
    size_mm: Vec3
    euler_xyz_deg: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class AntennaSpec:
    """A deployable tape antenna: a thin strip from ``root_mm`` outwards.

    The direction is ``azimuth_deg`` in the model xy plane (from +x towards +y) and
    ``elevation_deg`` towards +z. The tape's width lies in the plane of the direction
    and the z axis (a tape unrolled from around the body stands on edge), its
    thickness across it. ``bend_deg`` kinks the strip at ``bend_at`` (fraction of the
    length) about its width axis: nominal antennas are straight; :func:`as_built`
    bends one.
    """

    name: str
    root_mm: Vec3
    azimuth_deg: float
    length_mm: float = field(metadata=limits(gt=0, le=2000, unit="mm"))
    elevation_deg: float = field(default=0.0, metadata=limits(ge=-90, le=90, unit="deg"))
    width_mm: float = field(default=4.0, metadata=limits(gt=0, le=100, unit="mm"))
    thickness_mm: float = field(default=0.3, metadata=limits(gt=0, le=20, unit="mm"))
    bend_deg: float = field(default=0.0, metadata=limits(ge=-90, le=90, unit="deg"))
    bend_at: float = field(default=0.5, metadata=limits(gt=0, lt=1))
    material: str = "antenna"


@dataclass(frozen=True)
class MarkerSpec:
    """A retro-reflective marker: sphere centre in the model frame, optional post base.

    ``post_base_mm`` is where the post meets the body (model frame); ``null`` for a
    marker glued directly to the surface.
    """

    name: str
    position_mm: Vec3
    post_base_mm: Vec3 | None = None


@dataclass(frozen=True)
class MarkersSpec:
    """The mocap markers and their posts (posts are square rods ``post_width_mm`` wide)."""

    radius_mm: float = field(default=7.0, metadata=limits(gt=0, le=50, unit="mm"))
    post_width_mm: float = field(default=3.0, metadata=limits(gt=0, le=50, unit="mm"))
    markers: tuple[MarkerSpec, ...] = ()


@dataclass(frozen=True)
class FrameSpec:
    """The tracked body frame (target) in the model frame.

    Its origin is ``origin`` (the model origin, or the marker centroid as a mocap
    system sets it by default) plus ``offset_mm``; its axes are the model axes rotated
    by ``euler_xyz_deg``. ``T_target_model`` is the inverse of this placement.
    """

    origin: Literal["model", "marker_centroid"] = "marker_centroid"
    offset_mm: Vec3 = (0.0, 0.0, 0.0)
    euler_xyz_deg: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SegmentSpec:
    """An extra wireframe segment (model frame, mm)."""

    name: str
    kind: str
    start_mm: Vec3
    end_mm: Vec3


@dataclass(frozen=True)
class WireframeSpec:
    """Which wireframe segments the model offers to edge-based methods.

    ``box_mm`` is the origin-centred box whose 12 edges are the ``edge`` segments when
    ``body_edges`` is on; by default the body envelope. Give it when the visible edges
    are not the envelope's (the rail standoffs stand beyond the end plates' rims).
    """

    body_edges: bool = True
    box_mm: Vec3 | None = None
    antennas: bool = True
    rail_edges: bool = False
    extra: tuple[SegmentSpec, ...] = ()


@dataclass(frozen=True)
class TargetSpec:
    """A target description as read from YAML (mm, deg).

    ``materials`` adds material names to :data:`MATERIALS` (a part or antenna naming any
    other material is an error, so that a typo cannot make a material nobody shades).
    """

    name: str
    body: BodySpec
    parts: tuple[BoxSpec, ...]
    description: str = ""
    materials: tuple[str, ...] = ()
    antennas: tuple[AntennaSpec, ...] = ()
    wireframe: WireframeSpec = field(default_factory=WireframeSpec)
    markers: MarkersSpec = field(default_factory=MarkersSpec)
    tracked_frame: FrameSpec = field(default_factory=FrameSpec)


def _validate_spec(spec: TargetSpec) -> None:
    """Checks from_dict cannot express (positive sizes, unique names)."""
    if any(s <= 0 for s in spec.body.size_mm):
        raise ConfigError(f"sizes must be positive, got {spec.body.size_mm}", "body.size_mm")
    box = spec.wireframe.box_mm
    if box is not None and any(s <= 0 for s in box):
        raise ConfigError(f"sizes must be positive, got {box}", "wireframe.box_mm")
    if not spec.parts:
        raise ConfigError("a target needs at least one part", "parts")
    allowed = MATERIALS + tuple(spec.materials)
    used = [(f"parts[{i}]", p.material) for i, p in enumerate(spec.parts)]
    used += [(f"antennas[{i}]", a.material) for i, a in enumerate(spec.antennas)]
    for where, mat in used:
        if mat not in allowed:
            raise ConfigError(f"unknown material {mat!r}; known: {', '.join(allowed)} (add new "
                              "ones to the top-level 'materials' list)", f"{where}.material")
    for i, p in enumerate(spec.parts):
        if any(s <= 0 for s in p.size_mm):
            raise ConfigError(f"sizes must be positive, got {p.size_mm}", f"parts[{i}].size_mm")
    seen: dict[str, str] = {}
    named = [(f"parts[{i}]", p.name) for i, p in enumerate(spec.parts)]
    named += [(f"antennas[{i}]", a.name) for i, a in enumerate(spec.antennas)]
    named += [(f"markers.markers[{i}]", m.name) for i, m in enumerate(spec.markers.markers)]
    for where, name in named:
        if name in seen:
            raise ConfigError(
                f"duplicate name {name!r} (also used at {seen[name]}): give every part, "
                "antenna and marker its own name",
                f"{where}.name",
            )
        seen[name] = where
    if spec.tracked_frame.origin == "marker_centroid" and not spec.markers.markers:
        raise ConfigError(
            "origin 'marker_centroid' needs markers: list markers or use origin: model",
            "tracked_frame.origin",
        )


# =========================================================================== the model


def _readonly(a: ArrayLike, dtype: type, shape_tail: tuple[int, ...], name: str) -> NDArray:
    arr = np.array(a, dtype=dtype)
    if arr.size == 0:
        arr = arr.reshape((0, *shape_tail))
    if arr.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), "
                         f"got {arr.shape}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class TargetModel:
    """The target's geometry in metres (see the module docstring for the frames).

    Attributes
    ----------
    name : str
    vertices : (V, 3) float64, metres, model frame.
    faces : (F, 3) int64, outward (counter-clockwise seen from outside) triangles.
    face_material : (F,) int64 index into ``materials``.
    materials : tuple of material names (``solar_panel``, ``rail``, ``end_plate``, ...).
    segments : (S, 2, 3) float64, metres, model frame: wireframe segment end points.
    segment_kind : tuple of S kinds (``edge``, ``antenna``, ``rail_edge``, ...).
    segment_name : tuple of S names (``edge_x+y+``, the antenna's name, ...).
    segment_normals : (S, 2, 3) float64 unit normals of the two surfaces meeting at
        each segment (zeros where unknown, e.g. antennas: always treated as facing).
    markers_target : (P, 3) float64, metres, marker centres in the target frame.
    marker_names : tuple of P names.
    marker_radius_m : float.
    T_target_model : (4, 4) float64, maps model-frame points into the target frame.
    body_size_m : (3,) float64, the body envelope (x, y, z), metres.
    face_part : (F,) int64 index into ``part_names`` (which part each face belongs to).
    part_names : tuple of part names.
    spec : the YAML description it was built from (``None`` for mesh files).
    source : where it came from (file path or ``"<spec>"``).
    """

    name: str
    vertices: Array
    faces: NDArray[np.int64]
    face_material: NDArray[np.int64]
    materials: tuple[str, ...]
    segments: Array
    segment_kind: tuple[str, ...]
    segment_name: tuple[str, ...]
    segment_normals: Array
    markers_target: Array
    marker_names: tuple[str, ...]
    marker_radius_m: float
    T_target_model: Array
    body_size_m: Array
    face_part: NDArray[np.int64]
    part_names: tuple[str, ...]
    spec: TargetSpec | None = None
    source: str = ""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "vertices", _readonly(self.vertices, np.float64, (3,), "vertices"))
        set_(self, "faces", _readonly(self.faces, np.int64, (3,), "faces"))
        set_(self, "segments", _readonly(self.segments, np.float64, (2, 3), "segments"))
        set_(self, "segment_normals",
             _readonly(self.segment_normals, np.float64, (2, 3), "segment_normals"))
        set_(self, "markers_target",
             _readonly(self.markers_target, np.float64, (3,), "markers_target"))
        for name in ("face_material", "face_part"):
            arr = np.array(getattr(self, name), dtype=np.int64).reshape(-1)
            arr.flags.writeable = False
            set_(self, name, arr)
        T = np.array(self.T_target_model, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_target_model must be a finite 4x4, got shape {T.shape}")
        T.flags.writeable = False
        set_(self, "T_target_model", T)
        b = np.array(self.body_size_m, dtype=float).reshape(3)
        b.flags.writeable = False
        set_(self, "body_size_m", b)
        for name in ("materials", "segment_kind", "segment_name", "marker_names", "part_names"):
            set_(self, name, tuple(getattr(self, name)))
        F, S, P = len(self.faces), len(self.segments), len(self.markers_target)
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError("faces index vertices that do not exist")
        checks = [
            ("face_material", len(self.face_material), F),
            ("face_part", len(self.face_part), F),
            ("segment_kind", len(self.segment_kind), S),
            ("segment_name", len(self.segment_name), S),
            ("segment_normals", len(self.segment_normals), S),
            ("marker_names", len(self.marker_names), P),
        ]
        for what, n, expected in checks:
            if n != expected:
                raise ValueError(f"{what} has {n} entries, expected {expected}")
        if F and (self.face_material.max() >= len(self.materials) or self.face_material.min() < 0):
            raise ValueError("face_material indexes a material that does not exist")
        if F and (self.face_part.max() >= len(self.part_names) or self.face_part.min() < 0):
            raise ValueError("face_part indexes a part that does not exist")

    # ------------------------------------------------------------------ queries
    @property
    def dimensions(self) -> Array:
        """Body envelope (x, y, z) in metres: (0.100, 0.100, 0.227) for the 2U CubeSat."""
        return self.body_size_m.copy()

    @property
    def bounding_radius(self) -> float:
        """Radius (m) of the smallest origin-centred sphere holding the mesh and markers."""
        pts = [self.vertices, self.markers_model]
        r = max((float(np.linalg.norm(p, axis=1).max()) for p in pts if len(p)), default=0.0)
        if len(self.markers_target):
            r = max(r, float(np.linalg.norm(self.markers_model, axis=1).max())
                    + self.marker_radius_m)
        return r

    @property
    def markers_model(self) -> Array:
        """Marker centres (P, 3) in the model frame, metres."""
        return geometry.transform_points(geometry.invert(self.T_target_model),
                                         self.markers_target).reshape(-1, 3)

    @property
    def face_normals(self) -> Array:
        """Outward unit normals (F, 3) of the faces, model frame."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    @functools.cached_property
    def closed(self) -> bool:
        """Whether every mesh edge joins exactly two faces (then back-face culling in
        :func:`rigcore.render.render` is exact: pass ``cull_backfaces=model.closed``).
        Computed once per model (the mesh of a frozen model does not change)."""
        F = self.faces
        e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        return bool(len(F)) and bool(np.all(counts == 2))

    def material_id(self, name: str) -> int:
        """Index of material ``name``; raises ``KeyError`` listing the materials."""
        try:
            return self.materials.index(name)
        except ValueError:
            raise KeyError(f"no material {name!r}; materials: {', '.join(self.materials)}") from None

    def faces_of(self, material: str) -> NDArray[np.bool_]:
        """Boolean (F,) mask of the faces made of ``material``."""
        return self.face_material == self.material_id(material)

    def segments_of(self, *kinds: str) -> Array:
        """Segments (S', 2, 3) of the given kinds (all if none given)."""
        if not kinds:
            return self.segments.copy()
        keep = np.array([k in kinds for k in self.segment_kind], dtype=bool)
        return self.segments[keep]

    def transformed(self, T_new_model: ArrayLike) -> TargetModel:
        """The same target described in another frame ``new`` (``p_new = T_new_model @ p``).

        Vertices, segments and normals move; the markers stay in the target frame and
        ``T_target_model`` becomes ``T_target_new``. The result's ``spec`` is ``None``
        (the YAML description is in the original frame).
        """
        T = geometry._check_T(T_new_model, "T_new_model")
        R = T[:3, :3]
        seg = geometry.transform_points(T, self.segments.reshape(-1, 3)).reshape(-1, 2, 3)
        return dataclasses.replace(
            self,
            vertices=geometry.transform_points(T, self.vertices).reshape(-1, 3),
            segments=seg,
            segment_normals=(self.segment_normals.reshape(-1, 3) @ R.T).reshape(-1, 2, 3),
            T_target_model=self.T_target_model @ geometry.invert(T),
            spec=None,
        )

    def visible_segments(self, T_cam_model: ArrayLike, camera=None, *, distort: bool = True,
                         min_fraction: float = 0.5, samples: int = 16) -> NDArray[np.bool_]:
        """Which wireframe segments (S,) the camera can see at pose ``T_cam_model``.

        Without a camera, a segment is visible when at least one of the two surfaces
        meeting at it faces the camera (``segment_normals``; segments without normals,
        e.g. antennas, count as facing) and it lies in front of the camera. With a
        ``camera`` (:class:`rigcore.optics.CameraModel`) the segment must also be
        unoccluded: ``samples`` points along it are checked against a depth render of the
        mesh and at least ``min_fraction`` of them must be visible and inside the image.
        """
        T = geometry._check_T(T_cam_model, "T_cam_model")
        ends = geometry.transform_points(T, self.segments.reshape(-1, 3)).reshape(-1, 2, 3)
        mid = ends.mean(axis=1)
        n_cam = self.segment_normals @ T[:3, :3].T  # (S, 2, 3)
        has_n = np.linalg.norm(self.segment_normals, axis=2) > 0.5
        facing = np.einsum("sij,sj->si", n_cam, mid) < 0
        front = (facing | ~has_n).any(axis=1) & (ends[..., 2] > 0).all(axis=1)
        if camera is None or not len(self.segments):
            return front
        from rigcore.render import render  # lazily: render is a sibling base module

        res = render(self.vertices, self.faces, T, camera, outputs=("depth",), distort=distort)
        t = (np.arange(samples) + 0.5) / samples
        pts = ends[:, None, 0] + t[None, :, None] * (ends[:, None, 1] - ends[:, None, 0])
        pts = pts.reshape(-1, 3)
        uv = camera.project(pts, distort=distort)
        ok = camera.in_image(uv)
        ui = np.rint(np.nan_to_num(uv[:, 0], nan=-1)).astype(int)
        vi = np.rint(np.nan_to_num(uv[:, 1], nan=-1)).astype(int)
        # an edge point is seen when nothing lies in front of it: the farthest depth in its
        # 3x3 pixel neighbourhood (an edge is where depth jumps) is not nearer than the
        # point by more than a few millimetres (the depth change across a pixel on a
        # surface seen at a grazing angle)
        far = np.full(len(pts), -np.inf)
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                uu = np.clip(ui + du, 0, camera.width - 1)
                vv = np.clip(vi + dv, 0, camera.height - 1)
                far = np.maximum(far, res.depth[vv, uu])
        seen = ok & (far >= pts[:, 2] - (3e-3 + 2e-3 * pts[:, 2]))
        frac = seen.reshape(-1, samples).mean(axis=1)
        return front & (frac >= min_fraction)

    def with_markers(self, sphere_subdivisions: int = 8) -> TargetModel:
        """This model plus the marker spheres and their posts (material ``marker``).

        The simulator renders these; the nominal model the algorithms use has none.
        Needs the YAML ``spec`` for the posts; mesh-file models get spheres only.
        """
        markers_model = self.markers_model
        bases: list = [None] * len(markers_model)
        post_w = 3.0 * MM
        if self.spec is not None:
            bases = [None if m.post_base_mm is None else np.asarray(m.post_base_mm) * MM
                     for m in self.spec.markers.markers]
            post_w = self.spec.markers.post_width_mm * MM
        mesh = _MeshBuilder.from_model(self)
        for name, c, base in zip(self.marker_names, markers_model, bases, strict=True):
            sv, sf = _uv_sphere(c, self.marker_radius_m, sphere_subdivisions)
            mesh.add(sv, sf, "marker", name)
            if base is not None:
                d = c - base
                length = float(np.linalg.norm(d))
                if length > 0:
                    R = _frame_from_axis(d / length)
                    bv, bf = _box_mesh(base + d / 2, (post_w, post_w, length), R)
                    mesh.add(bv, bf, "marker", name + "_post")
        V, Fc, fm, mats, fp, parts = mesh.arrays()
        return dataclasses.replace(self, vertices=V, faces=Fc, face_material=fm,
                                   materials=mats, face_part=fp, part_names=parts)


# =========================================================================== mesh building


_BOX_CORNERS = np.array(
    [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], dtype=float
)
# corner index = 4*ix + 2*iy + iz; triangles counter-clockwise seen from outside
_BOX_FACES = np.array(
    [
        [0, 1, 3], [0, 3, 2],  # -x
        [4, 6, 7], [4, 7, 5],  # +x
        [0, 4, 5], [0, 5, 1],  # -y
        [2, 3, 7], [2, 7, 6],  # +y
        [0, 2, 6], [0, 6, 4],  # -z
        [1, 5, 7], [1, 7, 3],  # +z
    ],
    dtype=np.int64,
)
# the 12 edges of a box as corner index pairs, and the two faces (axis, sign) that meet there
_BOX_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def _box_mesh(centre: ArrayLike, size: ArrayLike, R: ArrayLike | None = None) -> tuple[Array, NDArray]:
    """Vertices (8, 3) and outward faces (12, 3) of a box of ``size`` at ``centre``."""
    R = np.eye(3) if R is None else np.asarray(R, dtype=float)
    v = (_BOX_CORNERS * np.asarray(size, dtype=float)) @ R.T + np.asarray(centre, dtype=float)
    return v, _BOX_FACES.copy()


def _box_edges(centre: ArrayLike, size: ArrayLike, R: ArrayLike | None = None):
    """The 12 edges of a box: (12, 2, 3) end points, (12, 2, 3) adjacent outward normals,
    and (12,) names like ``x+y-`` (the edge runs along the missing axis)."""
    R = np.eye(3) if R is None else np.asarray(R, dtype=float)
    v, _ = _box_mesh(centre, size, R)
    segs, normals, names = [], [], []
    for a, b in _BOX_EDGES:
        ca, cb = _BOX_CORNERS[a], _BOX_CORNERS[b]
        fixed = [k for k in range(3) if ca[k] == cb[k]]
        segs.append([v[a], v[b]])
        normals.append([R[:, k] * np.sign(ca[k]) for k in fixed])
        names.append("".join("xyz"[k] + ("+" if ca[k] > 0 else "-") for k in fixed))
    return np.array(segs), np.array(normals), names


def _frame_from_axis(axis: ArrayLike) -> Array:
    """A rotation whose third column is the unit ``axis``."""
    z = np.asarray(axis, dtype=float)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _uv_sphere(centre: ArrayLike, radius: float, n: int = 12) -> tuple[Array, NDArray]:
    """A closed latitude-longitude sphere with ``n`` rings and ``2n`` meridians."""
    n = max(int(n), 3)
    m = 2 * n
    theta = np.pi * np.arange(1, n) / n
    phi = 2 * np.pi * np.arange(m) / m
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack([st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, (n - 1, m))],
                    axis=-1).reshape(-1, 3)
    v = np.vstack([[0, 0, 1.0], ring, [0, 0, -1.0]]) * radius + np.asarray(centre, dtype=float)
    south = len(v) - 1
    faces = []
    for j in range(m):
        j2 = (j + 1) % m
        faces.append([0, 1 + j, 1 + j2])
        for i in range(n - 2):
            a, b = 1 + i * m + j, 1 + i * m + j2
            c, d = a + m, b + m
            faces += [[a, c, d], [a, d, b]]
        base = 1 + (n - 2) * m
        faces.append([base + j, south, base + j2])
    return v, np.array(faces, dtype=np.int64)


class _MeshBuilder:
    """Accumulates parts into one mesh with per-face material and part indices."""

    def __init__(self, materials: tuple[str, ...] = ()) -> None:
        self.materials = list(materials)
        self.parts: list[str] = []
        self.V: list[Array] = []
        self.F: list[NDArray] = []
        self.fm: list[NDArray] = []
        self.fp: list[NDArray] = []
        self.n = 0

    @classmethod
    def from_model(cls, model: TargetModel) -> _MeshBuilder:
        b = cls(model.materials)
        b.parts = list(model.part_names)
        b.V, b.F = [np.asarray(model.vertices)], [np.asarray(model.faces)]
        b.fm, b.fp = [np.asarray(model.face_material)], [np.asarray(model.face_part)]
        b.n = len(model.vertices)
        return b

    def add(self, v: Array, f: NDArray, material: str, part: str) -> None:
        if material not in self.materials:
            self.materials.append(material)
        self.parts.append(part)
        self.V.append(np.asarray(v, dtype=float))
        self.F.append(np.asarray(f, dtype=np.int64) + self.n)
        self.fm.append(np.full(len(f), self.materials.index(material), dtype=np.int64))
        self.fp.append(np.full(len(f), len(self.parts) - 1, dtype=np.int64))
        self.n += len(v)

    def arrays(self):
        return (np.vstack(self.V), np.vstack(self.F), np.concatenate(self.fm),
                tuple(self.materials), np.concatenate(self.fp), tuple(self.parts))


def _euler_R(euler_xyz_deg: ArrayLike) -> Array:
    return Rotation.from_euler("xyz", np.asarray(euler_xyz_deg, dtype=float), degrees=True).as_matrix()


def _antenna_pieces(a: AntennaSpec) -> list[tuple[Array, Array, Array]]:
    """The straight pieces of an antenna: (start, end, width_axis) in metres, model frame."""
    az, el = np.radians(a.azimuth_deg), np.radians(a.elevation_deg)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    # width axis: in the plane of d and z, perpendicular to d (z itself for a flat antenna)
    w = np.array([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)])
    root = np.asarray(a.root_mm, dtype=float) * MM
    L = a.length_mm * MM
    if a.bend_deg == 0.0:
        return [(root, root + L * d, w)]
    kink = root + a.bend_at * L * d
    # bend about the width axis: the tape's easy bending direction is across its thickness
    R = Rotation.from_rotvec(w * np.radians(a.bend_deg)).as_matrix()
    d2 = R @ d
    return [(root, kink, w), (kink, kink + (1 - a.bend_at) * L * d2, w)]


def _tracked_frame(spec: TargetSpec) -> Array:
    """T_target_model from the spec's tracked frame (metres)."""
    f = spec.tracked_frame
    origin = np.zeros(3)
    if f.origin == "marker_centroid":
        origin = np.mean([m.position_mm for m in spec.markers.markers], axis=0) * MM
    T_model_target = geometry.make_transform(_euler_R(f.euler_xyz_deg),
                                             origin + np.asarray(f.offset_mm) * MM)
    return geometry.invert(T_model_target)


def build_target(spec: TargetSpec, source: str = "<spec>") -> TargetModel:
    """Build a :class:`TargetModel` (metres) from a validated :class:`TargetSpec` (mm, deg)."""
    _validate_spec(spec)
    mesh = _MeshBuilder(("solar_panel", "rail", "end_plate", "antenna"))
    rails = []
    for p in spec.parts:
        R = _euler_R(p.euler_xyz_deg)
        c, s = np.asarray(p.centre_mm) * MM, np.asarray(p.size_mm) * MM
        v, f = _box_mesh(c, s, R)
        mesh.add(v, f, p.material, p.name)
        if p.material == "rail":
            rails.append((c, s, R))
    pieces_all = []
    for a in spec.antennas:
        pieces = _antenna_pieces(a)
        for k, (p0, p1, w) in enumerate(pieces):
            d = p1 - p0
            length = float(np.linalg.norm(d))
            R = np.column_stack([d / length, w, np.cross(d / length, w)])
            v, f = _box_mesh((p0 + p1) / 2, (length, a.width_mm * MM, a.thickness_mm * MM), R)
            mesh.add(v, f, a.material, a.name if len(pieces) == 1 else f"{a.name}_{k}")
        pieces_all.append((a.name, pieces))

    segs, normals, kinds, names = [], [], [], []
    half = np.asarray(spec.body.size_mm) * MM / 2
    wf = spec.wireframe
    if wf.body_edges:
        box = 2 * half if wf.box_mm is None else np.asarray(wf.box_mm, dtype=float) * MM
        s, n, nm = _box_edges(np.zeros(3), box)
        segs += list(s)
        normals += list(n)
        kinds += ["edge"] * len(s)
        names += [f"edge_{x}" for x in nm]
    if wf.rail_edges:
        # a rail's long edges that lie on the body envelope but are not its corner edges:
        # the step between the rail's outer faces and the inset panels
        for i, (c, s, R) in enumerate(rails):
            es, en, enm = _box_edges(c, s, R)
            for e, nn, nm in zip(es, en, enm, strict=True):
                on = np.isclose(np.abs(e), half, atol=1e-6).all(axis=0)
                axis = np.argmax(np.abs(e[1] - e[0]))
                if axis == 2 and on[:2].sum() == 1:
                    segs.append(e)
                    normals.append(nn)
                    kinds.append("rail_edge")
                    names.append(f"rail{i}_{nm}")
    if wf.antennas:
        for name, pieces in pieces_all:
            for k, (p0, p1, _) in enumerate(pieces):
                segs.append([p0, p1])
                normals.append(np.zeros((2, 3)))
                kinds.append("antenna")
                names.append(name if len(pieces) == 1 else f"{name}_{k}")
    for e in wf.extra:
        segs.append(np.array([e.start_mm, e.end_mm], dtype=float) * MM)
        normals.append(np.zeros((2, 3)))
        kinds.append(e.kind)
        names.append(e.name)

    T_target_model = _tracked_frame(spec)
    markers_model = np.array([m.position_mm for m in spec.markers.markers], dtype=float) * MM
    markers_target = (geometry.transform_points(T_target_model, markers_model).reshape(-1, 3)
                      if len(markers_model) else np.zeros((0, 3)))
    V, F, fm, mats, fp, parts = mesh.arrays()
    return TargetModel(
        name=spec.name, vertices=V, faces=F, face_material=fm, materials=mats,
        segments=np.array(segs).reshape(-1, 2, 3), segment_kind=tuple(kinds),
        segment_name=tuple(names), segment_normals=np.array(normals).reshape(-1, 2, 3),
        markers_target=markers_target, marker_names=tuple(m.name for m in spec.markers.markers),
        marker_radius_m=spec.markers.radius_mm * MM, T_target_model=T_target_model,
        body_size_m=2 * half, face_part=fp, part_names=parts, spec=spec, source=source,
    )


# =========================================================================== loading


def targets_dir() -> Path:
    """The folder of the installed ``targets`` package (the bundled target descriptions)."""
    try:
        import targets
    except ImportError:  # a source checkout that was not (re)installed: the sibling folder
        return Path(__file__).resolve().parent.parent / "targets"
    return Path(targets.__file__).resolve().parent


def available_targets() -> list[str]:
    """Names of the bundled target descriptions (``cubesat_2u``, ...)."""
    return sorted(p.stem for p in targets_dir().glob("*.yaml"))


def target_from_dict(data: dict, source: str = "<dict>") -> TargetModel:
    """Build a target from plain YAML data; raises ConfigError naming ``source`` and the key."""
    try:
        spec = from_dict(TargetSpec, data)
        return build_target(spec, source)
    except ConfigError as e:
        msg = str(e)
        for prefix in (f"{e.source}: " if e.source else "", f"{e.key_path}: " if e.key_path else ""):
            msg = msg.removeprefix(prefix)
        raise ConfigError(msg, e.key_path, source=source) from None


def load_target(name_or_path: str | Path, *, mesh_unit_m: float = 1.0,
                sharp_angle_deg: float = 30.0) -> TargetModel:
    """Load a target model.

    Parameters
    ----------
    name_or_path : a bundled target name (``"cubesat_2u"``, see :func:`available_targets`),
        a path to a YAML description, or a path to a mesh file (STL, OBJ, PLY, ...).
    mesh_unit_m : length of one mesh-file unit in metres (1e-3 for a CAD export in mm).
    sharp_angle_deg : mesh files only: an edge joining faces whose normals differ by more
        than this (dihedral angle) is a wireframe ``edge``; open boundaries are too.

    Raises
    ------
    ConfigError
        unknown name, missing or unreadable file, malformed YAML (message names the file
        and the key path).
    """
    p = Path(name_or_path)
    if p.suffix.lower() in MESH_SUFFIXES:
        return load_mesh_target(p, unit_m=mesh_unit_m, sharp_angle_deg=sharp_angle_deg)
    if p.suffix.lower() not in (".yaml", ".yml"):
        if p.exists() and p.is_file():
            raise ConfigError(f"cannot read target file {p}: expected .yaml or one of "
                              f"{', '.join(MESH_SUFFIXES)}")
        cand = targets_dir() / f"{name_or_path}.yaml"
        if not cand.exists():
            raise ConfigError(f"no target named {str(name_or_path)!r}: bundled targets are "
                              f"{', '.join(available_targets())}, or give a path to a YAML "
                              "or mesh file")
        p = cand
    data = load_yaml(p)
    if not isinstance(data, dict):
        raise ConfigError(f"expected a mapping with name, body, parts, got "
                          f"{type(data).__name__}", source=str(p))
    return target_from_dict(data, str(p))


def _merge_collinear(edges: NDArray, V: Array, tol_rad: float = 1e-3) -> list[list[int]]:
    """Chain edges (E, 2) into maximal straight polylines; returns vertex index chains."""
    from collections import defaultdict

    adj: dict[int, list[int]] = defaultdict(list)
    for ei, (a, b) in enumerate(edges):
        adj[a].append(ei)
        adj[b].append(ei)
    used = np.zeros(len(edges), dtype=bool)

    def direction(a: int, b: int) -> Array:
        d = V[b] - V[a]
        return d / np.linalg.norm(d)

    def extend(chain: list[int]) -> None:
        while True:
            end, prev = chain[-1], chain[-2]
            if len(adj[end]) != 2:
                return
            nxt = [e for e in adj[end] if not used[e]]
            if not nxt:
                return
            e = nxt[0]
            other = edges[e][0] if edges[e][1] == end else edges[e][1]
            if np.arccos(np.clip(direction(prev, end) @ direction(end, other), -1, 1)) > tol_rad:
                return
            used[e] = True
            chain.append(int(other))

    chains = []
    for ei, (a, b) in enumerate(edges):
        if used[ei]:
            continue
        used[ei] = True
        fwd = [int(a), int(b)]
        extend(fwd)
        back = [int(b), int(a)]
        extend(back)
        chains.append(back[::-1][:-2] + fwd if len(back) > 2 else fwd)
    return chains


def load_mesh_target(path: str | Path, *, unit_m: float = 1.0,
                     sharp_angle_deg: float = 30.0, name: str | None = None) -> TargetModel:
    """A target from a mesh file (trimesh): one material ``body``, sharp edges as wireframe.

    The mesh's own frame is the model frame (scaled by ``unit_m``); ``T_target_model`` is
    identity and there are no markers. Collinear runs of sharp edges are merged into one
    segment each. ``segment_normals`` are the two adjacent face normals (one, twice, on
    an open boundary).
    """
    import trimesh

    p = Path(path)
    if not p.exists():
        raise ConfigError(f"mesh file not found: {p}")
    try:
        mesh = trimesh.load(p, force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds; name the file and the cause
        raise ConfigError(f"cannot read mesh file {p}: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ConfigError(f"mesh file {p} holds no triangles")
    V = np.asarray(mesh.vertices, dtype=float) * unit_m
    F = np.asarray(mesh.faces, dtype=np.int64)
    fn = np.asarray(mesh.face_normals, dtype=float)
    angles = np.asarray(mesh.face_adjacency_angles)
    sharp = angles > np.radians(sharp_angle_deg)
    e_sharp = np.asarray(mesh.face_adjacency_edges)[sharp]
    f_sharp = np.asarray(mesh.face_adjacency)[sharp]
    # open boundary edges: edges used by one face only
    e_sorted = np.sort(np.asarray(mesh.edges), axis=1)
    uniq, inv, counts = np.unique(e_sorted, axis=0, return_inverse=True, return_counts=True)
    boundary = counts[inv.reshape(-1)] == 1
    e_bound = e_sorted[boundary]
    f_bound = np.asarray(mesh.edges_face)[boundary]
    edges = np.vstack([e_sharp.reshape(-1, 2), e_bound.reshape(-1, 2)]).astype(np.int64)
    efaces = np.vstack([f_sharp.reshape(-1, 2), np.column_stack([f_bound, f_bound])])
    edge_face = {tuple(sorted(map(int, e))): tuple(map(int, f)) for e, f in zip(edges, efaces, strict=True)}
    segs, normals = [], []
    for chain in _merge_collinear(edges, V):
        segs.append([V[chain[0]], V[chain[-1]]])
        fa, fb = edge_face[tuple(sorted(chain[:2]))]
        normals.append([fn[fa], fn[fb]])
    lo, hi = V.min(axis=0), V.max(axis=0)
    return TargetModel(
        name=name or p.stem, vertices=V, faces=F, face_material=np.zeros(len(F), dtype=np.int64),
        materials=("body",), segments=np.array(segs).reshape(-1, 2, 3),
        segment_kind=("edge",) * len(segs), segment_name=tuple(f"edge{i}" for i in range(len(segs))),
        segment_normals=np.array(normals).reshape(-1, 2, 3), markers_target=np.zeros((0, 3)),
        marker_names=(), marker_radius_m=0.0, T_target_model=np.eye(4), body_size_m=hi - lo,
        face_part=np.zeros(len(F), dtype=np.int64), part_names=(p.stem,), spec=None,
        source=str(p),
    )


# =========================================================================== as built


def as_built(
    model: TargetModel,
    rng: np.random.Generator | int | None = None,
    *,
    tolerance_m: float = 0.3e-3,
    part_jitter_m: float = 0.1e-3,
    antenna_jitter_deg: float = 1.0,
    antenna_bend_deg: float = 8.0,
    marker_tolerance_m: float = 0.3e-3,
    markers: bool = True,
    cables: int = 0,
) -> TargetModel:
    """The physical mock-up as built: the nominal model with realistic imperfections.

    * each body dimension (x, y, z) deviates by N(0, ``tolerance_m``): every part's
      centre and size scale with it, so touching parts stay touching;
    * each part's centre moves by N(0, ``part_jitter_m``) per axis;
    * each antenna's azimuth and elevation deviate by N(0, ``antenna_jitter_deg``), and
      one antenna, chosen at random, is kinked by ``antenna_bend_deg`` (random sign)
      at a random point of its middle third;
    * each marker sits N(0, ``marker_tolerance_m``) per axis off its nominal position
      (the tracked frame stays where the nominal description puts it, as a mocap rigid
      body defined once from the nominal markers);
    * with ``markers`` the marker spheres and posts are part of the mesh (material
      ``marker``), as the camera sees them;
    * ``cables`` loose harness cables (3 mm square, 40-80 mm long, material ``cable``)
      lie across randomly chosen solar panels, at random places and angles.

    The simulator renders and tracks this model; the algorithms use the nominal one.
    Mesh-file models (no ``spec``) get the dimension scaling only (and the markers).
    """
    gen = np.random.default_rng(rng)
    if model.spec is None:
        scale = 1 + gen.normal(0, tolerance_m, 3) / np.maximum(model.body_size_m, 1e-9)
        out = dataclasses.replace(model, vertices=model.vertices * scale,
                                  segments=model.segments * scale,
                                  body_size_m=model.body_size_m * scale)
        return out.with_markers() if markers and len(out.markers_target) else out
    spec = model.spec
    size = np.asarray(spec.body.size_mm, dtype=float)
    scale = 1 + gen.normal(0, tolerance_m / MM, 3) / size
    jitter_mm = part_jitter_m / MM

    def sc(v, noise_mm: float = 0.0) -> Vec3:
        v = np.asarray(v, dtype=float) * scale
        if noise_mm:
            v = v + gen.normal(0, noise_mm, 3)
        return tuple(float(x) for x in v)

    parts = tuple(
        dataclasses.replace(p, centre_mm=sc(p.centre_mm, jitter_mm), size_mm=sc(p.size_mm))
        for p in spec.parts
    )
    bent = int(gen.integers(len(spec.antennas))) if spec.antennas else -1
    antennas = []
    for i, a in enumerate(spec.antennas):
        antennas.append(dataclasses.replace(
            a,
            root_mm=sc(a.root_mm, jitter_mm),
            azimuth_deg=float(a.azimuth_deg + gen.normal(0, antenna_jitter_deg)),
            elevation_deg=float(np.clip(a.elevation_deg + gen.normal(0, antenna_jitter_deg), -90, 90)),
            bend_deg=(float(gen.choice([-1, 1]) * antenna_bend_deg) if i == bent else a.bend_deg),
            bend_at=float(gen.uniform(1 / 3, 2 / 3)) if i == bent else a.bend_at,
        ))
    # the tracked frame is defined by the nominal marker positions: keep it fixed by
    # giving it explicitly, then perturb the markers themselves
    T_model_target = geometry.invert(_tracked_frame(spec))
    euler_deg = Rotation.from_matrix(T_model_target[:3, :3]).as_euler("xyz", degrees=True)
    frame = FrameSpec(origin="model", offset_mm=tuple(float(x) for x in T_model_target[:3, 3] / MM),
                      euler_xyz_deg=tuple(float(x) for x in euler_deg))
    mk = tuple(
        dataclasses.replace(
            m, position_mm=sc(m.position_mm, marker_tolerance_m / MM),
            post_base_mm=None if m.post_base_mm is None else sc(m.post_base_mm))
        for m in spec.markers.markers
    )
    wf = spec.wireframe
    if wf.box_mm is not None:
        wf = dataclasses.replace(wf, box_mm=sc(wf.box_mm))
    new_spec = dataclasses.replace(
        spec, name=spec.name + "_as_built", body=BodySpec(size_mm=sc(size)), parts=parts,
        wireframe=wf,
        antennas=tuple(antennas), tracked_frame=frame,
        markers=dataclasses.replace(spec.markers, markers=mk),
    )
    new_spec = dataclasses.replace(new_spec, parts=new_spec.parts + _cables(new_spec, cables, gen))
    out = build_target(new_spec, source=f"as_built({model.source})")
    return out.with_markers() if markers and len(out.markers_target) else out


def _cables(spec: TargetSpec, n: int, gen: np.random.Generator) -> tuple[BoxSpec, ...]:
    """``n`` cable boxes lying on randomly chosen solar panels (mm, as the spec)."""
    panels = [p for p in spec.parts if p.material == "solar_panel"]
    if n <= 0 or not panels:
        return ()
    out = []
    d = 3.0  # cable thickness, mm
    for i in range(n):
        p = panels[int(gen.integers(len(panels)))]
        R = _euler_R(p.euler_xyz_deg)
        size = np.asarray(p.size_mm, dtype=float)
        k = int(np.argmin(size))  # the panel's thin axis, in its own frame
        normal = R[:, k] * np.sign(R[:, k] @ np.asarray(p.centre_mm, dtype=float) or 1.0)
        a, b = [j for j in range(3) if j != k]
        off = gen.uniform(-0.25, 0.25, 2) * size[[a, b]]
        centre = (np.asarray(p.centre_mm, dtype=float) + off[0] * R[:, a] + off[1] * R[:, b]
                  + normal * (size[k] / 2 + d / 2))
        ang = gen.uniform(0, np.pi)
        along = np.cos(ang) * R[:, a] + np.sin(ang) * R[:, b]
        length = float(min(gen.uniform(40.0, 80.0), 0.8 * min(size[a], size[b])))
        Rc = np.column_stack([along, np.cross(normal, along), normal])
        euler = Rotation.from_matrix(Rc).as_euler("xyz", degrees=True)
        out.append(BoxSpec(name=f"cable_{i}", material="cable",
                           centre_mm=tuple(float(x) for x in centre),
                           size_mm=(length, d, d), euler_xyz_deg=tuple(float(x) for x in euler)))
    return tuple(out)
