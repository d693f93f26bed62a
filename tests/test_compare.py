"""``ehss-rt compare``: recordings written here from the file format's spec (not by the
recorder), with metrics known in closed form; and ``--paper table2`` against the paper's
Table 2 as printed."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ehss_rt.compare import compare, config_differences, format_table2

# Table 2 of the paper, as printed (experiment, Section 8): STA without / with estimation.
PAPER_STA = {"u_l2": 359.67, "u_inf": 2.680, "e_l1": 791.03}
PAPER_STA_DO = {"u_l2": 333.23, "u_inf": 2.90, "e_l1": 635.29}

COLUMNS = ["t_s", "cycle", "reference_m", "position_m", "error_m", "u_out_v", "state"]
# The recording stores the supervisor's state as a number: 0 starting, 1 running.
STARTING, RUNNING = 0.0, 1.0
PRE_ROWS = 5  # cycles before enable (no reference yet)


def write_recording(path: Path, rate_hz: float, seconds: float, tau_s: float,
                    config: dict[str, Any] | None = None) -> Path:
    """A first-order step from 0.05 m to 0.15 m (time constant tau_s), u = exp(-t/tau), in
    the EHSSREC1 layout: magic line, JSON line padded to a multiple of 8, float64 rows."""
    n = int(round(seconds * rate_hz))
    t = np.arange(PRE_ROWS + n) / rate_hz
    t_live = np.clip(t - PRE_ROWS / rate_hz, 0.0, None)
    x = 0.05 + 0.1 * (1.0 - np.exp(-t_live / tau_s))
    r = np.where(np.arange(t.size) < PRE_ROWS, np.nan, 0.15)
    u = np.where(np.arange(t.size) < PRE_ROWS, 0.0, np.exp(-t_live / tau_s))
    state = np.where(np.arange(t.size) < PRE_ROWS, STARTING, RUNNING)
    data = np.column_stack([t, np.arange(t.size), r, x, x - r, u, state]).astype("<f8")
    meta = {"format": "EHSSREC1", "columns": COLUMNS, "ncols": len(COLUMNS), "dtype": "<f8",
            "row_bytes": 8 * len(COLUMNS), "recorder": {}, "rate_hz": rate_hz,
            "config": config or {"controller": {"kind": "sta_do"}, "plant": {"model": "full"}}}
    for offset in range(16, 1 << 16, 8):
        meta["data_offset"] = offset
        body = json.dumps(meta).encode()
        if len(b"EHSSREC1\n") + len(body) + 1 <= offset:
            break
    head = b"EHSSREC1\n" + body
    path.write_bytes(head + b" " * (offset - len(head) - 1) + b"\n" + data.tobytes())
    return path


def row(out: dict[str, Any], metric: str) -> dict[str, Any]:
    return next(r for r in out["metrics"] if r["metric"] == metric)


def test_metrics_side_by_side_with_change_and_better_marker(tmp_path: Path) -> None:
    a = write_recording(tmp_path / "a.ehrec", 1000.0, 10.0, tau_s=1.0)
    b = write_recording(tmp_path / "b.ehrec", 1000.0, 10.0, tau_s=2.0)
    out = compare([a, b])
    assert out["notes"] == []  # same rate and length: nothing cut
    dt = 1e-3
    for tau, m in zip((1.0, 2.0), out["per_recording"], strict=True):
        # 2 % band of a 0.1 m step: exp(-t/tau) = 0.02 at t = tau ln 50 (one sample of slack)
        assert m["settling_time_s"] == pytest.approx(tau * math.log(50.0), abs=dt)
        # int_0^T 0.1 exp(-t/tau) dt with T = 10 s; the sum is the integral / dt
        e_int = 0.1 * tau * (1.0 - math.exp(-10.0 / tau))
        assert m["e_l1_int"] == pytest.approx(e_int, rel=2 * dt / tau)  # rectangle rule
        assert m["e_l1_sum"] == pytest.approx(e_int / dt, rel=2 * dt / tau)
        assert m["u_inf"] == pytest.approx(1.0)
    settle = row(out, "settling_time_s")
    assert settle["best"] == ["A"]
    # (2 ln 50 - ln 50) / ln 50 = +100 %, within a sample of each
    assert settle["change_pct"][1] == pytest.approx(100.0, abs=0.1)
    assert settle["change_pct"][0] == 0.0
    e_l1 = row(out, "e_l1_int")
    expect = (2.0 * (1 - math.exp(-5.0)) / (1 - math.exp(-10.0)) - 1.0) * 100.0
    assert e_l1["change_pct"][1] == pytest.approx(expect, abs=0.5)
    assert e_l1["best"] == ["A"]
    assert row(out, "u_total_variation")["best"] == ["B"]  # u falls less in 10 s with tau = 2


def test_common_span_of_different_rates_and_lengths_is_said(tmp_path: Path) -> None:
    a = write_recording(tmp_path / "a.ehrec", 1000.0, 10.0, tau_s=1.0)
    b = write_recording(tmp_path / "b.ehrec", 500.0, 6.0, tau_s=1.0)
    out = compare([a, b])
    assert out["span_s"] == pytest.approx(6.0 - 1 / 500.0)
    assert any("common span" in n for n in out["notes"])
    assert any("rates differ" in n for n in out["notes"])
    a_m, b_m = out["per_recording"]
    # Both cut to 6 s: the same signal gives the same integral at either rate
    e_int = 0.1 * (1.0 - math.exp(-6.0))
    assert a_m["e_l1_int"] == pytest.approx(e_int, rel=4e-3)  # rectangle rule, dt = 2 ms
    assert b_m["e_l1_int"] == pytest.approx(e_int, rel=4e-3)
    assert a_m["cycles_live"] == pytest.approx(2 * b_m["cycles_live"], abs=2)


def test_mismatched_scenarios_are_listed(tmp_path: Path) -> None:
    a = write_recording(tmp_path / "a.ehrec", 1000.0, 2.0, 1.0,
                        {"controller": {"kind": "sta_do", "k1": 4.7}, "plant": {"model": "full"},
                         "loop": {"cpu": 1}})
    b = write_recording(tmp_path / "b.ehrec", 1000.0, 2.0, 1.0,
                        {"controller": {"kind": "sta", "k1": 4.7}, "plant": {"model": "full"},
                         "loop": {"cpu": -1}})
    out = compare([a, b])
    # loop.cpu is not part of the scenario: only the controller's kind is listed
    assert out["config_differences"] == [{"key": "controller.kind", "values": ["sta_do", "sta"]}]
    missing = config_differences([{"config": {"reference": {"kind": "step"}}}, {"config": {}}])
    assert missing == [{"key": "reference.kind", "values": ["step", None]}]


def test_cli_compare_json_text_and_overlay_png(cli, tmp_path: Path) -> None:
    write_recording(tmp_path / "a.ehrec", 1000.0, 8.0, tau_s=1.0)
    write_recording(tmp_path / "b.ehrec", 1000.0, 8.0, tau_s=2.0,
                    config={"controller": {"kind": "sta"}, "plant": {"model": "full"}})
    out = json.loads(cli("compare", "a.ehrec", "b.ehrec", "--json", "--plot", "o.png",
                         check=True).stdout)
    assert [r["label"] for r in out["recordings"]] == ["A", "B"]
    assert (tmp_path / "o.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = cli("compare", "a.ehrec", "b.ehrec", check=True).stdout
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("settling time"))
    assert "*" in line.split()[3] and "+100.0" in line  # A marked better; B +100 %
    assert "controller.kind: A sta_do, B sta" in text


@pytest.mark.parametrize("args", [(), ("nothere.ehrec",), ("notarec.txt",)])
def test_cli_compare_bad_input_is_one_line_exit_2(cli, tmp_path: Path, args: tuple[str, ...]
                                                  ) -> None:
    (tmp_path / "notarec.txt").write_text("hello\n")
    proc = cli("compare", *args)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1


def test_paper_table2_beside_the_bench(cli) -> None:
    """The whole 30 s scenario, twice on the virtual clock (a few seconds)."""
    out = json.loads(cli("compare", "--paper", "table2", "--json", check=True).stdout)
    cols = {r["column"]: r for r in out["table2"]}
    for key in ("u_l2", "u_inf", "e_l1"):
        assert cols[key]["paper"]["sta"] == PAPER_STA[key]
        assert cols[key]["paper"]["sta_do"] == PAPER_STA_DO[key]
    # The paper's own changes, from its table: -7.4 % (its text says 8 %) and -19.7 %
    assert cols["u_l2"]["paper"]["change_pct"] == pytest.approx(-7.35, abs=0.01)
    assert cols["e_l1"]["paper"]["change_pct"] == pytest.approx(-19.69, abs=0.01)
    runs = out["runs"]
    for b in cols["e_l1"]["bench"] + cols["u_l2"]["bench"]:
        k = b["metric"]
        assert b["sta"] == runs["sta"][k] and b["sta_do"] == runs["sta_do"][k]
        assert b["change_pct"] == pytest.approx((b["sta_do"] / b["sta"] - 1) * 100, rel=1e-9)
    # The paper's finding that the bench reproduces: the observer cuts ||e||_1.
    assert cols["e_l1"]["bench"][0]["change_pct"] < 0.0
    assert runs["sta"]["trip"] is None and runs["sta_do"]["trip"] is None
    assert out["scenario"]["duration_s"] == 30.0
    text = format_table2(out)  # the text form of the same two runs
    for printed in ("359.67", "333.23", "2.680", "2.90", "791.03", "635.29", "-7.4 %",
                    "-19.7 %", "-8 %"):
        assert printed in text, printed
