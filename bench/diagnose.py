"""Where the pose initializers lose the frames they miss: a stage-by-stage attribution.

``bench/generalization.py`` says how often each method misses in each scenario cell; this
says at which stage, so that the next change goes where the frames are lost. For every
frame a method gets wrong (a wrong pose returned, or no pose), the truth of the simulated
lab is asked, stage by stage, what the method could not have known:

1. **roi**: none of the ROI candidates the method searches (the WGE clusters it tries, in
   its own order, up to its own limit: ``SvdOptions.max_roi_candidates``,
   ``RegionOptions.max_candidates``) holds at least ``--cover`` (half) of the target's
   box (the model projected at the true ``T_cam_model``). The fit never saw the target
   whole.
2. **silhouette** (silhouette method only): the region that holds the target was
   searched, but the silhouette extracted there overlaps the true one (the nominal model
   rendered at the true pose, as the view database renders it) with an IoU below
   ``--iou`` (0.6). ``merged``: the measured silhouette is more than 1.3 times the true
   area (clutter filled in with the target); ``partial``: less than 0.7 times (a dark face
   lost); ``misshapen`` otherwise.
3. **fit**: the target's region (and a good silhouette) were there; the pose search or the
   quality gates lost it. ``rejected``: no pose returned; ``rotation``: a pose returned
   within 30 cm but rotated (``flip``: by 150 deg or more, a symmetric pose of the box);
   ``position``: a pose 30 cm or more off.

With ``--placement`` each silhouette miss whose region was searched is also asked whether
the right placement would have been enough: the method's exhaustive round (every view at
every roll, verified; :func:`poseinit.silhouette.hypotheses.exhaustive`) placed at the
true model origin with no rotation known, and at it moved 5 % farther and 1 cm aside,
passes the gates with a right pose or not. That is an experiment on the method, reading
the truth: it says what a better placement would buy, never what the method finds.

The truth is read only here, to score; the methods get what ``bench/generalization.py``
gives them (the raw image and the cell's prior) through the same factories. The cells are
that bench's: ``--tuning`` the ten tuning labs (seeds 0-4), else the held-out cells (seeds
100-109). Per cell and method it prints the counts per stage, then the totals, the time
and the peak memory.

Run: ``python bench/diagnose.py --tuning --step 16 --jobs 2`` (about 3 min),
``python bench/diagnose.py --step 16 --jobs 2`` (held out, about 8 min), ``--cells 7,15``,
``--methods silhouette``, ``--csv out.csv`` for the per-frame rows.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import math  # noqa: E402
import multiprocessing  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

_HERE = Path(__file__).resolve().parent
if "generalization" not in sys.modules:  # the cells and factories of the held-out bench
    _spec = importlib.util.spec_from_file_location("generalization", _HERE / "generalization.py")
    _gen = importlib.util.module_from_spec(_spec)
    sys.modules["generalization"] = _gen
    _spec.loader.exec_module(_gen)
gen = sys.modules["generalization"]

from poseinit.base import parse_range_prior  # noqa: E402
from poseinit.roi import to_gray  # noqa: E402
from poseinit.silhouette.hypotheses import exhaustive  # noqa: E402
from poseinit.silhouette.refine import render_contour  # noqa: E402
from poseinit.silhouette.regions import region_of_interest, silhouette_and_matches  # noqa: E402
from poseinit.silhouette.verify import passes, verify  # noqa: E402
from poseinit.svd.preprocess import preprocess  # noqa: E402
from rigcore import geometry as g  # noqa: E402
from rigcore.evaluate import pose_errors  # noqa: E402

STAGES = ("right", "roi", "silhouette merged", "silhouette partial", "silhouette misshapen",
          "fit rejected", "fit flip", "fit rotation", "fit position")


def target_box_px(model, camera, T_cam_model: np.ndarray) -> tuple[float, float, float, float]:
    """The box ``(u0, v0, w, h)`` (raw pixels) of the model's vertices projected at
    ``T_cam_model``."""
    uv = camera.project(g.transform_points(T_cam_model, model.vertices), distort=True)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])


def box_cover(box, target) -> float:
    """The fraction of the ``target`` box's area that lies inside ``box`` (both
    ``(u0, v0, w, h)``)."""
    u, v, w, h = (float(x) for x in box)
    tu, tv, tw, th = target
    iw = max(0.0, min(u + w, tu + tw) - max(u, tu))
    ih = max(0.0, min(v + h, tv + th) - max(v, tv))
    return iw * ih / max(tw * th, 1e-9)


def searched_boxes(method: str, init, image: np.ndarray, prior_m: float | None) -> list:
    """The ROI candidate boxes (raw pixels) ``init`` searches on ``image``, in its order,
    up to its limit: the method's own ROI step re-run here, through the initializers'
    own (private) ordering methods, so that this follows them when they change."""
    if method == "svd":
        hint, _ = parse_range_prior(prior_m, init.prior_tolerance)
        pre = preprocess(image, init.camera, init.model.size_per_range, hint,
                         init.options.preprocess)
        if not pre.ok:
            return []
        roi, parents = init._with_windows(pre.roi)
        order = init._candidate_order(roi, parents)
        return [roi.candidates[i] for i in order[: int(init.options.max_roi_candidates)]]
    roi = region_of_interest(init.context, to_gray(image), prior_m)
    if not roi.ok:
        return []
    n = int(init.options.regions.max_candidates)
    return [roi.box] + [init._candidate_roi(roi, i).box for i in range(1, min(n, len(roi.candidates)))]


def _region_stages(init, image: np.ndarray, prior_m: float | None, box_index: int):
    """The silhouette method's stages 1-2 (its window search's) on its ROI candidate
    ``box_index`` (0: the ROI itself), without the shape-context matches."""
    ctx = init.context
    gray = to_gray(image)
    roi = region_of_interest(ctx, gray, prior_m)
    roi_i = roi if box_index == 0 else init._candidate_roi(roi, box_index)
    return silhouette_and_matches(ctx, image, prior_m, {}, roi=roi_i, gray=gray,
                                  with_matches=False)


def silhouette_overlap(init, image: np.ndarray, prior_m: float | None, box_index: int,
                       T_true: np.ndarray) -> tuple[float, float]:
    """(IoU, measured / true area) of the silhouette the method extracts in its ROI
    candidate ``box_index`` against the nominal model's rendered at the true pose."""
    ctx = init.context
    st = _region_stages(init, image, prior_m, box_index)
    rc = render_contour(ctx.render_model, T_true, ctx.pinhole, init.database.options.closing_px)
    if st.silhouette is None or not st.silhouette.ok or rc is None:
        return 0.0, 0.0
    W, H = ctx.pinhole.size
    meas = np.zeros((H, W), bool)
    u, v, w, h = st.silhouette.box
    meas[v:v + h, u:u + w] = st.silhouette.mask
    true = np.zeros((H, W), bool)
    u, v, w, h = rc.box
    true[v:v + h, u:u + w] = rc.mask
    inter, union = np.logical_and(meas, true).sum(), np.logical_or(meas, true).sum()
    return float(inter / max(union, 1)), float(meas.sum() / max(true.sum(), 1))


