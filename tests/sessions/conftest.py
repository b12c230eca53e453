"""Fixtures for the session-format tests: small, valid sessions built with the real writer."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from sessionkit import CAMERA, write_frames

from rigcore.config import RigConfig
from sessions import SessionWriter


@pytest.fixture
def make_session(tmp_path: Path) -> Callable[..., Path]:
    """``make_session(name, n=5, close="complete"|"interrupted"|None, kind="sweep")`` -> folder."""

    def make(name: str = "s", n: int = 5, close: str | None = "complete", kind: str = "sweep",
             streams: bool = True) -> Path:
        path = tmp_path / name
        w = SessionWriter.create(path, {"kind": kind, "rig": RigConfig(), "camera": CAMERA,
                                        "target": "cubesat_2u", "devices": {"stage": {"serial": "55"}}})
        write_frames(w, range(n), streams)
        if close:
            w.close(close, "test" if close == "interrupted" else "")
        else:
            # leave it 'running' on disk, its files closed and its lock released, as a killed
            # process would
            w._release()
        return path

    return make
