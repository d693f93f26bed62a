"""Benchmark of `ehss-rt sweep`: the batch engine against the scalar loop, a 1000-point sweep,
and the dask LocalCluster's overhead against the local engine. Prints one JSON object.

    python tools/bench_sweep.py                      # all three, the paper's 30 s scenario
    python tools/bench_sweep.py --points 200 --skip-dask

1. Points per second per core, batch engine vs scalar loop (``ehss-rt run --clock virtual``)
   on the same points, one process each, measured in this run: the ratio is the figure.
2. ``--points`` points (default 1000: Remark II's working box, 5 controllers x 200) on
   ``--workers`` processes with the local engine: wall time (goal <= 60 s on 2 cores).
3. The same sweep on a dask LocalCluster of the same worker count: wall time and the ratio
   to (2).

On a shared machine the figures move with the other tenants' load: the ratios measured in
one run are what to read; rerun on the machine that will run the sweeps.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from ehss_rt.resources import config_path
from ehss_rt.runner import run
from ehss_rt.sweep import load_spec, run_sweep
from ehss_rt.sweep.batch import simulate
from ehss_rt.sweep.engine import point_config

SPEC = "sweep-paper-box.toml"


def per_core(spec_name: str, model: str, kind: str, n_scalar: int, n_batch: int,
             duration_s: float) -> dict[str, float]:
    """Scalar loop on n_scalar points, batch engine on n_batch points of the same sample
    (the first n_scalar are the same points), one process, the same duration."""
    spec = load_spec(config_path(spec_name), samples=n_batch)
    base = str(spec.base_path())
    fixed = {**spec.fixed, "loop.duration_s": duration_s, "controller.kind": kind,
             "plant.model": model}
    pts = [{**fixed, **p} for p in spec.plant_points]
    cfgs = [point_config(base, p) for p in pts]
    t0 = time.perf_counter()
    for cfg in cfgs[:n_scalar]:
        run(cfg)
    scalar_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    simulate(cfgs)
    batch_s = time.perf_counter() - t0
    scalar_pps = n_scalar / scalar_s
    batch_pps = n_batch / batch_s
    return {"controller": kind, "model": model, "duration_s": duration_s,
            "scalar_points": n_scalar, "scalar_wall_s": scalar_s,
            "scalar_points_per_s_per_core": scalar_pps, "batch_points": n_batch,
            "batch_wall_s": batch_s, "batch_points_per_s_per_core": batch_pps,
            "ratio": batch_pps / scalar_pps}


def sweep(engine: str, points: int, workers: int, duration_s: float | None) -> dict[str, float]:
    n_laws = len(load_spec(config_path(SPEC), samples=1).controllers)
    spec = load_spec(config_path(SPEC), samples=max(1, points // n_laws))
    if duration_s is not None:
        spec.fixed["loop.duration_s"] = duration_s
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        out = run_sweep(spec, engine=engine, workers=workers, out_dir=Path(tmp) / "o",
                        progress=False, plots=False)
    total_s = time.perf_counter() - t0  # with the cluster's start and the table's files
    return {"engine": engine, "points": out["points"], "workers": out["workers"],
            "batch_size": out["batch_size"], "wall_s": out["wall_s"], "total_s": total_s,
            "points_per_s": out["points_per_s"], "duration_s": out["duration_s"]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=1000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--duration", type=float, default=30.0, help="simulated s per point")
    p.add_argument("--scalar-points", type=int, default=8)
    p.add_argument("--batch-points", type=int, default=500)
    p.add_argument("--skip-dask", action="store_true")
    p.add_argument("--repeats", type=int, default=1,
                   help="local and dask sweeps, alternating, this many times each")
    p.add_argument("--skip-sweep", action="store_true")
    p.add_argument("--skip-per-core", action="store_true")
    args = p.parse_args()
    out: dict[str, object] = {
        "date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(),
        "load_average_1min_at_start": os.getloadavg()[0],
    }
    if not args.skip_per_core:
        out["per_core"] = [per_core(SPEC, model, kind, args.scalar_points, args.batch_points,
                                    args.duration)
                           for model, kind in (("interval", "sta_do"), ("full", "sta_do"))]
    if not args.skip_sweep:
        runs: dict[str, list[dict[str, float]]] = {"local": [], "dask": []}
        for _ in range(args.repeats):  # alternating: both see the same drift of the load
            runs["local"].append(sweep("local", args.points, args.workers, args.duration))
            if not args.skip_dask:
                runs["dask"].append(sweep("dask", args.points, args.workers, args.duration))
        for engine, rs in runs.items():
            if rs:
                walls = sorted(r["wall_s"] for r in rs)
                out[f"sweep_{engine}"] = {**rs[0], "wall_s": statistics.median(walls),
                                          "wall_s_runs": walls,
                                          "points_per_s": rs[0]["points"] /
                                          statistics.median(walls)}
        if runs["dask"]:
            ratios = [d["wall_s"] / loc["wall_s"]
                      for d, loc in zip(runs["dask"], runs["local"], strict=True)]
            out["dask_over_local_wall"] = statistics.median(ratios)
            out["dask_over_local_wall_runs"] = ratios
    out["load_average_1min_at_end"] = os.getloadavg()[0]
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
