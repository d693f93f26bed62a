"""Nobody can outvote the operator: a stop with the token is never refused (not by another
operator holding the console, not by a used-up rate limit, not by a flood), requests without
the token are charged to their own address, viewing slots are kept for pages with the token,
and half-open connections are closed. Clients written from RFC 9112 / RFC 6455 with raw
sockets and http.client; nothing of the server is imported. Starvation is measured as counts
of refused requests, never as durations."""

from __future__ import annotations

import base64
import http.client
import json
import os
import socket
import threading
import time
from urllib.parse import urlsplit

import pytest
from live_console import SECRET, LiveRun, raw_request

K1 = "controller.sta.k1"
BEARER = [(b"Authorization", b"Bearer " + SECRET.encode())]


class Flood:
    """Threads posting and reading without the token over kept-alive connections, as fast
    as they can; counts the answers by status."""

    def __init__(self, url: str, threads: int = 4) -> None:
        self.netloc = urlsplit(url).netloc
        self.codes: dict[tuple[str, int], int] = {}  # (method, status) -> count
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._run, args=(i,), daemon=True)
                        for i in range(threads)]

    def _run(self, i: int) -> None:
        conn = http.client.HTTPConnection(self.netloc, timeout=10)
        body = json.dumps({K1: 9.0})
        method = "POST" if i % 2 else "GET"
        while not self.stop.is_set():
            try:
                if method == "POST":
                    conn.request("POST", "/api/params", body=body,
                                 headers={"Content-Type": "application/json"})
                else:
                    conn.request("GET", "/api/status")
                r = conn.getresponse()
                r.read()
                code = r.status
            except (OSError, http.client.HTTPException):
                conn.close()
                conn = http.client.HTTPConnection(self.netloc, timeout=10)
                continue
            with self.lock:
                self.codes[method, code] = self.codes.get((method, code), 0) + 1

    def __enter__(self) -> Flood:
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(15)


def _post_k1(run: LiveRun, value: float, client: bytes = b"station-a") -> int:
    return raw_request(run.url, "POST", "/api/params", BEARER + [
        (b"X-Console-Client", client), (b"Content-Type", b"application/json")],
        json.dumps({K1: value}).encode())[0]


def test_the_operator_is_never_starved_and_a_stop_is_never_refused(live_run):
    run = live_run(clock="real", rate_hz=200.0, duration_s=300.0)
    run.wait_for(lambda s: s["state"] == "running", what="running")
    assert _post_k1(run, 4.8) == 200  # station A holds the console from now on
    with Flood(run.url) as flood:
        time.sleep(2.5)  # past the anonymous burst: the flood is being refused by now
        writes = []
        for i in range(10):  # the operator at 4 writes a second: under its 5 a second
            writes.append(_post_k1(run, 4.7 if i % 2 else 4.9))
            time.sleep(0.25)
        pages = [raw_request(run.url, "GET", path, BEARER if path.startswith("/api") else [])[0]
                 for path in ("/", "/static/console.js", "/static/uPlot.iife.min.js",
                              "/api/status", "/api/params", "/api/events") * 2]
        # now use up the operator's own write budget on purpose: writes refused for their
        # content (400) are charged too, and they come back at once, whatever the loop does
        spent = [_post_k1(run, -1.0) for i in range(40)]
        # a second station, another address, while A holds the console and the budget is
        # gone: its stop is taken
        stop, answer = raw_request(run.url, "POST", "/api/stop", BEARER, source="127.0.0.2")
        with flood.lock:
            flood_codes = dict(flood.codes)
    # the flood went over its own budget, and its writes moved nothing
    assert flood_codes.get(("GET", 429), 0) > 0, flood_codes
    assert {code for method, code in flood_codes if method == "POST"} <= {401, 429}, flood_codes
    assert writes == [200] * 10, writes  # not one of the operator's writes refused
    assert pages == [200] * len(pages), pages  # nor one of its page loads
    assert set(spent) == {400, 429} and 429 in spent[-3:], spent  # the budget was spent ...
    assert stop == 200, answer  # ... and the stop went through anyway
    assert json.loads(answer)["stopping"] is True
    summary = run.finish()
    assert summary["stopped_by_operator"] is True and summary["trip"] is None
    changed = [e for e in run.events() if e["kind"] == "param"]
    assert len(changed) == 1 + len(writes)  # nothing of the flood's


