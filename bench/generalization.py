"""Held-out scenario benchmark of the pose initializers: worlds nobody tuned on.

A matrix of 16 scenario cells (not the full product) over range {1.2, 1.63, 2.5 m} x range
prior {none, -20 %, +20 %} x lighting {lamp, hard sun, dim} x background {cluttered lab,
black curtain}, plus two cells of other geometry (2.1 m with the axis tilted 20 deg and the
camera 8 deg up; an under-exposed camera 15 deg up). Every cell is its own simulated lab
(``simulation:`` keys, :class:`rigcore.config.SimulationConfig`) on a HELD-OUT world seed,
100-109: tuning uses seeds 0-4 only. Each cell is a subsampled 360 deg stage sweep
(``bench/_simsweep.py``; every 4th frame of the 429 by default, ``--step``), rendered one
frame at a time; each method (:func:`labrig.process.svd_initializer`,
:func:`labrig.process.silhouette_initializer`: the factories ``labrig process`` uses, with
the world's simulated factory calibration and the NOMINAL target model) gets the raw image
and the cell's prior. A prior 20 % off is the true set-up range times 0.8 or 1.2; "none"
passes ``None`` when the method's ``estimate`` accepts it (its ``range_prior_m`` defaults
to None), else the prior the rig would be configured with (1630 mm), labelled ``none*``.
The true ``T_cam_model`` scores the estimates (:mod:`rigcore.evaluate`: success when
E_T < 30 cm and E_R < 10 deg, Chiodini et al. Sec. IV) and nothing else.

Confidence: one model per method on the method's own quality signals
(:func:`rigcore.confidence.fit_on_sessions`, as ``labrig report --train`` fits it on
several sessions: few monotone features; the threshold that meets precision >= 95 % at
recall >= 80 % with confident failures <= 1 % in the most tuning labs, each lab scored by
a model of the other labs), fitted ONLY on sweeps of the tuning seeds 0-4 (ten labs of
varied range, prior, lighting and background, every ``--train-step``-th frame), then
applied unchanged to every held-out cell.

Frames cache: ``--save-frames DIR`` writes each sweep's per-frame outcomes (returned, the
errors against the truth, CPU time, reason, the estimated pose and every quality signal)
as one CSV per sweep and method, and resumes from the sweeps already there;
``--from-frames DIR`` (repeatable, e.g. one directory per method) refits and scores the
confidence on them without running an initializer; ``--tuning-only`` runs (or reads) the
tuning sweeps alone, to study the signals without the held-out cells.

Per cell and method it prints: success rate, mean E_T / E_R of the successes, false
positives (a pose returned, flagged confident, and wrong), confidence precision and recall,
median and 95th-percentile time per frame (CPU time of the estimate on one core: BLAS and
OpenCV limited to one thread); then each method's worst cell and the mean over cells, each
target of the pose-initializer issue as met / MISSED (>= 90 % success in every cell; mean
of the successes <= 2 cm and <= 2 deg in every cell; confidence precision >= 95 % at
recall >= 80 % in every cell with confident wrong poses <= 1 % of frames; median time
silhouette <= 0.3 s, SVD <= 0.45 s, 95th percentile <= 0.8 s), and the peak memory.

Run: ``python bench/generalization.py`` (the full matrix: about 1 h on one free core),
``--step 16`` for a cheaper look, ``--quick [N]`` for a smoke test (N = 3 frames per cell
and per tuning sweep),
``--cells 1,8`` for some cells, ``--methods svd``, ``--jobs 2`` to run cells in parallel
processes (per-frame CPU times stay one core's), ``--json out.json`` to keep the figures.
The silhouette view database of each world's camera is built once and cached
(``LABRIG_CACHE_DIR``, default ``~/.cache/labrig``).
"""

from __future__ import annotations

import os

# one core per process: set before numpy / OpenCV start their thread pools
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import importlib.util  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import multiprocessing  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

_HERE = Path(__file__).resolve().parent
# the sweep helper loaded by its path (the tests import this script from the repository root)
if "_simsweep" not in sys.modules:
    _spec = importlib.util.spec_from_file_location("_simsweep", _HERE / "_simsweep.py")
    _simsweep = importlib.util.module_from_spec(_spec)
    sys.modules["_simsweep"] = _simsweep
    _spec.loader.exec_module(_simsweep)
