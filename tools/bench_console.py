"""Console benchmark: what the console, a browser and live changes cost the loop.

    python tools/bench_console.py [--seconds 10] [--repeats 3] [--rate 1000] [--screenshot PNG]
    python tools/bench_console.py --parts change,storm [--seconds 10] [--repeats 3]

``--parts browser`` (the default):
Alternating runs in one invocation (off, on, off, on, ...), so both modes see the same
machine load: each run is ``ehss-rt run`` on the real clock; "on" adds ``--console`` and a
headless Chromium (Debian's, through its chromedriver) showing the page. Figures:

- loop TET p99 with the console + browser over without (median of the runs; goal <= 1.1x),
  from each recording over its last ``--seconds`` of loop time: by then the browser is
  attached and the gain changes are made (each run lasts ``--seconds`` + WARMUP_S);
- loop row -> browser latency: at each WebSocket message the page takes Date.now() minus the
  wall time of the newest row's deadline (the loop's first deadline, published in the
  mailbox, plus t_s) (goal p99 <= 100 ms);
- change -> applied, in cycles: the cycle that first used a new gain minus the cycle that was
  running when the console wrote it to the mailbox (goal <= 2).

``--parts change``: the cost of a change to the cycles that handle it, against the cycles
without one in the same run: for each of the five cycles that handle it (judge, apply,
publish, audit, acknowledge), its TET (and read time) minus the median of the 200 cycles before;
medians over 40 changes of one value (``controller.sta.k1``) and 40 of every tunable at once
(limits and the reference at their live values: valid, not loosened); the figure is the
worst of the five cycles' medians (the old release did all
of it in one cycle, so its figure is that cycle's).

``--parts storm``: runs of quiet, storm, quiet (``--seconds`` each after the warm-up), two
kinds. **Through the mailbox** (``mailbox``): the console's HTTP surface now limits writes
per operator token (5 a second, burst 10), so no honest set of HTTP clients can make the
loop take hundreds of changes a second any more (the previous release's storm gave each
request its own 127.0.x.x address to get past a per-address limit, which no longer exists).
To load the loop's side of the hand-over as hard as it can be loaded, 4 storm clients are
forked from the loop's process after its set-up (the mailbox block is inherited; its name is
gone once the console has mapped it) and post valid gain changes straight into the mailbox,
one in flight at a time as the console keeps it, each waiting for its ack (1 ms polls, as
the console's): hundreds a second, judged, applied, published, audited and acknowledged by
the loop like any other. The forked clients drop real-time scheduling and leave the loop's
CPU, as every side process does. **Through HTTP** (``http``): 4 client threads post the same
valid changes to ``POST /api/params`` with the token as fast as the console answers: the
operator's write budget lets 5 a second through, the rest get 429 (counted); this measures
what a flood of authenticated writes costs the loop, not the loop's change path. Figures:
TET p99 in the storm over TET p99 in the quiet windows of the same run (goal <= 1.1x), and
the changes applied per second.

Prints one JSON object. On a shared VM the figures are noisy: compare ratios from one run.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import itertools
import json
import os
import platform
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.core.recorder import column, read_recording

SECRET = "bench-console-token"
WARMUP_S = 8.0  # loop time for the console and the browser to come up, not measured


def _percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def _post(url: str, body: dict[str, Any]) -> dict[str, Any]:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Authorization": f"Bearer {SECRET}"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def _browser(width: int = 1500, height: int = 1250) -> Any:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_path = shutil.which("chromedriver") or "/usr/bin/chromedriver"
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}", "--hide-scrollbars"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(executable_path=driver_path), options=opts)


def _wait_loop_time(driver: Any, t_s: float) -> None:
    deadline = time.monotonic() + t_s + 30
    while time.monotonic() < deadline and (driver.execute_script("return ehss.lastT") or 0) < t_s:
        time.sleep(0.05)


def one_run(tmp: Path, i: int, seconds: float, rate: float, console: bool,
            screenshot: str | None) -> dict[str, Any]:
    rec = tmp / f"run{i}.ehrec"
    cmd = [sys.executable, "-m", "ehss_rt.cli", "run", "--duration", str(seconds + WARMUP_S),
           "--json",
           "--quiet", "--no-plot", "--record", str(rec), "--set", f"loop.rate_hz={rate}",
           "--set", "loop.overrun_max_total=1000000",
           "--set", "loop.overrun_max_consecutive=100000"]
    if console:
        cmd += ["--console", "127.0.0.1:0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "EHSS_RT_CONSOLE_TOKEN": SECRET})
    lines: list[str] = []
    url_seen = threading.Event()
    url: list[str] = []

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            m = re.search(r"console: (http://\S+)", line)
            if m and not url:
                url.append(m.group(1).rstrip("/"))
                url_seen.set()
        url_seen.set()

    threading.Thread(target=read, daemon=True).start()
    out: dict[str, Any] = {"console": console}
    driver = None
    try:
        if console:
            url_seen.wait(60)
            base = url[0]
            driver = _browser()
            driver.get(base + "/")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not driver.execute_script(
                    "return window.ehss && ehss.lastCycle > 0"):
                time.sleep(0.1)
            attached_t_s = driver.execute_script("return ehss.lastT")
            out["attached_t_s"] = attached_t_s
            hand_over = []
            for k, k1 in enumerate((4.5, 4.7, 4.6, 4.7, 4.8, 4.7)):
                ack = _post(base + "/api/params", {"controller.sta.k1": k1})
                if "queued_cycle" in ack:
                    hand_over.append(ack["applied_cycle"] - ack["queued_cycle"])
                time.sleep(0.4 if k < 5 else 0.1)
            if screenshot:  # a new step target late in the run, so the picture shows one
                driver.find_element("id", "token").send_keys(SECRET)
                _wait_loop_time(driver, WARMUP_S + seconds - 7.0)
                _post(base + "/api/params", {"reference.amplitude_m": 0.12})
                _wait_loop_time(driver, WARMUP_S + seconds - 3.0)
                driver.save_screenshot(screenshot)
            out["hand_over_cycles"] = hand_over
            out["latency_ms"] = driver.execute_script("return ehss.latencies.slice(20)")
        stdout, _ = proc.communicate(timeout=seconds + 120)
    finally:
        if driver is not None:
            driver.quit()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(60)
    summary = json.loads(stdout.strip().splitlines()[-1])
    header, data = read_recording(rec)
    t = column(data, header, "t_s")
    tet = column(data, header, "tet_us")[t >= WARMUP_S]
    out.update({"tet_p99_us": float(np.percentile(tet, 99)),
                "tet_p50_us": float(np.percentile(tet, 50)),
                "overruns": summary["overruns"], "cycles": summary["cycles"]})
    return out


def _live_run(tmp: Path, i: int, duration_s: float, rate: float
              ) -> tuple[subprocess.Popen[str], str, Path]:
    """``ehss-rt run --console`` with the token from the environment; (process, url, rec)."""
    rec = tmp / f"run{i}.ehrec"
    cmd = [sys.executable, "-m", "ehss_rt.cli", "run", "--duration", str(duration_s),
           "--json", "--quiet", "--no-plot", "--record", str(rec),
           "--set", f"loop.rate_hz={rate}", "--set", "loop.overrun_max_total=1000000",
           "--set", "loop.overrun_max_consecutive=100000", "--console", "127.0.0.1:0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "EHSS_RT_CONSOLE_TOKEN": SECRET})
    assert proc.stderr is not None
    for line in proc.stderr:
        m = re.search(r"console: (http://\S+)", line)
        if m:
            threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep it drained
            return proc, m.group(1).rstrip("/"), rec
    raise RuntimeError(f"no console URL; exit status {proc.wait()}")


def _post_from(url: str, body: dict[str, Any], source: str) -> tuple[int, dict[str, Any]]:
    host, port = url.split("//")[1].split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=30, source_address=(source, 0))
    try:
        conn.request("POST", "/api/params", json.dumps(body),
                     {"Authorization": f"Bearer {SECRET}", "X-Console-Client": "bench"})
        r = conn.getresponse()
        return r.status, json.loads(r.read())
    finally:
        conn.close()


def _wait_running(url: str, t_s: float) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with urllib.request.urlopen(url + "/api/status", timeout=30) as r:
            status = json.loads(r.read())
        if status["state"] == "running" and (status["t_s"] or 0.0) >= t_s:
            return
        time.sleep(0.05)
    raise RuntimeError("the run did not reach running")


def _finish(proc: subprocess.Popen[str], rec: Path) -> tuple[dict[str, Any], np.ndarray]:
    """Stop the run; (the recording's header, its rows)."""
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=120)
    return read_recording(rec)


