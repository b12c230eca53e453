"""The model side: the CubeSat wireframe's groups, symmetries and visibility."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from poseinit.svd.groups import KINDS, NUM_POINTS
from poseinit.svd.model import SvdModel, model_groups, panel_outlines
from rigcore import geometry as g


def test_body_groups_of_a_box(nominal):
    groups = model_groups(nominal.segments, nominal.segment_kind)
    # a box: 6 faces, 8 corners x 3 pairs, 12 edges x 2 x 2 chains, 3 x 6 parallel pairs,
    # 3 x 4 parallel triads; the three antennas
    counts = {k: len(v) for k, v in groups.items()}
    assert counts == {"polygonal_tetrad": 6, "polygonal_triad": 48, "parallel_triad": 12,
                      "parallel_pair": 18, "proximity_pair": 24, "antenna": 3}
    edge_len = {round(float(np.linalg.norm(s[1] - s[0])), 6)
                for s, k in zip(nominal.segments, nominal.segment_kind, strict=True) if k == "edge"}
    for kind in KINDS:
        for grp in groups[kind]:
            assert grp.points.shape == (NUM_POINTS[kind], 3)
    for tet in groups["polygonal_tetrad"]:
        sides = np.linalg.norm(tet.points - np.roll(tet.points, -1, axis=0), axis=1)
        assert {round(float(x), 6) for x in sides} <= edge_len  # consecutive corners: an edge
    for tri in groups["polygonal_triad"]:
        # the middle segment runs between the two corners
        assert round(float(np.linalg.norm(tri.points[2] - tri.points[1])), 6) in edge_len


def test_antenna_roots_are_at_the_body(nominal):
    groups = model_groups(nominal.segments, nominal.segment_kind)
    half = nominal.body_size_m / 2
    for ant in groups["antenna"]:
        root, tip = ant.points
        assert np.all(np.abs(root) <= half + 2e-3)  # on the body's surface
        assert np.any(np.abs(tip) > half + 0.05)  # well outside it


def test_panel_outlines_and_model_counts(nominal, svd_model):
    segs, normals = panel_outlines(nominal)
    assert segs.shape == (16, 2, 3)
    # each outline lies on its panel's outer face, 1 mm inside the 100 mm body envelope
    for s, n in zip(segs, normals, strict=True):
        assert np.allclose(n[0], n[1])
        assert np.allclose(s @ n[0], 0.049, atol=1e-6)
    assert len(svd_model.groups["polygonal_tetrad"]) == 6 + 4
    assert 0.15 < svd_model.size_per_range < 0.45


def test_symmetries_of_the_body(svd_model):
    S = svd_model.symmetries
    assert len(S) == 8 and np.allclose(S[0], np.eye(4))
    body = svd_model.is_edge
    ends = svd_model.segments[body].reshape(-1, 3)
    for T in S:
        moved = g.transform_points(T, ends).reshape(-1, 3)
        d = np.linalg.norm(moved[:, None] - ends[None], axis=2).min(axis=1)
        assert d.max() < 1e-6
    # but not the antennas: that is what tells the symmetric poses apart
    ant = svd_model.segments[svd_model.is_antenna].reshape(-1, 3)
    for T in S[1:]:
        moved = g.transform_points(T, ant).reshape(-1, 3)
        assert np.linalg.norm(moved[:, None] - ant[None], axis=2).min(axis=1).max() > 0.01


def test_facing_and_occlusion(svd_model):
    # camera on the +x side looking at the body centre
    T = g.look_at([1.6, 0.0, 0.0], [0.0, 0.0, 0.0], (0.0, 0.0, 1.0))
    R, t = T[:3, :3], T[:3, 3]
    face = svd_model.facing(R, t)
    names = [*svd_model.target.segment_name, *["panel"] * 16]
    for i, k in enumerate(svd_model.kinds):
        if k != "edge":
            continue
        # edges of the +x face are seen; those of the -x face are not (its neighbours
        # are seen from just behind their planes, edge-on at best)
        if "x+" in names[i]:
            assert face[i], names[i]
        if "x-" in names[i]:
            assert not face[i], names[i]
    assert face[svd_model.is_antenna].all()
    # a point just behind the body (at -x) is hidden, one in front (at +x) is not
    pts = np.array([[-0.06, 0.0, 0.0], [0.06, 0.0, 0.0], [-0.06, 0.2, 0.0]])
    occ = svd_model.occluded(pts, R, t)
    assert occ.tolist() == [True, False, False]
    # vectorised over poses gives the same
    occ2 = svd_model.occluded(pts, R[None].repeat(2, 0), t[None].repeat(2, 0))
    assert (occ2 == occ).all()


def test_grazing_faces_fade_out(svd_model):
    # looking straight at the +x face: the side faces are seen edge-on
    T = g.look_at([1.6, 0.0, 0.0], [0.0, 0.0, 0.0], (0.0, 0.0, 1.0))
    w = svd_model.facing_weight(T[:3, :3], T[:3, 3])[0]
    f = svd_model.facing(T[:3, :3], T[:3, 3])
    assert np.all(w[~f] == 0) and np.all((w >= 0) & (w <= 1))
    assert w[svd_model.is_antenna].min() == 1.0


def test_model_without_edges_is_refused(nominal):
    bad = dataclasses.replace(nominal, segment_kind=("antenna",) * len(nominal.segments))
    with pytest.raises(ValueError, match="no 'edge'"):
        SvdModel(bad)
    with pytest.raises(ValueError):
        SvdModel("cubesat_2u")  # type: ignore[arg-type]