SimSweep = sys.modules["_simsweep"].SimSweep
if str(_HERE) not in sys.path:  # the machine-speed reference beside this script
    sys.path.append(str(_HERE))
import _speed as speed  # noqa: E402

from labrig.process import silhouette_initializer, svd_initializer  # noqa: E402
from poseinit.result import reason_kind  # noqa: E402
from rigcore.confidence import ConfidenceModel, fit_on_sessions, precision_recall  # noqa: E402
from rigcore.config import SimulationConfig  # noqa: E402
from rigcore.evaluate import SuccessRule, pose_errors  # noqa: E402

FACTORIES = {"svd": svd_initializer, "silhouette": silhouette_initializer}
RIG_PRIOR_M = 1.63  # what the rig is configured with (acquisition.range_prior_mm: 1630)
TUNING_SEEDS = (0, 1, 2, 3, 4)
HELD_OUT_SEEDS = tuple(range(100, 110))
TARGETS = {"success": 0.90, "e_t_m": 0.02, "e_r_deg": 2.0, "precision": 0.95, "recall": 0.80,
           "confident_wrong": 0.01, "median_s": {"silhouette": 0.30, "svd": 0.45}, "p95_s": 0.80}
RULE = SuccessRule()


@dataclass(frozen=True)
class Cell:
    """One scenario: a simulated lab and the prior the methods get.

    ``prior`` is ``none``, ``-20`` or ``+20`` (per cent off the set-up range);
    ``extra`` holds further ``simulation:`` keys (tilt, elevation, exposure).
    """

    number: int
    seed: int
    range_m: float
    prior: str
    lighting: str
    background: str
    extra: dict[str, float] = field(default_factory=dict)

    def simulation(self) -> SimulationConfig:
        return SimulationConfig(seed=self.seed, target_distance_mm=1000.0 * self.range_m,
                                lighting=self.lighting, background=self.background, **self.extra)

    def prior_m(self, accepts_none: bool) -> float | None:
        if self.prior == "none":
            return None if accepts_none else RIG_PRIOR_M
        return self.range_m * (1.0 + float(self.prior) / 100.0)

    def describe(self) -> str:
        extra = " ".join(f"{k.replace('_deg', '').replace('camera_', '')}={v:g}"
                         for k, v in self.extra.items())
        return f"{self.range_m:4.2f} m {self.lighting:5s} {self.background:7s} {extra}".rstrip()


def _cells(spec: list[tuple], seeds: tuple[int, ...]) -> list[Cell]:
    return [Cell(i + 1, seeds[i % len(seeds)], r, p, li, bg, dict(ex))
            for i, (r, p, li, bg, ex) in enumerate(spec)]


#: the held-out matrix: every range, prior, lighting and background level appears with
#: the others, every prior under several lightings (not the full 54-cell product)
CELLS = _cells([
    (1.63, "none", "lamp", "clutter", {}),
    (1.63, "-20", "lamp", "clutter", {}),
    (1.63, "+20", "lamp", "clutter", {}),
    (1.63, "none", "lamp", "curtain", {}),
    (1.20, "none", "lamp", "clutter", {}),
    (1.20, "+20", "sun", "curtain", {}),
    (1.20, "-20", "dim", "clutter", {}),
    (2.50, "none", "lamp", "curtain", {}),
    (2.50, "-20", "lamp", "clutter", {}),
    (2.50, "+20", "sun", "clutter", {}),
    (1.63, "none", "sun", "clutter", {}),
    (1.63, "+20", "sun", "curtain", {}),
    (1.63, "none", "dim", "curtain", {}),
    (1.63, "-20", "dim", "clutter", {}),
    (2.10, "none", "lamp", "clutter", {"axis_tilt_deg": 20.0, "camera_elevation_deg": 8.0}),
    (1.63, "+20", "lamp", "clutter", {"exposure_ev": -1.0, "camera_elevation_deg": 15.0}),
], HELD_OUT_SEEDS)