def placement_probe(init, image: np.ndarray, prior_m: float | None, box_index: int,
                    T_true: np.ndarray) -> dict[str, float]:
    """Whether the silhouette method's exhaustive round, placed at the true model origin
    (identity rotation: the attitude unknown) and at it moved 5 % farther and 1 cm aside
    (x), gives a verified pose that passes the gates and is right (1.0) or not (0.0):
    ``{"placed_true": ..., "placed_near": ...}``."""
    ctx = init.context
    st = _region_stages(init, image, prior_m, box_index)
    out = {"placed_true": 0.0, "placed_near": 0.0}
    if st.reason or st.chamfer is None:
        return out
    for key, scale, dx in (("placed_true", 1.0, 0.0), ("placed_near", 1.05, 0.01)):
        T_ref = np.eye(4)
        T_ref[:3, 3] = T_true[:3, 3] * scale + np.array([dx, 0.0, 0.0])
        alt = exhaustive(ctx, T_ref, st.chamfer, st.window)
        if not alt:
            continue
        b = verify(ctx, alt, st.measured, st.chamfer, st.window)
        et, er, _ = pose_errors(b.T, T_true)
        out[key] = float(passes(ctx, b) and bool(gen.RULE.is_success(et, er)[0]))
    return out


def attribute(method: str, init, sweep, frame, prior_m: float | None, res,
              iou_min: float, cover_min: float = 0.5,
              placement: bool = False) -> tuple[str, dict]:
    """The stage (one of :data:`STAGES`) where ``res``, the method's result on ``frame``
    of ``sweep``, was lost, and the measurements behind it."""
    T_true = frame.T_cam_model_true
    info: dict[str, float] = {}
    returned = bool(res.success and res.T_cam_model is not None)
    if returned:
        et, er, _ = pose_errors(res.T_cam_model, T_true)
        info.update(e_t=float(et[0]), e_r_deg=math.degrees(float(er[0])))
        if gen.RULE.is_success(et, er)[0]:
            return "right", info
    boxes = searched_boxes(method, init, frame.image, prior_m)
    target = target_box_px(sweep.model, sweep.camera, T_true)
    covers = [box_cover(b, target) for b in boxes]
    k = next((i for i, c in enumerate(covers) if c >= cover_min), None)
    info["roi_index"] = float(-1 if k is None else k)
    info["roi_cover"] = float(max(covers, default=0.0))
    if k is None:
        return "roi", info
    if method == "silhouette":
        iou, ratio = silhouette_overlap(init, frame.image, prior_m, k, T_true)
        info.update(iou=iou, area_ratio=ratio)
        if placement:
            info.update(placement_probe(init, frame.image, prior_m, k, T_true))
        if iou < iou_min:
            return ("silhouette merged" if ratio > 1.3 else "silhouette partial" if ratio < 0.7
                    else "silhouette misshapen"), info
    if not returned:
        return "fit rejected", info
    if info["e_t"] < gen.RULE.max_position_error_m:
        return ("fit flip" if info["e_r_deg"] >= 150.0 else "fit rotation"), info
    return "fit position", info


