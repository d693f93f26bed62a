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

CONFIG = Path(__file__).resolve().parents[2] / "config"
Cli = Callable[..., subprocess.CompletedProcess[str]]


# These tests are about the I/O path: a loaded machine's overruns must not end them first.
LENIENT_OVERRUNS = ("--set", "loop.overrun_max_consecutive=1000000",
                    "--set", "loop.overrun_max_total=1000000")


def _summary(proc: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no JSON summary (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return json.loads(lines[-1])


def _received(path: Path) -> list[tuple[float, float, bool]]:
    rows = []
    for line in path.read_text().splitlines():
        t, v, en = line.split(",")
        rows.append((float(t), float(v), en.strip() == "1"))
    return rows


def _in_process_final_error(cli: Cli, rate_hz: float) -> float:
    """The bench scenario on the in-process plant at the HIL config's rate (virtual clock)."""
    proc = cli("run", str(CONFIG / "bench-sim.toml"), "--duration", "10", "--clock",
               "virtual", "--json", "--no-plot", "--set", f"loop.rate_hz={rate_hz}",
               check=True)
    return abs(_summary(proc)["final_error_m"])


# tcp-fc23: one FC 23 request per cycle, at 1 kHz (config/hil-modbus-tcp-fc23.toml)
@pytest.mark.parametrize("mode", ["tcp", "rtu", "tcp-fc23"])
def test_closed_loop_settles_like_the_bench(mode: str, cli: Cli, tmp_path: Path) -> None:
    config = CONFIG / f"hil-modbus-{mode}.toml"
    # (the files as written: the test compares scenarios, the CLI does the validating)
    cfg = tomllib.loads(config.read_text())
    bench = tomllib.loads((CONFIG / "bench-sim.toml").read_text())
    for section in ("plant", "disturbance", "reference", "controller"):
        assert cfg[section] == bench[section], section  # the bench's scenario, rate aside
    reference = _in_process_final_error(cli, cfg["loop"]["rate_hz"])

    rx = tmp_path / "received.csv"
    proc = cli("run", str(config), "--duration", "10", "--json", "--no-plot",
               "--set", f'hil.args=["--received", "{rx}"]', *LENIENT_OVERRUNS, timeout=120.0)
    summary = _summary(proc)
    assert summary["trip"] is None, summary["trip"]
    assert proc.returncode == 0, proc.stderr
    assert summary["cycles"] > 0.9 * summary["cycles_planned"]
    final = abs(summary["final_error_m"])
    assert final <= 2.0 * reference, (final, reference)
    # the step was followed: the load moved most of the way towards the 0.1 m step
    assert final < 0.5 * cfg["reference"]["amplitude_m"]

    rows = _received(rx)
    lsb = 20.0 / 65535 * 1.01
    first_enable = next(i for i, r in enumerate(rows) if r[2])
    assert all(abs(v) <= lsb for _, v, _ in rows[:first_enable + 1])  # centre before enable
    assert any(abs(v) > 0.1 for _, v, en in rows if en)  # it did drive the valve
    last = rows[-1]
    assert abs(last[1]) <= lsb and last[2] is False  # 0 V and disabled at the end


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
    rows = _received(rx)
    assert any(abs(v) > 0.1 for _, v, en in rows if en)
    assert rows[-1][1] == 0.0 and rows[-1][2] is False  # the watchdog's safe state
