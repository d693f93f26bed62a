"""Shared by the serial and CAN HIL tests: a real plant server process, its drivers, a clock."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ehss_rt.drivers.base import FAULT, OK
from stall_meter import STALL_S, StallMeter, StallRetry

from ehss_rt import drivers
from ehss_rt.config import load_config
from ehss_rt.hil.launch import ServerProcess, start_server

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config"
REASONS: list[str] = []  # every non-OK reason read_until saw, for assertion messages


@contextmanager
def plant_server(config: str, sets: tuple[str, ...] = (), fault: str | None = None,
                 received: Path | None = None) -> Iterator[tuple[ServerProcess, dict[str, Any]]]:
    """The server of ``config`` as a child process (the runner's own launcher) and the run
    config with "@hil" replaced by its endpoint."""
    cfg = load_config(CONFIG / config, sets)
    extra = [a for s in sets for a in ("--set", s)]
    if fault:
        extra += ["--fault", fault]
    if received is not None:
        extra += ["--received", str(received)]
    server, live = start_server(cfg, extra)
    try:
        yield server, live
    finally:
        server.stop()


def sensor_of(live: dict[str, Any]) -> Any:
    cls = drivers.load("sensor", live["sensor"]["driver"])
    return cls(live["sensor"], live)


def transport_of(live: dict[str, Any]) -> Any:
    from ehss_rt.drivers.atos_dhzo import load_transport

    name = live["valve"]["transport"]
    return load_transport(name)(live["valve"][name], live)


def read_until(sensor: Any, done: Callable[[Any], bool], seconds: float,
               each: Callable[[], None] | None = None) -> tuple[Any, dict[int, int]]:
    """Read at ~1 kHz until ``done(sample)`` or ``seconds``; the sample and status counts."""
    counts = {OK: 0, 1: 0, FAULT: 0}
    deadline = time.monotonic() + seconds
    sample = sensor.read()
    while time.monotonic() < deadline:
        sample = sensor.read()
        counts[sample.status] += 1
        if sample.status != OK:
            REASONS.append(sample.reason)
        if each is not None:
            each()
        if done(sample):
            break
        time.sleep(0.001)
    return sample, counts


def run_cli_json(*args: str, cwd: Path, timeout: float = 120.0) -> dict[str, Any]:
    proc = subprocess.run([sys.executable, "-m", "ehss_rt.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"ehss-rt {' '.join(args)} -> {proc.returncode}\n{proc.stderr[-3000:]}"
    summary: dict[str, Any] = json.loads(lines[-1])
    summary["_returncode"] = proc.returncode
    return summary


_BENCH: dict[float, tuple[Any, Any]] = {}

# The bound on how far a HIL run may stray from the in-process bench, at the same instant
# after enable: the paper's own tolerance for "the load is where it was sent", the 2 % band of
# its 0.1 m step (the settling criterion of its Section 6). The I/O path adds quantisation
# (11 um at most: Modbus TCP, 27648 counts over the 0.3 m stroke), a sample up to one
# period old and timing jitter; none of those may move the load by what the paper would call
# a different position. Measured: 0.3 mm (Modbus TCP) to 1.3 mm (serial, 180 periods skipped
# at load average 9); STA alone against STA+DO differ by 9.5 mm, so the band tells them apart.
TRAJECTORY_BAND_M = 0.02 * 0.1


def _error_since_enable(recording: Path) -> tuple[Any, Any]:
    """(t since enable [s], position error [m]) from a recording."""
    import numpy as np

    from ehss_rt.core.recorder import read_recording

    header, data = read_recording(recording)
    col = {name: data[:, i] for i, name in enumerate(header["columns"])}
    live = np.flatnonzero(~np.isnan(col["reference_m"]))  # no reference before enable
    assert live.size, f"{recording}: the valve was never enabled"
    first = int(live[0])
    t = col["t_s"][first:] - col["t_s"][first]
    return t, col["position_m"][first:] - col["reference_m"][first:]


def bench_error(rate_hz: float, cwd: Path) -> tuple[Any, Any]:
    """The in-process bench run of the same scenario at ``rate_hz`` (virtual clock: the same
    plant and controller, only faster), as (t since enable, error); once per rate."""
    if rate_hz not in _BENCH:
        path = cwd / f"bench-{rate_hz:g}.ehrec"
        summary = run_cli_json("run", str(CONFIG / "bench-sim.toml"), "--duration", "10",
                               "--clock", "virtual", "--json", "--no-plot", "--record",
                               str(path), "--set", f"loop.rate_hz={rate_hz}", cwd=cwd)
        assert summary["trip"] is None
        _BENCH[rate_hz] = _error_since_enable(path)
    return _BENCH[rate_hz]


def gap_to_bench(recording: Path, rate_hz: float, cwd: Path) -> tuple[float, float, float]:
    """Largest |e_hil(t) - e_bench(t)| over the instants both runs cover, when it happened,
    and how far (in s after enable) the HIL run got."""
    import numpy as np

    t_hil, e_hil = _error_since_enable(recording)
    t_ref, e_ref = bench_error(rate_hz, cwd)
    upto = min(t_hil[-1], t_ref[-1])
    keep = t_hil <= upto
    gap = np.abs(e_hil[keep] - np.interp(t_hil[keep], t_ref, e_ref))
    worst = int(np.argmax(gap))
    return float(gap[worst]), float(t_hil[keep][worst]), float(t_hil[-1])


# Trips that a stalled machine can cause by itself (a shared 2-core VM stops everything for
# 50-150 ms now and then): no fresh sample, overruns, or a request to the local server that
# timed out (100 ms on loopback or a pty is a stalled machine, not a slow device). A run that
# ends in one is retried only when a separate process measured the stall (tests/stall_meter).
ENVIRONMENT_TRIPS = ("sensor_stale", "overrun")


def is_environment_trip(trip: dict[str, Any] | None) -> bool:
    if trip is None:
        return False
    return trip["kind"] in ENVIRONMENT_TRIPS or (
        trip["kind"] in ("sensor_fault", "valve_fault") and "timeout" in trip["detail"])


def closed_loop_run(config: str, received: Path, cwd: Path, record: Path) -> dict[str, Any]:
    """``ehss-rt run CONFIG --duration 10 --json``, the server logging what it received and
    the loop recording to ``record``."""
    received.unlink(missing_ok=True)
    return run_cli_json("run", str(CONFIG / config), "--duration", "10", "--json", "--no-plot",
                        "--set", f'hil.args=["--received", "{received}"]',
                        "--set", "loop.overrun_max_consecutive=1000000",
                        "--set", "loop.overrun_max_total=1000000", "--record", str(record),
                        cwd=cwd)


def follows_the_bench(config: str, cwd: Path) -> tuple[dict[str, Any], Path]:
    """The closed loop through ``ehss-rt run CONFIG`` must track the in-process bench to
    within TRAJECTORY_BAND_M at every matching instant of its 10 s. A run that tripped on a
    stalled machine, or strayed while it stalled (skipped periods), is run again, at most
    three runs in all, only when the stall meter (a separate process) measured a stall
    during it; every retry is reported as a StallRetry warning; the last run is judged."""
    rate_hz = load_config(CONFIG / config)["loop"]["rate_hz"]
    history = []
    for attempt in (1, 2, 3):
        rx, rec = cwd / f"rx{attempt}.csv", cwd / f"run{attempt}.ehrec"
        t0_s = time.monotonic()
        with StallMeter() as meter:
            summary = closed_loop_run(config, rx, cwd, rec)
        stall = meter.stall_in(t0_s, time.monotonic(), at_least_s=STALL_S)
        trip = summary["trip"]
        if trip is None:
            gap, at_s, covered_s = gap_to_bench(rec, rate_hz, cwd)
            history.append((attempt, None, summary["skipped"], round(gap * 1e3, 3), stall))
            if gap <= TRAJECTORY_BAND_M or summary["skipped"] == 0:
                break
        else:
            history.append((attempt, trip["kind"], summary["skipped"], None, stall))
            if not is_environment_trip(trip):
                break
        if stall is None or attempt == 3:
            break
        warnings.warn(StallRetry(f"{config}: closed-loop run {attempt} run again ("
                                 f"{history[-1]}) while {stall}"), stacklevel=2)
    assert trip is None, (trip, history)
    assert summary["_returncode"] == 0
    # The run covered the 10 s less start-up (the sensor gate, 10 cycles) and the tail.
    assert covered_s > 9.0, covered_s
    assert gap <= TRAJECTORY_BAND_M, (f"{gap * 1e3:.2f} mm from the bench at t = {at_s:.2f} s",
                                      history)
    return summary, rx
