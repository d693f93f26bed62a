"""Closed loop over Modbus TCP and Modbus RTU: ``ehss-rt run config/hil-modbus-*.toml`` as a
user runs it -- the runner starts the plant server as a child process, the controller talks
to it through the real drivers -- compared with the same scenario on the in-process plant."""

from __future__ import annotations

import json
import subprocess
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pty_hil import follows_the_bench
from received_csv import read_received

CONFIG = Path(__file__).resolve().parents[2] / "config"
Cli = Callable[..., subprocess.CompletedProcess[str]]


# These tests are about the I/O path: a loaded machine's overruns must not end them first.
LENIENT_OVERRUNS = ("--set", "loop.overrun_max_consecutive=1000000",
                    "--set", "loop.overrun_max_total=1000000")


def _summary(proc: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no JSON summary (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return json.loads(lines[-1])


# tcp-fc23: one FC 23 request per cycle, at 1 kHz (config/hil-modbus-tcp-fc23.toml)
@pytest.mark.parametrize("mode", ["tcp", "rtu", "tcp-fc23"])
def test_closed_loop_follows_the_bench(mode: str, tmp_path: Path) -> None:
    config = CONFIG / f"hil-modbus-{mode}.toml"
    # (the files as written: the test compares scenarios, the CLI does the validating)
    cfg = tomllib.loads(config.read_text())
    bench = tomllib.loads((CONFIG / "bench-sim.toml").read_text())
    for section in ("plant", "disturbance", "reference", "controller"):
        assert cfg[section] == bench[section], section  # the bench's scenario, rate aside
    summary, rx = follows_the_bench(config.name, tmp_path)  # 10 s within 2 mm of the bench's
    # the path sustains the config's rate: at most 10 % of the periods skipped
    assert summary["cycles"] > 0.9 * summary["cycles_planned"], summary["cycles"]

    rows = read_received(rx)
    # One LSB of the AO's 16-bit register over +-10 V, 1 % for the float formatting.
    lsb = 20.0 / 65535 * 1.01
    first_enable = next(i for i, r in enumerate(rows) if r.enabled)
    assert all(abs(r.volts) <= lsb for r in rows[:first_enable + 1])  # centre before enable
    assert any(abs(r.volts) > 0.1 for r in rows if r.enabled)  # it did drive the valve
    assert abs(rows[-1].volts) <= lsb and not rows[-1].enabled  # 0 V and disabled at the end


def test_line_cut_trips_and_the_module_centres_the_valve(cli: Cli, tmp_path: Path) -> None:
    """The server stops answering (and stops hearing) 2 s in: the loop trips on the sensor
    timeout; its own safe() cannot reach the module, so the module's watchdog must centre
    and disable the valve."""
    rx = tmp_path / "received.csv"
    # A 200 ms watchdog and a 1 s tail: the module's watchdog runs out well before the run
    # ends and the server is stopped.
    proc = cli("run", str(CONFIG / "hil-modbus-tcp.toml"), "--duration", "6", "--json",
               "--no-plot", "--set", f'hil.args=["--received", "{rx}", "--fault", "stop@2"]',
               "--set", "valve.modbus.watchdog.timeout_ms=200", "--set", "safety.tail_s=1.0",
               *LENIENT_OVERRUNS, timeout=120.0)
    summary = _summary(proc)
    # Read and write share the line: whichever request of the cycle the cut lands before
    # times out first, the sensor's (exit 4) or the valve's (exit 5).
    assert summary["trip"] is not None
    assert summary["trip"]["kind"] in ("sensor_fault", "valve_fault"), summary["trip"]
    assert "timeout" in summary["trip"]["detail"]
    assert summary["trip"]["exit_code"] == {"sensor_fault": 4,
                                            "valve_fault": 5}[summary["trip"]["kind"]]
    # ... and the software's safe() was not confirmed: the run says so, exit 8
    # (docs/safety-contract.md), even though the watchdog did centre the valve.
    assert summary["valve_safe_confirmed"] is False and "timeout" in summary["valve_safe_reason"]
    assert proc.returncode == 8 and "hardware e-stop" in proc.stderr
    rows = read_received(rx)
    assert any(abs(r.volts) > 0.1 for r in rows if r.enabled)
    assert rows[-1].volts == 0.0 and not rows[-1].enabled  # the watchdog's safe state