def change_run(tmp: Path, i: int, rate: float, n_changes: int) -> dict[str, Any]:
    proc, url, rec = _live_run(tmp, i, WARMUP_S + 2.0 * n_changes * 0.25 + 30.0, rate)
    sources = (f"127.0.0.{2 + j}" for j in itertools.count())
    try:
        _wait_running(url, 2.0)
        with urllib.request.urlopen(url + "/api/params", timeout=30) as r:
            params = json.loads(r.read())["params"]
        every = {name: p["value"] for name, p in params.items()}
        cycles: dict[str, list[int]] = {"one": [], "all": []}
        for k in range(2 * n_changes):
            part = "one" if k % 2 == 0 else "all"
            k1 = 4.7 if k % 4 < 2 else 4.8
            body = {"controller.sta.k1": k1} if part == "one" else {**every,
                                                                    "controller.sta.k1": k1}
            status, ack = _post_from(url, body, next(sources))
            if status != 200:
                raise RuntimeError(f"change refused: {status} {ack}")
            cycles[part].append(ack["applied_cycle"])
            time.sleep(0.25)
    finally:
        header, data = _finish(proc, rec)
    cycle = column(data, header, "cycle").astype(int)
    row_of = {c: r for r, c in enumerate(cycle)}
    out: dict[str, Any] = {"tunables": len(every)}
    # A change is handled at the top of the cycle (inside its read phase), over the cycle
    # before the applied one (judged), the applied one, and the three after (the live values
    # published, the audit, the ack); the release before did it all in the applied one. Per
    # change and cycle: its extra over the median of the 200 cycles before; summarised per
    # cycle over the changes (a median per cycle, not a max over noisy cycles, which would be
    # biased up).
    for name in ("tet_us", "read_us"):
        values = column(data, header, name)
        for part, applied in cycles.items():
            extra: list[list[float]] = [[], [], [], [], []]
            for c in applied:
                r = row_of.get(c)
                if r is None or r < 201 or r + 3 >= len(values):
                    continue
                base = float(np.median(values[r - 201:r - 1]))
                for q in range(5):
                    extra[q].append(float(values[r - 1 + q]) - base)
            out[f"{part}_{name}"] = extra
    return out


