"""Metrics without a file: `ehss-rt run --json` with record.enabled = false still has them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ehss_rt.cli import main

RUN = ["run", "--clock", "virtual", "--json", "--duration", "3", "--controller", "ntsm",
       "--set", "plant.model=interval"]
KEYS = ("settled", "settling_time_s", "overshoot_pct", "steady_state_error_m", "u_l2_sum",
        "u_l2_int", "u_inf", "e_l1_sum", "e_l1_int", "u_total_variation", "cycles_live")


def test_metrics_without_a_recording_match_the_recorded_ones(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(RUN + ["--set", "record.enabled=false"]) == 0
    memory = json.loads(capsys.readouterr().out)
    assert memory["recording"] is None and memory["rows_recorded"] == 0
    assert not list(tmp_path.rglob("*.ehrec"))  # nothing on disk
    assert main(RUN + ["--record", str(tmp_path / "r.ehrec"), "--no-plot"]) == 0
    recorded = json.loads(capsys.readouterr().out)
    for key in KEYS:
        assert memory[key] == recorded[key], key
    assert memory["cycles_live"] == 3000 - 10  # all but the start-up gate's cycles


def test_trace_takes_every_column_of_the_loop() -> None:
    """The in-memory trace's append takes the loop's columns by position: a column added to
    the loop must be added there too (or the run fails at its first cycle)."""
    import inspect

    from ehss_rt.core.signals import COLUMNS
    from ehss_rt.metrics import MetricsTrace

    params = tuple(inspect.signature(MetricsTrace(1).appender()).parameters)
    assert params == COLUMNS
