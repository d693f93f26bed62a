"""Security of the console: token, bad input, size and rate limits, one operator, Origin and
Host checks, tighten-only limits, non-loopback binding. One running loop for the module; the
WebSocket peer is written from RFC 6455, not from any library."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import socket
import time
from urllib.parse import urlsplit

import pytest
from live_console import SECRET, LiveRun, raw_request

K1 = "controller.sta.k1"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    r = LiveRun(tmp_path_factory.mktemp("security"), clock="real", rate_hz=200.0,
                duration_s=300.0)
    r.wait_for(lambda s: s["state"] == "running", what="running")
    yield r
    r.finish()


def _k1(run) -> float:
    return run.get("/api/params")[1]["params"][K1]["value"]


def _settle_rate_limit() -> None:
    time.sleep(2.2)  # 5 writes/s refill: the bucket is full again


def test_viewing_is_open_on_localhost_writes_need_the_token(run):
    assert run.get("/api/status", token=None)[0] == 200
    assert run.get("/api/params", token=None)[0] == 200
    for token in (None, "wrong-token", SECRET + "x", ""):
        status, body = run.post("/api/params", {K1: 5.0}, token=token)
        assert status == 401, (token, body)
        assert "token" in body["error"]
    for path in ("/api/stop", "/api/sets/save", "/api/capture/force"):
        assert run.post(path, {}, token=None)[0] == 401
    assert _k1(run) == 4.7
    assert run.proc.poll() is None  # the unauthenticated stop did not stop it


BAD_INPUT = [
    (b"{not json", "malformed"),
    (b'{"controller.sta.k1": NaN}', "NaN"),
    (b'{"controller.sta.k1": Infinity}', "Infinity"),
    (b'{"controller.sta.k1": -Infinity}', "Infinity"),
    (b'{"controller.sta.k1": 1e999}', "finite"),
    (b'{"controller.sta.k1": ' + b"9" * 400 + b"}", "too large"),
    (b'{"controller.sta.k1": ' + b"9" * 5000 + b"}", "malformed"),
    (b'{"controller.sta.k1": "5"}', "expected a number"),
    (b'{"controller.sta.k1": true}', "expected a number"),
    (b'{"controller.sta.k1": [5]}', "expected a number"),
    (b'{"controller.sta.k1": null}', "expected a number"),
    (b'{"controller.sta.k9": 5}', "unknown parameter"),
    (b'{"plant.substeps": 2}', "unknown parameter"),
    (b'{"controller.sta.k1": 5, "controller.sta.k1": 6}', "twice"),
    (b"[5]", "JSON object"),
    (b"{}", "no values"),
    (b'{"controller.sta.k1": -0.1}', "out of range"),
    (b'{"controller.sta.k1": 1000}', "out of range"),
    (b"\xff\xfe", "malformed"),
]


def test_bad_input_is_rejected_before_the_loop(run):
    _settle_rate_limit()
    before = run.events()
    for raw, why in BAD_INPUT:
        time.sleep(0.21)  # under the write rate limit: each one is judged on its content
        status, body = run.post("/api/params", raw=raw, token=SECRET)
        assert status == 400, (raw[:60], body)
        assert why.lower() in body["error"].lower(), (raw[:60], body)
    assert _k1(run) == 4.7
    time.sleep(0.3)
    assert run.events() == before  # nothing reached the loop


def _raw(run, method: str, path: str, body: bytes = b"", auth: bytes | None = SECRET.encode(),
         host: bytes | None = None) -> tuple[int, dict]:
    headers = [(b"Authorization", b"Bearer " + auth)] if auth is not None else []
    status, payload = raw_request(run.url, method, path, headers, body, host=host)
    return status, json.loads(payload) if payload.startswith(b"{") else {}


def test_header_bytes_that_are_not_utf8_are_a_refusal_not_a_crash(run):
    _settle_rate_limit()
    for auth in (b"\xff\xfe\xfd", b"\xc3(" + SECRET.encode(), SECRET.encode() + b"\x80"):
        status, body = _raw(run, "POST", "/api/params", b'{"controller.sta.k1": 5.0}', auth)
        assert status == 401, (auth, body)
        assert _raw(run, "GET", "/api/status", auth=auth)[0] == 200  # viewing: open here
    assert _k1(run) == 4.7


def _nested(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


DEEP = [  # (path, body): each well under 64 KiB
    ("/api/params", _nested(30_000)),
    ("/api/params", b'{"controller.sta.k1": ' + _nested(20) + b"}"),
    ("/api/params", b'{"a": ' * 5000 + b"1" + b"}" * 5000),
    ("/api/capture", b'{"channel": ' + _nested(30_000) + b"}"),
    ("/api/sets/diff", _nested(30_000)),
    ("/api/sets/diff", json.dumps({"a": "x = " + "[" * 30_000 + "]" * 30_000,
                                   "b": "live"}).encode()),
    ("/api/sets/diff", json.dumps({"a": "a" + ".a" * 20_000 + " = 1", "b": "live"}).encode()),
    ("/api/sets/load", b"x = " + _nested(30_000)),
    ("/api/sets/load", b"x = " + b"{a = " * 6000 + b"1" + b"}" * 6000),
    ("/api/sets/load", b"a" + b".a" * 20_000 + b" = 1"),
    ("/api/sets/load", b"[" + b"a." * 20_000 + b"a]\nk1 = 5.0"),
]


@pytest.mark.parametrize("path, body", DEEP, ids=[f"{p}-{i}" for i, (p, _) in enumerate(DEEP)])
def test_deep_nesting_is_a_400_and_never_reaches_the_loop(run, path, body):
    assert len(body) < 64 * 1024
    time.sleep(0.21)  # under the write rate limit: judged on its content
    before = run.events()
    status, answer = _raw(run, "POST", path, body)
    assert status == 400, (path, status, answer)
    assert "nested" in answer["error"], answer
    assert _k1(run) == 4.7
    assert run.events() == before


def test_a_huge_request_is_refused(run):
    _settle_rate_limit()
    status, _ = run.post("/api/params", raw=b'{"a": "' + b"x" * 200_000 + b'"}')
    assert status == 413


def test_limits_may_only_be_tightened(run):
    _settle_rate_limit()
    status, body = run.post("/api/params", {"safety.u_max_v": 10.5})
    assert status == 400 and "tightened" in body["error"]
    status, body = run.post("/api/params", {"safety.u_max_v": 9.0})
    assert status == 200, body
    status, body = run.post("/api/params", {"safety.u_max_v": 9.5})
    assert status == 400 and "loosen" in body["error"]
    status, body = run.post("/api/params", {"safety.position_min_m": 0.001})
    assert status == 400 and "tightened" in body["error"]
    # a limit that would put the load outside at once: refused with why
    status, body = run.post("/api/params", {"safety.position_max_m": 0.02})
    assert status == 400 and "trip at once" in body["error"]


def test_one_operator_at_a_time(run):
    _settle_rate_limit()
    assert run.post("/api/operator/release", {})[0] == 200
    a, b = {"X-Console-Client": "client-a"}, {"X-Console-Client": "client-b"}
    status, body = run.post("/api/params", {K1: 4.8}, headers=a)
    assert status == 200, body
    status, body = run.post("/api/params", {K1: 4.9}, headers=b)
    assert status == 409 and "another operator" in body["error"]
    assert _k1(run) == 4.8
    assert run.post("/api/operator/release", {}, headers=a)[0] == 200
    status, body = run.post("/api/params", {K1: 4.7}, headers=b)
    assert status == 200, body
    assert run.post("/api/operator/release", {}, headers=b)[0] == 200


def test_cross_origin_and_foreign_host_are_refused(run):
    _settle_rate_limit()
    status, body = run.post("/api/params", {K1: 5.0}, headers={"Origin": "http://evil.example"})
    assert status == 403 and "cross-origin" in body["error"]
    port = urlsplit(run.url).port
    status, body = run.get("/api/status", headers={"Host": f"rebind.example:{port}"})
    assert status == 403  # a DNS-rebinding page never gets an answer
    assert _k1(run) == 4.7


class _Socket:
    """A socket with the bytes read past what was asked for kept for the next read."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock, self.buf = sock, b""

    def until(self, marker: bytes) -> bytes:
        while marker not in self.buf:
            chunk = self.sock.recv(4096)
            assert chunk, "connection closed"
            self.buf += chunk
        head, _, self.buf = self.buf.partition(marker)
        return head

    def exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(4096)
            assert chunk, "connection closed"
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def close(self) -> None:
        self.sock.close()


