"""``ehss-rt latency``: the loop's own timing, with nothing in the cycle (like LinuxCNC's
latency-test), beside cyclictest at the same rate and priority when it is installed.

Two runs of the idle loop in one invocation, because they answer different questions:

* **sleep only** (``spin_us = 0``): clock_nanosleep's own wake-up against the deadline, the
  figure cyclictest measures; the only one compared with it.
* **with the spin** (``spin_us``, the loop's setting): the cycle-start jitter after the
  sleep-to-``spin_us``-early plus busy-wait, what the control loop sees; the spin's CPU cost
  (this thread's CPU time per cycle above the sleep-only run's); and the wakes past the
  deadline (the sleep overshot the whole spin window, so the spin could not help).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from typing import Any

from ehss_rt.core import rt
from ehss_rt.core.loop import Loop
from ehss_rt.core.recorder import NullRecorder
from ehss_rt.core.safety import Supervisor
from ehss_rt.drivers.base import OK, PositionSample
from ehss_rt.runner import percentile_from_hist, timing_summary


class _IdleIO:
    """Sensor, valve and controller that do nothing: only the loop's own cost remains."""

    s = velocity_est_mps = rho_hat = 0.0
    fault = None

    def __init__(self) -> None:
        self.sample = PositionSample()
        self.sample.set(0.1, 0, OK, "")

    def read(self) -> PositionSample:
        return self.sample

    def step(self, reference_m: float, position_m: float, velocity_mps: float,
             periods: int) -> float:
        return 0.0

    def reset(self) -> None:
        pass

    def write(self, volts: float) -> bool:
        return True

    def enable(self) -> None:
        pass

    def safe(self) -> None:
        pass


class _Zero:
    base_m = 0.0
    rate_mps = 0.0

    def at(self, t_s: float) -> float:
        return 0.1


SAFETY = {"u_max_v": 10.0, "position_min_m": 0.0, "position_max_m": 0.3, "velocity_max_mps": 0.0,
          "slew_v_per_s": 0.0, "stale_cycles": 5, "frozen_cycles": 0,
          "startup_healthy_cycles": 1, "startup_ramp_s": 0.0, "stop_ramp_s": 0.0, "tail_s": 0.0}


def _idle_run(rate_hz: float, seconds: float, spin_us: float) -> dict[str, Any]:
    """The idle loop on the real clock: its timing, wakes past the deadline, CPU time."""
    io = _IdleIO()
    dt = 1.0 / rate_hz
    clock = rt.RealClock(int(spin_us * 1000))
    loop = Loop(clock=clock, sensor=io, valve=io, controller=io,
                reference=_Zero(), supervisor=Supervisor(SAFETY, dt, io), recorder=NullRecorder(),
                rate_hz=rate_hz, duration_s=seconds, relative_reference=False,
                overrun_startup_cycles=1 << 30, overrun_max_consecutive=1 << 30,
                overrun_max_total=1 << 30)
    cpu0_s = time.thread_time()
    stats = loop.run()
    cpu_s = time.thread_time() - cpu0_s
    hist = stats.wake_hist
    return {"spin_us": spin_us, "cycles": stats.cycles, "missed_cycles": stats.skipped,
            "overruns": stats.overruns, **timing_summary(stats),
            "wakes_past_deadline": clock.past_deadline,
            "cpu_us_per_cycle": cpu_s * 1e6 / max(stats.cycles, 1),
            "histogram_us": {str(i): c for i, c in enumerate(hist) if c}}


def measure(rate_hz: float, seconds: float, priority: int, spin_us: float,
            dma_latency: bool = True, with_cyclictest: bool = True) -> dict[str, Any]:
    status = rt.setup(priority, -1, True, True, dma_latency)
    try:
        sleep = _idle_run(rate_hz, seconds, 0.0)
        spin = _idle_run(rate_hz, seconds, spin_us)
    finally:
        rt.restore(status)
    out: dict[str, Any] = {
        "rate_hz": rate_hz, "seconds": seconds, "rt_status": status.as_dict(),
        # the sleep's own wake-up (spin_us = 0): the figure beside cyclictest's
        "cycles": sleep["cycles"], "missed_cycles": sleep["missed_cycles"],
        "overruns": sleep["overruns"], "wake_latency_us": sleep["wake_latency_us"],
        "histogram_us": sleep["histogram_us"], "sleep_only": sleep,
        # what the loop sees with its spin: cycle-start jitter, the spin's CPU, late wakes
        "with_spin": spin,
        "cycle_start_jitter_us": spin["wake_latency_us"],
        "spin_cpu_us_per_cycle": spin["cpu_us_per_cycle"] - sleep["cpu_us_per_cycle"],
        "wakes_past_deadline": spin["wakes_past_deadline"],
    }
    # cyclictest holds /dev/cpu_dma_latency at 0 itself unless told otherwise (--laptop).
    out["cyclictest"] = cyclictest(rate_hz, seconds, priority) if with_cyclictest else {
        "available": False, "skipped": True}
    ct = out["cyclictest"]
    if ct.get("p99") and out["wake_latency_us"]["p99"] == out["wake_latency_us"]["p99"]:
        out["ratio_p99_sleep_to_cyclictest"] = out["wake_latency_us"]["p99"] / ct["p99"]
    return out


