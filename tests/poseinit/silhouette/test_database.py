"""The view database: grid, rendering, 3D points behind the samples, serialisation, key."""

from __future__ import annotations

import math

import numpy as np
import pytest

from poseinit.silhouette.database import (
    DatabaseOptions,
    ViewDatabase,
    ViewGrid,
    build_database,
    database_key,
    view_pose,
)
from rigcore import geometry as g

SMALL = ViewGrid.from_deg(ranges_mm=(1600.0,), elevations_deg=(-20, 20), azimuth_step_deg=90.0)


def test_default_grid_is_scale_normalised_and_the_reference_grid_has_756_views():
    grid = ViewGrid()
    # one range (scale-normalised), elevations +-50 deg: the +-45 deg the rig can see
    assert grid.size == 396 == len(grid.parameters()) and len(grid.ranges_m) == 1
    assert max(grid.elevations_rad) >= math.radians(45) and min(grid.elevations_rad) <= -math.radians(45)
    ref = ViewGrid.from_deg()
    assert ref.size == 756
    p = ref.parameters()
    assert set(np.round(p[:, 0], 6)) == {1.5, 1.6, 1.7}
    assert np.allclose(sorted(set(np.round(np.degrees(p[:, 1]), 6))), range(-30, 31, 10))
    with pytest.raises(ValueError):
        ViewGrid(elevations_rad=(math.radians(90),))
    with pytest.raises(ValueError):
        ViewGrid.from_deg(azimuth_step_deg=0)


def test_view_pose_looks_at_the_origin_with_z_up():
    T = view_pose(1.6, math.radians(20), math.radians(30))
    assert np.allclose(T[:3, 3], [0, 0, 1.6])  # the origin is straight ahead at the range
    up_cam = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert up_cam[1] < 0 and abs(up_cam[0]) < 1e-12  # model z points up in the image


def test_samples_have_their_model_points(nominal, camera):
    db = build_database(nominal, camera, SMALL, DatabaseOptions(n_samples=60))
    assert len(db) == SMALL.size
    assert db.samples_uv.shape == (len(db), 60, 2) and db.sc_counts.shape == (len(db), 60, 60)
    fin = np.isfinite(db.samples_xyz).all(axis=2)
    assert fin.mean() > 0.9  # only pixels the closing added have no depth
    pin = camera.without_distortion()
    for v in range(len(db)):
        X = db.samples_xyz[v][fin[v]].astype(float)
        uv = pin.project(g.transform_points(db.T_cam_model[v], X), distort=False)
        # the model point behind a sample projects back onto the sample (float32 storage)
        assert np.abs(uv - db.samples_uv[v][fin[v]]).max() < 0.05
        # the points lie on the model (inside its bounding sphere, markers included)
        assert np.linalg.norm(X, axis=1).max() <= nominal.bounding_radius + 1e-3
    h = db.shape_contexts()
    assert np.allclose(h.sum(axis=2), 1.0, atol=1e-5)
    assert 0.2 < db.typical_extent_m() < 0.5


def test_round_trip_and_key(nominal, camera):
    db = build_database(nominal, camera, SMALL)
    db2 = ViewDatabase.from_bytes(db.to_bytes())
    assert db2.key == db.key == database_key(nominal, camera, SMALL)
    assert db2.grid == db.grid and db2.options == db.options and db2.camera == db.camera
    for name in ("samples_uv", "samples_xyz", "sc_counts", "signature", "hu", "area"):
        assert np.array_equal(getattr(db2, name), getattr(db, name), equal_nan=True)
    with pytest.raises(ValueError, match="not a view database"):
        ViewDatabase.from_bytes(b"not an archive")


def test_a_damaged_archive_of_the_right_version_is_a_clear_error(nominal, camera):
    import io
    import json

    db = build_database(nominal, camera, SMALL)
    with np.load(io.BytesIO(db.to_bytes()), allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    meta = json.loads(str(entries["meta"]))

    def archive(**changed):
        buf = io.BytesIO()
        np.savez(buf, **{**entries, **changed})
        return buf.getvalue()

    no_options = {k: v for k, v in meta.items() if k != "options"}
    with pytest.raises(ValueError, match="damaged"):
        ViewDatabase.from_bytes(archive(meta=np.array(json.dumps(no_options))))
    with pytest.raises(ValueError, match="damaged"):
        ViewDatabase.from_bytes(archive(samples_uv=entries["samples_uv"][:, :5]))


def test_key_changes_with_model_grid_camera_options(nominal, built, camera):
    k = database_key(nominal, camera, SMALL)
    assert database_key(nominal, camera, SMALL) == k
    assert database_key(built, camera, SMALL) != k
    assert database_key(nominal, camera.scaled(960, 540), SMALL) != k
    assert database_key(nominal, camera, ViewGrid()) != k
    assert database_key(nominal, camera, SMALL, DatabaseOptions(n_samples=64)) != k
    # the distortion does not matter (the views are pinhole renders of undistorted images)
    from dataclasses import replace
    assert database_key(nominal, replace(camera, k1=0.0), SMALL) == k


def test_a_grid_that_sees_nothing_is_refused(nominal, camera):
    with pytest.raises(ValueError, match="does not see the whole model"):
        build_database(nominal, camera, ViewGrid(ranges_m=(0.01,)))