#: the tuning labs the confidence model is fitted on (seeds 0-4 only)
TRAIN = _cells([
    (1.63, "none", "lamp", "clutter", {}),
    (1.20, "+20", "sun", "curtain", {}),
    (2.50, "-20", "dim", "clutter", {}),
    (2.10, "none", "lamp", "curtain", {"axis_tilt_deg": 20.0, "camera_elevation_deg": 8.0}),
    (1.63, "+20", "sun", "clutter", {"exposure_ev": 0.5}),
    (2.50, "none", "lamp", "curtain", {}),
    (1.20, "-20", "lamp", "clutter", {}),
    (1.63, "-20", "dim", "curtain", {}),
    (2.50, "+20", "sun", "clutter", {}),
    (1.40, "none", "lamp", "clutter", {"exposure_ev": -1.0, "camera_elevation_deg": 12.0}),
], TUNING_SEEDS)


def select_cells(spec: str, pool: list[Cell]) -> list[Cell]:
    """The cells of ``pool`` whose numbers ``spec`` lists (``"1,8"``; empty: all of them).
    Raises ``ValueError`` saying what is wrong with ``spec``."""
    if not spec:
        return list(pool)
    try:
        wanted = {int(c) for c in spec.split(",") if c.strip()}
    except ValueError:
        raise ValueError(f"--cells takes comma-separated cell numbers 1-{len(pool)}, "
                         f"got {spec!r}") from None
    if not wanted <= {c.number for c in pool}:
        raise ValueError(f"--cells: the cells are numbered 1-{len(pool)}, got {sorted(wanted)}")
    return [c for c in pool if c.number in wanted]


def accepts_no_prior(init: Any) -> bool:
    """Whether ``init.estimate`` takes ``range_prior_m=None`` (its default is None)."""
    p = inspect.signature(init.estimate).parameters.get("range_prior_m")
    return p is not None and p.default is None


def frame_indices(n_frames: int, step: int, quick: int) -> list[int]:
    """Every ``step``-th frame, or ``quick`` frames spread over the sweep."""
    if quick:
        return sorted({int(round(x)) for x in np.linspace(0, n_frames - 1, quick + 1)[:-1]})
    return list(range(0, n_frames, max(1, step)))


def run_cell(cell: Cell, methods: tuple[str, ...], step: int, quick: int,
             trace_memory: bool = False) -> dict[str, Any]:
    """Sweep one cell, one frame at a time; per method the per-frame outcomes."""
    cv2.setNumThreads(1)
    sweep = SimSweep(simulation=cell.simulation())
    camera, model = sweep.camera, sweep.model
    inits = {m: FACTORIES[m](model, camera) for m in methods}
    priors = {m: cell.prior_m(accepts_no_prior(inits[m])) for m in methods}
    out: dict[str, Any] = {"cell": dataclasses.asdict(cell), "methods": {}}
    rows: dict[str, list[dict]] = {m: [] for m in methods}
    peak: dict[str, float] = {}
    for k, frame in enumerate(sweep.frames(frame_indices(sweep.n_frames, step, quick))):
        for m in methods:
            if trace_memory and k == 0:  # one estimate traced (untimed: tracing slows numpy)
                tracemalloc.start()
                inits[m].estimate(frame.image, priors[m])
                peak[m] = tracemalloc.get_traced_memory()[1] / 2**20
                tracemalloc.stop()
            c0 = time.process_time()
            res = inits[m].estimate(frame.image, priors[m])
            cpu = time.process_time() - c0
            returned = bool(res.success and res.T_cam_model is not None)
            e_t = e_r = math.nan
            if returned:
                et, er, _ = pose_errors(res.T_cam_model, frame.T_cam_model_true)
                e_t, e_r = float(et[0]), float(er[0])
            q = {}
            for key, v in (res.quality or {}).items():
                try:
                    q[str(key)] = float(v)
                except (TypeError, ValueError):
                    q[str(key)] = math.nan
            T = (np.asarray(res.T_cam_model, dtype=float).reshape(-1).tolist() if returned
                 else [math.nan] * 16)
            rows[m].append({"index": frame.index, "returned": returned, "e_t": e_t, "e_r": e_r,
                            "cpu_s": cpu, "reason": reason_kind(res.reason), "q": q,
                            "T": T})
        del frame
    for m in methods:
        out["methods"][m] = {"prior_m": priors[m], "rows": rows[m], "peak_mb": peak.get(m)}
    return out


