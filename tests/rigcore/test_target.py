"""Tests of the target model: the 2U CubeSat description, YAML errors, mesh files, as-built."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh
import yaml

from rigcore import geometry as g
from rigcore.errors import ConfigError
from rigcore.optics import zed_hd1080_nominal
from rigcore.target import (
    TargetModel,
    as_built,
    available_targets,
    load_target,
    target_from_dict,
    targets_dir,
)

MM = 1e-3


@pytest.fixture(scope="module")
def cubesat() -> TargetModel:
    return load_target("cubesat_2u")


def point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Distance (N,) from points p (N, 3) to the nearest of triangles tri (F, 3, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    out = np.full(len(p), np.inf)
    for i, q in enumerate(p):
        d_plane = np.einsum("ij,ij->i", q - a, n)
        foot = q - d_plane[:, None] * n
        inside = np.ones(len(tri), dtype=bool)
        for x0, x1 in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("ij,ij->i", np.cross(x1 - x0, foot - x0), n) >= -1e-12
        best = np.where(inside, np.abs(d_plane), np.inf)
        for x0, x1 in ((a, b), (b, c), (c, a)):
            e = x1 - x0
            t = np.clip(np.einsum("ij,ij->i", q - x0, e) / np.einsum("ij,ij->i", e, e), 0, 1)
            best = np.minimum(best, np.linalg.norm(q - (x0 + t[:, None] * e), axis=1))
        out[i] = best.min()
    return out


def samples_on(segments: np.ndarray, n: int = 9) -> np.ndarray:
    t = np.linspace(0, 1, n)[None, :, None]
    return (segments[:, :1] + t * (segments[:, 1:] - segments[:, :1])).reshape(-1, 3)


# ------------------------------------------------------------------ the 2U CubeSat


def test_bundled_targets_are_found(cubesat):
    assert "cubesat_2u" in available_targets()
    assert (targets_dir() / "cubesat_2u.yaml").exists()
    assert cubesat.name == "cubesat_2u"
    assert load_target(targets_dir() / "cubesat_2u.yaml").faces.shape == cubesat.faces.shape


def test_body_is_100_by_100_by_227_mm(cubesat):
    np.testing.assert_allclose(cubesat.dimensions, [0.100, 0.100, 0.227])
    body = ~cubesat.faces_of("antenna")
    V = cubesat.vertices[np.unique(cubesat.faces[body])]
    np.testing.assert_allclose(V.max(axis=0) - V.min(axis=0), [0.100, 0.100, 0.227], atol=1e-12)
    np.testing.assert_allclose((V.max(axis=0) + V.min(axis=0)) / 2, 0, atol=1e-12)  # centred
    # rails run the full length and stand proud of the end plates at both ends (standoffs)
    rail = cubesat.vertices[np.unique(cubesat.faces[cubesat.faces_of("rail")])]
    plate = cubesat.vertices[np.unique(cubesat.faces[cubesat.faces_of("end_plate")])]
    assert rail[:, 2].max() == pytest.approx(0.1135) and rail[:, 2].min() == pytest.approx(-0.1135)
    assert 1 * MM < rail[:, 2].max() - plate[:, 2].max() <= 6.5 * MM
    assert 1 * MM < plate[:, 2].min() - rail[:, 2].min() <= 6.5 * MM
    # rails 8.5 mm square (CubeSat Design Specification minimum)
    for name in cubesat.part_names:
        if name.startswith("rail"):
            Vr = cubesat.vertices[np.unique(cubesat.faces[cubesat.face_part
                                                          == cubesat.part_names.index(name)])]
            np.testing.assert_allclose(Vr.max(0) - Vr.min(0), [8.5 * MM, 8.5 * MM, 0.227])
    # solar panels are inset below the rails' outer faces
    panel = cubesat.vertices[np.unique(cubesat.faces[cubesat.faces_of("solar_panel")])]
    assert 0.2 * MM < 0.050 - np.abs(panel[:, :2]).max() < 3 * MM
    assert cubesat.bounding_radius > 0.1135 + 0.1  # the antennas reach out


def test_materials_present(cubesat):
    for name in ("solar_panel", "rail", "end_plate", "antenna"):
        assert cubesat.faces_of(name).sum() >= 12, name
    with pytest.raises(KeyError, match="materials"):
        cubesat.material_id("gold_foil")
    assert len(cubesat.face_material) == len(cubesat.faces)


def test_mesh_is_closed_and_outward(cubesat):
    """Every part is a closed box with outward winding (the renderer may cull back faces)."""
    for p in range(len(cubesat.part_names)):
        F = cubesat.faces[cubesat.face_part == p]
        edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert np.all(counts == 2)
        V = cubesat.vertices[F]
        centre = cubesat.vertices[np.unique(F)].mean(axis=0)
        n = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
        assert np.all(np.einsum("ij,ij->i", n, V.mean(axis=1) - centre) > 0)


def test_wireframe_edges_lie_on_the_mesh(cubesat):
    edges = cubesat.segments_of("edge")
    assert len(edges) == 12
    lengths = np.sort(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1))
    # the long edges are the rails' corners; the short ones the end plates' rims, inside
    # the 3 mm rail standoffs
    np.testing.assert_allclose(lengths, [0.1] * 8 + [0.221] * 4)
    tri = cubesat.vertices[cubesat.faces]
    assert point_triangle_distance(samples_on(edges), tri).max() < 1e-9
    # the edges are where two surfaces meet: their recorded normals are the box's faces
    box = np.array([0.1, 0.1, 0.221])
    for seg, n in zip(edges, cubesat.segment_normals[:12], strict=True):
        mid = seg.mean(axis=0)
        assert np.all(np.abs(n @ mid - 0.5 * np.abs(n) @ box) < 1e-12)
    # antenna centre lines run inside their strips (half the 0.3 mm thickness from a face)
    antennas = cubesat.segments_of("antenna")
    assert len(antennas) == 3
    ant_tri = cubesat.vertices[cubesat.faces[cubesat.faces_of("antenna")]]
    d = point_triangle_distance(samples_on(antennas), ant_tri)
    assert d.max() <= 0.15 * MM + 1e-9


def test_optional_rail_edges(tmp_path):
    path = write_spec(tmp_path, lambda d: d["wireframe"].update(rail_edges=True))
    m = load_target(path)
    rail = m.segments_of("rail_edge")
    assert len(rail) == 8  # two rail/panel steps per rail
    np.testing.assert_allclose(np.linalg.norm(rail[:, 1] - rail[:, 0], axis=1), 0.227)
    # each lies on the envelope in one coordinate, at the rail's inner side in the other
    xy = np.sort(np.abs(rail[:, 0, :2]), axis=1)
    np.testing.assert_allclose(xy, [[0.0415, 0.05]] * 8)
    tri = m.vertices[m.faces]
    assert point_triangle_distance(samples_on(rail, 5), tri).max() < 1e-9


def test_antennas_break_the_body_symmetry(cubesat):
    """No symmetry of the 100 x 100 x 227 box (the 16 axis permutations/sign flips that keep
    it) maps the antenna set onto itself, so the pose is unique."""
    ant = cubesat.segments_of("antenna")
    lengths = np.linalg.norm(ant[:, 1] - ant[:, 0], axis=1)
    assert len(set(np.round(lengths, 4))) == 3
    for signs in itertools.product((1, -1), repeat=3):
        for swap in (False, True):
            R = np.diag(signs).astype(float)
            if swap:
                R = R[[1, 0, 2]]
            if np.allclose(R, np.eye(3)):
                continue
            moved = ant @ R.T
            # best matching of the moved antennas to the originals (either end order)
            cost = min(
                max(min(np.abs(moved[i] - ant[j]).max(), np.abs(moved[i][::-1] - ant[j]).max())
                    for i, j in enumerate(perm))
                for perm in itertools.permutations(range(3))
            )
            assert cost > 0.02, (signs, swap)
    # all at the +z end
    assert np.all(ant[:, :, 2] > 0.05)


def test_markers_and_tracked_frame(cubesat):
    P = cubesat.markers_target
    assert P.shape == (5, 3) and cubesat.marker_radius_m == pytest.approx(7 * MM)
    # tracked frame origin at the marker centroid, axes along the model's
    np.testing.assert_allclose(P.mean(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(cubesat.T_target_model[:3, :3], np.eye(3))
    np.testing.assert_allclose(cubesat.markers_model.mean(axis=0), -cubesat.T_target_model[:3, 3])
    # inter-marker distances are distinct (the mocap identifies the rigid body by them)
    d = np.sort([np.linalg.norm(a - b) for a, b in itertools.combinations(P, 2)])
    assert np.diff(d).min() > 2 * MM
    # markers sit outside the body, clear of it by more than their radius
    assert np.all((np.abs(cubesat.markers_model) - cubesat.dimensions / 2).max(axis=1)
                  > cubesat.marker_radius_m)


def test_closed(cubesat, tmp_path):
    assert cubesat.closed and as_built(cubesat, rng=1).closed
    sq = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [1, 1, 0]], faces=[[0, 1, 2]])
    sq.export(tmp_path / "tri.stl")
    assert not load_target(tmp_path / "tri.stl").closed


def test_transformed_moves_geometry_and_keeps_the_markers(cubesat):
    T = g.from_rotvec([0.1, -0.2, 0.3], [0.01, 0.02, -0.03])
    moved = cubesat.transformed(T)
    np.testing.assert_allclose(moved.vertices, g.transform_points(T, cubesat.vertices))
    np.testing.assert_allclose(moved.markers_target, cubesat.markers_target)
    np.testing.assert_allclose(moved.markers_model, g.transform_points(T, cubesat.markers_model),
                               atol=1e-12)
    back = moved.transformed(g.invert(T))
    np.testing.assert_allclose(back.segments, cubesat.segments, atol=1e-12)
    np.testing.assert_allclose(back.T_target_model, cubesat.T_target_model, atol=1e-12)


def test_visible_segments(cubesat):
    # camera on the +x side looking at the body along -x, long axis vertical in the image
    T_cam_model = g.look_at([1.63, 0.0, 0.0], [0.0, 0.0, 0.0], up_w=(0.0, 0.0, 1.0))
    vis = cubesat.visible_segments(T_cam_model)
    names = np.array(cubesat.segment_name)
    kinds = np.array(cubesat.segment_kind)
    edges = kinds == "edge"
    # edges with an x+ face are seen; the 4 edges of the x- face are not
    assert set(names[edges & vis]) == {n for n in names[edges] if "x+" in n}
    assert vis[kinds == "antenna"].all()
    # with occlusion: a camera along +x sees the x+ face's 4 edges; the antenna rooted
    # on the x- face (pointing away along 200 deg) is hidden behind the body only in part
    cam = zed_hd1080_nominal()
    vis_occ = cubesat.visible_segments(T_cam_model, cam)
    assert set(names[edges & vis_occ]) <= set(names[edges & vis])
    assert {"edge_x+y+", "edge_x+y-", "edge_x+z+", "edge_x+z-"} <= set(names[edges & vis_occ])
    # from the -x side, antenna_1 (pointing +x from the x+ face) is right behind the body
    T_back = g.look_at([-1.63, 0.0, 0.0], [0.0, 0.0, 0.0], up_w=(0.0, 0.0, 1.0))
    i1 = cubesat.segment_name.index("antenna_1")
    assert cubesat.visible_segments(T_back)[i1]  # facing: antennas always are
    assert not cubesat.visible_segments(T_back, cam)[i1]  # but occluded
    # looking down the +z end: the z+ end's 4 edges are seen, the body hides the z- ones
    T_top = g.look_at([0.0, 0.0, 1.63], [0.0, 0.0, 0.0], up_w=(0.0, 1.0, 0.0))
    top = cubesat.visible_segments(T_top, cam)
    assert {n for n in names[edges & top]} == {"edge_x+z+", "edge_x-z+", "edge_y+z+", "edge_y-z+"}


# ------------------------------------------------------------------ YAML errors


def write_spec(tmp_path, mutate) -> str:
    data = yaml.safe_load((targets_dir() / "cubesat_2u.yaml").read_text())
    mutate(data)
    p = tmp_path / "bad_target.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(p)


@pytest.mark.parametrize(
    "mutate, key",
    [
        (lambda d: d["parts"][3].update(size_mm=[8.5, 8.5]), "parts[3].size_mm"),
        (lambda d: d["parts"][2].update(size_mm=[8.5, -1, 227]), "parts[2].size_mm"),
        (lambda d: d["parts"][1].pop("material"), "parts[1].material"),
        (lambda d: d["parts"][0].update(colour="red"), "parts[0].colour"),
        (lambda d: d["parts"][5].update(material="solarpanel"), "parts[5].material"),
        (lambda d: d["antennas"][1].update(length_mm="long"), "antennas[1].length_mm"),
        (lambda d: d["antennas"][0].update(length_mm=-5), "antennas[0].length_mm"),
        (lambda d: d["markers"]["markers"][2].update(name="m1"), "markers.markers[2].name"),
        (lambda d: d["markers"].update(radius_mm=0), "markers.radius_mm"),
        (lambda d: d["tracked_frame"].update(origin="centre"), "tracked_frame.origin"),
        (lambda d: d.pop("body"), "body"),
        (lambda d: d.update(parts=[]), "parts"),
    ],
)
def test_malformed_yaml_names_file_and_key(tmp_path, mutate, key):
    path = write_spec(tmp_path, mutate)
    with pytest.raises(ConfigError) as exc:
        load_target(path)
    msg = str(exc.value)
    assert path in msg and key in msg, msg
    assert exc.value.key_path == key and exc.value.source == path


def test_yaml_syntax_and_lookup_errors(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("name: x\nparts: [\n  {name: a\n")
    with pytest.raises(ConfigError, match=r"broken\.yaml.*line"):
        load_target(p)
    p.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_target(p)
    with pytest.raises(ConfigError, match="cubesat_2u"):  # lists the bundled targets
        load_target("cubesat_9u")
    with pytest.raises(ConfigError, match="not found"):
        load_target(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_target(tmp_path / "missing.stl")


def test_minimal_description_without_markers():
    data = {"name": "plate", "body": {"size_mm": [10, 20, 30]},
            "parts": [{"name": "b", "material": "rail", "centre_mm": [0, 0, 0],
                       "size_mm": [10, 20, 30]}],
            "tracked_frame": {"origin": "model", "offset_mm": [1, 2, 3]}}
    m = target_from_dict(data)
    assert len(m.segments) == 12 and len(m.markers_target) == 0
    np.testing.assert_allclose(m.T_target_model[:3, 3], [-1e-3, -2e-3, -3e-3])
    data["parts"][0]["material"] = "gold_foil"
    with pytest.raises(ConfigError, match="unknown material 'gold_foil'"):
        target_from_dict(data)
    data["materials"] = ["gold_foil"]
    assert "gold_foil" in target_from_dict(data).materials
    data["tracked_frame"] = {"origin": "marker_centroid"}
    with pytest.raises(ConfigError, match="tracked_frame.origin"):
        target_from_dict(data, "plate.yaml")


# ------------------------------------------------------------------ mesh files


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".obj"])
def test_mesh_file_round_trip(tmp_path, suffix):
    box = trimesh.creation.box(extents=(100.0, 100.0, 227.0))  # a CAD export in mm
    box = box.subdivide().subdivide()  # split the edges: the loader merges them back
    path = tmp_path / f"cubesat{suffix}"
    box.export(path)
    m = load_target(path, mesh_unit_m=1e-3)
    assert m.materials == ("body",) and np.all(m.face_material == 0)
    assert len(m.faces) == len(box.faces)
    np.testing.assert_allclose(m.dimensions, [0.1, 0.1, 0.227], atol=1e-7)
    lengths = np.sort(np.linalg.norm(m.segments[:, 1] - m.segments[:, 0], axis=1))
    np.testing.assert_allclose(lengths, [0.1] * 8 + [0.227] * 4, atol=1e-7)
    assert set(m.segment_kind) == {"edge"}
    tri = m.vertices[m.faces]
    assert point_triangle_distance(samples_on(m.segments, 5), tri).max() < 1e-7
    # the segments' normals are the two faces of the box that meet there
    assert np.allclose(np.abs(m.segment_normals).sum(axis=2), 1, atol=1e-6)
    assert m.T_target_model.tolist() == np.eye(4).tolist() and len(m.markers_target) == 0


def test_mesh_file_sharp_angle_and_open_boundary(tmp_path):
    # a cylinder: its side is smooth (30 facets, 12 deg apart), its rims are sharp (90 deg)
    cyl = trimesh.creation.cylinder(radius=0.05, height=0.2, sections=30)
    cyl.export(tmp_path / "cyl.stl")
    m = load_target(tmp_path / "cyl.stl")
    assert len(m.segments) == 60  # the two rims, 30 chords each
    assert np.allclose(np.abs(m.segments[:, :, 2]), 0.1)
    # an open mesh (one square, two triangles): its outline is the wireframe
    sq = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]],
                         faces=[[0, 1, 2], [0, 2, 3]], process=False)
    sq.export(tmp_path / "sq.ply")
    m = load_target(tmp_path / "sq.ply")
    assert len(m.segments) == 4
    bad = tmp_path / "garbage.stl"
    bad.write_bytes(b"solid nonsense\nthis is not an stl\n")
    with pytest.raises(ConfigError, match="garbage.stl"):
        load_target(bad)


# ------------------------------------------------------------------ as built


def test_as_built_is_seeded_and_close_to_nominal(cubesat):
    a = as_built(cubesat, rng=5)
    b = as_built(cubesat, rng=5)
    c = as_built(cubesat, rng=6)
    assert np.array_equal(a.vertices, b.vertices)
    assert not np.array_equal(a.vertices, c.vertices)
    # the markers are part of the as-built mesh, the nominal one has none
    assert "marker" in a.materials and "marker" not in cubesat.materials
    n_marker_parts = sum(p.startswith("m") and p[1].isdigit() for p in a.part_names)
    assert n_marker_parts == 10  # 5 spheres and 5 posts
    # dimensions within 5 sigma of a 0.3 mm tolerance, but not exactly nominal
    dev = a.dimensions - cubesat.dimensions
    assert np.all(np.abs(dev) < 5 * 0.3e-3) and np.any(np.abs(dev) > 1e-6)
    # the tracked frame is the nominal one; the markers moved by about their tolerance
    np.testing.assert_allclose(a.T_target_model, cubesat.T_target_model, atol=1e-12)
    moved = np.linalg.norm(a.markers_target - cubesat.markers_target, axis=1)
    assert np.all(moved < 5e-3) and np.all(moved > 0)
    # the nominal mesh vertices move by at most a few millimetres (antennas excepted)
    body = ~cubesat.faces_of("antenna")
    Vn = cubesat.vertices[cubesat.faces[body]]
    Va = a.vertices[a.faces[: len(cubesat.faces)][body]]
    assert np.abs(Va - Vn).max() < 3e-3


def test_as_built_bends_one_antenna(cubesat):
    bend = 8.0
    a = as_built(cubesat, rng=11, antenna_bend_deg=bend, antenna_jitter_deg=0.0, markers=False)
    ant = [n for n, k in zip(a.segment_name, a.segment_kind, strict=True) if k == "antenna"]
    assert len(ant) == 4  # one antenna is two straight pieces
    pieces = a.segments_of("antenna")
    dirs = pieces[:, 1] - pieces[:, 0]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    kinks = [(i, j) for i in range(4) for j in range(4)
             if i != j and np.allclose(pieces[i, 1], pieces[j, 0])]
    assert len(kinks) == 1
    i, j = kinks[0]
    assert np.degrees(np.arccos(dirs[i] @ dirs[j])) == pytest.approx(bend, abs=1e-6)
    # total length preserved
    nominal = np.linalg.norm(cubesat.segments_of("antenna")[:, 1] - cubesat.segments_of("antenna")[:, 0], axis=1)
    lengths = np.linalg.norm(pieces[:, 1] - pieces[:, 0], axis=1)
    assert lengths.sum() == pytest.approx(nominal.sum(), abs=1e-3)


def test_as_built_cables_lie_on_panels(cubesat):
    a = as_built(cubesat, rng=4, cables=2, markers=False)
    cable = a.faces_of("cable")
    assert cable.sum() == 24  # two boxes
    V = a.vertices[np.unique(a.faces[cable])]
    # on the long faces, just outside the panels, within the body's length
    r = np.abs(V[:, :2]).max(axis=1)
    assert np.all(r > 0.049 - 1e-4) and np.all(r < 0.049 + 3e-3 + 1e-3)
    assert np.all(np.abs(V[:, 2]) < 0.1135)
    assert a.closed
