"""SIGTERM at random moments, many times: every run must end with the valve safe (the last
recorded cycle at 0 V, stopped or tripped) and a readable recording.

    python tools/sigterm_soak.py [--runs 100] [--config CONFIG] [--seed N]

Prints one JSON object: runs, how many ended safe, exit codes seen, and the failures.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    from ehss_rt.core.recorder import read_recording
    from ehss_rt.core.safety import DONE, TRIPPED

    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--config", default="bench-sim.toml")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-delay", type=float, default=3.0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    codes: collections.Counter[int] = collections.Counter()
    failures = []
    safe = 0
    with tempfile.TemporaryDirectory() as d:
        for i in range(args.runs):
            rec = Path(d) / f"r{i}.ehrec"
            delay = rng.uniform(0.0, args.max_delay)
            proc = subprocess.Popen(
                [sys.executable, "-m", "ehss_rt.cli", "run", args.config, "--quiet", "--no-plot",
                 "--duration", "60", "--record", str(rec), "--set", "safety.stop_ramp_s=0.1"],
                cwd=d, stdout=subprocess.DEVNULL)
            time.sleep(delay)
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=60)
            codes[rc] += 1
            ok = True
            if rec.exists():
                header, data = read_recording(rec)
                if len(data):
                    state = data[-1, header["columns"].index("state")]
                    volts = data[-1, header["columns"].index("u_applied_v")]
                    ok = state in (DONE, TRIPPED) and volts == 0.0 and rc == 0
            else:
                ok = rc in (0, -signal.SIGTERM)  # killed before anything was opened
            safe += ok
            if not ok:
                failures.append({"run": i, "delay_s": delay, "exit_code": rc})
            rec.unlink(missing_ok=True)
    print(json.dumps({"runs": args.runs, "ended_safe": safe, "exit_codes": dict(codes),
                      "failures": failures}, indent=2))


if __name__ == "__main__":
    main()