def _job(args: tuple) -> dict[str, Any]:
    return run_cell(*args)


# --------------------------------------------------------------------------- frames cache
# One CSV per sweep and method (``tuning_01_seed0_svd.csv``, ``cell_16_seed105_silhouette.csv``)
# with a row per frame: the frame number, whether a pose came back, its errors against the
# truth (m, rad), CPU time, the failure reason, the estimated T_cam_model (T_0..T_15, row
# major) and every quality signal the method returned (their own names). ``frames.json``
# says how they were made (commit, steps). Confidence models are refitted on these
# without re-running the initializers (``--from-frames``).

FRAME_COLUMNS = ("index", "returned", "e_t", "e_r", "cpu_s", "reason")


def frames_name(kind: str, cell: Cell, method: str) -> str:
    """File name of one sweep's frames: ``{kind}_{number:02d}_seed{seed}_{method}.csv``."""
    return f"{kind}_{cell.number:02d}_seed{cell.seed}_{method}.csv"


def save_frames(directory: Path, kind: str, res: dict[str, Any]) -> None:
    """Write each method's per-frame rows of one sweep result (see above)."""
    directory.mkdir(parents=True, exist_ok=True)
    cell = Cell(**res["cell"])
    for m, data in res["methods"].items():
        recs = []
        for r in data["rows"]:
            rec = {k: r[k] for k in FRAME_COLUMNS}
            rec.update({f"T_{i}": v for i, v in enumerate(r.get("T") or [math.nan] * 16)})
            rec.update(r["q"])
            rec["prior_m"] = math.nan if data["prior_m"] is None else data["prior_m"]
            recs.append(rec)
        pd.DataFrame(recs).to_csv(directory / frames_name(kind, cell, m), index=False)


def load_saved(directory: Path | None, kind: str, cell: Cell,
               methods: tuple[str, ...]) -> dict[str, Any] | None:
    """The sweep's saved frames for every method, or None (not saved, or no directory)."""
    if directory is None or not all((directory / frames_name(kind, cell, m)).is_file()
                                    for m in methods):
        return None
    return load_frames([directory], kind, cell, methods)


