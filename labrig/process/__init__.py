"""Offline processing: run the pose initializers on every frame of a session (``labrig process``).

For each method, every frame's image goes through the method's initializer and one row per
frame is written to ``results/<method>/estimates.csv`` through
:class:`sessions.results.ResultsWriter` (the estimated ``T_cam_model``, success, time,
reason, the quality signals): recorded data is never touched. A second run resumes: frames
already in the results are skipped (``force=True`` redoes them all). Results made with other
parameters are not mixed with new ones: such a run asks for ``force``.

Work is spread over

* ``executor="local"`` (default): a :class:`concurrent.futures.ProcessPoolExecutor` of
  ``workers`` processes;
* ``executor="dask"``: a Dask cluster (``scheduler``: its address, or a
  ``distributed.Client``); the workers must see the session folder at the same path;
* ``executor="serial"``: this process, one frame after the other (debugging, tests).

Each task is one frame (every method still to do on it): the worker reads that one image
once (never a whole session), runs each method's initializer it built once (per worker
process and thread, from the camera model :func:`processing_camera` chooses (a
calibration's corrected one, else the session's recorded one) and the NOMINAL target model)
and returns a small result per method; the parent writes rows in frame order. Algorithms get the image, the intrinsics, the target model and the coarse range
prior of the rig configuration (``acquisition.range_prior_mm``), never the ground truth.

Methods are registered in :data:`METHODS` as ``name -> "module:attribute"`` of a factory
``factory(model, camera, **options)`` returning an object with
``estimate(image, range_prior_m=None, debug=False) -> poseinit.result.PoseInitResult``;
modules are imported lazily, in the workers. A factory may carry a ``prepare(model,
camera, **options)`` attribute, run once in the parent before the workers start (the
silhouette method builds its cached view database there).

Evaluation (:func:`evaluate_session`) joins the results with the ground truth: the mocap
poses of the session and ``T_support_cam`` from a calibration file (``labrig calibrate``) or
a calibration recorded in the session (``session.yaml: metadata.calibration``). Never the
simulator's hidden truth.

The parts: :mod:`labrig.process.methods` (the method registry and the two factories),
:mod:`labrig.process.worker` (one frame in a worker), :mod:`labrig.process.executors`
(local, Dask, serial pools), :mod:`labrig.process.run` (:func:`process_session`, the parent
that writes results in frame order) and :mod:`labrig.process.evaluate`
(:func:`evaluate_session`). Every public name is importable from ``labrig.process``.
"""

from labrig.process.evaluate import (
    MethodEvaluation,
    SessionEvaluation,
    evaluate_session,
    session_T_support_cam,
)
from labrig.process.executors import EXECUTORS, limit_threads
from labrig.process.methods import (
    DEFAULT_METHODS,
    METHODS,
    dataclass_options,
    nominal_model,
    processing_camera,
    register_method,
    resolve_methods,
    results_camera,
    silhouette_initializer,
    svd_initializer,
)
from labrig.process.run import MethodRun, Processing, no_image_row, process_session, range_prior_m
from labrig.process.worker import (
    FrameTask,
    _build_state,
    read_frame_image,
    run_frame,
    run_frame_tasks,
)

__all__ = [
    "DEFAULT_METHODS", "EXECUTORS", "METHODS", "FrameTask", "MethodEvaluation", "MethodRun",
    "Processing", "SessionEvaluation", "_build_state", "dataclass_options", "evaluate_session",
    "limit_threads", "no_image_row", "nominal_model", "process_session", "processing_camera", "results_camera",
    "range_prior_m", "read_frame_image", "register_method", "resolve_methods", "run_frame",
    "run_frame_tasks", "session_T_support_cam", "silhouette_initializer",
    "svd_initializer",
]
