"""Per-step cost of each control law, printed as JSON.

Each law is stepped ``--steps`` times (default 200 000) on a precomputed, realistic position
signal (0.1 m +- 1 mm sine plus a slow drift, 1 kHz), every call timed with
time.perf_counter_ns; median and p99 are reported in microseconds, next to baselines measured
in the same run: back-to-back perf_counter_ns calls (timer overhead) and a call of an empty
method with the same signature.  ``batch_mean_us`` times batches of 1000 calls with one timer
pair (no per-call timer overhead).  Every call is told one period, as the loop tells it when
it skipped none; ``after_gap_us`` is the median cost of a step told ``GAPS`` periods (every
p-th sample of the same signal: the differentiator substeps such a gap, the others add it in
closed form).  Usage: python tools/bench_control.py [--steps N] [--baseline REV] [--rounds R]

With ``--baseline REV`` the control package of git revision REV (loaded from ``git show``
under another name) is measured in the same process, alternated with this tree's ``--rounds``
times (the order swapped every round): ``vs_baseline`` holds, per law, the medians over the
rounds of the per-call median and of the batch mean, and the ratios this / baseline.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import subprocess
import sys
import time
import types
from array import array
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ehss_rt.control import make_controller

ROOT = Path(__file__).resolve().parents[1]
DT_S = 1e-3
GAPS = (2, 11, 101)  # periods told after a stall (1 + the periods skipped)


class _Empty:
    __slots__ = ()

    def step(self, reference_m: float, position_m: float, velocity_mps: float = math.nan,
             periods: int = 1) -> float:
        return 0.0


def _signal(n: int) -> tuple[list[float], list[float]]:
    x = [0.1 + 1e-3 * math.sin(2.0 * math.pi * 0.5 * k * DT_S) + 1e-6 * k for k in range(n)]
    v = [1e-3 * math.pi * math.cos(2.0 * math.pi * 0.5 * k * DT_S) + 1e-3 for k in range(n)]
    return x, v


def _per_call(step: Callable[..., float], xs: list[float], vs: list[float]) -> dict[str, float]:
    n = len(xs)
    dts = array("q", bytes(8 * n))
    clock = time.perf_counter_ns
    ref = 0.1
    for k in range(n):
        x = xs[k]
        v = vs[k]
        t0 = clock()
        step(ref, x, v, 1)
        dts[k] = clock() - t0
    s = sorted(dts)
    # batches: one timer pair per 1000 calls
    batch = 1000
    means = []
    for b in range(0, n - batch + 1, batch):
        t0 = clock()
        for k in range(b, b + batch):
            step(ref, xs[k], vs[k], 1)
        means.append((clock() - t0) / batch)
    return {
        "median_us": s[n // 2] / 1000.0,
        "p99_us": s[min(n - 1, int(0.99 * n))] / 1000.0,
        "max_us": s[-1] / 1000.0,
        "batch_mean_us": statistics.median(means) / 1000.0,
    }


def _after_gap(step: Callable[..., float], xs: list[float], vs: list[float], periods: int,
               calls: int = 2000) -> float:
    """Median cost of a step told ``periods``, stepping every ``periods``-th sample."""
    clock = time.perf_counter_ns
    dts = []
    ref = 0.1
    for k in range(0, min(len(xs), calls * periods), periods):
        t0 = clock()
        step(ref, xs[k], vs[k], periods)
        dts.append(clock() - t0)
    return statistics.median(dts) / 1000.0


def _timer_overhead(n: int) -> dict[str, float]:
    clock = time.perf_counter_ns
    dts = array("q", bytes(8 * n))
    for k in range(n):
        t0 = clock()
        dts[k] = clock() - t0
    s = sorted(dts)
    return {"median_us": s[n // 2] / 1000.0, "p99_us": s[int(0.99 * n)] / 1000.0}


LAWS: dict[str, dict[str, Any]] = {
    "sta_euler": {"kind": "sta"},
    "sta_implicit": {"kind": "sta", "sta": {"discretization": "implicit"}},
    "sta_do_practical": {"kind": "sta_do"},
    "sta_do_paper": {"kind": "sta_do", "do": {"form": "paper"}},
    "sta_do_practical_implicit": {
        "kind": "sta_do",
        "sta": {"discretization": "implicit"},
        "differentiator": {"discretization": "implicit"},
    },
    "ntsm_differentiator": {"kind": "ntsm"},
    "ntsm_true_velocity": {"kind": "ntsm", "ntsm": {"velocity": "true"}},
    "pid": {"kind": "pid"},
}


def _baseline_factory(rev: str) -> Callable[..., Any]:
    """make_controller as it was at ``rev``: ehss_rt/control/ of that revision, each module
    loaded from git under the package name ``_baseline_control`` (its own imports rewritten
    to it, so nothing of this tree's laws is mixed in)."""
    def show(path: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"],
                              capture_output=True, text=True, check=True).stdout

    names = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", rev,
                            "ehss_rt/control/"], capture_output=True, text=True,
                           check=True).stdout.split()
    package = types.ModuleType("_baseline_control")
    package.__path__ = []
    sys.modules["_baseline_control"] = package
    pending = {Path(n).stem: show(n).replace("ehss_rt.control", "_baseline_control")
               for n in names if n.endswith(".py") and not n.endswith("__init__.py")}
    while pending:  # in dependency order: a module whose imports are not loaded yet waits
        for stem, src in list(pending.items()):
            if any(f"_baseline_control.{other} " in src for other in pending if other != stem):
                continue
            module = types.ModuleType(f"_baseline_control.{stem}")
            sys.modules[module.__name__] = module
            exec(compile(src, f"{rev}:ehss_rt/control/{stem}.py", "exec"), module.__dict__)
            setattr(package, stem, module)
            del pending[stem]
    init = show("ehss_rt/control/__init__.py").replace("ehss_rt.control", "_baseline_control")
    exec(compile(init, f"{rev}:ehss_rt/control/__init__.py", "exec"), package.__dict__)
    return package.make_controller  # type: ignore[no-any-return]


