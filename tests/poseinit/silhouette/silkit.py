"""Helpers of the silhouette tests: the reduced view grid (scenes: ``scenekit``)."""

from __future__ import annotations

from poseinit.silhouette.database import ViewGrid

#: the reduced grid of the tests: one range, 7 elevations, azimuth every 10 deg (252 views)
TEST_GRID = ViewGrid.from_deg(ranges_mm=(1600.0,), elevations_deg=(-30, -20, -10, 0, 10, 20, 30),
                              azimuth_step_deg=10.0)
