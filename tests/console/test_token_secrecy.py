"""The operator's secret is on no command line and in no side process's environment: a HIL
run with the console and the status line, its token given in EHSS_RT_CONSOLE_TOKEN; every
child of the loop's process is found in /proc and its cmdline and environ are read, as
another local user (cmdline) or the same one (environ) could. The console must still hold
the secret (it came down a pipe): a write with it is taken."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from live_console import raw_request

SECRET = b"not-on-any-command-line-0451"
ROOT = Path(__file__).resolve().parents[2]


def _children(pid: int) -> dict[int, bytes]:
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    out[int(entry)] = f.read()
        except (OSError, ValueError):
            continue
    return out


def _descendants(pid: int) -> dict[int, bytes]:
    """Every process below ``pid`` (children, their children, ...) and its cmdline."""
    out: dict[int, bytes] = {}
    todo = [pid]
    while todo:
        for child, cmdline in _children(todo.pop()).items():
            out[child] = cmdline
            todo.append(child)
    return out


def test_the_secret_reaches_the_console_and_no_other_process(tmp_path):
    env = {**os.environ, "EHSS_RT_CONSOLE_TOKEN": "keeper:" + SECRET.decode()}
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehss_rt.cli", "run", str(ROOT / "config/hil-modbus-tcp.toml"),
         "--console", "127.0.0.1:0", "--duration", "120", "--no-plot",
         "--record", str(tmp_path / "r.ehrec"), "--set", "loop.overrun_max_total=1000000",
         "--set", "loop.overrun_max_consecutive=100000"],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    lines: list[bytes] = []
    url_seen = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if b"console: http://" in line:
                url_seen.set()
        url_seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert url_seen.wait(90), b"".join(lines)
        url = re.search(rb"console: (http://\S+)/", b"".join(lines)).group(1).decode()
        kinds = {"ehss_rt.core.recorder_writer": None, "ehss_rt.status": None,
                 "plant-server": None, "ehss_rt.console.server": None}
        deadline = time.monotonic() + 60
        while None in kinds.values() and time.monotonic() < deadline:
            for pid, cmdline in _children(proc.pid).items():
                for kind in kinds:
                    if kind.encode() in cmdline:
                        kinds[kind] = pid
            time.sleep(0.2)
        assert None not in kinds.values(), kinds  # every side process was found
        with open(f"/proc/{proc.pid}/cmdline", "rb") as f:
            assert SECRET not in f.read()  # not on the loop's own command line either
        for kind, pid in kinds.items():
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                assert SECRET not in f.read(), kind
            with open(f"/proc/{pid}/environ", "rb") as f:
                environ = f.read()
            assert SECRET not in environ, kind
            assert b"EHSS_RT_CONSOLE_TOKEN=" not in environ, kind
        # not only the side processes named above: any process the run started (Python's
        # own helpers too, e.g. multiprocessing's resource tracker) starts without it
        for pid, cmdline in _descendants(proc.pid).items():
            try:
                with open(f"/proc/{pid}/environ", "rb") as f:
                    environ = f.read()
            except OSError:
                continue  # it ended meanwhile
            assert SECRET not in environ and SECRET not in cmdline, cmdline[:120]
        status, body = raw_request(url, "POST", "/api/params", [
            (b"Authorization", b"Bearer " + SECRET), (b"Content-Type", b"application/json")],
            b'{"controller.sta.k1": 4.8}')
        assert status == 200, body  # the console has the secret all the same
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=120)
        reader.join(10)
    assert SECRET not in b"".join(lines)  # given, so never printed
