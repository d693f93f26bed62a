"""Helpers for the console tests: a running loop with its console, driven from outside:
``ehss-rt run --console`` in a subprocess, its URL read from stderr, and a plain HTTP client
(urllib) against it.
The clients here know the API from its documentation only: no import of the server."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

TOKEN_NAME = "tester"
SECRET = "s3cret-token-for-tests"
TOKEN = f"{TOKEN_NAME}:{SECRET}"

def read_recording(path: Path | str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(header, column name -> array) of a recording, read with numpy alone as the README's
    format section says (not through the project's reader)."""
    with open(path, "rb") as f:
        assert f.readline() == b"EHSSREC1\n"
        header = json.loads(f.readline())
    n, off = header["ncols"], header["data_offset"]
    rows = (os.path.getsize(path) - off) // (8 * n)
    data = np.fromfile(path, dtype="<f8", offset=off, count=rows * n).reshape(rows, n)
    return header, {c: data[:, i] for i, c in enumerate(header["columns"])}



def raw_request(url: str, method: str, path: str, headers: list[tuple[bytes, bytes]] | None = None,
                body: bytes = b"", source: str | None = None, host: bytes | None = None,
                timeout_s: float = 30.0) -> tuple[int, bytes]:
    """One HTTP/1.1 request written byte by byte from RFC 9112 (any header bytes, any body,
    from any local source address), ``Connection: close``; returns (status, body)."""
    from urllib.parse import urlsplit

    u = urlsplit(url)
    sock = socket.create_connection((u.hostname, u.port), timeout=timeout_s,
                                    source_address=(source, 0) if source else None)
    try:
        head = [f"{method} {path} HTTP/1.1".encode(), b"Host: " + (host or u.netloc.encode()),
                b"Connection: close", b"Content-Length: " + str(len(body)).encode()]
        head += [k + b": " + v for k, v in headers or []]
        sock.sendall(b"\r\n".join(head) + b"\r\n\r\n" + body)
        got = b""
        while chunk := sock.recv(65536):
            got += chunk
    finally:
        sock.close()
    status_line, _, rest = got.partition(b"\r\n")
    _, _, payload = rest.partition(b"\r\n\r\n")
    return int(status_line.split(b" ", 2)[1]), payload


class LiveRun:
    def __init__(self, cwd: Path, *, clock: str = "real", rate_hz: float = 200.0,
                 duration_s: float = 120.0, extra: list[str] | None = None,
                 console: str | None = "127.0.0.1:0", token: str | None = TOKEN,
                 env: dict[str, str] | None = None, wait_url: bool = True,
                 command: str = "run") -> None:
        self.cwd = cwd
        self.recording = cwd / "live.ehrec"
        cmd = [sys.executable, "-m", "ehss_rt.cli", command, "--record", str(self.recording),
               "--quiet", "--no-plot", "--json", "--clock", clock,
               "--duration", str(duration_s), "--set", f"loop.rate_hz={rate_hz}",
               "--set", "loop.overrun_max_total=1000000",
               "--set", "loop.overrun_max_consecutive=100000"]
        if console is not None:
            cmd += ["--console", console]
        cmd += extra or []
        # the token through the environment, as documented (never on the command line)
        given = {"EHSS_RT_CONSOLE_TOKEN": token} if token is not None else {}
        self.proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, **given, **(env or {})})
        self.stderr: list[str] = []
        self.url = ""
        self._seen = threading.Event()
        self._reader = threading.Thread(target=self._read_stderr, daemon=True)
        self._reader.start()
        if wait_url:
            if not self._seen.wait(90):
                self.kill()
                raise AssertionError("no 'console: http://' line on stderr:\n"
                                     + "".join(self.stderr))
            assert self.url, "".join(self.stderr)

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr.append(line)
            m = re.search(r"console: (http://\S+)", line)
            if m and not self.url:
                self.url = m.group(1).rstrip("/")
                self._seen.set()
        self._seen.set()

    # -- HTTP -----------------------------------------------------------------------------
    def request(self, method: str, path: str, body: Any = None, token: str | None = SECRET,
                headers: dict[str, str] | None = None, raw: bytes | None = None
                ) -> tuple[int, Any]:
        data = raw if raw is not None else (
            None if body is None else json.dumps(body).encode())
        req = urllib.request.Request(self.url + path, data=data, method=method)
        if token:
            req.add_header("Authorization", f"Bearer {token}")
        for k, v in (headers or {}).items():
            req.add_header(k, v)
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                text = r.read().decode()
                status = r.status
        except urllib.error.HTTPError as e:
            text, status = e.read().decode(), e.code
        try:
            return status, json.loads(text)
        except json.JSONDecodeError:
            return status, text

    def get(self, path: str, **kw: Any) -> tuple[int, Any]:
        return self.request("GET", path, **kw)

    def post(self, path: str, body: Any = None, **kw: Any) -> tuple[int, Any]:
        return self.request("POST", path, body, **kw)

    def wait_for(self, predicate: Any, timeout_s: float = 60.0, what: str = "") -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status, body = self.get("/api/status")
            if status == 200 and predicate(body):
                return body
            time.sleep(0.05)
        raise AssertionError(f"timed out waiting for {what}; last status {body}")

    def finish(self, timeout_s: float = 120.0) -> dict[str, Any]:
        """Ask for a controlled stop (SIGTERM, as Ctrl-C) and return the run's JSON summary."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        # stdout alone: communicate() would also read stderr, racing the reader thread for
        # the last lines (a log line taken by it never reaches self.stderr)
        assert self.proc.stdout is not None
        chunks: list[str] = []
        drain = threading.Thread(target=lambda: chunks.append(self.proc.stdout.read()),
                                 daemon=True)
        drain.start()
        self.proc.wait(timeout=timeout_s)
        drain.join(10)
        self._reader.join(10)
        out = "".join(chunks)
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            raise AssertionError(f"no JSON summary; stdout {out!r}, stderr "
                                 f"{''.join(self.stderr)}") from None

    def events(self) -> list[dict[str, Any]]:
        path = self.recording.with_name(self.recording.name + ".events")
        if not path.exists():
            return []
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def live_run(tmp_path: Path):
    runs: list[LiveRun] = []

    def start(**kw: Any) -> LiveRun:
        run = LiveRun(tmp_path, **kw)
        runs.append(run)
        return run

    yield start
    for run in runs:
        if run.proc.poll() is None:
            run.proc.send_signal(signal.SIGTERM)
            try:
                run.proc.wait(60)
            except subprocess.TimeoutExpired:
                run.kill()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver") or (
    "/usr/bin/chromedriver" if Path("/usr/bin/chromedriver").exists() else None)


# Set by .ci/run: there a missing browser fails the run instead of skipping its tests (CI
# that passes without having run them says nothing about the page).
REQUIRE_BROWSER = "EHSS_RT_REQUIRE_BROWSER"


def browser_missing(reason: str) -> None:
    """Skip, or fail where the environment says the browser is required."""
    if os.environ.get(REQUIRE_BROWSER) == "1":
        pytest.fail(f"{reason}, and {REQUIRE_BROWSER}=1 requires it", pytrace=False)
    pytest.skip(reason)


@pytest.fixture
def browser():
    if not (CHROMIUM and CHROMEDRIVER):
        browser_missing("Debian's chromium and chromium-driver are not installed "
                        "(apt-get install chromium chromium-driver; .ci/run does this)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1000", "--disable-extensions", "--no-first-run"):
        opts.add_argument(arg)
    # The driver's path is given, so selenium-manager never tries to download anything.
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()
