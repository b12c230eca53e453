"""Wireframe alignment, directional chamfer search and the body's symmetries."""

from __future__ import annotations

import math

import numpy as np
import pytest

from poseinit.roi import to_gray, weak_gradient_roi
from poseinit.silhouette.extract import extract_in_roi
from poseinit.silhouette.refine import MeasuredEdges
from poseinit.silhouette.symmetry import (
    appendage_samples,
    appendage_score,
    appendage_support,
    body_symmetries,
)
from poseinit.silhouette.wireframe import (
    DirectionalChamfer,
    WireframeOptions,
    fit_wireframe,
    local_search,
    wireframe_of,
    wireframe_score,
    with_rail_edges,
)
from rigcore import geometry as g


def test_symmetry_groups_of_boxes():
    assert len(body_symmetries([0.1, 0.1, 0.227])) == 8
    assert len(body_symmetries([0.1, 0.12, 0.227])) == 4
    assert len(body_symmetries([0.1, 0.1, 0.1])) == 24
    for R in body_symmetries([0.1, 0.1, 0.227]):
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(np.abs(R @ [0.05, 0.05, 0.1135]), [0.05, 0.05, 0.1135])
    assert np.allclose(body_symmetries([0.1, 0.1, 0.227])[0], np.eye(3))


def test_rail_edges_and_visibility(nominal):
    railed = with_rail_edges(nominal)
    assert railed.segment_kind.count("rail_edge") == 8
    wf = wireframe_of(railed)
    T = g.look_at([1.6, 0.0, 0.0], [0, 0, 0])  # looking at the +x face
    vis = wf.visible(T)
    x_face = np.isclose(wf.points[:, 0], 0.05) & ~wf.antenna
    back = np.isclose(wf.points[:, 0], -0.05) & ~wf.antenna
    assert vis[x_face].all() and not vis[back].any()
    assert vis[wf.antenna].all()


@pytest.fixture(scope="module")
def measured(scene, camera):
    img, T = scene(10.0, 130.0, 40.0, seed=11)
    gray = to_gray(img)
    roi = weak_gradient_roi(gray)
    pin = camera.without_distortion()
    und = camera.undistort_image(gray)
    u0, v0, w, h = roi.box
    sil = extract_in_roi(und[v0:v0 + h, u0:u0 + w], roi.box, camera.size,
                         expected_area_px=20000.0)
    ie = sil.image_edges
    meas = MeasuredEdges(points=ie.points, normals=ie.normals, mask=sil.mask, box=sil.box,
                         contour=sil.edges)
    return meas, T, pin


@pytest.fixture(scope="module")
def fits(measured, nominal):
    """Local search + LM fit from three starts 6 deg and ~5 px off the truth: (wireframe,
    last start, [(start, fit)])."""
    meas, T, pin = measured
    wf = wireframe_of(with_rail_edges(nominal))
    dc = DirectionalChamfer(meas)
    rng = np.random.default_rng(5)
    out = []
    for _ in range(3):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        T0 = T @ g.make_transform(g.from_rotvec(axis * math.radians(6.0))[:3, :3])
        T0[:3, 3] += [0.006, -0.004, 0.0]  # ~5 px across the line of sight
        Ts, s = local_search(T0, wf, pin, dc)
        assert s <= dc.score(*_proj(wf, T0, pin)).mean() + 1e-9
        out.append((T0, fit_wireframe(Ts, wf, pin, meas, WireframeOptions())))
    return wf, out


def _errors(fit, T):
    return (math.degrees(g.rotation_error_rad(fit.T_cam_model, T)),
            g.position_error(fit.T_cam_model[:3, 3], T[:3, 3]), fit.chamfer_px)


def test_fit_converges_from_a_few_degrees(measured, fits):
    meas, T, pin = measured
    wf, runs = fits
    errs = [_errors(fit, T) for _, fit in runs]
    for (T0, _), e in zip(runs, errs, strict=True):
        assert e[0] < math.degrees(g.rotation_error_rad(T0, T))
    # the LM stops in the nearest minimum: most starts reach the pose. "Reached": within
    # 1.5 deg and 1 cm, and edges as close as the truth's own (the nominal wireframe at the
    # true pose on this image, as-built differences and edge blur included) plus 0.2 px
    ch_true, _ = wireframe_score(T, wf, pin, meas)
    good = [e for e in errs if e[0] < 1.5 and e[1] < 0.01 and e[2] < ch_true + 0.2]
    assert len(good) >= 2, (ch_true, errs)
    ch_off, _ = wireframe_score(runs[-1][0], wf, pin, meas)
    assert ch_true < ch_off


