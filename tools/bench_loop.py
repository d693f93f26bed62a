"""Loop benchmarks: whole-cycle TET per phase, virtual-clock speed, recording on vs off.

    python tools/bench_loop.py [--seconds 10] [--repeats 3] [--json]

Every figure is a median over ``--repeats`` runs measured in this invocation, so the ratios
compare runs made under the same machine load. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.config import load_config
from ehss_rt.recorder import read_recording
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out = {
            "date": time.strftime("%Y-%m-%d"), "machine": platform.platform(),
            "cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
            "virtual_clock": virtual_speed(args.repeats, tmp),
            "real_clock_1khz": real_runs(args.seconds, args.repeats, tmp),
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
