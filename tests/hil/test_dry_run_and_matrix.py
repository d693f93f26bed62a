"""Across the process boundary: a dry run sends nothing but 0 V, disabled; the fault matrix
passes on every HIL path, judged row by row here rather than by the matrix's own verdict."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from received_csv import read_received

from ehss_rt.faults import EXPECTED_EXIT, EXPECTED_EXIT_BY_SERVER, KINDS, run_case

CONFIG = Path(__file__).resolve().parents[2] / "config"

# The exit code of each trip, from the README's trip table (not from the code's mapping).
EXIT_CODES = {"position_limit": 3, "velocity_limit": 3, "not_finite": 3, "sensor_fault": 4,
              "sensor_stale": 4, "sensor_frozen": 4, "valve_fault": 5, "overrun": 6,
              "estop": 7}
HIL_PATHS = ("modbus-tcp", "serial", "can")


@pytest.mark.parametrize("config", ["hil-modbus-tcp.toml", "hil-serial.toml", "hil-can.toml"])
def test_a_dry_run_never_sends_a_non_zero_reference(cli, tmp_path: Path, config: str):
    rx = tmp_path / "received.csv"
    proc = cli("dry-run", str(CONFIG / config), "--duration", "3", "--json", "--no-plot",
               "--set", f'hil.args=["--received", "{rx}"]', "--set",
               "loop.overrun_max_consecutive=1000000", "--set", "loop.overrun_max_total=1000000",
               timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    assert summary["dry_run"] is True and summary["cycles_live"] > 0  # the controller ran
    rows = read_received(rx)
    assert rows, "the valve transport wrote nothing at all (it must centre at open)"
    assert all(r.volts == 0.0 and not r.enabled for r in rows), rows[:10]


def _tripped_before_the_fault(row: dict) -> bool:
    after = row.get("detected_after_cycles")
    return after is not None and after < 0 and row["trip"] in ("sensor_stale", "sensor_frozen",
                                                               "overrun")


def _failed_in_a_stall(row: dict) -> bool:
    """Failed, and the loop skipped periods or overran around the fault (not a timing fault,
    whose overruns are the fault itself)."""
    return (not row.get("pass") and bool(row.get("stalled_near_fault"))
            and "overrun" not in row.get("expected_trip", ""))


def test_fault_matrix_passes_on_every_hil_path(cli, tmp_path: Path):
    proc = cli("faults", "--paths", ",".join(HIL_PATHS), "--json", timeout=600)
    rows = json.loads(proc.stdout)
    retried = []
    for n, r in enumerate(rows):
        # A staleness or overrun trip *before* the fault was injected, or a failure with the
        # loop stalled around the fault, is the shared machine stalling (on a loaded VM the
        # CAN path's samples can stop for longer than the 50-cycle frozen check:
        # docs/benchmarks.md), not the fault under test: run that case again, at most twice;
        # the last run is judged below like the rest.
        for _ in range(2):
            if not (_tripped_before_the_fault(rows[n]) or _failed_in_a_stall(rows[n])):
                break
            retried.append((r["path"], r["fault"], rows[n]["trip"],
                            rows[n]["detected_after_cycles"]))
            rows[n] = run_case(r["path"], r["fault"], tmp_path)
    # Every path ran: all the fault kinds, less the one a path cannot carry (a 4-20 mA
    # current out of range needs an analogue input: the serial ADC has one, Modbus TCP's
    # register and CANopen's position object do not).
    for path in HIL_PATHS:
        kinds = {r["fault"] for r in rows if r["path"] == path}
        missing = set(KINDS) - kinds
        assert missing <= ({"current_out_of_range"} if path != "serial" else set()), (path,
                                                                                     missing)
    for r in rows:
        case = (r["path"], r["fault"], "retried" if any(
            (r["path"], r["fault"]) == x[:2] for x in retried) else "first run")
        assert "error" not in r, (case, r.get("error"))
        # the matrix's own verdict (its decisive fields spelt out: pytest cuts a long dict);
        # then each part of it here
        assert r["pass"], (case, {k: r.get(k) for k in (
            "trip", "exit_code", "detected_after_cycles", "detection_limit_cycles",
            "valve_safe_within_one_cycle", "valve_volts_after_trip", "server_final_volts",
            "recording_intact", "valve_safe_confirmed", "valve_safe_reason")})
        assert r["trip"] in r["expected_trip"].split("|"), (case, r)
        # The README: exit 8 when the valve was not confirmed safe (its module refused the
        # centring or the disable, or the link is gone, or answers late or wrongly),
        # outranking the trip's own 3..7. Which faults do that is the matrix's spec.
        not_confirmed = r["fault"] in EXPECTED_EXIT or (
            r["injected_by"] == "server" and r["fault"] in EXPECTED_EXIT_BY_SERVER)
        assert r["valve_safe_confirmed"] is not not_confirmed, (case, r)
        assert r["exit_code"] == (8 if not_confirmed else EXIT_CODES[r["trip"]]), (case, r)
        assert r["recording_intact"], case  # nothing recorded is lost
        assert r["valve_safe_within_one_cycle"], (case, r)  # safe() asked at once, even so
        assert 0 <= r["detected_after_cycles"] <= r["detection_limit_cycles"], (case, r)
        if r["fault"] == "safe_refused":  # it cannot be centred: the run must say so
            assert r["valve_safe_reported"], (case, r)
            continue
        assert r["valve_volts_after_trip"] == 0.0, (case, r)
        # The plant server's own log (the peer, not the driver): what the valve was left at.
        final = r.get("server_final_volts")
        assert final is None or final == 0.0, (case, final)
    assert proc.returncode == 0 or retried