def _ws_open(url: str, query: str = "") -> tuple[int, socket.socket]:
    u = urlsplit(url)
    sock = socket.create_connection((u.hostname, u.port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /api/ws{query} HTTP/1.1\r\nHost: {u.netloc}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  "Sec-WebSocket-Version: 13\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(4096)
        if not chunk:
            break
        head += chunk
    return int(head.split(b" ", 2)[1]), sock


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    r = LiveRun(tmp_path_factory.mktemp("surface"), clock="real", rate_hz=200.0,
                duration_s=300.0)
    r.wait_for(lambda s: s["state"] == "running", what="running")
    yield r
    r.finish()


# docs/console.md: at most 16 viewing WebSockets, 4 of them kept for pages with the token
WS_MAX, WS_KEPT = 16, 4


def test_idle_sockets_without_the_token_cannot_lock_the_operator_out(run):
    held: list[socket.socket] = []
    try:
        codes = []
        for _ in range(WS_MAX + 4):  # idle viewers without the token, more than all slots
            code, sock = _ws_open(run.url)
            codes.append(code)
            held.append(sock)
        assert codes.count(101) == WS_MAX - WS_KEPT, codes
        assert set(codes[WS_MAX - WS_KEPT:]) == {503}, codes
        token_codes = []
        for _ in range(WS_KEPT):
            code, sock = _ws_open(run.url, f"?token={SECRET}")
            token_codes.append(code)
            held.append(sock)
        assert token_codes == [101] * WS_KEPT  # the operator's pages get in
        code, sock = _ws_open(run.url, f"?token={SECRET}")
        held.append(sock)
        assert code == 503  # and the cap holds for everyone
    finally:
        for sock in held:
            sock.close()


def test_half_open_connections_and_slow_bodies_are_closed(run):
    u = urlsplit(run.url)
    half_open = []
    for _ in range(300):  # slowloris: a request head that never ends
        sock = socket.create_connection((u.hostname, u.port), timeout=10)
        sock.sendall(f"GET /api/status HTTP/1.1\r\nHost: {u.netloc}\r\n".encode())
        half_open.append(sock)
    slow = socket.create_connection((u.hostname, u.port), timeout=10)
    slow.sendall(f"POST /api/params HTTP/1.1\r\nHost: {u.netloc}\r\nAuthorization: Bearer "
                 f"{SECRET}\r\nContent-Length: 100\r\n\r\n{{".encode())
    # while they are held, the operator is served
    assert raw_request(run.url, "GET", "/api/status", BEARER)[0] == 200
    # the server closes every one of them: keep trickling header lines, as slowloris does,
    # and watch for the end of each connection. The deadline (60 s) is only there to end a
    # failing test; the documented bound is 5 s.
    open_ = set(range(len(half_open)))
    deadline = time.monotonic() + 60.0
    while open_ and time.monotonic() < deadline:
        for i in list(open_):
            sock = half_open[i]
            try:
                sock.sendall(b"X-Trickle: 1\r\n")
                sock.setblocking(False)
                if sock.recv(4096) == b"":
                    open_.discard(i)
            except BlockingIOError:
                pass
            except OSError:  # reset or broken pipe: closed by the server
                open_.discard(i)
            finally:
                sock.setblocking(True)
        time.sleep(0.5)
    for sock in half_open:
        sock.close()
    assert not open_, f"{len(open_)} of {len(half_open)} half-open connections still held"
    slow.settimeout(60.0)
    answer = slow.recv(4096)
    slow.close()
    assert answer.startswith(b"HTTP/1.1 408"), answer[:80]
    assert run.get("/api/params")[1]["params"][K1]["value"] == 4.7
