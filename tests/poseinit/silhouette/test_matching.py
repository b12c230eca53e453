"""Matching a silhouette against the database (matching.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scenekit import rig_pose

from poseinit.silhouette.contour import outer_contour
from poseinit.silhouette.database import describe_contour, rendered_silhouette
from poseinit.silhouette.matching import MatchOptions, match_views, select_candidates
from poseinit.silhouette.refine import render_contour
from poseinit.silhouette.shape_context import rotate_points


def _measured(model, camera, T, options):
    rc = render_contour(model, T, camera.without_distortion(), options.closing_px)
    return describe_contour(outer_contour(rc.mask, offset=rc.box[:2]), options)


@pytest.mark.parametrize("el, az, roll", [(0.0, 40.0, 30.0), (20.0, 200.0, -120.0),
                                          (-30.0, 310.0, 75.0)])
def test_a_view_is_found_with_its_roll(database, nominal, camera, el, az, roll):
    """A silhouette rendered at a grid view, rolled, is matched to that view (or one of its
    symmetric twins: the body looks the same) with the roll."""
    from poseinit.silhouette.database import model_for_database

    model = model_for_database(nominal, database.options)
    desc = _measured(model, camera, rig_pose(el, az, roll, range_m=1.6, offset_px=(0, 0)),
                     database.options)
    ms = match_views(desc, database, MatchOptions(), range_prior_m=1.6)
    assert ms and ms[0].distance <= min(m.distance for m in ms)
    p = database.params
    hit = [m for m in ms[:3] if abs(math.degrees(p[m.view, 1]) - el) < 1
           and abs((math.degrees(p[m.view, 2]) - az + 180) % 360 - 180) < 1]
    assert hit, [(math.degrees(p[m.view, 1]), math.degrees(p[m.view, 2])) for m in ms[:3]]
    err = (math.degrees(hit[0].roll_rad) - roll + 180) % 360 - 180
    assert abs(err) < 4.0
    assert hit[0].implied_range_m == pytest.approx(1.6, rel=0.02)
    assert len(hit[0].rows) == database.options.n_samples


def test_range_prior_prunes_views(database, nominal, camera):
    from poseinit.silhouette.database import model_for_database

    model = model_for_database(nominal, database.options)
    desc = _measured(model, camera, rig_pose(0.0, 40.0, 0.0, range_m=1.6), database.options)
    all_views = select_candidates(desc, database, MatchOptions(n_moment_candidates=1000))
    far = select_candidates(desc, database, MatchOptions(n_moment_candidates=1000), 3.0)
    assert len(all_views) == len(database)
    # at 3 m every view implies a very different silhouette size: nothing survives the
    # tolerance, and the filter then gives way rather than return nothing
    assert len(far) == len(database)
    near = select_candidates(desc, database, MatchOptions(n_moment_candidates=50), 1.6)
    assert len(near) == 50


def test_descriptions_must_match_the_database(database, nominal, camera):
    from poseinit.silhouette.database import DatabaseOptions
    from poseinit.silhouette.signature import SignatureParams

    rc = render_contour(nominal, rig_pose(0, 0, 0), camera.without_distortion())
    c = outer_contour(rc.mask, offset=rc.box[:2])
    other = describe_contour(c, DatabaseOptions(signature=SignatureParams(n_angular=36)))
    with pytest.raises(ValueError, match="options"):
        match_views(other, database)
    # the roll convention: from +u towards +v about the centre, undone by its opposite
    desc = describe_contour(c, database.options)
    ctr = desc.moments.centroid
    assert np.allclose(rotate_points(ctr + np.array([[10.0, 0.0]]), math.pi / 2, ctr),
                       ctr + np.array([[0.0, 10.0]]))
    turned = rotate_points(desc.samples, 0.7, ctr)
    assert not np.allclose(turned, desc.samples)
    assert np.allclose(rotate_points(turned, -0.7, ctr), desc.samples)
    # the closing of the rendered silhouette only adds pixels
    assert rendered_silhouette(rc, 3).sum() >= rendered_silhouette(rc, 0).sum() > 0