@pytest.mark.xfail(strict=True, reason="issue 17: on rigcore.synth's panels (cell gaps parallel "
                   "to the body edges) one of the three 6 deg starts stalls at 3.2 deg")
def test_no_start_goes_astray(measured, fits):
    _, T, _ = measured
    errs = [_errors(fit, T) for _, fit in fits[1]]
    assert all(e[0] < 3.0 and e[1] < 0.015 for e in errs), errs


def _proj(wf, T, pin):
    from poseinit.silhouette.wireframe import _project_samples

    _, x, n = _project_samples(wf, T, pin, wf.visible(T))
    return x, n


def test_appendages_tell_the_symmetric_variants_apart(measured, nominal):
    meas, T, pin = measured
    samples = appendage_samples(nominal)
    assert len(samples.line_points) > 50 and len(samples.sphere_centres) == 5
    dc = DirectionalChamfer(meas)
    syms = body_symmetries(nominal.body_size_m)
    scores = [appendage_score(T @ g.make_transform(S), samples, pin, dc) for S in syms]
    support = [appendage_support(T @ g.make_transform(S), samples, pin, meas) for S in syms]
    assert int(np.argmin(scores)) == 0 and int(np.argmax(support)) == 0
    assert min(scores[1:]) > scores[0] + 0.5


def test_package_exports_lazily():
    import poseinit.silhouette as ps

    assert ps.SilhouetteInitializer.__name__ == "SilhouetteInitializer"
    assert ps.build_database.__module__ == "poseinit.silhouette.database"
    with pytest.raises(AttributeError):
        ps.nothing_here  # noqa: B018


def test_chamfer_lookups_outside_the_box_score_the_cap(measured):
    meas, _, _ = measured
    dc = DirectionalChamfer(meas, cap_px=5.0)
    u0, v0, w, h = meas.box
    far = np.array([[u0 - 500.0, v0 + 3.0], [u0 + w + 40.0, v0 - 9.0], [-1e6, -1e6]])
    assert np.all(dc.score(far, np.array([[1.0, 0.0]] * 3)) == 5.0)
    # inside, a lookup is the distance transform of its orientation bin at the pixel
    p = meas.points[len(meas.points) // 2]
    b = dc.bins(meas.normals[len(meas.points) // 2][None])[0]
    d = dc.score(p[None], meas.normals[len(meas.points) // 2][None])[0]
    assert d == dc.dts[b, int(np.floor(p[1] - v0 + 0.5)), int(np.floor(p[0] - u0 + 0.5))]
    assert d < 1.0  # an edge point lies on its own edge


def test_explained_edge_counts_what_a_pose_shows(measured, nominal):
    from poseinit.silhouette.wireframe import wireframe_scores

    meas, T, pin = measured
    wf = wireframe_of(with_rail_edges(nominal))
    ch, sup, expl = wireframe_scores(T, wf, pin, meas)
    n_vis = int(wf.visible(T).sum())
    # the definition: sum over the visible samples of (neutral - capped distance)
    assert expl == pytest.approx(n_vis * (2.0 - ch), rel=1e-6)
    # a pose far off explains nothing (every sample at the cap: a negative sum)
    T_off = T.copy()
    T_off[:3, 3] += [0.2, 0.0, 0.0]
    _, _, expl_off = wireframe_scores(T_off, wf, pin, meas)
    assert expl_off < 0 < expl


def test_explained_search_recovers_a_turned_pose(measured, nominal):
    from poseinit.silhouette.wireframe import explained_search, wireframe_scores

    meas, T, pin = measured
    wf = wireframe_of(with_rail_edges(nominal), spacing_m=0.008)
    dc = DirectionalChamfer(meas, cap_px=6.0)
    # one search step away about a camera axis that turns faces in and out of view
    T0 = g.make_transform(g.from_rotvec([math.radians(6.0), 0.0, 0.0])[:3, :3] @ T[:3, :3],
                          T[:3, 3])
    Ts, score = explained_search(T0, wf, pin, dc, step_deg=6.0)
    assert math.degrees(g.rotation_error_rad(Ts, T)) < 1.0
    assert score >= wireframe_scores(T0, wf, pin, meas, cap_px=6.0)[2] - 1e-6
