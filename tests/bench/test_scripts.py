"""The benchmark scripts run as ``python bench/NAME.py``, which puts ``bench/`` first on
``sys.path``: a script named like one of the project's top-level packages would shadow it
(``bench/calibration.py`` once hid the ``calibration`` package from every bench that opens
the simulated camera)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "bench"
PACKAGES = {p.parent.name for p in ROOT.glob("*/__init__.py")}


def test_no_bench_script_is_named_like_a_package():
    assert {"calibration", "drivers", "poseinit", "rigcore", "sessions", "labrig"} <= PACKAGES
    clash = sorted(p.stem for p in BENCH.glob("*.py") if p.stem in PACKAGES)
    assert not clash, f"bench scripts shadow packages when run as scripts: {clash}"


@pytest.mark.parametrize("script", ["camera.py", "silhouette.py", "make_sim_pictures.py",
                                    "diagnose.py", "priors.py"])
def test_a_bench_that_opens_the_simulated_camera_starts(script):
    # --help parses the arguments after the imports: an import the script's folder shadows
    # fails here as it would on a researcher's machine
    r = subprocess.run([sys.executable, str(BENCH / script), "--help"], cwd=BENCH,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