def _storm_window(header: dict[str, Any], data: np.ndarray, rate: float, t0: float,
                  applied: list[int], refused: dict[Any, int]) -> dict[str, Any]:
    cycle = column(data, header, "cycle")
    tet = column(data, header, "tet_us")
    first, last = min(applied), max(applied)
    in_storm = (cycle >= first) & (cycle <= last)
    quiet = ((cycle >= t0 * rate) & (cycle < first)) | (cycle > last)
    storm_s = (last - first) / rate
    return {"storm_tet_p99_us": float(np.percentile(tet[in_storm], 99)),
            "quiet_tet_p99_us": float(np.percentile(tet[quiet], 99)),
            "storm_tet_p50_us": float(np.percentile(tet[in_storm], 50)),
            "quiet_tet_p50_us": float(np.percentile(tet[quiet], 50)),
            "changes_per_s": len(applied) / storm_s if storm_s > 0 else None,
            "changes": len(applied), "refused": refused}


def storm_run_http(tmp: Path, i: int, rate: float, seconds: float, clients: int = 4
                   ) -> dict[str, Any]:
    proc, url, rec = _live_run(tmp, i, WARMUP_S + 3 * seconds + 30.0, rate)
    applied: list[int] = []
    refused: dict[Any, int] = {}
    try:
        _wait_running(url, WARMUP_S)
        with urllib.request.urlopen(url + "/api/status", timeout=30) as r:
            t0 = json.loads(r.read())["t_s"]
        time.sleep(seconds)  # quiet
        stop = time.monotonic() + seconds

        def client(c: int) -> None:
            for n in itertools.count():
                if time.monotonic() >= stop:
                    return
                status, ack = _post_from(url, {"controller.sta.k1": 4.6 + 0.01 * (n % 20)},
                                         "127.0.0.1")
                if status == 200:
                    applied.append(ack["applied_cycle"])
                else:
                    refused[status] = refused.get(status, 0) + 1

        threads = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        time.sleep(seconds)  # quiet again
    finally:
        header, data = _finish(proc, rec)
    return _storm_window(header, data, rate, t0, applied, refused)


