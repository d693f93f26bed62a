"""The auxiliary channels through the HIL Modbus TCP server: the plant's pressures, supply,
spool and temperature published on input registers (one holding float), read by the real
driver, recorded with their units."""

from __future__ import annotations

import json
import math
import subprocess
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ehss_rt.core.recorder import read_recording

CONFIG = Path(__file__).resolve().parents[2] / "config"
Cli = Callable[..., subprocess.CompletedProcess[str]]
SPAN = 27648  # counts over 4..20 mA / 0..10 V, the HIL coupler's analog inputs
P_RANGE_PA = 50e5
CHANNELS = (
    f'[{{name="p1_pa", address=2, input="current", raw_lo=0, raw_hi={SPAN}, value_lo=0.0, '
    f'value_hi={P_RANGE_PA}}}, '
    f'{{name="p2_pa", address=3, input="current", raw_lo=0, raw_hi={SPAN}, value_lo=0.0, '
    f'value_hi={P_RANGE_PA}}}, '
    '{name="ps_pa", table="holding", address=20, format="float32"}, '
    f'{{name="oil_temp_c", address=4, input="voltage", raw_lo=0, raw_hi={SPAN}, '
    'value_lo=-20.0, value_hi=120.0}, '
    f'{{name="spool_v", address=5, raw_lo=-{SPAN}, raw_hi={SPAN}, value_lo=-10.0, '
    'value_hi=10.0}]')


def test_hil_modbus_tcp_records_the_plants_pressures(cli: Cli, tmp_path: Path) -> None:
    proc = cli("run", str(CONFIG / "hil-modbus-tcp.toml"), "--duration", "1.5", "--no-plot",
               "--record", "h.ehrec", "--json", "--set", f"sensor.aux={CHANNELS}",
               "--set", "safety.pressure_max_pa=40e5",
               "--set", "loop.overrun_max_consecutive=1000000",
               "--set", "loop.overrun_max_total=1000000")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("{")][-1])
    assert summary["trip"] is None
    header, data = read_recording(tmp_path / "h.ehrec")
    col = {n: data[:, i] for i, n in enumerate(header["columns"])}
    assert header["units"]["p1_pa"] == "Pa" and header["units"]["oil_temp_c"] == "degC"
    assert np.all(col["aux_status"] == 0.0)
    plant = tomllib.loads((CONFIG / "plant-paper.toml").read_text())
    a1 = math.pi / 4 * plant["bore"] ** 2
    a2 = math.pi / 4 * (plant["bore"] ** 2 - plant["rod"] ** 2)
    # Before enable the spool is centred and the load at rest in the plant's initial state:
    # p2 = 0.5 p_s, A1 p1 = A2 p2, within one count of the 16-bit input (+ rounding).
    lsb = P_RANGE_PA / SPAN
    rest = col["state"] == 0
    assert rest.sum() >= 5
    assert np.all(np.abs(col["p2_pa"][rest] - 0.5 * plant["p_s"]) <= lsb)
    assert np.all(np.abs(col["p1_pa"][rest] - a2 / a1 * 0.5 * plant["p_s"]) <= lsb)
    assert np.all(col["ps_pa"] == plant["p_s"])  # float32 holds 3e6 exactly
    assert np.all(np.abs(col["oil_temp_c"] - 40.0) <= 140.0 / SPAN)
    assert np.all(np.abs(col["spool_v"][rest]) <= 20.0 / (2 * SPAN))
    # once enabled the valve moves the spool and the load: the chambers change
    assert np.max(np.abs(col["spool_v"])) > 0.1
    assert np.ptp(col["p1_pa"]) > 10 * lsb
    np.testing.assert_allclose(col["force_n"], col["p1_pa"] * a1 - col["p2_pa"] * a2,
                               rtol=1e-9, atol=1e-6)
