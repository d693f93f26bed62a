"""Shared by the serial and CAN HIL tests: a real plant server process, its drivers, a clock."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ehss_rt.drivers.base import FAULT, OK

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


def received_rows(path: Path) -> list[tuple[float, float, int]]:
    rows = []
    for line in path.read_text().splitlines():
        t, v, e = line.split(",")
        rows.append((float(t), float(v), int(e)))
    return rows


_BENCH: dict[str, float] = {}


def bench_final_error(cwd: Path) -> float:
    """|final error| of the in-process bench run of the same scenario (10 s), computed once
    per session; the virtual clock gives the same plant and controller, only faster."""
    if "final" not in _BENCH:
        summary = run_cli_json("run", str(CONFIG / "bench-sim.toml"), "--duration", "10",
                               "--clock", "virtual", "--json", "--no-plot", cwd=cwd)
        assert summary["trip"] is None
        _BENCH["final"] = abs(summary["final_error_m"])
    return _BENCH["final"]


# Trips that say the machine stalled (every process on it), not that the I/O path failed: a
# shared 2-core VM stops everything for 50-150 ms now and then. One retry for those only.
ENVIRONMENT_TRIPS = ("sensor_stale", "overrun")


def closed_loop_run(config: str, received: Path, cwd: Path) -> dict[str, Any]:
    """``ehss-rt run CONFIG --duration 10 --json`` with the server logging what it received;
    run once more if the first run's trip was a machine stall (reported in the result)."""
    args = ("run", str(CONFIG / config), "--duration", "10", "--json", "--no-plot", "--set",
            f'hil.args=["--received", "{received}"]',
            "--set", "loop.overrun_max_consecutive=1000000",
            "--set", "loop.overrun_max_total=1000000")
    summary = run_cli_json(*args, cwd=cwd)
    trip = summary["trip"]
    if trip is not None and trip["kind"] in ENVIRONMENT_TRIPS:
        received.unlink(missing_ok=True)
        first = trip
        summary = run_cli_json(*args, cwd=cwd)
        summary["_retried_after"] = first
    return summary
