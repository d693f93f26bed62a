"""Loop benchmarks: whole-cycle TET per phase, virtual-clock speed, recording on vs off,
/dev/cpu_dma_latency held vs not (bench TET and ``ehss-rt latency`` beside cyclictest).

    python tools/bench_loop.py [--seconds 10] [--repeats 3] [--parts virtual,recording,dma,latency]

Every figure is a median over ``--repeats`` runs measured in this invocation, alternating the
variants, so the ratios compare runs made under the same machine load. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt import latency
from ehss_rt.config import load_config
from ehss_rt.core.recorder import read_recording
from ehss_rt.runner import run, timing_summary

PHASES = ("read_us", "control_us", "safety_us", "write_us", "record_us", "tet_us",
          "wake_latency_us")


def virtual_speed(repeats: int, tmp: Path) -> dict[str, Any]:
    factors = []
    for i in range(repeats):
        cfg = load_config(None, ["loop.clock=virtual"])
        result = run(cfg, record_path=tmp / f"v{i}.ehrec")
        factors.append((result.periods_elapsed / cfg["loop"]["rate_hz"]) / result.stats.wall_s)
    return {"scenario_s": 30.0, "sim_s_per_wall_s_median": statistics.median(factors),
            "runs": factors}


def real_runs(seconds: float, repeats: int, tmp: Path) -> dict[str, Any]:
    on_p99, off_p99, on_p50, off_p50 = [], [], [], []
    phases: dict[str, list[float]] = {p: [] for p in PHASES}
    phases_p99: dict[str, list[float]] = {p: [] for p in PHASES}
    overruns = {"on": [], "off": []}
    for i in range(repeats):  # alternate, so slow drifts in machine load hit both alike
        for recording in (True, False):
            sets = ["loop.clock=real", f"loop.duration_s={seconds}",
                    f"record.enabled={'true' if recording else 'false'}",
                    "loop.overrun_max_consecutive=1000000", "loop.overrun_max_total=1000000"]
            cfg = load_config(None, sets)
            result = run(cfg, record_path=tmp / f"r{i}.ehrec" if recording else None)
            t = timing_summary(result.stats)
            (on_p99 if recording else off_p99).append(t["tet_us"]["p99"])
            (on_p50 if recording else off_p50).append(t["tet_us"]["p50"])
            overruns["on" if recording else "off"].append(result.stats.overruns)
            if recording and result.recording:
                header, data = read_recording(result.recording)
                for p in PHASES:
                    col = data[:, header["columns"].index(p)]
                    phases[p].append(float(np.median(col)))
                    phases_p99[p].append(float(np.percentile(col, 99)))
    return {
        "seconds_per_run": seconds, "repeats": repeats,
        "tet_p50_us": {"recording_on": statistics.median(on_p50),
                       "recording_off": statistics.median(off_p50)},
        "tet_p99_us": {"recording_on": statistics.median(on_p99),
                       "recording_off": statistics.median(off_p99)},
        "tet_p99_ratio_on_off": statistics.median(on_p99) / statistics.median(off_p99),
        "phase_median_us": {p: statistics.median(v) for p, v in phases.items()},
        "phase_p99_us": {p: statistics.median(v) for p, v in phases_p99.items()},
        "overruns": overruns,
    }


def dma_runs(seconds: float, repeats: int, tmp: Path, cpu: int = -1) -> dict[str, Any]:
    """The bench run (recording on, as a user runs it) with and without the PM QoS request."""
    figures: dict[str, dict[str, list[float]]] = {
        v: {"tet_p50": [], "tet_p99": [], "wake_p50": [], "wake_p99": [], "overruns": []}
        for v in ("held", "not_held")}
    status: dict[str, str] = {}
    for i in range(repeats):
        for held in (True, False):
            cfg = load_config(None, ["loop.clock=real", f"loop.duration_s={seconds}",
                                     f"loop.cpu_dma_latency={'true' if held else 'false'}",
                                     f"loop.cpu={cpu}",
                                     "loop.overrun_max_consecutive=1000000",
                                     "loop.overrun_max_total=1000000"])
            result = run(cfg, record_path=tmp / f"d{i}{held}.ehrec")
            if held:
                status = result.rt_status
            t = timing_summary(result.stats)
            f = figures["held" if held else "not_held"]
            f["tet_p50"].append(t["tet_us"]["p50"])
            f["tet_p99"].append(t["tet_us"]["p99"])
            f["wake_p50"].append(t["wake_latency_us"]["p50"])
            f["wake_p99"].append(t["wake_latency_us"]["p99"])
            f["overruns"].append(result.stats.overruns)
    med = {v: {k: statistics.median(x) for k, x in f.items()} for v, f in figures.items()}
    return {"seconds_per_run": seconds, "repeats": repeats, "loop_cpu": cpu,
            "rt_status_held": status,
            "median": med, "runs": figures,
            "tet_p99_ratio_held_to_not": med["held"]["tet_p99"] / med["not_held"]["tet_p99"]}


def latency_runs(seconds: float, repeats: int) -> dict[str, Any]:
    """``ehss-rt latency`` with and without the request, and cyclictest (which holds it
    itself), alternating, each ``seconds`` long at 1 kHz, SCHED_FIFO 80: the sleep's own
    wake-up (its spin_us = 0 run, like for like with cyclictest's)."""
    ours: dict[str, list[float]] = {"held": [], "not_held": []}
    theirs: list[float] = []
    for _ in range(repeats):
        for held in (True, False):
            out = latency.measure(1000.0, seconds, 80, 150.0, dma_latency=held,
                                  with_cyclictest=False)
            ours["held" if held else "not_held"].append(out["wake_latency_us"]["p99"])
        ct = latency.cyclictest(1000.0, seconds, 80)
        if ct.get("p99"):
            theirs.append(ct["p99"])
    res: dict[str, Any] = {"seconds_per_run": seconds, "repeats": repeats,
                           "wake_p99_us": {"held": ours["held"], "not_held": ours["not_held"],
                                           "cyclictest": theirs}}
    if theirs:
        ct_med = statistics.median(theirs)
        res["ratio_p99_to_cyclictest"] = {v: statistics.median(x) / ct_med
                                          for v, x in ours.items()}
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--parts", default="virtual,recording,dma,latency")
    ap.add_argument("--cpu", type=int, default=-1,
                    help="loop.cpu for the dma part (the writer then runs on the others)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out: dict[str, Any] = {
            "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.platform(),
            "cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
            "load_average_at_start": list(os.getloadavg()),
        }
        if "virtual" in parts:
            out["virtual_clock"] = virtual_speed(args.repeats, tmp)
        if "recording" in parts:
            out["real_clock_1khz"] = real_runs(args.seconds, args.repeats, tmp)
        if "dma" in parts:
            out["cpu_dma_latency_bench"] = dma_runs(args.seconds, args.repeats, tmp, args.cpu)
        if "latency" in parts:
            out["cpu_dma_latency_wakeup"] = latency_runs(args.seconds, args.repeats)
        out["load_average_at_end"] = list(os.getloadavg())
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