def _alternated(rev: str, rounds: int, xs: list[float], vs: list[float]) -> dict[str, Any]:
    theirs_factory = _baseline_factory(rev)
    out: dict[str, Any] = {"revision": rev, "rounds": rounds}
    for name, cfg in LAWS.items():
        runs: dict[str, list[dict[str, float]]] = {"this": [], "baseline": []}
        for r in range(rounds):
            order = (("this", make_controller), ("baseline", theirs_factory))
            for side, factory in order if r % 2 == 0 else order[::-1]:
                ctrl = factory(cfg, DT_S)
                ctrl.reset()
                runs[side].append(_per_call(ctrl.step, xs, vs))
        row: dict[str, float] = {}
        for key in ("median_us", "batch_mean_us"):
            ours = statistics.median(m[key] for m in runs["this"])
            theirs = statistics.median(m[key] for m in runs["baseline"])
            row.update({key: ours, f"baseline_{key}": theirs, f"ratio_{key}": ours / theirs})
        out[name] = row
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--baseline", help="git revision to compare with, in the same run")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    n = max(1000, args.steps)
    xs, vs = _signal(n)
    out: dict[str, Any] = {
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "machine": platform.machine(),
        "steps": n,
        "dt_s": DT_S,
        "baseline": {
            "timer_overhead": _timer_overhead(n),
            "empty_method": _per_call(_Empty().step, xs, vs),
        },
        "laws": {},
    }
    for name, cfg in LAWS.items():
        ctrl = make_controller(cfg, DT_S)
        ctrl.reset()
        out["laws"][name] = _per_call(ctrl.step, xs, vs)
        gaps = {}
        for periods in GAPS:
            ctrl.reset()
            gaps[str(periods)] = _after_gap(ctrl.step, xs, vs, periods)
        out["laws"][name]["after_gap_us"] = gaps
    if args.baseline:
        out["vs_baseline"] = _alternated(args.baseline, args.rounds, xs, vs)
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
