"""Benchmark the run recorder: append cost, and per-cycle time of a synthetic control loop with
recording off, on (writer process), and with a writer thread for comparison.

Each cycle does ~busy_us of pure-Python work, then appends a 24-column row the way
ehss_rt.core.loop does (24 positional floats). Cycles run back to back on a virtual 1 kHz
schedule (``--paced`` sleeps to real 1 ms deadlines instead). Modes are interleaved in
rounds, each round opening a fresh recorder, so drift of the machine's load hits all modes
alike; "off_b" is a second "off" whose ratio to "off" shows the noise floor. Prints one JSON
object; the project's requirement is p99_ratio_on_off <= 1.10.

    .venv/bin/python tools/bench_recorder.py [--cycles 20000] [--busy-us 30] [--cpu 1]
                                             [--fifo 50] [--paced]
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import statistics
import struct
import sys
import tempfile
import threading
import time
from array import array
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ehss_rt.core.recorder import NullRecorder, Recorder, encode_header

NCOLS = 24
COLUMNS = [f"c{i}" for i in range(NCOLS)]


class ThreadRecorder:
    """The design the recorder avoids: a writer thread in the loop's process. The loop only
    appends tuples to a deque; the thread packs and writes every 20 ms -- and needs the GIL
    for the packing, which it takes from the loop."""

    def __init__(self, path: Path, columns: list[str], header: dict[str, Any]) -> None:
        self.path, self.columns, self.header = path, columns, header
        self.rows_appended = self.overflows = 0
        self._queue: collections.deque[tuple[float, ...]] = collections.deque()
        self._stop = threading.Event()
        self._struct = struct.Struct(f"<{len(columns)}d")
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._fd = -1
        self.append: Callable[..., None] = self._append

    def _append(self, *values: float) -> None:
        self._queue.append(values)

    def open(self) -> ThreadRecorder:
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.write(self._fd, encode_header(self.columns, self.header))
        self._thread.start()
        return self

    def _drain(self) -> None:
        q, pack, rows = self._queue, self._struct.pack, []
        while q:
            rows.append(pack(*q.popleft()))
        if rows:
            os.write(self._fd, b"".join(rows))
            self.rows_appended += len(rows)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self._drain()

    def close(self) -> int:
        self._stop.set()
        self._thread.join()
        self._drain()
        os.close(self._fd)
        return self.rows_appended


def make_work(busy_us: float) -> tuple[Callable[[int], float], int]:
    def work(k: int, n: int) -> float:
        acc, x, sin = 0.0, k * 1e-3, math.sin
        for i in range(n):
            acc += sin(x + i) * 0.5
        return acc

    def per_call(n: int) -> float:  # fastest of several tries: other load only adds time
        best = math.inf
        for _ in range(7):
            t = time.perf_counter()
            for k in range(100):
                work(k, n)
            best = min(best, (time.perf_counter() - t) / 100)
        return best

    n = max(1, int(100 * busy_us * 1e-6 / per_call(100)))
    n = max(1, int(n * busy_us * 1e-6 / per_call(n)))
    return (lambda k: work(k, n)), n


def run_cycles(append: Callable[..., None], work: Callable[[int], float], k0: int, n: int,
               tets: array, cpu_tets: array, paced: bool) -> None:
    perf, cpu = time.perf_counter_ns, time.thread_time_ns
    next_ns = perf()
    for k in range(k0, k0 + n):
        if paced:
            next_ns += 1_000_000
            delay = next_ns - perf()
            if delay > 0:
                time.sleep(delay * 1e-9)
        c0 = cpu()
        t0 = perf()
        t_s = k * 1e-3
        a = work(k)
        b, c = a * 0.5, a - t_s
        append(t_s, k, a, b, c, a * 0.1, b * 0.2, c * 0.3, a + 1.0, b + 2.0, c + 3.0, 4.0,
               5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 0, 1, 2, 3, 4)
        t1 = perf()
        c1 = cpu()
        tets.append(t1 - t0)
        cpu_tets.append(c1 - c0)


def pct(sorted_us: list[float], q: float) -> float:
    return sorted_us[min(len(sorted_us) - 1, int(q * len(sorted_us)))]


def summarize(tets: array) -> dict[str, float]:
    us = sorted(t * 1e-3 for t in tets)
    return {"p50_us": round(pct(us, 0.50), 2), "p99_us": round(pct(us, 0.99), 2),
            "p999_us": round(pct(us, 0.999), 2), "max_us": round(us[-1], 2),
            "mean_us": round(statistics.fmean(us), 2)}


def bench_append(tmp: Path) -> dict[str, Any]:
    """ns per call, batches of 5000 (well inside the ring) with pauses for the writer."""
    vals = tuple(float(i) * 1.1 for i in range(NCOLS))
    rec = Recorder(tmp / "append.rec", COLUMNS, {}).open()
    generic = Recorder.append.__get__(rec)  # the *values method, bypassing the compiled one
    pack_into, ring = rec._struct.pack_into, bytearray(rec.row_bytes)
    thread_rec = ThreadRecorder(tmp / "append_thread.rec", COLUMNS, {}).open()

    def bare(*v: float) -> None:
        pack_into(ring, 0, *v)

    variants: dict[str, Callable[..., None]] = {
        "recorder_append": rec.append, "recorder_appender_local": rec.appender(),
        "recorder_generic_star_method": generic, "null_recorder_append": NullRecorder().append,
        "thread_deque_append": thread_rec.append, "bare_pack_into_star_wrapper": bare,
    }
    src = ("def timed(f, n, perf):\n    t = perf()\n    for _ in range(n):\n"
           "        f(" + ", ".join(f"{v!r}" for v in vals) + ")\n    return perf() - t\n")
    ns: dict[str, Any] = {}
    exec(src, ns)  # literal positional args, as in the loop, not f(*vals)
    timed = ns["timed"]
    out: dict[str, Any] = {}
    batch, results = 5000, {name: [] for name in variants}
    for _ in range(20):
        for name, f in variants.items():
            results[name].append(timed(f, batch, time.perf_counter_ns) / batch)
            time.sleep(0.03)
    for name, per in results.items():
        out[name] = {"min_ns": round(min(per)), "median_ns": round(statistics.median(per))}
    out["empty_loop_ns"] = round(min(timed(lambda *v: None, batch, time.perf_counter_ns) / batch
                                     for _ in range(20)))
    out["recorder_overflows"] = rec.overflows
    rec.close()
    thread_rec.close()
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cycles", type=int, default=20000, help="cycles per mode")
    p.add_argument("--busy-us", type=float, default=30.0, help="work per cycle")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--cpu", type=int, default=-1, help="pin the loop to this CPU")
    p.add_argument("--paced", action="store_true", help="sleep to real 1 ms deadlines")
    p.add_argument("--fifo", type=int, default=0, metavar="PRIO",
                   help="run the loop SCHED_FIFO (the writer process demotes itself)")
    a = p.parse_args()
    if a.cpu >= 0:
        os.sched_setaffinity(0, {a.cpu})
    if a.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(a.fifo))
    work, iterations = make_work(a.busy_us)
    per_round = a.cycles // a.rounds
    # off_b is a second "off": off vs off_b shows how much of any ratio is just noise.
    modes = ["off", "on", "thread", "off_b"]
    tets = {m: array("q") for m in modes}
    cpu_tets = {m: array("q") for m in modes}
    rows = {m: 0 for m in modes}
    overflows = 0
    with tempfile.TemporaryDirectory(prefix="bench_recorder_") as d:
        tmp = Path(d)
        append_cost = bench_append(tmp)
        run_cycles(NullRecorder().append, work, 0, 1000, array("q"), array("q"),
                   a.paced)  # warm-up
        for r in range(a.rounds):
            for m in modes[r % len(modes):] + modes[:r % len(modes)]:
                path = tmp / f"{m}.rec"
                path.unlink(missing_ok=True)
                rec: Any
                if m in ("off", "off_b"):
                    rec = NullRecorder()
                elif m == "on":
                    rec = Recorder(path, COLUMNS, {"bench": True})
                else:
                    rec = ThreadRecorder(path, COLUMNS, {})
                rec.open()
                run_cycles(rec.append, work, r * per_round, per_round, tets[m], cpu_tets[m],
                           a.paced)
                rows[m] += rec.close()
                overflows += rec.overflows
    wall = {m: summarize(tets[m]) for m in modes}
    cpu = {m: summarize(cpu_tets[m]) for m in modes}

    def ratios(s: dict[str, dict[str, float]], key: str) -> dict[str, float]:
        return {f"{m}/off": round(s[m][key] / s["off"][key], 3) for m in ("on", "thread", "off_b")}

    result = {
        "python": sys.version.split()[0], "cpus": os.cpu_count(),
        "loop_cpu": a.cpu if a.cpu >= 0 else None, "loop_fifo_priority": a.fifo or None,
        "paced": a.paced, "cycles_per_mode": per_round * a.rounds, "busy_us": a.busy_us,
        "work_iterations": iterations, "append_ns": append_cost,
        "cycle_time": wall, "p99_ratio_on_off": ratios(wall, "p99_us")["on/off"],
        "p99_ratios": ratios(wall, "p99_us"), "max_ratios": ratios(wall, "max_us"),
        # What recording adds to a typical cycle: ~append_ns when caches are warm, more when
        # the loop sleeps between cycles (--paced) and comes back to cold caches.
        "p50_delta_us": {f"{m}-off": round(wall[m]["p50_us"] - wall["off"]["p50_us"], 2)
                         for m in ("on", "thread", "off_b")},
        # Thread CPU time leaves out preemption by other processes (the noise of a shared
        # machine) but also GIL waits, so it shows recording's own cost, not the thread's.
        "cycle_cpu_time": cpu, "cpu_p99_ratios": ratios(cpu, "p99_us"),
        "rows_written": rows, "recorder_overflows": overflows,
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
