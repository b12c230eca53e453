"""The method registry of :mod:`labrig.process`: names -> initializer factories.

Methods are registered in :data:`METHODS` as ``name -> "module:attribute"`` of a factory
``factory(model, camera, **options)`` returning an object with
``estimate(image, range_prior_m=None, debug=False) -> poseinit.result.PoseInitResult``.
A factory is imported by name where it runs (in the workers); a factory may carry a
``prepare(model, camera, **options)`` attribute, run once in the parent before the workers
start (the silhouette method builds its cached view database there).
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labrig import dbcache
from rigcore.errors import ConfigError, LabrigError
from rigcore.optics import CameraModel
from rigcore.target import load_target
from sessions.calibration_file import load_calibration, session_calibration
from sessions.schema import check_name

log = logging.getLogger(__name__)

# the factories are named through the package (labrig.process), as before the split: the
# name is stored in each run's params (run.yaml), so results made earlier still resume
METHODS: dict[str, str] = {
    "svd": "labrig.process:svd_initializer",
    "silhouette": "labrig.process:silhouette_initializer",
}
"""Method name -> ``"module:attribute"`` of its initializer factory (imported lazily)."""

DEFAULT_METHODS = ("svd", "silhouette")
"""What ``--method all`` runs."""


def register_method(name: str, factory: str) -> None:
    """Add (or replace) a method: ``factory`` is ``"module:attribute"`` of its factory.

    The factory is imported by name in each worker, so it must be importable there.
    """
    check_name(name, "method")
    if not isinstance(factory, str) or factory.count(":") != 1:
        raise ValueError(f"factory must be 'module:attribute', got {factory!r}")
    METHODS[name] = factory


def resolve_methods(methods: str | Sequence[str]) -> list[str]:
    """Method names from ``"all"``, one name, a comma-separated list or a sequence."""
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    out: list[str] = []
    for m in methods:
        for name in (DEFAULT_METHODS if m == "all" else (m,)):
            if name not in METHODS:
                raise LabrigError(
                    f"unknown method {name!r}: known methods are {', '.join(sorted(METHODS))} "
                    "(or 'all')")
            if name not in out:
                out.append(name)
    if not out:
        raise LabrigError("no method given: use --method svd, silhouette or all")
    return out


def _import(spec: str) -> Any:
    module, attr = spec.split(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise LabrigError(
            f"cannot load the initializer {spec!r}: {e}. Is that method installed in this "
            "environment (and on every Dask worker)?") from None


def dataclass_options(cls: type, data: Mapping[str, Any] | None, what: str) -> Any:
    """``cls()`` with the values of ``data`` (plain YAML data) put in, nested dataclasses too.

    Raises ConfigError naming the option path on an unknown name or a rejected value.
    """
    def put(obj: Any, d: Any, path: str) -> Any:
        if not isinstance(d, Mapping):
            raise ConfigError(f"expected a mapping of options, got {d!r}", path)
        names = [f.name for f in dataclasses.fields(obj) if f.init]
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k not in names:
                raise ConfigError(f"unknown option {k!r}; options: {', '.join(names)}",
                                  f"{path}.{k}")
            cur = getattr(obj, k)
            if dataclasses.is_dataclass(cur) and isinstance(v, Mapping):
                kw[k] = put(cur, v, f"{path}.{k}")
            elif isinstance(cur, tuple) and isinstance(v, list):
                kw[k] = tuple(v)
            else:
                kw[k] = v
        try:
            return dataclasses.replace(obj, **kw)
        except (TypeError, ValueError) as e:
            raise ConfigError(str(e), path) from None

    return put(cls(), data or {}, what)


def svd_initializer(model: Any, camera: Any, **options: Any) -> Any:
    """The SVD initializer; ``options`` set fields of :class:`poseinit.svd.initializer.SvdOptions`."""
    # imported here: the registry loads a method only where it runs (+1.3 s for poseinit.svd)
    from poseinit.svd.initializer import SvdInitializer, SvdOptions

    return SvdInitializer(model, camera, dataclass_options(SvdOptions, options, "svd"))


def silhouette_initializer(model: Any, camera: Any, *, grid: Mapping[str, Any] | None = None,
                           database: Mapping[str, Any] | None = None, cache_dir: str | None = None,
                           **options: Any) -> Any:
    """The silhouette-matching initializer with its view database.

    Parameters
    ----------
    grid : the view grid in people's units, the arguments of
        :meth:`poseinit.silhouette.database.ViewGrid.from_deg` (``ranges_mm``,
        ``elevations_deg``, ``azimuth_step_deg``); default :class:`ViewGrid`'s scale-normalised
        396 views (one range, elevations -50..50 deg).
    database : fields of :class:`poseinit.silhouette.database.DatabaseOptions`.
    cache_dir : where :mod:`labrig.dbcache` keeps built databases.
    options : fields of :class:`poseinit.silhouette.options.SilhouetteOptions` (nested: one record per stage).

    The database (hundreds of renders) is built once per model, camera, grid and options
    and kept by :mod:`labrig.dbcache`, so the workers of a run, and later runs, load it.
    """
    # imported here: the registry loads a method only where it runs (+1.6 s for poseinit.silhouette)
    from poseinit.silhouette.database import DatabaseOptions, ViewGrid
    from poseinit.silhouette.initializer import SilhouetteInitializer, SilhouetteOptions

    g_ = ViewGrid.from_deg(**{k: tuple(v) if isinstance(v, list) else v
                              for k, v in (grid or {}).items()}) if grid else ViewGrid()
    db_opts = dataclass_options(DatabaseOptions, database, "silhouette.database")
    db = _view_database(model, camera, g_, db_opts, cache_dir)
    return SilhouetteInitializer(model, camera, db,
                                 dataclass_options(SilhouetteOptions, options, "silhouette"))


def _silhouette_prepare(model: Any, camera: Any, *, grid: Mapping[str, Any] | None = None,
                        database: Mapping[str, Any] | None = None, cache_dir: str | None = None,
                        **options: Any) -> None:
    """Build the view database once, before the workers start, so that they all load it."""
    from poseinit.silhouette.database import DatabaseOptions, ViewGrid  # as in the factory

    g_ = ViewGrid.from_deg(**{k: tuple(v) if isinstance(v, list) else v
                              for k, v in (grid or {}).items()}) if grid else ViewGrid()
    _view_database(model, camera, g_, dataclass_options(DatabaseOptions, database,
                                                        "silhouette.database"), cache_dir)


silhouette_initializer.prepare = _silhouette_prepare  # type: ignore[attr-defined]


def _view_database(model: Any, camera: Any, grid: Any, options: Any, cache_dir: str | None) -> Any:
    """The view database from :mod:`labrig.dbcache` (built and stored on a miss)."""
    from poseinit.silhouette.database import ViewDatabase, build_database, database_key  # as above

    data = dbcache.load_or_build(
        database_key(model, camera, grid, options),
        lambda: build_database(model, camera, grid, options).to_bytes(),
        cache_dir if cache_dir is not None else dbcache.default_cache_dir(),
        prefix="silhouette-db", validate=ViewDatabase.from_bytes)
    return ViewDatabase.from_bytes(data)


def nominal_model(session: Any) -> Any:
    """The NOMINAL target model named by the session (what the algorithms may know)."""
    name = session.meta.target or session.rig_config().target
    return load_target(name)


def results_camera(session: Any, method: str) -> CameraModel | None:
    """The camera model ``method``'s results in the session were made with (``run.yaml:
    params.camera``; results without it used the session's own intrinsics); None when the
    session has no results of ``method``. SessionError for unreadable results."""
    from sessions.results import list_results, read_results

    if method not in list_results(session.path):
        return None
    d = (read_results(session.path, method).run.get("params") or {}).get("camera")
    return CameraModel.from_dict(d) if d else session.camera_model()


def processing_camera(session: Any, calibration: str | Path | np.ndarray | None = None
                      ) -> tuple[CameraModel, str]:
    """The camera model the initializers run with, and where it came from (for people).

    A calibration whose joint adjustment corrected the camera model (``calibration.yaml:
    intrinsics.camera_corrected``, written by ``labrig calibrate``) knows the camera better
    than the session's recorded intrinsics (the factory file's: a principal point off by
    1 px turns every estimate by 1/f rad, 0.04 deg on the ZED at 1080p). So: the corrected
    model of the given calibration file, else (nothing given) that of the calibration
    recorded in the session (``results/calibration.yaml``, as ``labrig process
    --calibration`` leaves it), else the session's intrinsics. A 4x4 array, a calibration
    without corrections, or corrections for another image size than the session's (logged)
    leave the session's intrinsics.

    Raises
    ------
    SessionError : the session records no intrinsics.
    CalibrationError : the given calibration file cannot be read, or (none given) the one
        recorded in the session (``results/calibration.yaml``) is damaged: it is not
        passed over, since results made with its camera model would then not resume.
    """
    own = session.camera_model()
    if isinstance(calibration, np.ndarray):
        return own, "the session's intrinsics"
    if calibration is not None:
        cal, where = load_calibration(calibration), f"calibration file {calibration}"
    else:
        cal, where = session_calibration(session.path), "the calibration recorded in the session"
    corrected = None if cal is None else cal.camera_corrected
    if corrected is None:
        return own, "the session's intrinsics"
    if corrected.size != own.size:
        log.warning("the camera model corrected by %s is for %dx%d images, the session's are "
                    "%dx%d: the session's intrinsics are used", where, *corrected.size, *own.size)
        return own, "the session's intrinsics"
    return corrected, f"the session's intrinsics corrected by {where}"
