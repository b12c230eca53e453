"""The simulator's hidden truths of a session (``truth/``): for tests and simulation reports only.

Processing never imports this module: what an algorithm may use comes from
:func:`sessions.open_session`, which does not read ``truth/``. The simulator
writes the truths through :meth:`SessionWriter.write_truth` (YAML documents,
e.g. ``world`` with the true ``T_support_cam``) and
:meth:`SessionWriter.truth_table` (per-frame tables, e.g. ``frames`` with the
exact ``T_cam_model`` and stage angle at each exposure).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from numpy.typing import NDArray

from rigcore.errors import SessionError
from sessions.meta import load_meta
from sessions.problems import Problem
from sessions.reader import read_declared_table
from sessions.results import poses_from_table
from sessions.schema import TMP_SUFFIX, TRUTH_COLUMNS, TRUTH_DIR


@dataclass
class Truth:
    """Hidden truths of one session.

    Attributes
    ----------
    docs : ``truth/<name>.yaml`` documents by name (``world`` ...).
    tables : ``truth/<name>.csv`` tables by name (``frames`` ...), typed.
    problems : truncated or malformed lines met while reading the tables.
    """

    path: Path
    docs: dict[str, Any] = field(default_factory=dict)
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)

    @property
    def world(self) -> dict[str, Any]:
        """The ``world`` document (empty if the simulator wrote none)."""
        return self.docs.get("world", {})

    @property
    def frames(self) -> pd.DataFrame:
        """The ``frames`` truth table (exact T_cam_model and angle per frame)."""
        if "frames" not in self.tables:
            raise SessionError(f"session {self.path} has no truth/frames.csv")
        return self.tables["frames"]

    def T_cam_model(self) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Frame indices (N,) and the exact T_cam_model (N, 4, 4) of each truth frame."""
        f = self.frames
        T, _ = poses_from_table(f, "")
        return f["index"].to_numpy(dtype=np.int64), T

    def transform(self, key: str, doc: str = "world") -> NDArray[np.float64]:
        """A 4x4 transform stored as nested lists in a truth document (``T_support_cam``)."""
        try:
            T = np.asarray(self.docs[doc][key], dtype=float)
        except KeyError:
            raise SessionError(f"truth/{doc}.yaml of {self.path} has no {key!r}") from None
        if T.shape != (4, 4):
            raise SessionError(f"truth/{doc}.yaml: {key} is not a 4x4 matrix (shape {T.shape})")
        return T


def read_truth(path: str | Path) -> Truth:
    """Read every truth document and table of the session at ``path``."""
    root = Path(path)
    meta, _ = load_meta(root)
    out = Truth(root)
    d = root / TRUTH_DIR
    if not d.is_dir():
        return out
    for p in sorted(d.iterdir()):
        if p.name.endswith(TMP_SUFFIX) or p.is_symlink():
            continue
        if p.suffix == ".yaml":
            try:
                out.docs[p.stem] = yaml.safe_load(p.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
                raise SessionError(f"cannot read {TRUTH_DIR}/{p.name}: {e}") from None
        elif p.suffix == ".csv":
            t = read_declared_table(root, TRUTH_DIR, p.stem, meta.truth_tables or {}, TRUTH_COLUMNS)
            out.tables[p.stem] = t.df
            out.problems.extend(t.problems)
    return out
