"""Fault injection: the matrix's in-process column, dry-run faults, and SIGTERM at random."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from ehss_rt.core.recorder import read_header, read_recording
from ehss_rt.core.safety import DONE, TRIPPED
from ehss_rt.faults import EXPECTED_EXIT, KINDS, parse_faults, run_case


@pytest.mark.parametrize("kind", KINDS)
def test_every_fault_on_the_simulated_plant_is_caught_and_the_valve_goes_safe(
        kind: str, tmp_path: Path):
    row = run_case("sim", kind, tmp_path)
    assert "error" not in row, row
    assert row["trip"] in row["expected_trip"].split("|"), row
    assert row["valve_safe_within_one_cycle"], row
    if kind in EXPECTED_EXIT:  # the valve cannot be centred: the run must say so
        assert row["valve_safe_reported"] and row["exit_code"] == EXPECTED_EXIT[kind], row
        assert row["valve_safe_confirmed"] is False, row
        assert row["valve_volts_after_trip"] != 0.0, row  # NaN: still enabled, as refused
    else:
        assert row["valve_volts_after_trip"] == 0.0, row
        assert row["valve_safe_confirmed"] is True, row
    assert row["recording_intact"], row
    assert row["pass"], row


def test_fault_specs_parse_and_reject():
    spec = parse_faults(["freeze@2.5+0.5"])[0]
    assert (spec.kind, spec.t_s, spec.duration_s) == ("freeze", 2.5, 0.5)
    assert spec.active(2.6) and not spec.active(3.0) and not spec.active(2.4)
    from ehss_rt.config import ConfigError

    for bad in ("melt@1", "freeze@soon", "freeze@-1"):
        with pytest.raises(ConfigError):
            parse_faults([bad])


def test_dry_run_with_an_injected_fault_lists_it_and_applies_nothing(cli, tmp_path: Path):
    proc = cli("dry-run", "--clock", "virtual", "--duration", "2", "--json", "--no-plot",
               "--record", "d.ehrec", "--fault", "nan@1.0")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    would = {t["kind"]: t for t in summary["would_trip"]}
    assert "not_finite" in would and would["not_finite"]["t_s"] >= 1.0
    header, data = read_recording(tmp_path / "d.ehrec")
    assert np.all(data[:, header["columns"].index("u_applied_v")] == 0.0)


def _rows_on_disk(path: Path) -> int:
    try:
        header = read_header(path)
    except (OSError, ValueError):  # not there yet, or its header not complete yet
        return 0
    return (path.stat().st_size - header["data_offset"]) // (8 * len(header["columns"]))


def test_sigterm_at_random_moments_always_ends_safe_with_a_readable_recording(tmp_path: Path):
    """Even runs are signalled at a random moment of the first 2 s (before, during or after
    start-up: each outcome has its own check); odd runs only once the loop is recording, so
    at least half of them reach the full check of a stopped run's last row."""
    rng = random.Random(20261213)
    outcomes: Counter[str] = Counter()
    for i in range(20):
        rec = tmp_path / f"t{i}.ehrec"
        proc = subprocess.Popen(
            [sys.executable, "-m", "ehss_rt.cli", "run", "--quiet", "--no-plot", "--duration",
             "30", "--record", str(rec), "--set", "loop.priority=0",
             "--set", "safety.stop_ramp_s=0.1", "--set", "loop.overrun_max_consecutive=1000000",
             "--set", "loop.overrun_max_total=1000000"], cwd=tmp_path, stdout=subprocess.DEVNULL)
        in_loop = i % 2 == 1
        if in_loop:
            deadline = time.monotonic() + 60  # only bounds a broken run's hang
            while _rows_on_disk(rec) < 20 and proc.poll() is None:
                assert time.monotonic() < deadline, i
                time.sleep(0.02)
            time.sleep(rng.uniform(0.0, 0.5))
        else:
            time.sleep(rng.uniform(0.0, 2.0))  # before, during or after start-up
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
        if rc == -signal.SIGTERM:
            # Before the interpreter reached the handler: nothing was opened yet.
            assert not in_loop and not rec.exists(), i
            outcomes["before the handler"] += 1
            continue
        assert rc == 0, i
        data = read_recording(rec)[1] if rec.exists() else np.empty((0, 0))
        if len(data) == 0:
            # Stopped before the loop's first cycle: the valve was never enabled.
            assert not in_loop, i
            outcomes["before the first cycle"] += 1
            continue
        header = read_header(rec)
        cols = {n: data[:, j] for j, n in enumerate(header["columns"])}
        assert cols["state"][-1] in (DONE, TRIPPED), i
        assert cols["u_applied_v"][-1] == 0.0, i
        outcomes["in the loop"] += 1
    assert outcomes["in the loop"] >= 10, outcomes  # every odd run, and any even one that got there


def test_the_matrix_fails_a_row_whose_trip_does_not_make_the_valve_safe(tmp_path: Path,
                                                                        monkeypatch):
    from ehss_rt.core.safety import Supervisor

    real_trip = Supervisor._trip

    def trip_without_safe(self, *args):  # type: ignore[no-untyped-def]
        valve_safe = self.valve.safe
        self.valve.safe = lambda: None
        try:
            return real_trip(self, *args)
        finally:
            self.valve.safe = valve_safe

    monkeypatch.setattr(Supervisor, "_trip", trip_without_safe)
    row = run_case("sim", "nan", tmp_path)
    assert row["trip"] == "not_finite"
    assert not row["valve_safe_within_one_cycle"] and not row["pass"]


def test_a_module_that_refuses_only_matters_once_the_valve_was_live(cli, tmp_path: Path):
    # A dry run never enables the valve: a module refusing its centring leaves it as safe as
    # it was. A live run tripping on the refusal is not confirmed safe: exit 8.
    args = ("--clock", "virtual", "--duration", "2", "--json", "--no-plot", "--record", "r.ehrec")
    dry = cli("dry-run", *args, "--fault", "safe_refused@1")
    assert dry.returncode == 0, dry.stderr
    assert json.loads(dry.stdout)["valve_safe_confirmed"] is True
    from ehss_rt.config import load_config
    from ehss_rt.faults import FaultSpec, wrapper_for
    from ehss_rt.runner import run

    cfg = load_config(None, ["loop.clock=virtual", "loop.duration_s=2"])
    result = run(cfg, record_path=tmp_path / "live.ehrec",
                 wrap_drivers=wrapper_for([FaultSpec("safe_refused", 1.0)], cfg))
    assert result.trip is not None and result.trip["kind"] == "valve_fault"
    assert result.trip["valve_safe_confirmed"] is False and not result.valve_safe_confirmed
    assert result.valve_safe_reason is not None and "refuses" in result.valve_safe_reason


def test_wire_faults_are_matrix_rows_on_their_own_path_only():
    from ehss_rt.faults import EXPECTED_TRIP, PATH_KINDS, matrix_cases

    assert ("serial", "serial_backlog") in matrix_cases(["serial"])
    assert ("serial", "late_poll_reply") in matrix_cases(["serial"])
    assert ("can", "can_error_frame") in matrix_cases(["can"])
    for path in ("sim", "modbus-tcp"):
        assert not {k for _, k in matrix_cases([path])} & set(PATH_KINDS)
    assert set(PATH_KINDS) <= set(EXPECTED_TRIP)
    with pytest.raises(Exception, match="unknown kind"):  # not a --fault kind
        parse_faults(["serial_backlog@1"])
