"""Every endpoint fuzzed from outside (hypothesis): any method, path, header bytes and body,
with or without the token, sent by a raw-socket HTTP/1.1 client. No answer is a 5xx, and
nothing reaches the loop: the audit trail has no change and every live value is what it was.

The bodies are built so that none of them is a valid change (a number a tunable could take
never appears as a value), so any change in the recording is a leak. The one request that
must work, a stop with the token, is the one the fuzz never sends."""

from __future__ import annotations

import json
import socket
import time
from urllib.parse import urlsplit

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from live_console import SECRET, LiveRun

ROUTES = [("GET", "/"), ("GET", "/favicon.ico"), ("GET", "/static/console.js"),
          ("GET", "/static/../server.py"), ("GET", "/api/status"), ("GET", "/api/params"),
          ("POST", "/api/params"), ("POST", "/api/stop"), ("POST", "/api/operator/release"),
          ("GET", "/api/events"), ("GET", "/api/capture"), ("POST", "/api/capture"),
          ("POST", "/api/capture/force"), ("POST", "/api/capture/stop"),
          ("GET", "/api/sets/live"), ("POST", "/api/sets/save"), ("POST", "/api/sets/load"),
          ("POST", "/api/sets/diff"), ("GET", "/api/ws"), ("GET", "/api/nothing")]
# the body-taking routes again, so that bodies reach them more often
ROUTES += [("POST", p) for p in ("/api/params", "/api/capture", "/api/sets/load",
                                 "/api/sets/diff")] * 2
ENDPOINTS = sorted({p for _, p in ROUTES})
SAFE_WITH_TOKEN = [r for r in ROUTES if r[1] != "/api/stop"]  # a stop would end the run
TUNABLE_NAMES = ["controller.sta.k1", "controller.sta.k2", "controller.do.b0",
                 "controller.do.w_q_rad_s", "reference.amplitude_m", "reference.offset_m",
                 "safety.u_max_v", "safety.position_min_m", "safety.position_max_m",
                 "safety.velocity_max_mps", "controller.differentiator.L"]
METHODS = ["GET", "POST", "PUT", "DELETE", "PATCH", "HEAD", "OPTIONS", "CONNECT", "TRACE"]

# header bytes: anything but CR, LF and NUL (which would end or break the header line itself)
header_bytes = st.binary(max_size=80).map(
    lambda b: b.replace(b"\r", b"").replace(b"\n", b"").replace(b"\0", b""))
# what RFC 9110 lets a field value hold (visible ASCII, space, tab, obs-text 0x80..0xFF): a
# parser passes these on, so they reach the console's own code, UTF-8 or not
field_bytes = st.lists(st.one_of(st.integers(0x20, 0x7E), st.integers(0x80, 0xFF),
                                 st.just(0x09)), max_size=60).map(bytes)
# no tunable takes a value this large: |x| >= 1e6 is out of every range (the largest, pid.kp,
# ends at 1e4)
out_of_every_range = st.one_of(st.floats(min_value=1e6, allow_nan=False, allow_infinity=False),
                               st.floats(max_value=-1e6, allow_nan=False,
                                         allow_infinity=False))
not_a_number = st.one_of(st.text(max_size=10), st.booleans(), st.none(),
                         st.lists(st.integers(), max_size=3),
                         st.dictionaries(st.text(max_size=5), st.integers(), max_size=2))
json_values = st.recursive(st.one_of(not_a_number, out_of_every_range),
                           lambda inner: st.lists(inner, max_size=3)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=3),
                           max_leaves=20)
change_objects = st.dictionaries(st.one_of(st.sampled_from(TUNABLE_NAMES), st.text(max_size=20)),
                                 json_values, max_size=4)


# shallow, or deep enough that a recursive parser or printer runs out of stack (Python's
# default recursion limit is 1000)
depths = st.sampled_from([1, 3, 17, 1_500, 4_000, 12_000, 30_000])


def _nested(depth: int, opener: bytes = b"[", closer: bytes = b"]") -> bytes:
    return opener * depth + closer * depth


def _toml_line(name: str, value: object) -> str:
    section, _, key = name.rpartition(".")
    return f"[{section}]\n{key} = {json.dumps(value)}\n"


toml_texts = st.one_of(
    st.text(max_size=200),
    st.builds(lambda n, v: _toml_line(n, v), st.sampled_from(TUNABLE_NAMES),
              st.one_of(out_of_every_range, st.text(max_size=5), st.booleans())),
    depths.map(lambda d: "x = " + "[" * d + "]" * d),
    depths.map(lambda d: "x = " + "{a = " * d + "1" + "}" * d),
    depths.map(lambda d: "a" + ".a" * min(d, 15_000) + " = 1"),
    st.just("[loop]\nrate_hz = 5000.0\n[controller]\nkind = \"pid\"\n"),
    st.just("when = 1979-05-27T07:32:00Z\n[reference]\nstart_s = 1979-05-27\n"),
)
bodies = st.one_of(
    st.binary(max_size=300),
    change_objects.map(lambda d: json.dumps(d).encode()),
    json_values.map(lambda v: json.dumps(v).encode()),
    depths.map(_nested),
    depths.map(lambda d: b'{"a":' * min(d, 12_000) + b"1" + b"}" * min(d, 12_000)),
    st.sampled_from([b'{"controller.sta.k1": NaN}', b'{"controller.sta.k1": 1e999}',
                     b'{"x": Infinity}', b"\xff\xfe", b'{"a": 1, "a": 2}']),
    toml_texts.map(lambda t: t.encode("utf-8", "surrogatepass")),
    st.fixed_dictionaries({"a": st.one_of(toml_texts, st.just("live"), json_values),
                           "b": st.one_of(toml_texts, st.just("live"), json_values)}).map(
        lambda d: json.dumps(d).encode()),
    st.dictionaries(st.sampled_from(["channel", "level", "edge", "pre_fraction", "length_s",
                                     "mode"]), json_values, max_size=6).map(
        lambda d: json.dumps(d).encode()),
)


