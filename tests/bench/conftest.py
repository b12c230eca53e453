"""Fixtures of the benchmark scripts' tests: the scripts are loaded by their path (``bench/``
is no package; run as ``python bench/NAME.py``, each finds its neighbours by path)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"


def load_script(name: str):
    """The module of ``bench/{name}.py``, loaded afresh as ``bench_{name}``."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[f"bench_{name}"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def bench_script():
    """``bench_script(name)``: the module of ``bench/{name}.py``."""
    return load_script
