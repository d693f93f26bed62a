"""Wall time of a full identification (tests + fit) and of the fit alone, as JSON.

    .venv/bin/python tools/bench_identify.py [--repeats N] [--clock virtual|real]

Runs `ehss-rt identify` (default schedule) on the simulated plant with a corner of the
parameter box and a transmitter-like sensor, N times, in a scratch directory. Baseline measured
in the same run: one model run (every fitted test simulated once, what each Jacobian column
costs), so the fit's figure reads as a count of model runs as well as seconds.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ehss_rt.resources import config_path

CORNER = {"beta": 1.5, "omega": 0.5, "b_l": 1.5, "i_fs": 1.5, "tau": 0.5}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--clock", choices=("virtual", "real"), default="virtual")
    args = ap.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        text = config_path("plant-paper.toml").read_text()
        for name, f in CORNER.items():
            text = re.sub(rf"^{name} = ([0-9.eE+-]+)",
                          lambda m, f=f, name=name: f"{name} = {float(m.group(1)) * f!r}", text,
                          flags=re.M)
        (d / "corner.toml").write_text(text)
        for i in range(args.repeats):
            t0 = time.perf_counter()
            proc = subprocess.run(
                [sys.executable, "-m", "ehss_rt.cli", "identify", "--clock", args.clock,
                 "--json", "--no-plot", "--out", f"id{i}.toml", "--record-dir", f"rec{i}",
                 "--prior", "plant-paper.toml", "--set", "plant.parameters=corner.toml",
                 "--set", "sensor.noise_m=2e-5", "--set", "sensor.quantum_m=1.085e-5"],
                cwd=d, capture_output=True, text=True, check=True)
            out = json.loads(proc.stdout)
            out["process_wall_s"] = time.perf_counter() - t0
            runs.append(out)
        from ehss_rt.identify.data import load_test
        from ehss_rt.identify.fit import simulate
        from ehss_rt.plant import load_params

        tests = [load_test(p) for p in sorted((d / "rec0").glob("*.ehrec"))]
        fitted = [t for t in tests if t.use == "fit"]
        prior = load_params()
        model_runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            for t in fitted:
                simulate(prior, t)
            model_runs.append(time.perf_counter() - t0)
    model_s = statistics.median(model_runs)
    fit_s = statistics.median(r["fit_wall_s"] for r in runs)
    shipped = load_params()
    truth = {n: getattr(shipped, n) * CORNER.get(n, 1.0) for n in ("beta", "b_l", "tau")}
    truth_flow = (shipped.i_fs * CORNER["i_fs"]) ** 2 * shipped.omega * CORNER["omega"]
    errors = {n: [100.0 * (r["parameters"][n]["value"] / v - 1.0) for r in runs]
              for n, v in truth.items()}
    errors["i_fs^2*omega"] = [100.0 * (r["combinations"]["i_fs^2*omega"]["value"] / truth_flow
                                       - 1.0) for r in runs]
    print(json.dumps({
        "clock": args.clock, "repeats": args.repeats,
        "tests_wall_s": statistics.median(r["tests_wall_s"] for r in runs),
        "fit_wall_s": fit_s,
        "total_wall_s": statistics.median(r["total_wall_s"] for r in runs),
        "process_wall_s": statistics.median(r["process_wall_s"] for r in runs),
        "model_evaluations": statistics.median(r["nfev"] for r in runs),
        "baseline_one_model_run_s": model_s,
        "fit_in_model_runs": fit_s / model_s,
        "samples_fitted": sum(t.n for t in fitted),
        "error_pct_worst": {n: max(v, key=abs) for n, v in errors.items()},
        "holdout_nrmse_worst": max(f["nrmse"] for r in runs for f in r["fit"].values()
                                   if f["used"] == "holdout"),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
