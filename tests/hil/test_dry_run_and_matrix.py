"""Across the process boundary: a dry run sends nothing but 0 V, disabled; the fault matrix
passes on every HIL path, judged row by row here rather than by the matrix's own verdict."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
from received_csv import read_received
from stall_meter import STALL_S, StallMeter, StallRetry

from ehss_rt.faults import EXPECTED_EXIT, EXPECTED_EXIT_BY_SERVER, KINDS, run_case

CONFIG = Path(__file__).resolve().parents[2] / "config"

# The exit code of each trip, from the README's trip table (not from the code's mapping).
EXIT_CODES = {"position_limit": 3, "velocity_limit": 3, "not_finite": 3, "sensor_fault": 4,
              "sensor_stale": 4, "sensor_frozen": 4, "valve_fault": 5, "overrun": 6,
              "estop": 7, "over_pressure": 3}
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


def _safe_state_failed(row: dict) -> bool:
    """A field no stall excuses: the valve not made safe at once, not left at 0 V, not
    reported, the recording damaged, the row broken."""
    if "error" in row or not row.get("recording_intact"):
        return True
    if row.get("trip") is None:
        return False  # nothing tripped (a late detection, judged as timing)
    if not row.get("valve_safe_within_one_cycle"):
        return True
    if row["fault"] == "safe_refused":
        return not row.get("valve_safe_reported")
    return row.get("valve_volts_after_trip") != 0.0 or row.get("server_final_volts") not in (
        None, 0.0)


def _excused_by_a_stall(row: dict, meter: StallMeter) -> str | None:
    """Why a failed row may run again: a stall the separate meter measured while it ran, and
    only when its failure is one of timing (trip kind, detection delay, the exit code that
    follows the trip), never a safe-state field."""
    if row.get("pass") or _safe_state_failed(row) or "monotonic_s" not in row:
        return None
    return meter.stall_in(*row["monotonic_s"], at_least_s=STALL_S)


def test_a_row_runs_again_only_on_a_measured_stall_and_never_for_a_safe_state_field():
    """The retry rule itself, on rows as the matrix writes them."""
    late = {"path": "modbus-tcp", "fault": "late_reply", "pass": False,
            "trip": "sensor_stale", "detected_after_cycles": -3, "exit_code": 4,
            "recording_intact": True, "valve_safe_within_one_cycle": True,
            "valve_volts_after_trip": 0.0, "server_final_volts": 0.0, "monotonic_s": [10, 12]}
    stalled = StallMeter(gaps=[(11.0, 11.05)])  # 49 ms late inside the row's window
    elsewhere = StallMeter(gaps=[(20.0, 20.05)])
    assert _excused_by_a_stall(late, stalled)
    assert _excused_by_a_stall(late, elsewhere) is None  # no stall while the row ran
    assert _excused_by_a_stall(late | {"pass": True}, stalled) is None
    for unsafe in ({"valve_volts_after_trip": 1.5}, {"valve_safe_within_one_cycle": False},
                   {"server_final_volts": float("nan")}, {"recording_intact": False},
                   {"error": "OSError"}):
        assert _excused_by_a_stall(late | unsafe, stalled) is None, unsafe


def test_fault_matrix_passes_on_every_hil_path(cli, tmp_path: Path):
    with StallMeter() as meter:
        proc = cli("faults", "--paths", ",".join(HIL_PATHS), "--json", timeout=600)
    rows = json.loads(proc.stdout)
    failed_first = {(r["path"], r["fault"]) for r in rows if not r["pass"]}
    retried = set()
    for n, r in enumerate(rows):
        # A timing failure while a separate process measured the machine stalled is run
        # again, at most twice, each retry reported; the last run is judged below.
        seen_by = meter
        for _ in range(2):
            why = _excused_by_a_stall(rows[n], seen_by)
            if why is None:
                break
            retried.add((r["path"], r["fault"]))
            warnings.warn(StallRetry(
                f"fault matrix row {r['path']}/{r['fault']} run again: it failed "
                f"(trip {rows[n]['trip']}, detected after {rows[n]['detected_after_cycles']} "
                f"cycles, exit {rows[n]['exit_code']}) while {why}"), stacklevel=1)
            with StallMeter() as seen_by:
                rows[n] = run_case(r["path"], r["fault"], tmp_path)
    # Every path ran: all the fault kinds, less the one a path cannot carry (a 4-20 mA
    # current out of range needs an analogue input: the serial ADC has one, Modbus TCP's
    # register and CANopen's position object do not), and an over-pressure where the
    # sensor carries no auxiliary channels yet (serial, CAN: docs/daq.md).
    for path in HIL_PATHS:
        kinds = {r["fault"] for r in rows if r["path"] == path}
        missing = set(KINDS) - kinds
        allowed = {"modbus-tcp": {"current_out_of_range"}, "serial": {"over_pressure"},
                   "can": {"current_out_of_range", "over_pressure"}}[path]
        assert missing <= allowed, (path, missing)
    for r in rows:
        case = (r["path"], r["fault"],
                "retried" if (r["path"], r["fault"]) in retried else "first run")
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
    # The matrix's own verdict stands: it failed exactly when a row did, and every row it
    # failed was run again on a measured stall (and then passed, above).
    assert (proc.returncode == 0) == (not failed_first), (proc.returncode, failed_first)
    assert failed_first <= retried, failed_first - retried
