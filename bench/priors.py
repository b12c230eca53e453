"""The tuning labs with the range prior set to chosen fractions of the true range.

``bench/generalization.py`` gives each tuning lab one prior (none, 20 % short or 20 % long)
and each held-out cell one. To tune what a prior changes (the SVD's crop, the silhouette's
expected area), this bench runs every tuning lab (world seeds 0-4 only: nothing held out
is run) with each prior of ``--factors`` (the true set-up range times each factor; 0: no
prior) and prints, per lab, factor and method, the frames right, the wrong poses returned
and the CPU seconds, with the totals per factor. ``--options METHOD=JSON`` passes options
to a method's factory (the fields of ``SvdOptions`` or ``SilhouetteOptions``, nested), so
that two settings are compared on the same frames::

    python bench/priors.py --methods svd --factors 0.8,1.0,1.2 --step 16 --jobs 2
    python bench/priors.py --methods svd --options 'svd={"preprocess": {"hint_extent_margin": 1.0}}'

The truth only scores (the success rule of ``rigcore.evaluate``); the methods get the image
and the prior, through ``bench/generalization.py``'s per-cell runner.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

_HERE = Path(__file__).resolve().parent
if "generalization" not in sys.modules:  # the tuning labs and the runner of the held-out bench
    _spec = importlib.util.spec_from_file_location("generalization", _HERE / "generalization.py")
    _gen = importlib.util.module_from_spec(_spec)
    sys.modules["generalization"] = _gen
    _spec.loader.exec_module(_gen)
gen = sys.modules["generalization"]


def prior_cells(factors: list[float], labs: list[Any]) -> list[Any]:
    """Each tuning lab once per factor, numbered in turn (lab ``i`` of ``labs`` with factor
    ``j`` is cell ``i * len(factors) + j + 1``): the prior ``"none"`` for a factor of 0,
    else the per cent the factor is off the set-up range (``"+20"``; ``"+0"`` is the
    simulator's own distance, a tuning scenario only)."""
    out = []
    for lab in labs:
        for f in factors:
            prior = "none" if f == 0 else f"{100.0 * (f - 1.0):+g}"
            out.append(dataclasses.replace(lab, number=len(out) + 1, prior=prior))
    return out


def parse_options(items: list[str], methods: tuple[str, ...]) -> dict[str, dict]:
    """``["svd={...}"]`` -> ``{"svd": {...}}``; raises ValueError saying what is wrong."""
    out: dict[str, dict] = {}
    for it in items:
        name, sep, text = it.partition("=")
        if not sep or name not in methods:
            raise ValueError(f"--options takes METHOD=JSON with METHOD one of {', '.join(methods)}, "
                             f"got {it!r}")
        try:
            opts = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"--options {name}: not JSON ({e})") from None
        if not isinstance(opts, dict):
            raise ValueError(f"--options {name}: a JSON object of option fields, got {text!r}")
        out[name] = opts
    return out


def check_options(options: dict[str, dict]) -> None:
    """Raise ConfigError (naming the option) for options a method's factory would refuse,
    before any sweep is rendered (the factories' own keys, the silhouette's ``grid``,
    ``database`` and ``cache_dir``, are left to them)."""
    from labrig.process.methods import dataclass_options
    from poseinit.silhouette.options import SilhouetteOptions
    from poseinit.svd.initializer import SvdOptions

    kinds = {"svd": SvdOptions, "silhouette": SilhouetteOptions}
    for name, opts in options.items():
        own = {k: v for k, v in opts.items() if k not in ("grid", "database", "cache_dir")}
        dataclass_options(kinds[name], own, name)


