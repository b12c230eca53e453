"""Packaging metadata: licence file, typed markers, package data that exists, the extras."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
tomllib = pytest.importorskip("tomllib")  # Python 3.11+


@pytest.fixture(scope="module")
def project() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))


def test_licence_authors_classifiers(project):
    p = project["project"]
    assert p["license"] == {"text": "MIT"}
    assert (REPO / "LICENSE").read_text().startswith("MIT License")
    assert p["authors"] and "License :: OSI Approved :: MIT License" in p["classifiers"]
    assert "Typing :: Typed" in p["classifiers"]


def test_every_package_data_pattern_matches_a_file(project):
    for package, patterns in project["tool"]["setuptools"]["package-data"].items():
        for pattern in patterns:
            assert list((REPO / package).glob(pattern)), f"{package}: {pattern} matches nothing"
    for package in ("labrig", "rigcore", "drivers", "sessions", "calibration", "poseinit"):
        assert (REPO / package / "py.typed").exists()
        assert "py.typed" in project["tool"]["setuptools"]["package-data"][package]


def test_linters_are_in_dev_not_test(project):
    extras = project["project"]["optional-dependencies"]
    names = {e.split(">")[0].split("=")[0].split("[")[0] for e in extras["test"]}
    assert not names & {"ruff", "import-linter"}
    assert {"ruff>=0.4", "import-linter>=2.0", "labrig[test]"} <= set(extras["dev"])
    ci = (REPO / ".ci" / "run").read_text()
    assert 'pip install -e ".[test]" && python -m pytest' in ci
    assert ci.index("python -m pytest") < ci.index('".[dev]"') < ci.index("ruff check")
