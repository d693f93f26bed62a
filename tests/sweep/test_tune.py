"""``ehss-rt tune``: differential evolution over batch evaluations, a preset `run` accepts."""

from __future__ import annotations

import json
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
    after = out["gains_after"]
    assert 4.0 <= after["controller.ntsm.k3"] <= 20.0
    assert out["gains_before"]["controller.ntsm.k3"] == 10.0  # the paper's simulation gain
    assert {"worst_settling_s", "settled_fraction", "trips"} <= set(out["after"])
    # the result is the best candidate of every generation evaluated (DE keeps the best)
    assert out["cost"] == pytest.approx(min(h["best_cost"] for h in out["history"]))
    preset = Path(out["files"]["preset"])
    cfg = load_config(preset, ["loop.clock=virtual", "record.enabled=false",
                               "loop.duration_s=1.0"])
    assert cfg["controller"]["kind"] == "ntsm" and cfg["plant"]["model"] == "interval"
    assert cfg["controller"]["ntsm"]["k3"] == pytest.approx(after["controller.ntsm.k3"])
    assert run(cfg).metrics["cycles_live"] > 0


def test_tune_bad_gain_range_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                    ) -> None:
    spec = tmp_path / "tune.toml"
    spec.write_text(SPEC.replace("[4.0, 20.0]", "[20.0, 4.0]"))
    assert main(["tune", str(spec)]) == 2
    assert "inverted range" in capsys.readouterr().err
