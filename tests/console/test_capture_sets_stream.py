"""Triggered capture, parameter sets (save, diff, load, autosave), the PlotJuggler UDP stream
and the report's events, against one running loop."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import tomllib

import numpy as np
from live_console import read_recording

K1 = "controller.sta.k1"


def _wait_capture(run, count: int, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status, body = run.get("/api/capture")
        if len(body["files"]) >= count:
            return body
        time.sleep(0.1)
    raise AssertionError(f"no capture: {body}")


def _toml(tree: dict, prefix: str = "") -> str:
    """A minimal TOML writer for the test (tables and scalars), independent of the console's."""
    lines, subs = [], []
    for k, v in tree.items():
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    out = (f"[{prefix}]\n" if prefix and lines else "") + "".join(f"{x}\n" for x in lines)
    for k, v in subs:
        out += _toml(v, f"{prefix}.{k}" if prefix else k)
    return out


def test_capture_sets_stream_and_report(live_run, tmp_path):
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(10)
    port = udp.getsockname()[1]
    run = live_run(clock="real", rate_hz=200.0, extra=["--stream", f"udp://127.0.0.1:{port}"])
    assert any(f"udp://127.0.0.1:{port}" in line for line in run.stderr)
    run.wait_for(lambda s: s["state"] == "running" and s["cycle"] > 100,
                 what="running")

    # -- PlotJuggler stream: one JSON object per datagram, loop timestamps, bounded rate
    got, t_end = [], time.monotonic() + 2.0
    while time.monotonic() < t_end:
        got.append(json.loads(udp.recv(65536)))
    udp.close()
    stamps = [g["timestamp"] for g in got]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert all(abs(g["timestamp"] - g["cycle"] / 200.0) < 1e-9 for g in got)
    assert "position_m" in got[-1]
    assert 20 <= len(got) <= 2.0 * 100 * 1.5 + 50  # default 100 datagrams/s at most

    # -- capture: rising edge on the position (the load is moving up the 0.1 m step)
    level = run.get("/api/status")[1]["position_m"] + 0.002
    spec = {"channel": "position_m", "level": level, "edge": "rising", "pre_fraction": 0.25,
            "length_s": 1.0, "mode": "single"}
    code, body = run.post("/api/capture", spec)
    assert code == 200 and body["state"] == "armed", body
    code, body = run.post("/api/capture", {**spec, "edge": "sideways"})
    assert code == 400 and "edge" in body["error"]
    cap = _wait_capture(run, 1)["files"][0]
    header, cols = read_recording(cap["path"])
    assert len(cols["t_s"]) == 200 and header["capture"]["channel"] == "position_m"
    x = cols["position_m"]
    pre = 50  # 25 % of 200 rows
    assert x[pre - 1] < level <= x[pre]
    assert int(cols["cycle"][pre]) == cap["trigger_cycle"]
    captured = np.column_stack([cols[c] for c in header["columns"]])
    # force: a capture now, whatever the signal does
    assert run.post("/api/capture/force", {})[0] == 200
    forced = _wait_capture(run, 2)["files"][1]
    report = subprocess.run([sys.executable, "-m", "ehss_rt.cli", "report", forced["path"],
                             "--json"], capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    assert json.loads(report.stdout)["cycles_live"] > 100

    # -- parameter sets
    code, original = run.get("/api/sets/live")
    assert code == 200 and tomllib.loads(original)["controller"]["sta"]["k1"] == 4.7
    code, ack = run.post("/api/params", {K1: 5.0})
    assert code == 200, ack
    code, saved = run.post("/api/sets/save", {})
    assert code == 200 and os.path.exists(saved["path"])
    assert tomllib.loads(open(saved["path"]).read())["controller"]["sta"]["k1"] == 5.0
    code, d = run.post("/api/sets/diff", {"a": original, "b": saved["toml"]}, token=None)
    assert code == 200 and {"name": K1, "a": 4.7, "b": 5.0, "live": True} in d["diff"]
    code, d = run.post("/api/sets/diff", {"a": saved["toml"], "b": "live"}, token=None)
    assert code == 200 and d["diff"] == []
    time.sleep(0.3)
    code, loaded = run.request("POST", "/api/sets/load", raw=original.encode(),
                               token="s3cret-token-for-tests")
    assert code == 200 and loaded["values"] == {K1: 4.7}, loaded
    code, bad = run.request("POST", "/api/sets/load", raw=b"[controller\nk1 = ",
                            token="s3cret-token-for-tests")
    assert code == 400 and "TOML" in bad["error"]
    # a set that differs in keys no running loop can change: refused, naming every one of
    # them, nothing applied (the tunable k1 = 6.0 in it included); the diff marks them
    other = tomllib.loads(original)
    other["loop"]["rate_hz"] = 1000.0
    other["controller"]["kind"] = "pid"
    other["plant"]["model"] = "interval"
    other["safety"]["stale_cycles"] += 7
    other["controller"]["sta"]["k1"] = 6.0
    text = _toml(other)
    time.sleep(0.3)
    code, refused = run.request("POST", "/api/sets/load", raw=text.encode(),
                                token="s3cret-token-for-tests")
    assert code == 409, refused
    assert {d["name"] for d in refused["not_live"]} == {
        "loop.rate_hz", "controller.kind", "plant.model", "safety.stale_cycles"}, refused
    assert "loop.rate_hz" in refused["error"]
    code, d = run.post("/api/sets/diff", {"a": "live", "b": text}, token=None)
    assert code == 200
    assert {(x["name"], x["live"]) for x in d["diff"]} == {
        ("loop.rate_hz", False), ("controller.kind", False), ("plant.model", False),
        ("safety.stale_cycles", False), (K1, True)}, d
    assert run.get("/api/params")[1]["params"][K1]["value"] == 4.7
    time.sleep(0.3)
    code, ack = run.post("/api/params", {K1: 5.5})
    assert code == 200
    run.finish()

    # the capture holds every cycle (consecutive rows of the recording), not the decimation
    rh, rec = read_recording(run.recording)
    start = int(np.flatnonzero(rec["cycle"] == captured[0, header["columns"].index("cycle")])[0])
    whole = np.column_stack([rec[c] for c in rh["columns"]])[start:start + len(captured)]
    assert np.array_equal(whole, captured, equal_nan=True)

    changes = [(e["name"], e["new"]) for e in run.events() if e["kind"] == "param"]
    assert changes == [(K1, 5.0), (K1, 4.7), (K1, 5.5)]
    # autosave: the final set beside the recording, and ehss-rt run accepts it
    auto = run.recording.with_name("live.params.toml")
    assert tomllib.loads(auto.read_text())["controller"]["sta"]["k1"] == 5.5
    again = subprocess.run([sys.executable, "-m", "ehss_rt.cli", "run", str(auto), "--clock",
                            "virtual", "--duration", "0.2", "--json", "--no-plot", "--record",
                            str(tmp_path / "again.ehrec")], capture_output=True, text=True,
                           timeout=120, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    h, _ = read_recording(tmp_path / "again.ehrec")
    assert h["config"]["controller"]["sta"]["k1"] == 5.5

    # the report shows the events in its JSON and marks them on its plot
    png = tmp_path / "report.png"
    report = subprocess.run([sys.executable, "-m", "ehss_rt.cli", "report",
                             str(run.recording), "--json", "--plot", str(png)],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    events = json.loads(report.stdout)["events"]
    assert [(e["name"], e["new"]) for e in events if e["kind"] == "param"] == changes
    assert png.stat().st_size > 10_000
