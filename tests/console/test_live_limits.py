"""Limits only tighten while live, and the loop is the judge: clients racing each other, a
stalled loop whose ack comes late, a reference target beyond the limits. The clients are
plain ``http.client`` connections written here from docs/console.md (not the server's code,
not live_console's helper); what the loop applied is read from the recording's event stream.
"""

from __future__ import annotations

import http.client
import json
import os
import signal
import threading
import time
from urllib.parse import urlsplit

from live_console import SECRET

U_MAX = "safety.u_max_v"


def _post(url: str, body: dict, client_id: str = "") -> tuple[int, dict]:
    """One write on its own connection."""
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    headers = {"Authorization": f"Bearer {SECRET}", "Content-Type": "application/json"}
    if client_id:
        headers["X-Console-Client"] = client_id
    try:
        conn.request("POST", "/api/params", json.dumps(body), headers)
        r = conn.getresponse()
        return r.status, json.loads(r.read())
    finally:
        conn.close()


def _get(url: str, path: str) -> dict:
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    try:
        conn.request("GET", path)
        r = conn.getresponse()
        assert r.status == 200
        return json.loads(r.read())
    finally:
        conn.close()


def _applied(run, name: str) -> list[tuple[float, float]]:
    return [(e["old"], e["new"]) for e in run.events()
            if e["kind"] == "param" and e["name"] == name]