def _storm_client(buf: memoryview, lock: Any, index: int, c: int, start_at: float,
                  stop_at: float) -> None:
    """One forked storm client: valid k1 changes straight into the mailbox, one in flight."""
    from ehss_rt.core.mailbox import MailboxClient
    from ehss_rt.core.sidecar import loop_cpu_of_this_process, side_cpus

    with contextlib.suppress(OSError):  # never real-time, never on the loop's CPU
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    cpus = side_cpus(loop_cpu_of_this_process())
    if cpus:
        os.sched_setaffinity(0, cpus)
    # the console's end of the mailbox on the block inherited through fork (its name is
    # gone once the console has mapped it): MailboxClient without its attach
    client = MailboxClient.__new__(MailboxClient)
    client.buf = buf
    time.sleep(max(0.0, start_at - time.monotonic()))
    n = 0
    while time.monotonic() < stop_at:
        with lock:
            while client.busy() and time.monotonic() < stop_at + 5.0:
                time.sleep(0.001)
            seq = client.submit([(index, 4.6 + 0.01 * (n % 20))], f"storm{c}@fork")
            while client.ack_seq() != seq and time.monotonic() < stop_at + 5.0:
                time.sleep(0.001)
        n += 1


def storm_child(spec: dict[str, Any]) -> int:
    """``--storm-child``: the loop's process of a mailbox storm (see the module's doc)."""
    import multiprocessing

    from ehss_rt.config import load_config
    from ehss_rt.console import make_options
    from ehss_rt.runner import Run, RunOptions

    rate, seconds, clients = spec["rate"], spec["seconds"], spec["clients"]
    cfg = load_config(None, [f"loop.rate_hz={rate}", f"loop.duration_s={WARMUP_S + 3 * seconds}",
                             "loop.overrun_max_total=1000000",
                             "loop.overrun_max_consecutive=100000"])
    stages = Run.configure(cfg, RunOptions(record_path=spec["record"],
                                           console=make_options("127.0.0.1:0", None)))
    stages.activate()
    box = stages.live.mailbox
    index = [b.name for b in box.bindings].index("controller.sta.k1")
    lock = multiprocessing.get_context("fork").Lock()  # one request in flight
    start_at = time.monotonic() + WARMUP_S + seconds
    kids = []
    for c in range(clients):
        pid = os.fork()
        if pid == 0:
            try:
                _storm_client(box.buf, lock, index, c, start_at, start_at + seconds)
            finally:
                os._exit(0)
        kids.append(pid)
    try:
        stages.execute()
    finally:
        stages.deactivate()
        for pid in kids:
            os.waitpid(pid, 0)
    return 0


