"""Silhouette-matching pose initialization (Chiodini et al., Sec. II-B).

Public entry points (imported lazily, so ``import poseinit.silhouette`` stays cheap):

* :class:`~poseinit.silhouette.initializer.SilhouetteInitializer` and
  :class:`~poseinit.silhouette.options.SilhouetteOptions` (one record per stage):
  ``estimate(image, range_prior_m=None, debug=False) -> PoseInitResult``;
* :func:`~poseinit.silhouette.database.build_database`,
  :class:`~poseinit.silhouette.database.ViewDatabase` (``to_bytes`` / ``from_bytes``),
  :class:`~poseinit.silhouette.database.ViewGrid`,
  :class:`~poseinit.silhouette.database.DatabaseOptions`,
  :func:`~poseinit.silhouette.database.database_key` (the cache key).

Caching the database on disk is the application's job (``labrig.dbcache.load_or_build``):
algorithms do no file I/O.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SilhouetteInitializer": "poseinit.silhouette.initializer",
    "SilhouetteOptions": "poseinit.silhouette.options",
    "build_database": "poseinit.silhouette.database",
    "ViewDatabase": "poseinit.silhouette.database",
    "ViewGrid": "poseinit.silhouette.database",
    "DatabaseOptions": "poseinit.silhouette.database",
    "database_key": "poseinit.silhouette.database",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'poseinit.silhouette' has no attribute {name!r}")
