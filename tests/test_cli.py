"""``ehss-rt`` as a user runs it: from an empty directory, as a new process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from ehss_rt.config import ConfigError
from ehss_rt.core.recorder import read_recording


def test_virtual_bench_run_settles_without_trip(cli, tmp_path: Path):
    proc = cli("run", "--clock", "virtual", "--json", check=True)
    summary = json.loads(proc.stdout)
    assert summary["settled"] is True
    assert summary["trip"] is None
    assert summary["cycles"] == 30000
    assert summary["rows_recorded"] == 30000
    for key in ("settling_time_s", "overshoot_pct", "steady_state_error_m", "u_l2_sum",
                "u_l2_int", "u_inf", "e_l1_sum", "e_l1_int", "u_total_variation", "overruns",
                "clock", "wall_s", "recording", "plot"):
        assert key in summary, key
    assert set(summary["tet_us"]) == {"p50", "p99", "max"}
    assert set(summary["wake_latency_us"]) == {"p50", "p99", "p999", "max"}
    assert (tmp_path / summary["recording"]).is_file()
    assert (tmp_path / summary["plot"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_exports_mat_and_csv(cli, tmp_path: Path):
    cli("run", "--clock", "virtual", "--duration", "2", "--record", "r.ehrec", "--no-plot",
        "--quiet", check=True)
    proc = cli("report", "r.ehrec", "--csv", "r.csv", "--mat", "r.mat", "--plot", "r.png",
               "--json", check=True)
    out = json.loads(proc.stdout)
    header, data = read_recording(tmp_path / "r.ehrec")
    mat = scipy.io.loadmat(tmp_path / "r.mat")
    assert np.array_equal(mat["position_m"].ravel(), data[:, header["columns"].index("position_m")])
    assert json.loads(str(mat["header_json"][0]))["columns"] == header["columns"]
    # Units travel with the recording: its header and the .mat's units struct.
    assert header["units"]["position_m"] == "m" and header["units"]["u_applied_v"] == "V"
    assert str(mat["units"]["tet_us"][0, 0][0]) == "us"
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert lines[0].split(",") == header["columns"]
    assert len(lines) == 1 + len(data) == 2001
    assert "u_l2_sum" in out and (tmp_path / "r.png").is_file()


# Remark II of the paper, as printed (a7 and a8 with their ends in increasing order).
REMARK_II = {"a1": (7.124e-3, 7.159e-3), "a2": (22.79e-3, 22.91e-3), "a3": (0.9828, 0.9876),
             "a4": (137.268, 138.628), "a5": (200.0, 200.0), "a6": (2400.0, 2400.0),
             "a7": (0.0, 315.55e7), "a8": (1.64e6 * 1.4, 1.64e6 * 2.9),
             "a9": (0.0001256, 0.0001256), "a10": (40.0, 40.0)}


def test_model_json_from_an_empty_directory(cli):
    import tomllib

    report = json.loads(cli("model", "--json", check=True).stdout)
    coef = {c["name"]: c for c in report["coefficients"]}
    assert set(coef) == set(REMARK_II)
    for name, (lo, hi) in REMARK_II.items():
        assert tuple(coef[name]["paper"]) == pytest.approx((lo, hi), rel=1e-12), name
        ours_lo, ours_hi = coef[name]["ours"]
        if name in ("a7", "a8"):  # set by the unrecoverable parameters: overlap suffices
            assert ours_lo < hi and ours_hi > lo, name
        else:  # the paper prints 4 significant digits: land within 0.1 %
            assert ours_lo >= lo * (1 - 1e-3) and ours_hi <= hi * (1 + 1e-3), name
    # a1..a4 recomputed here from the shipped parameters (R_l = R2 -+ R1 x_s over the
    # spool travel), not taken from the report's own arithmetic.
    p = tomllib.loads((Path(__file__).resolve().parents[1] / "config" / "plant-paper.toml")
                      .read_text())
    r_l = (p["R2"] - p["R1"] * p["x_s_max"], p["R2"] + p["R1"] * p["x_s_max"])
    n2 = p["N"] ** 2
    assert coef["a1"]["ours"] == pytest.approx([r_l[0] / n2, r_l[1] / n2], rel=1e-9)
    assert coef["a2"]["ours"] == pytest.approx([p["R"] * r_l[0] / n2, p["R"] * r_l[1] / n2],
                                               rel=1e-9)
    assert coef["a3"]["ours"] == pytest.approx([p["R1"] / r_l[1], p["R1"] / r_l[0]], rel=1e-9)
    a4 = [n2 * p["R1"] / (2 * r * r * p["m_s"]) for r in (r_l[1], r_l[0])]
    assert coef["a4"]["ours"] == pytest.approx(a4, rel=1e-9)
    # a7's formula subtracts n sqrt(p2) / (v2 + v_p2): with p1 = p2 = p_s it is negative, so
    # the paper's printed lower end of 0 cannot be reached from its own formula.
    assert coef["a7"]["ours"][0] < 0.0
    assert report["all_ok"] is True


def test_a_trip_exits_with_its_own_code(cli):
    proc = cli("run", "--clock", "virtual", "--duration", "5", "--quiet", "--no-plot",
               "--set", "safety.position_max_m=0.08")
    assert proc.returncode == 3
    assert "position_limit" in proc.stdout
    # cycles run against the 5 000 planned, not against the counter reached
    line = next(li for li in proc.stdout.splitlines() if "cycles run / planned" in li)
    run_cycles = int(line.split()[-3])
    assert line.split()[-1] == "5000" and 0 < run_cycles < 5000, line
    assert "valve safe" in proc.stdout and "confirmed" in proc.stdout


def test_dry_run_lists_what_would_trip_and_applies_nothing(cli, tmp_path: Path):
    proc = cli("dry-run", "--clock", "virtual", "--duration", "3", "--json", "--record",
               "d.ehrec", "--no-plot", "--set", "safety.position_max_m=0.04")
    summary = json.loads(proc.stdout)
    assert proc.returncode == 0
    kinds = {t["kind"] for t in summary["would_trip"]}
    assert "position_limit" in kinds  # the load rests at 0.05 m
    header, data = read_recording(tmp_path / "d.ehrec")
    applied = data[:, header["columns"].index("u_applied_v")]
    would = data[:, header["columns"].index("u_out_v")]
    assert np.all(applied == 0.0)
    assert np.any(np.abs(would) > 0.1)  # the controller was live and commanding


def test_latency_reports_percentiles_and_missed_cycles(cli):
    out = json.loads(cli("latency", "--seconds", "1", "--priority", "0", "--json",
                         check=True).stdout)
    assert out["cycles"] + out["missed_cycles"] >= 999
    w = out["wake_latency_us"]
    # Percentiles are bin upper edges capped at the largest value seen: ordered, never
    # above the maximum.
    assert w["p50"] <= w["p99"] <= w["p999"] <= w["max"]
    assert set(out["rt_status"]) == {"sched_fifo", "affinity", "mlockall", "gc",
                                     "cpu_dma_latency", "kernel_preemption"}
    assert "available" in out["cyclictest"]
    # The figure beside cyclictest's is the sleep's own wake-up (no spin), not the cycle
    # start after the busy-wait; the spin run is reported beside it, with what it costs.
    sleep, spin = out["sleep_only"], out["with_spin"]
    assert sleep["spin_us"] == 0.0 and spin["spin_us"] == 150.0
    assert w == sleep["wake_latency_us"] and out["cycle_start_jitter_us"] == spin[
        "wake_latency_us"]
    # every sleep-only wake is past its deadline (there is no spin to reach it exactly); a
    # last wake past the run's end is a skip, not a cycle
    assert sleep["cycles"] <= sleep["wakes_past_deadline"] <= sleep["cycles"] + 1
    assert 0 <= out["wakes_past_deadline"] == spin["wakes_past_deadline"] <= spin["cycles"] + 1
    assert out["spin_cpu_us_per_cycle"] == spin["cpu_us_per_cycle"] - sleep["cpu_us_per_cycle"]
    if out["cyclictest"].get("p99"):
        assert out["ratio_p99_sleep_to_cyclictest"] == w["p99"] / out["cyclictest"]["p99"]


def test_structured_log_goes_to_stderr_not_stdout(cli, tmp_path: Path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, EHSS_RT_LOG="info")
    proc = subprocess.run([sys.executable, "-m", "ehss_rt.cli", "run", "--clock", "virtual",
                           "--duration", "1", "--json", "--no-plot"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)
    json.loads(proc.stdout)  # stdout is the one JSON object only
    assert "event='run.start'" in proc.stderr and "event='run.end'" in proc.stderr


# -- errors that are not config errors (exit 9, traceback logged) and those that are (2) -------

def _driver_that(fails_in: str, exc: Exception) -> type:
    from ehss_rt.drivers.sim import SimPlant

    class Failing(SimPlant):
        def __init__(self, options: dict, cfg: dict) -> None:
            if fails_in == "init":
                raise exc
            super().__init__(options, cfg)

        def open(self) -> None:
            if fails_in == "open":
                raise exc
            super().open()

    return Failing


@pytest.mark.parametrize(("fails_in", "exc", "code"), [
    ("init", TypeError("unsupported operand type(s) for +: 'int' and 'str'"), 9),
    ("init", ValueError("a bug that happens to be a ValueError"), 9),
    ("open", RuntimeError("the module answered nonsense"), 9),
    ("init", ConfigError("sensor.port: no serial port configured"), 2),
    ("open", ConfigError("sensor.port: /dev/ttyX does not exist"), 2),
])
def test_only_config_errors_from_the_drivers_are_exit_2(monkeypatch, capfd, tmp_path: Path,
                                                       fails_in: str, exc: Exception,
                                                       code: int):
    from ehss_rt import cli, drivers

    failing = _driver_that(fails_in, exc)
    monkeypatch.setattr(drivers, "load", lambda role, name: failing)
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["run", "--clock", "virtual", "--duration", "1", "--json", "--no-plot"])
    out, err = capfd.readouterr()
    assert rc == code, err
    assert out == ""  # nothing ran, nothing to summarise
    lines = err.strip().splitlines()
    if code == 2:  # the user's mistake: one line, no traceback
        assert lines == [f"ehss-rt: error: {exc}"]
    else:  # a bug or a device problem: named as such, with its traceback in the log
        assert lines[-1].startswith("ehss-rt: error: ") and type(exc).__name__ in lines[-1]
        assert "not a config error" in lines[-1]
        assert "event='driver.setup_failed'" in err
        assert "Traceback (most recent call last)" in err and str(exc) in err
    assert not list(tmp_path.glob("runs/*")) # the recording opens after the drivers do