def storm_run_mailbox(tmp: Path, i: int, rate: float, seconds: float, clients: int = 4
                      ) -> dict[str, Any]:
    rec = tmp / f"run{i}.ehrec"
    spec = {"rate": rate, "seconds": seconds, "clients": clients, "record": str(rec)}
    subprocess.run([sys.executable, __file__, "--storm-child", json.dumps(spec)], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
    header, data = read_recording(rec)
    events = [json.loads(line) for line in
              rec.with_name(rec.name + ".events").read_text().splitlines() if line.strip()]
    applied = [e["cycle"] for e in events if e["kind"] == "param"
               and e["who"].startswith("storm")]
    refused = {"loop": sum(e["kind"] == "param_refused" for e in events)}
    return _storm_window(header, data, rate, WARMUP_S, applied, refused)


def _spread(values: list[float]) -> dict[str, Any]:
    return {"median": statistics.median(values), "p10": _percentile(values, 0.1),
            "p90": _percentile(values, 0.9), "n": len(values)}


def changes_main(a: argparse.Namespace, parts: set[str]) -> dict[str, Any]:
    result: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M"), "machine": f"{platform.node()} "
        f"({os.cpu_count()} CPUs, Python {platform.python_version()})", "rate_hz": a.rate,
        "load_average": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        if "change" in parts:
            runs = [change_run(Path(tmp), r, a.rate, 40) for r in range(a.repeats)]
            result["tunables"] = runs[0]["tunables"]
            for name in ("tet_us", "read_us"):
                for part in ("one", "all"):
                    per_cycle = [_spread([x for r in runs for x in r[f"{part}_{name}"][q]])
                                 for q in range(5)]
                    medians = [c["median"] for c in per_cycle]
                    result[f"change_extra_{name}_{part}"] = {
                        "worst_cycle_median": max(medians), "sum_of_medians": sum(medians),
                        "judge_apply_publish_audit_ack": per_cycle}
        if "storm" in parts:
            for kind, storm in (("mailbox", storm_run_mailbox), ("http", storm_run_http)):
                runs = [storm(Path(tmp), 100 + r, a.rate, a.seconds) for r in range(a.repeats)]
                ratios = [r["storm_tet_p99_us"] / r["quiet_tet_p99_us"] for r in runs]
                result[f"storm_{kind}"] = {"tet_p99_ratio_median": statistics.median(ratios),
                                           "ratios": ratios, "runs": runs}
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--screenshot", metavar="PNG", help="save the page of the last run")
    p.add_argument("--parts", default="browser", help="browser, change, storm (comma list)")
    p.add_argument("--storm-child", metavar="JSON", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.storm_child:
        return storm_child(json.loads(a.storm_child))
    parts = set(a.parts.split(","))
    if parts & {"change", "storm"}:
        print(json.dumps(changes_main(a, parts), indent=2))
        if "browser" not in parts:
            return 0
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.repeats):
            for console in (False, True):
                last = r == a.repeats - 1 and console
                runs.append(one_run(Path(tmp), len(runs), a.seconds, a.rate, console,
                                    a.screenshot if last else None))
                print(f"run {len(runs)}: console={console} TET p99 "
                      f"{runs[-1]['tet_p99_us']:.1f} us", file=sys.stderr)
    off = [r["tet_p99_us"] for r in runs if not r["console"]]
    on = [r["tet_p99_us"] for r in runs if r["console"]]
    lat = [x for r in runs if r["console"] for x in r["latency_ms"]]
    hand = [x for r in runs if r["console"] for x in r["hand_over_cycles"]]
    result = {
        "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.node()} "
        f"({os.cpu_count()} CPUs, Python {platform.python_version()})",
        "seconds": a.seconds, "repeats": a.repeats, "rate_hz": a.rate,
        "tet_p99_us": {"off_median": statistics.median(off), "on_median": statistics.median(on),
                       "ratio": statistics.median(on) / statistics.median(off),
                       "off": off, "on": on},
        "tet_p50_us": {"off_median": statistics.median(r["tet_p50_us"] for r in runs
                                                       if not r["console"]),
                       "on_median": statistics.median(r["tet_p50_us"] for r in runs
                                                      if r["console"])},
        "row_to_browser_ms": {"p50": _percentile(lat, 0.5), "p99": _percentile(lat, 0.99),
                              "max": max(lat) if lat else None, "samples": len(lat)},
        "change_to_applied_cycles": {"max": max(hand) if hand else None,
                                     "median": statistics.median(hand) if hand else None,
                                     "samples": hand},
        "overruns": {"off": [r["overruns"] for r in runs if not r["console"]],
                     "on": [r["overruns"] for r in runs if r["console"]]},
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
