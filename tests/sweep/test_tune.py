"""``ehss-rt tune``: differential evolution over batch evaluations, a preset `run` accepts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from ehss_rt.cli import main
from ehss_rt.config import load_config
from ehss_rt.runner import run

SPEC = """
base = "bench-sim.toml"
duration_s = 3.0
controllers = ["ntsm"]
[set]
"plant.model" = "interval"
[sampling]
method = "corners"
[dims]
"plant.a.a7" = [1.0e9, 3.1555e9]
[tune]
controller = "ntsm"
maxiter = 1
popsize = 2
seed = 3
holdout = 3
tv_max_v = 500.0
[tune.gains]
"controller.ntsm.k3" = [4.0, 20.0]
"controller.ntsm.k4" = [0.001, 0.05]
"""


def test_tune_writes_a_preset_run_accepts(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "tune.toml"
    spec.write_text(SPEC)
    out_dir = tmp_path / "t"
    assert main(["tune", str(spec), "--json", "--workers", "2", "--out", str(out_dir),
                 "--no-plots"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["training_points"] == 2 and out["holdout_points"] == 3
    assert out["generations"] == 2  # the initial population and one more
    assert [h["candidates"] for h in out["history"]][0] >= 4  # popsize 2 x 2 gains
    assert out["evaluations"] == sum(h["candidates"] for h in out["history"]) * 2
    gains = out["gains_after"]
    assert 4.0 <= gains["controller.ntsm.k3"] <= 20.0
    assert out["gains_before"]["controller.ntsm.k3"] == 10.0  # the paper's simulation gain
    assert {"worst_settling_s", "settled_fraction", "trips"} <= set(out["after"])
    # the result is the best candidate of every generation evaluated (DE keeps the best)
    assert out["cost"] == pytest.approx(min(h["best_cost"] for h in out["history"]))
    # The worst case improves, on the held-out points (the tuner's own report) ...
    duration_s = out["duration_s"]
    before, after = out["before"], out["after"]
    assert after["settled_fraction"] == 1.0 and after["worst_settling_s"] is not None
    worst_before = (before["worst_settling_s"] if before["settled_fraction"] == 1.0
                    else math.inf)  # a point that never settles is worse than any that does
    assert after["worst_settling_s"] < worst_before, (before, after)
    # ... and on the training corners, run again by the scalar loop from the written preset:
    # its worst settling is the cost the tuner claims (no constraint was violated), and the
    # base gains' worst is longer (here: a corner that does not settle in the 3 s).
    preset = Path(out["files"]["preset"])

    def worst_settling_s(path: Path | None) -> float:
        worst = 0.0
        for a7 in (1.0e9, 3.1555e9):
            sets = ["loop.clock=virtual", "record.enabled=false", f"loop.duration_s={duration_s}",
                    f"plant.a.a7={a7}", "plant.model=interval", "controller.kind=ntsm"]
            cfg = load_config(path, sets)
            m = run(cfg).metrics
            worst = max(worst, m["settling_time_s"] if m["settled"] else math.inf)
        return worst

    cfg = load_config(preset, [])
    assert cfg["controller"]["kind"] == "ntsm" and cfg["plant"]["model"] == "interval"
    assert cfg["controller"]["ntsm"]["k3"] == pytest.approx(gains["controller.ntsm.k3"])
    tuned_s = worst_settling_s(preset)
    assert tuned_s == pytest.approx(out["cost"], abs=0.5 / 1000.0)  # the same cycle at 1 kHz
    assert worst_settling_s(None) > tuned_s


def test_tune_bad_gain_range_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                    ) -> None:
    spec = tmp_path / "tune.toml"
    spec.write_text(SPEC.replace("[4.0, 20.0]", "[20.0, 4.0]"))
    assert main(["tune", str(spec)]) == 2
    assert "inverted range" in capsys.readouterr().err
