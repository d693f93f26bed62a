"""What the drivers' exception guard (ehss_rt.drivers.base.Driver) costs, printed as JSON.

Two measurements, each guarded beside unguarded in the same run, interleaved:

* ``calls``: ``read()`` and ``write()`` of a driver that does nothing (the guard alone) and
  of the simulated plant (whose read steps the model), called ``--calls`` times each,
  every call timed with perf_counter_ns (median, p99), and in batches of 1000 calls with one
  timer pair (``batch_mean_ns``, no timer overhead). "unguarded" calls the same methods with
  the guard peeled off (``__wrapped__``).
* ``loop``: the bench run (config/bench-sim.toml) on the virtual clock for ``--seconds``,
  ``--repeats`` times each way, ABAB; the loop's own TET median and p99 (us), and the read
  and write phases' medians from the recording.

Usage: python tools/bench_guard.py [--calls N] [--seconds S] [--repeats R]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import statistics
import sys
import tempfile
import time
from array import array
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from ehss_rt.drivers.base import Driver, PositionSample
from ehss_rt.drivers.sim import SimPlant

from ehss_rt.config import load_config


class Trivial(Driver):
    """A driver doing nothing: what remains is the call and the guard."""

    def __init__(self) -> None:
        self.sample = PositionSample()

    def read(self) -> PositionSample:
        return self.sample

    def write(self, volts: float) -> bool:
        return True


@contextlib.contextmanager
def unguarded(cls: type = SimPlant) -> Iterator[None]:
    """``cls``'s read/write without the guard, for the duration."""
    saved = {n: cls.__dict__[n] for n in ("read", "write")}
    try:
        for name, fn in saved.items():
            setattr(cls, name, fn.__wrapped__)
        yield
    finally:
        for name, fn in saved.items():
            setattr(cls, name, fn)


def _time_calls(call: Callable[[], Any], n: int) -> dict[str, float]:
    clock = time.perf_counter_ns
    dts = array("q", bytes(8 * n))
    for k in range(n):
        t0 = clock()
        call()
        dts[k] = clock() - t0
    s = sorted(dts)
    batch = 1000
    means = []
    for _ in range(max(1, n // batch)):
        t0 = clock()
        for _ in range(batch):
            call()
        means.append((clock() - t0) / batch)
    return {"median_ns": float(s[n // 2]), "p99_ns": float(s[int(0.99 * n)]),
            "batch_mean_ns": statistics.median(means)}


def bench_calls(n: int) -> dict[str, Any]:
    cfg = load_config(None, ["loop.clock=virtual"])
    plant = SimPlant(cfg["sensor"], cfg)
    plant.open()
    out: dict[str, Any] = {}
    for label, obj, method in (("trivial.read", Trivial(), "read"),
                               ("trivial.write", Trivial(), "write"),
                               ("sim.read", plant, "read"), ("sim.write", plant, "write")):
        rows: dict[str, list[dict[str, float]]] = {"guarded": [], "unguarded": []}
        for _ in range(3):  # ABAB: drift on a shared machine hits both alike
            for mode in ("guarded", "unguarded"):
                ctx = (unguarded(type(obj)) if mode == "unguarded"
                       else contextlib.nullcontext())
                with ctx:
                    fn = getattr(obj, method)
                    call = fn if method == "read" else (lambda fn=fn: fn(0.5))
                    rows[mode].append(_time_calls(call, n))
        res = {mode: {k: statistics.median(r[k] for r in runs) for k in runs[0]}
               for mode, runs in rows.items()}
        g, u = res["guarded"], res["unguarded"]
        res["guard_cost_ns"] = {"median": g["median_ns"] - u["median_ns"],
                                "batch_mean": g["batch_mean_ns"] - u["batch_mean_ns"]}
        res["ratio_median"] = g["median_ns"] / u["median_ns"] if u["median_ns"] else None
        out[label] = res
    return out


def bench_loop(seconds: float, repeats: int) -> dict[str, Any]:
    from ehss_rt.core.recorder import read_recording
    from ehss_rt.runner import run, timing_summary

    cfg = load_config(None, ["loop.clock=virtual", f"loop.duration_s={seconds}",
                             "controller.do.b0=0.0078"])
    runs: dict[str, list[dict[str, float]]] = {"guarded": [], "unguarded": []}
    with tempfile.TemporaryDirectory() as d:
        for i in range(repeats):
            for mode in ("guarded", "unguarded"):
                ctx = unguarded() if mode == "unguarded" else contextlib.nullcontext()
                rec = Path(d) / f"{mode}-{i}.ehrec"
                with ctx:
                    result = run(cfg, record_path=rec)
                t = timing_summary(result.stats)["tet_us"]
                header, data = read_recording(rec)
                cols = header["columns"]
                runs[mode].append({
                    "tet_p50_us": t["p50"], "tet_p99_us": t["p99"],
                    "read_p50_us": float(statistics.median(data[:, cols.index("read_us")])),
                    "write_p50_us": float(statistics.median(data[:, cols.index("write_us")])),
                })
    res: dict[str, Any] = {mode: {k: statistics.median(r[k] for r in rs) for k in rs[0]}
                           for mode, rs in runs.items()}
    res["tet_p50_ratio"] = res["guarded"]["tet_p50_us"] / res["unguarded"]["tet_p50_us"]
    res["note"] = ("TET from a 1 us histogram (upper bin edges): a difference under 1 us does "
                   "not show in tet_p50; read/write medians are exact")
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=100_000)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    out = {"python": platform.python_version(), "machine": platform.machine(),
           "calls": bench_calls(args.calls), "loop": bench_loop(args.seconds, args.repeats)}
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