def cyclictest(rate_hz: float, seconds: float, priority: int) -> dict[str, Any]:
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"available": False}
    interval_us = int(round(1e6 / rate_hz))
    loops = int(seconds * rate_hz)
    cmd = [exe, "-q", "-m", "-t1", f"-i{interval_us}", f"-l{loops}", "-h20000"]
    if priority > 0:
        cmd.append(f"-p{priority}")
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds * 3 + 30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return {"available": True, "error": str(exc)}
    hist = [0] * 20001
    for line in proc.stdout.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)", line)
        if m:
            hist[min(int(m.group(1)), 20000)] += int(m.group(2))
    m = re.search(r"# Max Latencies:\s+(\d+)", proc.stdout)
    if sum(hist) == 0:
        return {"available": True, "error": (proc.stderr or proc.stdout).strip()[-300:]}
    return {"available": True, "command": " ".join(cmd),
            "p50": percentile_from_hist(hist, 0.5), "p99": percentile_from_hist(hist, 0.99),
            "p999": percentile_from_hist(hist, 0.999),
            "max": float(m.group(1)) if m else None, "cycles": sum(hist)}


def format_latency(out: dict[str, Any]) -> str:
    w = out["wake_latency_us"]
    spin = out["with_spin"]
    lines = [f"ehss-rt latency: {out['rate_hz']:.0f} Hz, two runs of {out['seconds']:.0f} s: "
             f"sleep only {out['cycles']} cycles ({out['missed_cycles']} missed, "
             f"{out['overruns']} overruns); spin {spin['spin_us']:.0f} us {spin['cycles']} "
             f"cycles ({spin['missed_cycles']} missed, {spin['overruns']} overruns)",
             "  real-time setup: " + ", ".join(f"{k} {v}" for k, v in out["rt_status"].items()),
             "",
             f"  {'sleep wake-up [us]':<22}{'ehss-rt':>10}{'cyclictest':>12}{'ratio':>8}"]
    ct = out["cyclictest"]
    for key, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        ours = w[key]
        theirs = ct.get(key) if ct.get("available") else None
        ratio = f"{ours / theirs:8.2f}" if theirs else f"{'-':>8}"
        shown = theirs if theirs is not None else float("nan")
        lines.append(f"  {name:<22}{ours:10.1f}{shown:12.1f}{ratio}")
    if ct.get("skipped"):
        pass
    elif not ct.get("available"):
        lines.append("  (cyclictest not installed: apt-get install rt-tests)")
    elif ct.get("error"):
        lines.append(f"  cyclictest failed: {ct['error']}")
    j = out["cycle_start_jitter_us"]
    lines += ["", f"  with the {spin['spin_us']:.0f} us spin: cycle-start jitter p50 "
              f"{j['p50']:.1f} / p99 {j['p99']:.1f} / max {j['max']:.1f} us; the spin costs "
              f"{out['spin_cpu_us_per_cycle']:.1f} us of CPU per cycle; "
              f"{out['wakes_past_deadline']} of {spin['cycles']} wakes past the deadline"]
    lines.append("")
    lines.append("  sleep wake-up histogram (us: cycles)")
    hist = out["histogram_us"]
    peak = max(hist.values()) if hist else 1
    for us, count in list(hist.items())[:40]:
        bar = "#" * max(1, int(40 * count / peak))
        lines.append(f"  {int(us):6d} {count:8d} {bar}")
    if len(hist) > 40:
        lines.append(f"  ... {len(hist) - 40} more bins up to {list(hist)[-1]} us")
    return "\n".join(lines)