def tally(rows: list[dict]) -> tuple[int, int, float]:
    """(right, wrong poses returned, CPU seconds) of one cell's rows for one method."""
    right = wrong = 0
    for r in rows:
        if r["returned"]:
            ok = bool(gen.RULE.is_success(r["e_t"], r["e_r"]))
            right += int(ok)
            wrong += int(not ok)
    return right, wrong, sum(r["cpu_s"] for r in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--factors", default="0.8,1.2",
                    help="priors as factors of the true set-up range, comma-separated (0: none)")
    ap.add_argument("--cells", default="", help="tuning lab numbers 1-10 (default all)")
    ap.add_argument("--methods", default="svd,silhouette")
    ap.add_argument("--step", type=int, default=16, help="every step-th frame of the 429")
    ap.add_argument("--quick", type=int, default=0, metavar="N",
                    help="a smoke test: N frames per lab and prior")
    ap.add_argument("--jobs", type=int, default=1, help="labs run in parallel processes")
    ap.add_argument("--options", action="append", default=[], metavar="METHOD=JSON",
                    help="options of a method's factory (repeatable)")
    args = ap.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if not methods or set(methods) - set(gen.FACTORIES):
        ap.error(f"--methods takes {','.join(gen.FACTORIES)}, got {args.methods!r}")
    try:
        factors = [float(x) for x in args.factors.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--factors takes comma-separated numbers, got {args.factors!r}")
    if not factors or any(not math.isfinite(f) or f < 0 for f in factors):
        ap.error(f"--factors are range factors >= 0 (0: no prior), got {args.factors!r}")
    if args.step < 1 or args.quick < 0:
        ap.error("--step must be >= 1 and --quick >= 0")
    try:
        labs = gen.select_cells(args.cells, gen.TRAIN)
        options = parse_options(args.options, methods)
        check_options(options)
    except ValueError as e:  # ConfigError is a ValueError
        ap.error(str(e))
    for name, opts in options.items():
        # the runner builds each method through gen.FACTORIES; forked workers inherit these
        base = gen.FACTORIES[name]
        gen.FACTORIES[name] = lambda model, camera, _b=base, _o=opts: _b(model, camera, **_o)
    cells = prior_cells(factors, labs)
    print(f"range priors on {len(labs)} tuning labs (world seeds "
          f"{sorted({c.seed for c in labs})}; nothing held out), factors {factors}, "
          + (f"{args.quick} frames" if args.quick else f"every {args.step}th frame")
          + f", methods {', '.join(methods)}"
          + "".join(f"; {k} options {json.dumps(v)}" for k, v in options.items()), flush=True)
    t0 = time.perf_counter()
    results = gen.run_all([(c, methods, args.step, args.quick, False) for c in cells],
                          args.jobs, "prior")
    results.sort(key=lambda r: r["cell"]["number"])
    print(f"{'lab':>3} {'seed':>4}  {'scenario':46s} {'prior':>6} {'method':10s} "
          f"{'right':>5} {'wrong':>5} {'of':>4} {'CPU s':>7}")
    totals: dict[tuple[str, str], list[float]] = {}
    for r in results:
        c = gen.Cell(**r["cell"])
        lab = labs[(c.number - 1) // len(factors)].number  # prior_cells' numbering
        for m in methods:
            rows = r["methods"][m]["rows"]
            right, wrong, cpu = tally(rows)
            t = totals.setdefault((m, c.prior), [0, 0, 0, 0.0])
            t[0] += right
            t[1] += wrong
            t[2] += len(rows)
            t[3] += cpu
            print(f"{lab:3d} {c.seed:4d}  {c.describe():46s} {c.prior:>6} {m:10s} "
                  f"{right:5d} {wrong:5d} {len(rows):4d} {cpu:7.1f}")
    for (m, prior), (right, wrong, n, cpu) in sorted(totals.items()):
        print(f"total {m:10s} prior {prior:>6}: {right} right / {wrong} wrong of {n} frames, "
              f"{cpu:.1f} CPU-s")
    print(f"wall time {time.perf_counter() - t0:.0f} s; peak RSS {gen.peak_rss_mib():.0f} MiB "
          "(largest process)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