@st.composite
def requests(draw: st.DrawFn
             ) -> tuple[bytes, bytes, list[tuple[bytes, bytes]], bytes, bytes | None, bool]:
    # four in five are well-formed HTTP (a method the route has, field values a parser
    # passes on), so most bodies and headers reach the console's own code; the rest are
    # anything at all
    wild = draw(st.integers(0, 4)) == 0
    with_token = draw(st.booleans())
    values = header_bytes if wild else field_bytes
    method, route = draw(st.sampled_from(SAFE_WITH_TOKEN if with_token else ROUTES))
    if wild:
        method = draw(st.one_of(st.sampled_from(METHODS),
                                st.text("ABCDEFGHIJKLMNOPQRSTUVWXYZ", min_size=1, max_size=8)))
    if with_token:  # only the listed paths: a mutated one may still route to the stop
        path = route.encode()
    else:
        path = route.encode() + draw(st.one_of(
            st.just(b""), st.just(b"?token=" + SECRET.encode()),
            st.binary(max_size=30).map(lambda b: b"?" + b.hex().encode()),
            st.sampled_from([b"/", b"%00", b"?token=%ff%fe", b"/..", b"?" + b"a=1&" * 500]),
        ))
    auth = [(b"Authorization", b"Bearer " + SECRET.encode())] if with_token else draw(
        st.lists(st.tuples(st.just(b"Authorization"), st.one_of(
            values, values.map(lambda b: b"Bearer " + b),
            st.just(b"Bearer " + SECRET.encode() + b"\xff"))), max_size=1))
    others = draw(st.lists(st.tuples(
        st.sampled_from([b"Origin", b"Content-Type", b"X-Console-Client", b"Upgrade",
                         b"Connection", b"Sec-WebSocket-Key", b"Sec-WebSocket-Version",
                         b"Accept-Encoding", b"Expect", b"X-Fuzz"]), values),
        max_size=4 if wild else 1))
    host = draw(st.one_of(st.none(), header_bytes, st.just(b"rebind.example"))) if wild else None
    return method.encode(), path, auth + others, draw(bodies), host, with_token


def _send(url: str, method: bytes, path: bytes, headers: list[tuple[bytes, bytes]],
          body: bytes, host: bytes | None) -> int:
    """One request as raw bytes; the status, or 0 when the server closed without one."""
    u = urlsplit(url)
    with socket.create_connection((u.hostname, u.port), timeout=30) as sock:
        head = [method + b" " + path + b" HTTP/1.1",
                b"Host: " + (host if host is not None else u.netloc.encode()),
                b"Connection: close", b"Content-Length: " + str(len(body)).encode()]
        head += [k + b": " + v for k, v in headers]
        try:
            sock.sendall(b"\r\n".join(head) + b"\r\n\r\n" + body)
        except OSError:  # the server refused the head and closed before the body went
            pass
        got = b""
        try:
            while chunk := sock.recv(65536):
                got += chunk
        except ConnectionResetError:
            pass
    if not got.startswith(b"HTTP/1."):
        return 0
    return int(got.split(b" ", 2)[1])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    r = LiveRun(tmp_path_factory.mktemp("fuzz"), clock="real", rate_hz=200.0,
                duration_s=600.0)
    r.wait_for(lambda s: s["state"] == "running", what="running")
    yield r
    r.finish()


def _values(run: LiveRun) -> dict[str, float]:
    code, body = run.get("/api/params")
    assert code == 200, body
    return {name: p["value"] for name, p in body["params"].items()}


def test_no_request_gets_a_5xx_or_changes_anything(run):
    before_values = _values(run)
    before_events = [e for e in run.events() if e["kind"] == "param"]
    seen: dict[int, int] = {}
    last_write = [0.0]

    @settings(max_examples=200, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(requests())
    def check(request):
        method, path, headers, body, host, with_token = request
        if with_token:  # under the operator's 5 writes a second, so the body is judged
            time.sleep(max(0.0, last_write[0] + 0.21 - time.monotonic()))
            last_write[0] = time.monotonic()
        status = _send(run.url, method, path, headers, body, host)
        seen[status] = seen.get(status, 0) + 1
        assert status < 500, (method, path, headers, body[:200], host, status)

    check()
    assert run.proc.poll() is None  # the run is alive
    time.sleep(0.5)  # the writer's flush: any change would be in the events by now
    assert [e for e in run.events() if e["kind"] == "param"] == before_events
    assert _values(run) == before_values, seen
    assert run.get("/api/status")[1]["state"] == "running"
    assert seen.get(400, 0) > 0 and seen.get(200, 0) > 0, seen  # bodies were judged