def _ws_handshake(url: str, origin: str | None) -> tuple[int, _Socket, str]:
    u = urlsplit(url)
    sock = _Socket(socket.create_connection((u.hostname, u.port), timeout=10))
    key = base64.b64encode(os.urandom(16)).decode()
    lines = ["GET /api/ws HTTP/1.1", f"Host: {u.netloc}", "Upgrade: websocket",
             "Connection: Upgrade", f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13"]
    if origin:
        lines.append(f"Origin: {origin}")
    sock.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
    head = sock.until(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    expected = base64.b64encode(hashlib.sha1(
        (key + "258EAFA5-E914-47DA-95CA-C5AB0DC85B11").encode()).digest()).decode()
    return status, sock, expected if status == 101 and expected.encode() in head else ""


def _read_frame(sock: _Socket) -> bytes:
    b0, b1 = sock.exact(2)
    n = b1 & 0x7F
    if n == 126:
        n = int.from_bytes(sock.exact(2), "big")
    elif n == 127:
        n = int.from_bytes(sock.exact(8), "big")
    assert b0 & 0x0F == 1  # a text frame
    return sock.exact(n)


def test_websocket_checks_origin_and_streams(run):
    status, sock, _ = _ws_handshake(run.url, "http://evil.example")
    sock.close()
    assert status == 403
    status, sock, accept = _ws_handshake(run.url, f"http://{urlsplit(run.url).netloc}")
    try:
        assert status == 101 and accept
        hello = json.loads(_read_frame(sock))
        assert hello["type"] == "hello" and "position_m" in hello["channels"]
        data = json.loads(_read_frame(sock))
        assert data["type"] == "data" and data["cycle"] and data["t"]
        # min <= max per bucket, stamped with the loop's cycle and t_s = cycle / rate
        for lo, hi in zip(data["mn"]["position_m"], data["mx"]["position_m"], strict=True):
            assert lo <= hi
        assert abs(data["t"][0] - data["cycle"][0] / 200.0) < 1e-9
    finally:
        sock.close()


def test_a_flood_is_cut_off_and_never_reaches_the_loop(run):
    from concurrent.futures import ThreadPoolExecutor

    _settle_rate_limit()
    before = [e for e in run.events() if e["kind"] == "param"]
    t0 = time.monotonic()
    with ThreadPoolExecutor(6) as pool:
        codes = list(pool.map(lambda i: run.post("/api/params", {K1: 4.7 + 0.001 * (i % 2)})[0],
                              range(60)))
    elapsed = time.monotonic() - t0
    accepted = codes.count(200)
    assert set(codes) <= {200, 409, 429}, codes  # 409: the previous change still in flight
    assert codes.count(429) >= 10, codes
    assert 1 <= accepted <= 10 + 5 * elapsed + 1  # burst 10, then 5 a second
    time.sleep(0.5)  # the writer's flush
    after = [e for e in run.events() if e["kind"] == "param"]
    assert len(after) - len(before) == accepted  # only what was accepted reached the loop
    _settle_rate_limit()
    assert run.post("/api/params", {K1: 4.7})[0] == 200


def test_non_loopback_bind_generates_and_prints_a_token_once(tmp_path):
    run = LiveRun(tmp_path, clock="real", rate_hz=100.0, duration_s=60.0,
                  console="0.0.0.0:0", token=None, env={"EHSS_RT_CONSOLE_TOKEN": ""},
                  extra=["--console-allow-host", "rig-pc.example"])
    try:
        run.wait_for(lambda s: s["state"] == "running", what="running")
        # bound beyond loopback, a DNS-rebinding page in this PC's own browser (a loopback
        # peer, no token, a name of the attacker's in Host) gets nothing: not the page, not
        # the status, not the WebSocket
        port = urlsplit(run.url).port
        for name in (b"rebind.example", b"rig-pc.example.evil", b"127.0.0.1.nip.io"):
            host = name + b":" + str(port).encode()
            for path in ("/", "/api/status", "/api/params", "/api/ws"):
                assert _raw(run, "GET", path, auth=None, host=host)[0] == 403, (name, path)
        for name in (b"127.0.0.1", b"localhost", b"rig-pc.example", b"RIG-PC.example."):
            host = name + b":" + str(port).encode()
            assert _raw(run, "GET", "/api/status", auth=None, host=host)[0] == 200, name
        lines = [line for line in run.stderr if "console token:" in line]
        assert len(lines) == 1
        token = re.search(r"console token: (\S+)", lines[0]).group(1)
        assert run.post("/api/params", {K1: 5.0}, token=None)[0] == 401
        status, body = run.post("/api/params", {K1: 5.0}, token=token)
        assert status == 200, body
    finally:
        run.finish()
    assert sum("console token:" in line for line in run.stderr) == 1