def test_back_to_back_loosening_writes_never_loosen(live_run):
    """Rounds of two writes sent together from two connections: x, then x + 0.5. Each one
    alone is below the configured 10 V; the second loosens against the first. Whatever
    order they reach the loop in, the limit the loop applies only ever goes down, and a
    refused write says it would loosen the limit."""
    run = live_run(clock="real", rate_hz=200.0)
    run.wait_for(lambda s: s["state"] == "running", what="running")
    answers: list[tuple[float, int, dict]] = []
    for x in (8.0, 7.0, 6.0, 5.0):
        gate = threading.Barrier(2)

        def write(value: float, gate: threading.Barrier = gate, x: float = x) -> None:
            gate.wait()
            if value > x:
                time.sleep(0.002)  # just behind the first: inside its wait for the ack
            answers.append((value, *_post(run.url, {U_MAX: value})))

        threads = [threading.Thread(target=write, args=(v,)) for v in (x, x + 0.5)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    live = _get(run.url, "/api/params")["params"][U_MAX]["value"]
    run.finish()
    applied = _applied(run, U_MAX)
    assert applied, answers
    news = [new for _, new in applied]
    assert all(b < a for a, b in zip([10.0, *news[:-1]], news, strict=True)), (applied, answers)
    assert live == news[-1] == 5.0
    for value, status, body in answers:
        assert status in (200, 400, 409), (value, status, body)
        if status == 400:
            assert "loosen" in body["error"] and U_MAX in body["error"], body


def test_a_change_acked_late_is_pending_then_reported_and_judged_against_it(live_run):
    """The loop's process stopped (SIGSTOP) for longer than the console waits for an ack:
    the write gets 504 and stays pending (GET shows it, the live value is still the old
    one, a second write is refused while it waits); after SIGCONT the loop applies it, GET
    reports it as a late ack with the new value, and raising the limit back (6 -> 8) is
    refused: the recording shows 10 -> 6 only."""
    run = live_run(clock="real", rate_hz=200.0)
    run.wait_for(lambda s: s["state"] == "running", what="running")
    os.kill(run.proc.pid, signal.SIGSTOP)
    try:
        status, body = _post(run.url, {U_MAX: 6.0})
        assert status == 504, body
        params = _get(run.url, "/api/params")
        assert params["pending"]["values"] == {U_MAX: 6.0}
        assert params["params"][U_MAX]["value"] == 10.0  # what the loop uses: not yet 6
        status, body = _post(run.url, {U_MAX: 9.0})
        assert status == 409 and "pending" in body["error"], body
    finally:
        os.kill(run.proc.pid, signal.SIGCONT)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        params = _get(run.url, "/api/params")
        if params["pending"] is None:
            break
        time.sleep(0.05)
    assert params["pending"] is None and params["late_ack"]["status"] == 200, params
    assert params["late_ack"]["applied_cycle"] > 0
    assert params["params"][U_MAX]["value"] == 6.0
    status, body = _post(run.url, {U_MAX: 8.0})
    assert status == 400 and "loosen" in body["error"], body
    run.finish()
    assert _applied(run, U_MAX) == [(10.0, 6.0)]


def test_a_reference_target_beyond_the_live_limits_is_refused(live_run):
    """A step's target is base + offset + amplitude: amplitude 0.3 m from the base the loop
    set at enable goes beyond safety.position_max_m (0.295 m): refused with a 400 naming
    the limit, nothing applied, and the run does not trip."""
    run = live_run(clock="real", rate_hz=200.0)
    run.wait_for(lambda s: s["state"] == "running", what="running")
    status, body = _post(run.url, {"reference.amplitude_m": 0.3})
    assert status == 400 and "safety.position_max_m" in body["error"], body
    status, body = _post(run.url, {"reference.amplitude_m": 0.01})
    assert status == 200, body
    time.sleep(0.5)
    state = _get(run.url, "/api/status")
    assert state["state"] == "running" and state["trip"] is None, state
    summary = run.finish()
    assert summary.get("trip") in (None, {}), summary
    assert [new for _, new in _applied(run, "reference.amplitude_m")] == [0.01]


def test_a_reference_change_before_enable_cannot_slip_past_the_limits(live_run):
    """Before the valve is enabled a relative reference has no base: it becomes the position
    at enable. The supervisor waits 1000 healthy samples (5 s at 200 Hz) before it enables;
    a step amplitude of 0.3 m sent meanwhile would put the target 0.3 m above a base that
    is itself inside [0.005, 0.295] m, beyond the high limit whatever the base. The loop
    cannot judge a target it cannot know yet: nothing touching the reference or the
    position limits is applied before enable (409), and the run never trips."""
    run = live_run(clock="real", rate_hz=200.0, duration_s=60.0,
                   extra=["--set", "safety.startup_healthy_cycles=1000"])
    state = _get(run.url, "/api/status")
    assert state["state"] == "starting", state
    answers = [_post(run.url, {"reference.amplitude_m": 0.3}),
               _post(run.url, {"safety.position_max_m": 0.2})]
    assert _get(run.url, "/api/status")["state"] == "starting"  # all answered before enable
    for status, body in answers:
        assert status == 409 and "enable" in body["error"], answers
    run.wait_for(lambda s: s["state"] == "running", what="running")
    status, body = _post(run.url, {"reference.amplitude_m": 0.3})  # judged now: the base is set
    assert status == 400 and "safety.position_max_m" in body["error"], body
    params = _get(run.url, "/api/params")["params"]
    assert params["reference.amplitude_m"]["value"] == 0.1
    assert params["safety.position_max_m"]["value"] == 0.295
    summary = run.finish()
    assert summary.get("trip") in (None, {}), summary
    assert _applied(run, "reference.amplitude_m") == []
    assert _applied(run, "safety.position_max_m") == []


def _mailbox_address(pid: int) -> int:
    """Where the loop maps its mailbox: the one 4096-byte shared block under /dev/shm (the
    block's size and layout are in the docstring of ehss_rt/core/mailbox.py; the loop unlinks
    the name once the console has attached, so the block is reached through /proc/PID/mem)."""
    found = []
    with open(f"/proc/{pid}/maps") as f:
        for line in f:
            fields = line.split(maxsplit=5)
            if len(fields) == 6 and fields[5].startswith("/dev/shm/"):
                lo, hi = (int(x, 16) for x in fields[0].split("-"))
                if hi - lo == 4096:
                    found.append(lo)
    assert len(found) == 1, found
    return found[0]


def test_a_loop_stopped_inside_a_publish_gets_503_with_the_reason(live_run):
    """The loop is stopped inside a publish of its live values: played by writing an odd
    sequence number at byte 3072 (live_seq, "odd while the loop rewrites the values below")
    by hand, into the loop's own mapping. A read of the parameters answers 503 naming the
    stalled update instead of spinning (before: 500 after 100 000 yields); once the number
    is even again, 200."""
    import struct

    run = live_run(clock="real", rate_hz=200.0)
    run.wait_for(lambda s: s["state"] == "running", what="running")
    live_seq = _mailbox_address(run.proc.pid) + 3072
    with open(f"/proc/{run.proc.pid}/mem", "r+b", buffering=0) as mem:
        mem.seek(live_seq)
        seq = struct.unpack("=Q", mem.read(8))[0]
        assert seq % 2 == 0
        mem.seek(live_seq)
        mem.write(struct.pack("=Q", seq + 1))
        parts = urlsplit(run.url)
        conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
        try:
            conn.request("GET", "/api/params")
            r = conn.getresponse()
            status, raw = r.status, r.read()
        finally:
            conn.close()
        mem.seek(live_seq)
        mem.write(struct.pack("=Q", seq + 2))
    assert status == 503, (status, raw)
    assert "inside an update of its live values" in json.loads(raw)["error"], raw
    assert U_MAX in _get(run.url, "/api/params")["params"]
