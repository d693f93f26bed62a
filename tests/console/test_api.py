"""The automation API against a running loop (real and virtual clock), with urllib."""

from __future__ import annotations

import json
import math
import os

import numpy as np
from live_console import SECRET, TOKEN_NAME, read_recording


def test_status_params_change_and_audit_real_clock(live_run):
    run = live_run(clock="real", rate_hz=200.0)
    first = run.wait_for(lambda s: s["state"] == "running" and s["cycle"] > 100, what="running")
    for key in ("cycle", "t_s", "state", "trip", "overruns"):
        assert key in first
    assert first["trip"] is None
    later = run.wait_for(lambda s: s["cycle"] > first["cycle"] + 20, what="cycles advancing")
    assert later["t_s"] > first["t_s"]

    status, body = run.get("/api/params")
    assert status == 200
    k1 = body["params"]["controller.sta.k1"]
    assert k1["value"] == 4.7 and k1["unit"] and k1["min"] == 0.0 and k1["max"] > 4.7

    # k1 -> 0: by Eq. 38 (u = v - k1 |s|^1/2 sgn s) the command drops by 4.7 |s|^1/2 at
    # exactly the acknowledged cycle; the integrator v is kept (bumpless).
    status, ack = run.post("/api/params", {"controller.sta.k1": 0.0})
    assert status == 200, ack
    applied = ack["applied_cycle"]
    assert applied >= later["cycle"]
    assert ack["values"] == {"controller.sta.k1": 0.0}
    assert ack["old"] == {"controller.sta.k1": 4.7}
    # hand-over: the cycle after the one running when it was written (goal <= 2; the bench
    # measures it; here only a bound a VM stall of 200 ms cannot break)
    assert -1 <= applied - ack["queued_cycle"] <= 40
    status, body = run.get("/api/params")
    assert body["params"]["controller.sta.k1"]["value"] == 0.0
    status, ack2 = run.post("/api/params", {"controller.sta.k1": 4.7})
    assert status == 200

    # all or nothing: one bad value and nothing is applied
    status, err = run.post("/api/params", {"controller.sta.k2": 0.02,
                                           "controller.sta.k1": -1.0})
    assert status == 400 and "controller.sta.k1" in err["error"]
    status, body = run.get("/api/params")
    assert body["params"]["controller.sta.k2"]["value"] == 0.01

    summary = run.finish()
    assert summary["stopped_by_operator"] is True
    events = [e for e in run.events() if e["kind"] == "param"]
    assert [(e["cycle"], e["name"], e["old"], e["new"]) for e in events] == [
        (applied, "controller.sta.k1", 4.7, 0.0),
        (ack2["applied_cycle"], "controller.sta.k1", 0.0, 4.7)]
    assert events[0]["who"].startswith(f"{TOKEN_NAME}@127.0.0.1:")
    assert math.isclose(events[0]["t_s"], applied / 200.0, abs_tol=1e-9)

    _, cols = read_recording(run.recording)
    row = int(np.flatnonzero(cols["cycle"] == applied)[0])
    u = cols["u_cmd_v"]
    s = cols["s"][row]
    jump = u[row] - u[row - 1]
    expected = -4.7 * math.sqrt(abs(s)) * math.copysign(1.0, -s)
    assert abs(jump - expected) < 0.05 + 0.1 * abs(expected), (jump, expected)
    before = np.abs(np.diff(u[row - 20:row]))
    assert before.max() < 0.2 * abs(expected)


def test_virtual_clock_change_and_api_stop(live_run):
    run = live_run(clock="virtual", rate_hz=200.0, duration_s=4000.0,
                   env={"EHSS_RT_LOG": "info"})
    run.wait_for(lambda s: s["state"] == "running", what="running")
    status, ack = run.post("/api/params", {"controller.sta.k2": 0.02,
                                           "controller.do.w_q_rad_s": 2.0})
    assert status == 200, ack
    assert set(ack["values"]) == {"controller.sta.k2", "controller.do.w_q_rad_s"}
    status, body = run.post("/api/stop", {})
    assert status == 200 and "not an emergency stop" in body["note"].lower()
    summary = run.finish()
    assert summary["stopped_by_operator"] is True
    assert summary["cycles"] < 4000 * 200
    params = [e for e in run.events() if e["kind"] == "param"]
    assert {e["name"] for e in params} == {"controller.sta.k2", "controller.do.w_q_rad_s"}
    assert {e["cycle"] for e in params} == {ack["applied_cycle"]}  # one atomic change
    assert any("console.change" in line for line in run.stderr)
    assert any("console.stop" in line for line in run.stderr)


def test_token_from_environment_and_refused_while_tripped(live_run, tmp_path):
    # the load rests at 0.05 m and steps to 0.15 m: a 0.1 m upper limit trips on the way;
    # the tail keeps the loop (and the console) up long enough to ask.
    run = live_run(clock="real", rate_hz=200.0, token=None,
                   env={"EHSS_RT_CONSOLE_TOKEN": f"envop:{SECRET}"},
                   extra=["--set", "safety.position_max_m=0.1", "--set", "safety.tail_s=6"])
    assert not any("console token:" in line for line in run.stderr)  # given, not generated
    run.wait_for(lambda s: s["state"] == "tripped", timeout_s=90, what="the trip")
    status, body = run.get("/api/status")
    assert "position_limit" in (body["trip"] or "")
    status, err = run.post("/api/params", {"controller.sta.k1": 5.0})
    assert status == 409 and "tripped" in err["error"]
    run.finish()
    assert not [e for e in run.events() if e["kind"] == "param"]
    states = [e["new"] for e in run.events() if e["kind"] == "state"]
    assert "tripped" in states


def _console_pid(parent: int) -> int:
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmd = f.read()
        except OSError:
            continue
        if ppid == parent and b"ehss_rt.console.server" in cmd:
            return int(entry)
    raise AssertionError("no console process")


def test_a_stuck_then_killed_console_changes_nothing_in_the_loop(live_run):
    import signal
    import time

    run = live_run(clock="real", rate_hz=200.0, duration_s=6.0)
    run.wait_for(lambda s: s["state"] == "running", what="running")
    pid = _console_pid(run.proc.pid)
    os.kill(pid, signal.SIGSTOP)  # stuck: the loop never waits on it
    time.sleep(1.5)
    os.kill(pid, signal.SIGKILL)  # and then gone
    out, _ = run.proc.communicate(timeout=120)
    assert run.proc.returncode == 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["trip"] is None
    assert summary["cycles_planned"] == 6 * 200, summary
    assert summary["rows_recorded"] == summary["cycles"]  # every cycle run is recorded
    assert (run.recording.parent / "live.params.toml").exists()  # autosaved by the loop's side


def test_dry_run_takes_the_console_too(live_run):
    run = live_run(command="dry-run", clock="virtual", rate_hz=200.0, duration_s=3000.0)
    status = run.wait_for(lambda s: s["state"] == "running", what="running")
    assert status["dry_run"] is True
    code, ack = run.post("/api/params", {"reference.amplitude_m": 0.05})
    assert code == 200, ack
    summary = run.finish()
    assert summary["dry_run"] is True and summary["stopped_by_operator"] is True
    assert [e["new"] for e in run.events() if e["kind"] == "param"] == [0.05]
