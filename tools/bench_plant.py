"""Cost of one plant step at 1 kHz, and of a virtual-clock run, against a baseline.

    .venv/bin/python tools/bench_plant.py [--steps N] [--substeps K] [--rounds R]
        [--baseline REV] [--markdown]

Each call is timed on its own with perf_counter_ns, GC off, under a slow sine command so
the spool, flows and stops take the branches a closed loop takes. With ``--baseline REV``
the plant modules of git revision REV (ehss_rt/plant/full.py and interval.py, loaded from
``git show``) are measured in the same process, alternated with this tree's ``--rounds``
times (the order swapped every round), and so is a virtual-clock run of the paper's
scenario (recording off) with that plant swapped in: medians, p99 and the ratio this /
baseline. ``--markdown`` prints the rows for docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path
from typing import Any

from ehss_rt.plant import make_plant

ROOT = Path(__file__).resolve().parents[1]


def _baseline_classes(rev: str) -> dict[str, type]:
    """FullPlant and IntervalPlant as they were at ``rev``."""
    classes: dict[str, type] = {}
    for name, cls in (("full", "FullPlant"), ("interval", "IntervalPlant")):
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:ehss_rt/plant/{name}.py"],
                             capture_output=True, text=True, check=True).stdout
        module = types.ModuleType(f"baseline_{name}")
        exec(compile(src, f"{rev}:ehss_rt/plant/{name}.py", "exec"), module.__dict__)
        classes[name] = getattr(module, cls)
    return classes


def _like(plant: Any, cls: type) -> Any:
    """A plant of class ``cls`` built with the same settings as ``plant``."""
    kw: dict[str, Any] = {k: getattr(plant, k) for k in (
        "front_end", "substeps", "initial_position_m", "initial_p2_fraction", "i_fs_a",
        "tau_s", "nominal_dt_s", "force")}
    if hasattr(plant, "pressure_dynamics"):
        kw["pressure_dynamics"] = plant.pressure_dynamics
    else:
        kw.update(overrides=dict(plant.coefficients))
    return cls(plant.params, **kw)


def _time_steps(plant: Any, steps: int) -> list[int]:
    dt = 1e-3
    step = plant.step
    clock = time.perf_counter_ns
    for k in range(2000):  # warm up
        step(2.0 * math.sin(k * 1e-3), dt)
    plant.reset()
    samples = [0] * steps
    gc.collect()
    gc.disable()
    try:
        for k in range(steps):
            u = 2.0 * math.sin(0.5 * k * dt)
            t0 = clock()
            step(u, dt)
            samples[k] = clock() - t0
    finally:
        gc.enable()
    samples.sort()
    return samples


def _stats(samples: list[int]) -> dict[str, float]:
    samples = sorted(samples)
    return {"median_us": statistics.median(samples) / 1e3,
            "p99_us": samples[min(len(samples) - 1, int(0.99 * len(samples)))] / 1e3}


def _virtual_run_s(baseline: type | None) -> float:
    """Wall seconds of the paper's 30 s scenario on the virtual clock, recording off; with
    ``baseline`` the simulated plant is one of that class, built alike."""
    from ehss_rt.config import load_config
    from ehss_rt.runner import Run

    cfg = load_config(None, ["loop.clock=virtual", "record.enabled=false"])
    stages = Run.configure(cfg)
    if baseline is not None:
        sim = stages.sensor.sim
        sim.plant = _like(sim.plant, baseline)
    stages.activate()
    try:
        stats = stages.execute()
    finally:
        stages.deactivate()
    return stats.wall_s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--substeps", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--baseline", help="git revision to compare with, in the same run")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    base = _baseline_classes(args.baseline) if args.baseline else {}
    rows = []
    for model in ("full", "interval"):
        for front_end in ("amplifier", "coil"):
            plant = make_plant({"model": model, "front_end": front_end,
                                "substeps": args.substeps})
            ours: list[int] = []
            theirs: list[int] = []
            old = _like(plant, base[model]) if base else None
            for r in range(args.rounds):
                for which in ((0, 1) if r % 2 == 0 else (1, 0)):
                    if which == 0:
                        ours += _time_steps(plant, args.steps)
                    elif old is not None:
                        theirs += _time_steps(old, args.steps)
            row: dict[str, Any] = {"model": model, "front_end": front_end,
                                   "substeps": args.substeps, **_stats(ours)}
            if theirs:
                b = _stats(theirs)
                row.update(baseline_median_us=b["median_us"], baseline_p99_us=b["p99_us"],
                           ratio_median=row["median_us"] / b["median_us"])
            rows.append(row)
    out: dict[str, Any] = {"python": sys.version.split()[0], "dt_s": 1e-3, "results": rows}
    if base:
        ours_s: list[float] = []
        theirs_s: list[float] = []
        for r in range(args.rounds):
            for which in ((0, 1) if r % 2 == 0 else (1, 0)):
                (ours_s if which == 0 else theirs_s).append(
                    _virtual_run_s(None if which == 0 else base["full"]))
        out["virtual_clock"] = {
            "simulated_s": 30.0, "wall_s": ours_s, "baseline_wall_s": theirs_s,
            "ratio_median": statistics.median(ours_s) / statistics.median(theirs_s)}
    if args.markdown:
        day = time.strftime("%Y-%m-%d")
        for r in rows:
            extra = (f" | {r['baseline_median_us']:.2f} us | {r['ratio_median']:.3f}"
                     if "ratio_median" in r else "")
            print(f"| {day} | {r['model']} / {r['front_end']} step | {r['median_us']:.2f} us | "
                  f"{r['p99_us']:.1f} us{extra} |")
        if "virtual_clock" in out:
            v = out["virtual_clock"]
            print(f"| {day} | virtual clock, 30 s scenario | "
                  f"{statistics.median(v['wall_s']):.2f} s | - | "
                  f"{statistics.median(v['baseline_wall_s']):.2f} s | {v['ratio_median']:.3f} |")
    else:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