def _git_commit() -> str:
    import subprocess
    try:
        out = subprocess.run(["git", "-C", str(_HERE), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(_HERE), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return out.stdout.strip() + ("+changes" if dirty else "") if out.returncode == 0 else "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def write_frames_meta(directory: Path, methods: tuple[str, ...], step: int, train_step: int,
                      quick: int) -> None:
    """``frames.json``: the commit and the sampling the saved frames came from."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "frames.json").write_text(json.dumps({
        "commit": _git_commit(), "methods": list(methods), "step": step,
        "train_step": train_step, "quick": quick,
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}, indent=1))


def frames_meta(directory: Path) -> dict[str, Any]:
    """What ``frames.json`` of a saved-frames directory says (empty when absent)."""
    p = directory / "frames.json"
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except (OSError, ValueError):
        return {}


def load_frames(directories: list[Path], kind: str, cell: Cell,
                methods: tuple[str, ...]) -> dict[str, Any]:
    """A sweep result as :func:`run_cell` makes it, from saved frames (the first directory
    that holds each method's file)."""
    out: dict[str, Any] = {"cell": dataclasses.asdict(cell), "methods": {}}
    for m in methods:
        path = next((d / frames_name(kind, cell, m) for d in directories
                     if (d / frames_name(kind, cell, m)).is_file()), None)
        if path is None:
            raise FileNotFoundError(
                f"no saved frames {frames_name(kind, cell, m)} in {', '.join(map(str, directories))}: "
                f"run the bench with --save-frames DIR --methods {m} first (same --cells)")
        df = pd.read_csv(path, keep_default_na=True)
        qcols = [c for c in df.columns if c not in FRAME_COLUMNS and c != "prior_m"
                 and not (c.startswith("T_") and c[2:].isdigit())]
        rows = []
        for rec in df.to_dict("records"):
            rows.append({"index": int(rec["index"]), "returned": bool(rec["returned"]),
                         "e_t": float(rec["e_t"]), "e_r": float(rec["e_r"]),
                         "cpu_s": float(rec["cpu_s"]),
                         "reason": "" if pd.isna(rec["reason"]) else str(rec["reason"]),
                         "q": {c: float(rec[c]) if pd.notna(rec[c]) else math.nan for c in qcols
                               if isinstance(rec[c], (int, float)) or pd.isna(rec[c])},
                         "T": [float(rec.get(f"T_{i}", math.nan)) for i in range(16)]})
        prior = float(df["prior_m"].iloc[0]) if len(df) and "prior_m" in df else math.nan
        out["methods"][m] = {"prior_m": None if not math.isfinite(prior) else prior,
                             "rows": rows, "peak_mb": None}
    return out


def _frame_table(rows: list[dict]) -> tuple[pd.DataFrame, np.ndarray, np.ndarray, np.ndarray,
                                            np.ndarray, np.ndarray]:
    q = pd.DataFrame([r["q"] for r in rows])
    ret = np.array([r["returned"] for r in rows], bool)
    e_t = np.array([r["e_t"] for r in rows], float)
    e_r = np.array([r["e_r"] for r in rows], float)
    succ = RULE.is_success(e_t, e_r) & ret
    cpu = np.array([r["cpu_s"] for r in rows], float)
    return q, ret, succ, e_t, e_r, cpu


def fit_models(train: list[dict], methods: tuple[str, ...]) -> dict[str, ConfidenceModel]:
    """One confidence model per method, on the tuning-seed sweeps only."""
    models = {}
    for m in methods:
        parts = [_frame_table(t["methods"][m]["rows"])[:3] for t in train]
        models[m] = fit_on_sessions(parts, method=m, target_precision=TARGETS["precision"],
                                    min_recall=TARGETS["recall"],
                                    max_wrong_fraction=TARGETS["confident_wrong"])
    return models


def summarise(res: dict[str, Any], m: str, model: ConfidenceModel) -> dict[str, Any]:
    """The figures of one cell and method."""
    rows = res["methods"][m]["rows"]
    q, ret, succ, e_t, e_r, cpu = _frame_table(rows)
    conf = model.confident(q, ret)
    pr = precision_recall(conf, succ)
    n = len(rows)
    wrong_conf = int((conf & ~succ).sum())
    return {
        "n": n, "success": float(succ.mean()) if n else math.nan,
        "returned": int(ret.sum()),
        "e_t_m": float(e_t[succ].mean()) if succ.any() else math.nan,
        "e_r_deg": float(np.degrees(e_r[succ]).mean()) if succ.any() else math.nan,
        "false_pos": wrong_conf, "confident_wrong": wrong_conf / n if n else math.nan,
        "wrong_returned": int((ret & ~succ).sum()),
        "precision": pr.precision, "recall": pr.recall, "n_confident": pr.n_confident,
        "median_s": float(np.median(cpu)), "p95_s": float(np.percentile(cpu, 95)),
        "prior_m": res["methods"][m]["prior_m"], "cpu": cpu.tolist(),
    }


def finite_mean(values: list[float]) -> float:
    """Mean of the finite values (NaN when there is none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else math.nan


def pct(v: float) -> str:
    return "   -  " if not np.isfinite(v) else f"{100 * v:5.1f}%"


def prior_label(cell: Cell, prior_m: float | None) -> str:
    if cell.prior == "none":
        return "none" if prior_m is None else "none*"
    return f"{cell.prior}%"


def peak_rss_mib() -> float:
    """The peak resident memory (MiB) of the largest process: this one or a finished child
    (the cell workers)."""
    return max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
               resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024


def run_all(jobs: list[tuple], n_jobs: int, what: str, done=None) -> list[dict]:
    """Run cell jobs (in ``n_jobs`` processes when > 1), in order; ``done(result)`` is called
    as each cell finishes (default: a progress line)."""
    out: list[dict] = []
    t0 = time.perf_counter()

    def report(r: dict) -> None:
        out.append(r)
        if done is None:
            print(f"  {what} cell {r['cell']['number']} (seed {r['cell']['seed']}) done, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
        else:
            done(r)

    if n_jobs > 1:
        ctx = multiprocessing.get_context("fork")
        with ctx.Pool(n_jobs, maxtasksperchild=1) as pool:
            for r in pool.imap(_job, jobs):
                report(r)
    else:
        for j in jobs:
            report(_job(j))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step", type=int, default=4, help="every n-th frame of each sweep (default 4)")
    ap.add_argument("--train-step", type=int, default=16,
                    help="every n-th frame of the tuning sweeps the confidence is fitted on")
    ap.add_argument("--quick", type=int, nargs="?", const=3, default=0, metavar="N",
                    help="a smoke test: N frames (default 3) per cell and per tuning sweep")
    ap.add_argument("--cells", default="", help="comma-separated cell numbers (default all)")
    ap.add_argument("--methods", default="svd,silhouette")
    ap.add_argument("--jobs", type=int, default=1, help="cells run in parallel processes")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--save-frames", type=Path, default=None, metavar="DIR",
                    help="write each sweep's per-frame outcomes and quality signals here "
                         "(one CSV per sweep and method) for --from-frames")
    ap.add_argument("--from-frames", type=Path, action="append", default=[], metavar="DIR",
                    help="do not run the initializers: read the frames --save-frames wrote "
                         "(repeatable: e.g. one directory per method) and refit/score the "
                         "confidence on them")
    ap.add_argument("--tuning-only", action="store_true",
                    help="run (or read) the tuning sweeps and fit the confidence only: no "
                         "held-out cell is run (to study the signals without seeing them)")
    args = ap.parse_args(argv)
    if args.save_frames is not None and args.from_frames:
        ap.error("--save-frames and --from-frames do not go together")
    for d in args.from_frames:
        if not d.is_dir():
            ap.error(f"--from-frames {d}: no such directory (write it with --save-frames)")
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    bad = [m for m in methods if m not in FACTORIES]
    if bad or not methods:
        ap.error(f"unknown method {bad[0] if bad else '(none)'}; choose from {', '.join(FACTORIES)}")
    try:
        cells = select_cells(args.cells, CELLS)
    except ValueError as e:
        ap.error(str(e))
    if args.quick < 0:
        ap.error(f"--quick takes a number of frames >= 1, got {args.quick}")
    quick = int(args.quick)
    cv2.setNumThreads(1)

    if not args.tuning_only:
        print(f"held-out scenario benchmark: {len(cells)} cells on world seeds "
              f"{sorted({c.seed for c in cells})} (held out: tuning uses seeds 0-4), "
              + (f"{quick} frames per cell" if quick else f"every {args.step}th frame of 429")
              + f"; methods {', '.join(methods)}", flush=True)
    # the machine's speed before and after: the time targets are judged on raw CPU seconds,
    # which move 10-15 % between sessions on unchanged code
    ref0 = None if args.from_frames else speed.measure()
    if ref0 is not None:
        print(speed.describe(ref0, "before"), flush=True)
    print(f"confidence fitted on the tuning seeds {list(TUNING_SEEDS)} only "
          + (f"({quick} frames each)" if quick else f"(every {args.train_step}th frame)"), flush=True)
    if args.from_frames:
        meta = [frames_meta(d) for d in args.from_frames]
        print("frames read from " + "; ".join(
            f"{d} (main {m.get('commit', '?')}, step {m.get('step', '?')}, train step "
            f"{m.get('train_step', '?')}, methods {','.join(m.get('methods', []))})"
            for d, m in zip(args.from_frames, meta, strict=True)) + ": the initializers do not run", flush=True)
        try:
            train = [load_frames(args.from_frames, "tuning", c, methods) for c in TRAIN]
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    else:
        if args.save_frames is not None and not (args.save_frames / "frames.json").is_file():
            write_frames_meta(args.save_frames, methods, args.step, args.train_step, quick)

        def train_done(r: dict) -> None:
            if args.save_frames is not None:
                save_frames(args.save_frames, "tuning", r)
            print(f"  tuning cell {r['cell']['number']} (seed {r['cell']['seed']}) done", flush=True)

        # sweeps already saved in the --save-frames directory are read, not run again
        # (an interrupted run resumes; a --tuning-only run is followed by the held-out one)
        saved = {c.number: load_saved(args.save_frames, "tuning", c, methods) for c in TRAIN}
        train = run_all([(c, methods, args.train_step, quick, False) for c in TRAIN
                         if saved[c.number] is None], args.jobs, "tuning", train_done)
        train = sorted(train + [r for r in saved.values() if r is not None],
                       key=lambda r: r["cell"]["number"])
    models = fit_models(train, methods)
    for m in methods:
        t = models[m].train
        print(f"  {m}: fitted on {t['frames']} tuning frames ({t['successes']} successes) of "
              f"{len(TRAIN)} labs, features {', '.join(models[m].features) or '(none)'}; "
              f"confident at a probability >= {models[m].threshold:.3f} ({t['rule']} rule); "
              f"in sample: precision {pct(t['precision'])}, recall {pct(t['recall'])}", flush=True)
    if args.tuning_only:
        print("--tuning-only: no held-out cell run")
        return 0
    figures: dict[str, list[dict]] = {m: [] for m in methods}
    print()
    head = (f"{'cell':>4s} {'seed':>4s}  {'scenario':34s} {'prior':>6s} {'method':10s}"
            f"{'n':>4s} {'success':>8s} {'E_T cm':>7s} {'E_R deg':>8s} {'conf.wrong':>11s} "
            f"{'precision':>9s} {'recall':>7s} {'med s':>6s} {'p95 s':>6s}")
    print(head)
    print("-" * len(head), flush=True)

    def cell_done(res: dict) -> None:  # each cell's rows as soon as it is scored
        cell = Cell(**res["cell"])
        for m in methods:
            f = summarise(res, m, models[m])
            f["cell"] = cell.number
            figures[m].append(f)
            print(f"{cell.number:4d} {cell.seed:4d}  {cell.describe():34s} "
                  f"{prior_label(cell, f['prior_m']):>6s} {m:10s}{f['n']:4d} {pct(f['success']):>8s} "
                  f"{100 * f['e_t_m']:7.2f} {f['e_r_deg']:8.2f} "
                  f"{f['false_pos']:4d} {pct(f['confident_wrong']):>6s} {pct(f['precision']):>9s} "
                  f"{pct(f['recall']):>7s} {f['median_s']:6.3f} {f['p95_s']:6.3f}", flush=True)

    if args.from_frames:
        results = []
        for c in cells:
            try:
                r = load_frames(args.from_frames, "cell", c, methods)
            except FileNotFoundError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            results.append(r)
            cell_done(r)
    else:
        def held_done(r: dict) -> None:
            if args.save_frames is not None:
                save_frames(args.save_frames, "cell", r)
            cell_done(r)

        saved = {c.number: load_saved(args.save_frames, "cell", c, methods) for c in cells}
        for r in saved.values():
            if r is not None:
                cell_done(r)
        results = run_all([(c, methods, args.step, quick, i == 0) for i, c in enumerate(cells)
                           if saved[c.number] is None], args.jobs, "held-out", held_done)
        results = sorted(results + [r for r in saved.values() if r is not None],
                         key=lambda r: r["cell"]["number"])
    if any(f["prior_m"] is not None and CELLS[f["cell"] - 1].prior == "none"
           for fs in figures.values() for f in fs):
        print(f"none*: the method's estimate needs a prior: it got the rig's configured "
              f"{1000 * RIG_PRIOR_M:.0f} mm")

    print()
    print("per method: worst cell (lowest success) and the mean over cells")
    verdicts: list[tuple[str, str, bool, str]] = []
    for m in methods:
        fs = figures[m]
        worst = min(fs, key=lambda f: (f["success"], -f["e_t_m"] if np.isfinite(f["e_t_m"]) else 0))
        mean = {k: finite_mean([f[k] for f in fs]) for k in
                ("success", "e_t_m", "e_r_deg", "precision", "recall", "confident_wrong")}
        cpu = np.concatenate([f["cpu"] for f in fs])
        print(f"  {m:10s} worst cell {worst['cell']:2d}: success {pct(worst['success'])}, "
              f"E_T {100 * worst['e_t_m']:.2f} cm, E_R {worst['e_r_deg']:.2f} deg, "
              f"precision {pct(worst['precision'])}, recall {pct(worst['recall'])}")
        print(f"  {m:10s} mean of {len(fs)} cells: success {pct(mean['success'])}, "
              f"E_T {100 * mean['e_t_m']:.2f} cm, E_R {mean['e_r_deg']:.2f} deg, "
              f"precision {pct(mean['precision'])}, recall {pct(mean['recall'])}, "
              f"confident wrong {pct(mean['confident_wrong'])} of frames; time median "
              f"{np.median(cpu):.3f} s, p95 {np.percentile(cpu, 95):.3f} s over {len(cpu)} frames")

        why: dict[str, int] = {}
        for r in results:
            for row in r["methods"][m]["rows"]:
                ok = row["returned"] and bool(RULE.is_success(row["e_t"], row["e_r"]))
                if not ok:
                    k = "pose returned but wrong" if row["returned"] else (row["reason"] or "?")
                    why[k] = why.get(k, 0) + 1
        if why:
            print(f"  {m:10s} failures: " + "; ".join(
                f"{n} {k}" for k, n in sorted(why.items(), key=lambda kv: -kv[1])[:4]))

        def cells_where(bad, fs=fs) -> list[int]:
            return [f["cell"] for f in fs if bad(f)]

        checks = [
            ("success >= 90 % in every cell", cells_where(lambda f: not f["success"] >= TARGETS["success"])),
            ("mean E_T of the successes <= 2 cm in every cell",
             cells_where(lambda f: not f["e_t_m"] <= TARGETS["e_t_m"])),
            ("mean E_R of the successes <= 2 deg in every cell",
             cells_where(lambda f: not f["e_r_deg"] <= TARGETS["e_r_deg"])),
            ("confidence precision >= 95 % at recall >= 80 % in every cell",
             cells_where(lambda f: not (f["precision"] >= TARGETS["precision"]
                                        and f["recall"] >= TARGETS["recall"]))),
            ("confident wrong poses <= 1 % of frames in every cell",
             cells_where(lambda f: not f["confident_wrong"] <= TARGETS["confident_wrong"])),
        ]
        for name, where in checks:
            verdicts.append((m, name, not where, f"cells {','.join(map(str, where))}" if where else ""))
        med_t = TARGETS["median_s"][m]
        verdicts.append((m, f"median time per frame <= {med_t:g} s", bool(np.median(cpu) <= med_t),
                         f"{np.median(cpu):.3f} s"))
        verdicts.append((m, "95th percentile time per frame <= 0.8 s",
                         bool(np.percentile(cpu, 95) <= TARGETS["p95_s"]),
                         f"{np.percentile(cpu, 95):.3f} s"))
    ref1 = None if args.from_frames else speed.measure()
    if ref0 is not None and ref1 is not None:
        print(speed.describe(ref1, "after"))
        ref = 0.5 * (ref0.total_s + ref1.total_s)
        for m in methods:
            cpu = np.concatenate([f["cpu"] for f in figures[m]])
            print(f"  {m:10s} time per frame in reference units (frame CPU-s / reference "
                  f"CPU-s): median {np.median(cpu) / ref:.3f}, p95 {np.percentile(cpu, 95) / ref:.3f}")
    print()
    print("targets (pose-initializer issue), judged on the held-out cells:")
    for m, name, ok, detail in verdicts:
        print(f"  {m:10s} {name:62s} {'met' if ok else 'MISSED'}" + (f"  ({detail})" if detail else ""))
    peaks = {m: results[0]["methods"][m]["peak_mb"] for m in methods} if results else {}
    print()
    print("peak memory of one estimate (tracemalloc): "
          + (", ".join(f"{m} {v:.1f} MB" for m, v in peaks.items() if v is not None)
             or "not measured (frames read from --from-frames; times are those saved)"))
    rss = peak_rss_mib()
    print(f"peak RSS of a benchmark process: {rss:.0f} MB (renderer, silhouette database and "
          "one frame at a time" + (f"; {args.jobs} such processes ran at once" if args.jobs > 1 else "")
          + ")")
    if args.json is not None:
        clean = {m: [{k: v for k, v in f.items() if k != "cpu"} for f in fs]
                 for m, fs in figures.items()}
        args.json.write_text(json.dumps({"cells": [dataclasses.asdict(c) for c in cells],
                                         "figures": clean,
                                         "verdicts": [list(v) for v in verdicts],
                                         "speed_reference_s": [None if r is None else r.total_s
                                                               for r in (ref0, ref1)]},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