def run_cell(kind: str, cell, methods: tuple[str, ...], step: int, iou_min: float,
             cover_min: float, placement: bool = False) -> dict[str, Any]:
    """Every ``step``-th frame of one cell's sweep, each method's stage per frame."""
    cv2.setNumThreads(1)
    sweep = gen.SimSweep(simulation=cell.simulation())
    inits = {m: gen.FACTORIES[m](sweep.model, sweep.camera) for m in methods}
    priors = {m: cell.prior_m(gen.accepts_no_prior(inits[m])) for m in methods}
    rows = []
    for frame in sweep.frames(gen.frame_indices(sweep.n_frames, step, 0)):
        for m in methods:
            res = inits[m].estimate(frame.image, priors[m])
            stage, info = attribute(m, inits[m], sweep, frame, priors[m], res, iou_min,
                                    cover_min, placement)
            rows.append({"kind": kind, "cell": cell.number, "seed": cell.seed, "method": m,
                         "index": frame.index, "stage": stage, **info})
        del frame
    return {"kind": kind, "cell": cell.number, "describe": cell.describe(), "prior": cell.prior,
            "rows": rows}


def _job(args: tuple) -> dict[str, Any]:
    return run_cell(*args)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tuning", action="store_true", help="the tuning labs (seeds 0-4)")
    ap.add_argument("--cells", default="", help="comma-separated cell numbers (default all)")
    ap.add_argument("--methods", default="svd,silhouette")
    ap.add_argument("--step", type=int, default=16, help="every step-th frame of the 429")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--iou", type=float, default=0.6, help="silhouette IoU below which it is lost")
    ap.add_argument("--cover", type=float, default=0.5,
                    help="fraction of the target's box a searched ROI must hold")
    ap.add_argument("--csv", type=Path, help="write the per-frame rows here")
    ap.add_argument("--placement", action="store_true",
                    help="also ask whether the right placement would find each silhouette miss")
    args = ap.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if not methods or set(methods) - set(gen.FACTORIES):
        ap.error(f"--methods takes {','.join(gen.FACTORIES)}, got {args.methods!r}")
    if args.step < 1:
        ap.error("--step must be >= 1")
    kind = "tuning" if args.tuning else "held-out"
    try:
        pool_cells = gen.select_cells(args.cells, gen.TRAIN if args.tuning else gen.CELLS)
    except ValueError as e:
        ap.error(f"{e} ({kind} cells)")
    seeds = sorted({c.seed for c in pool_cells})
    print(f"stage attribution on {len(pool_cells)} {kind} cells, world seeds {seeds}, every "
          f"{args.step}th frame, methods {', '.join(methods)}", flush=True)
    t0 = time.perf_counter()
    if not 0.0 < args.cover <= 1.0 or not 0.0 < args.iou <= 1.0:
        ap.error("--cover and --iou are fractions in (0, 1]")
    jobs = [(kind, c, methods, args.step, args.iou, args.cover, args.placement)
            for c in pool_cells]
    results = []
    if args.jobs > 1:
        with multiprocessing.get_context("fork").Pool(args.jobs, maxtasksperchild=1) as pool:
            for r in pool.imap(_job, jobs):
                results.append(r)
                print(f"  cell {r['cell']} done, {time.perf_counter() - t0:.0f} s", flush=True)
    else:
        for j in jobs:
            results.append(_job(j))
            print(f"  cell {results[-1]['cell']} done, {time.perf_counter() - t0:.0f} s", flush=True)
    short = {s: s.replace("silhouette ", "sil ") for s in STAGES}
    head = f"{'cell':>4} {'scene':46s} {'prior':>5} {'method':10s} " + " ".join(
        f"{short[s]:>13s}" for s in STAGES)
    print(head)
    totals = {m: Counter() for m in methods}
    all_rows = []
    for r in results:
        for m in methods:
            c = Counter(x["stage"] for x in r["rows"] if x["method"] == m)
            totals[m].update(c)
            print(f"{r['cell']:>4} {r['describe']:46s} {r['prior']:>5} {m:10s} "
                  + " ".join(f"{c.get(s, 0):>13d}" for s in STAGES))
        all_rows += r["rows"]
    for m in methods:
        n = sum(totals[m].values())
        lost = n - totals[m]["right"]
        print(f"total {m:10s} {n} frames, {totals[m]['right']} right; of the {lost} lost: "
              + ", ".join(f"{s} {totals[m][s]} ({totals[m][s] / max(lost, 1):.0%})"
                          for s in STAGES[1:] if totals[m][s]))
    if args.placement and "silhouette" in methods:
        probed = [x for x in all_rows if x["method"] == "silhouette" and "placed_true" in x]
        print(f"placement probe, silhouette: of {len(probed)} misses in a searched region, "
              f"{sum(int(x['placed_true']) for x in probed)} found with the true placement, "
              f"{sum(int(x['placed_near']) for x in probed)} with it 5 % farther and 1 cm "
              "aside")
    if args.csv:
        import pandas as pd
        pd.DataFrame(all_rows).to_csv(args.csv, index=False)
        print(f"per-frame rows: {args.csv}")
    print(f"wall time {time.perf_counter() - t0:.0f} s; peak RSS {gen.peak_rss_mib():.0f} MiB "
          "(largest process)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
