"""The console process: web page, HTTP API, WebSocket, triggered capture, UDP stream.

Started by :class:`ehss_rt.console.ConsoleProcess` as ``python -m ehss_rt.console.server``;
its spec (recording, mailbox, tunables, token) arrives as one JSON line on stdin, whose EOF
(the loop process closed it or died) ends the console. aiohttp serves everything from one
asyncio loop; a 20 ms tick tails the recording and feeds the WebSocket clients, the
capture and the UDP stream. Every input is checked here, before anything reaches the loop.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hmac
import json
import math
import os
import resource
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from aiohttp import WSMsgType, web

from ehss_rt.console import is_loopback
from ehss_rt.console.capture import Capture, TriggerSpec
from ehss_rt.console.paramsets import (
    changes_from,
    diff,
    dumps,
    live_config,
    nesting_depth,
    not_live,
)
from ehss_rt.console.stream import LIVE_CHANNELS, Tail, UdpStream, decimate
from ehss_rt.console.tunables import ChangeError, Tunable, check_changes
from ehss_rt.core.mailbox import (
    APPLIED,
    REFUSALS,
    REFUSED_AUDIT,
    REFUSED_INVALID,
    REFUSED_LIMITS,
    REFUSED_LOOSEN,
    REFUSED_NO_BASE,
    REFUSED_STATE,
    REFUSED_TARGET,
    LiveValuesStalled,
    MailboxClient,
)
from ehss_rt.core.recorder import read_events
from ehss_rt.core.safety import RUNNING, STARTING, STATE_NAMES
from ehss_rt.log import get_logger

log = get_logger("ehss_rt.console")

STATIC = Path(__file__).resolve().parent / "static"
TICK_S = 0.02
MAX_BODY_BYTES = 64 * 1024
MAX_WS_CLIENTS = 16
WS_RESERVED_FOR_TOKEN = 4  # of those, never taken by a page without the token
# A connection that has not sent a whole request head this long after it opened (or after its
# last answer) is closed: aiohttp's keep-alive timer, armed at connect, closes it (slowloris).
HEAD_TIMEOUT_S = 5.0
BODY_TIMEOUT_S = 5.0  # a body not all there by then: 408
MAX_JSON_DEPTH = 16  # no request the console takes nests deeper than 3
WS_QUEUE = 100  # messages per client (~2 s at 50/s); beyond: drop the oldest
OPERATOR_IDLE_S = 30.0
ACK_TIMEOUT_S = 5.0
DISPLAY_POINTS_PER_S = 250.0
MAX_BUCKETS_PER_TICK = 50


class RateLimit:
    """A token bucket per identity (the token's name, or ``anon@`` the peer address for a
    request without the token): ``burst`` at once, ``rate_per_s`` sustained."""

    def __init__(self, rate_per_s: float, burst: float) -> None:
        self.rate, self.burst = rate_per_s, burst
        self.buckets: dict[str, tuple[float, float]] = {}

    def allow(self, key: str) -> bool:
        now = time.monotonic()
        level, then = self.buckets.get(key, (self.burst, now))
        level = min(self.burst, level + (now - then) * self.rate)
        if level < 1.0:
            self.buckets[key] = (level, now)
            return False
        self.buckets[key] = (level - 1.0, now)
        if len(self.buckets) > 1000:  # a scan from many addresses: forget the oldest
            self.buckets.pop(next(iter(self.buckets)))
        return True


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number JSON allows (no NaN or Infinity)")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"key {k[:40]!r} given twice")
        out[k] = v
    return out


def strict_json(text: str) -> Any:
    """JSON as RFC 8259 has it: no NaN/Infinity tokens, no duplicate keys, and (its section 9
    lets a parser set one) a nesting limit, so nothing downstream recurses deeply."""
    try:
        out = json.loads(text, parse_constant=_reject_constant,
                         object_pairs_hook=_no_duplicates)
    except RecursionError:
        raise ValueError(f"nested deeper than {MAX_JSON_DEPTH} levels") from None
    if nesting_depth(out) > MAX_JSON_DEPTH:
        raise ValueError(f"nested deeper than {MAX_JSON_DEPTH} levels")
    return out


def host_name(header: str) -> str:
    """The name in a Host header, lower case, without port, brackets or a final dot."""
    h = header.strip().lower()
    if h.startswith("["):
        end = h.find("]")
        return h[1:end] if end > 0 else ""
    return h.partition(":")[0].rstrip(".")


def _error(status: int, message: str, **extra: Any) -> web.Response:
    headers = {"WWW-Authenticate": 'Bearer realm="ehss-rt console"'} if status == 401 else None
    return web.json_response({"error": message, **extra}, status=status, headers=headers)


class Console:
    def __init__(self, spec: dict[str, Any]) -> None:
        self.spec = spec
        self.token: str = spec["token"]
        self.token_name: str = spec["token_name"]
        self.loop_pid: int = spec["loop_pid"]
        self.recording = Path(spec["recording"])
        self.config: dict[str, Any] = spec["config"]
        self.tunables: dict[str, Tunable] = {}
        self.order: list[str] = []
        for t in spec["tunables"]:
            t.pop("value")  # the loop's block has the live value (the ``live`` property)
            t.pop("type", None)
            self.tunables[t["name"]] = Tunable(**t)
            self.order.append(t["name"])
        self.mailbox = MailboxClient(spec["mailbox"])
        self.tail = Tail(str(self.recording))
        self.rate_hz = self.tail.rate_hz
        # the run's live signals: the table's, plus its auxiliary channels (core/daq.py); a
        # recording of an earlier release names none and has the table's
        self.channels = tuple(self.tail.header.get("live_channels", LIVE_CHANNELS))
        self.bucket = max(1, round(self.rate_hz / DISPLAY_POINTS_PER_S))
        self.capture = Capture(self.tail.ring, self.tail.columns, self.tail.header, self.rate_hz,
                               self.recording.parent, self.recording.stem)
        self.udp = UdpStream(*spec["stream"], self.rate_hz, spec["stream_hz"],
                             self.tail.index, self.channels) if spec.get("stream") else None
        self.clients: dict[web.WebSocketResponse, dict[str, Any]] = {}
        self.last_row: np.ndarray | None = None
        self.write_limit = RateLimit(5.0, 10.0)
        self.read_limit = RateLimit(100.0, 200.0)
        self.operator: dict[str, Any] | None = None
        self.change_lock = asyncio.Lock()
        self.pending: dict[str, Any] | None = None  # a change whose ack timed out
        self.late: dict[str, Any] | None = None  # ... and its outcome, once the ack came
        self.port = 0
        self.host = spec["host"]
        # Host names a browser may use (beside loopback names): a DNS-rebinding page reaches
        # the console through a name of its own, which is not among them.
        self.allowed_hosts = {h.lower() for h in spec.get("allow_hosts", [])}
        if self.host not in ("0.0.0.0", "::", ""):
            self.allowed_hosts.add(host_name(self.host))
        self.sets_saved = 0
        self.t0_epoch_ms: float | None = None
        self.stopped = asyncio.Event()

    # -- the tick: tail, stream, capture ------------------------------------------------

    async def ticker(self) -> None:
        while not self.stopped.is_set():
            try:
                self.tick()
            except Exception as exc:  # never let one bad batch end the console
                log.error("console.tick_failed", error=repr(exc))
            await asyncio.sleep(TICK_S)

    def tick(self) -> None:
        self._late_ack()
        rows = self.tail.poll()
        if self.t0_epoch_ms is None:
            start_ns = self.mailbox.loop_status()["start_ns"]
            if start_ns and self.spec.get("clock") == "real":
                self.t0_epoch_ms = (time.time_ns() - time.monotonic_ns() + start_ns) / 1e6
        if not len(rows):
            return
        first = self.tail.rows_read - len(rows)
        self.last_row = rows[-1]
        if self.udp is not None:
            self.udp.feed(rows, first)
        saved = self.capture.feed()
        if saved is not None:
            log.info("console.capture", path=saved["path"], rows=saved["rows"])
        if self.clients:
            # A virtual clock runs many times faster than real time: wider buckets then, so a
            # browser never gets more than MAX_BUCKETS_PER_TICK per message.
            bucket = max(self.bucket, -(-len(rows) // MAX_BUCKETS_PER_TICK))
            msg = {"type": "data", **decimate(rows, self.tail.index, bucket, self.channels),
                   "health": self.health()}
            text = json.dumps(msg)
            for info in self.clients.values():
                q: asyncio.Queue[str] = info["queue"]
                if q.full():  # the browser is behind: drop the oldest, never wait
                    q.get_nowait()
                    info["dropped"] += 1
                q.put_nowait(text)

    def health(self) -> dict[str, Any]:
        row = self.last_row
        ls = self.mailbox.loop_status()
        out: dict[str, Any] = {"rows": self.tail.rows_read, "dropped": self.tail.dropped,
                               "rate_hz": self.rate_hz, "clock": self.spec.get("clock"),
                               "dry_run": self.spec.get("dry_run", False),
                               "trip": ls["trip"], "t0_epoch_ms": self.t0_epoch_ms,
                               "pending": self.mailbox.busy()}
        if row is None:
            out.update({"cycle": None, "t_s": None, "state": "starting", "overruns": 0,
                        "skipped": 0})
            return out
        i = self.tail.index
        state = int(row[i["state"]])
        recent = self.tail.ring.last(int(self.rate_hz))[:, i["tet_us"]]
        recent = recent[np.isfinite(recent)]
        out.update({
            "cycle": int(row[i["cycle"]]), "t_s": float(row[i["t_s"]]),
            "state": STATE_NAMES[state] if 0 <= state < len(STATE_NAMES) else str(state),
            "overruns": int(row[i["overruns"]]), "skipped": int(row[i["skipped"]]),
            "tet_p99_us": float(np.percentile(recent, 99)) if len(recent) else None,
            "sample_age_us": _finite(row[i["sample_age_us"]]),
            "sensor_status": int(row[i["sensor_status"]]),
            "position_m": _finite(row[i["position_m"]]),
        })
        return out

    # -- security ----------------------------------------------------------------------

    def _peer(self, request: web.Request) -> tuple[str, str]:
        peer = request.transport.get_extra_info("peername") if request.transport else None
        host = str(peer[0]) if peer else "?"
        port = str(peer[1]) if peer and len(peer) > 1 else "?"
        return host, f"{host}:{port}"

    def _host_ok(self, request: web.Request) -> bool:
        """Host names a loopback address or one of the allowed names (DNS rebinding)."""
        name = host_name(request.headers.get("Host", ""))
        return is_loopback(name) or name in self.allowed_hosts

    def _origin_ok(self, request: web.Request) -> bool:
        origin = request.headers.get("Origin")
        return origin is None or origin == f"http://{request.headers.get('Host', '')}"

    def _token_ok(self, request: web.Request) -> bool:
        auth = request.headers.get("Authorization", "")
        scheme, _, given = auth.partition(" ")
        if scheme.lower() != "bearer":
            given = request.query.get("token", "") if request.method == "GET" else ""
        # aiohttp hands header bytes that are not UTF-8 over as surrogates: back to bytes
        raw = given.strip().encode("utf-8", "surrogateescape")
        # the token as printed (NAME:SECRET) or the secret alone
        return (hmac.compare_digest(raw, self.token.encode())
                or hmac.compare_digest(raw, f"{self.token_name}:{self.token}".encode()))

    @web.middleware
    async def guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        """Host, Origin, then who is asking (the token), then that identity's own rate limit:
        a request without the token is charged to its address and can never use up the
        operator's budget; an authenticated stop is never limited."""
        host, _ = self._peer(request)
        if not self._host_ok(request):
            return _error(403, "Host header is not a loopback name or an allowed name "
                               "(--console-allow-host)")
        authed = self._token_ok(request)
        request["authed"] = authed
        if request.path.startswith("/api/"):
            if not self._origin_ok(request):
                return _error(403, "cross-origin request refused")
            if not authed and not is_loopback(host):
                return _error(401, "viewing from another host needs the token")
            stop = request.method == "POST" and request.path == "/api/stop"
            identity = self.token_name if authed else f"anon@{host}"
            if not (authed and stop) and not self.read_limit.allow(identity):
                return _error(429, "too many requests: slow down")
        # the page and its static files are constant: never limited, so a flood cannot keep
        # the operator from loading the page
        try:
            return await handler(request)
        except LiveValuesStalled as exc:  # the loop is stopped mid-publish: not our error
            return _error(503, str(exc))

    def _authenticate(self, request: web.Request) -> tuple[str, web.Response | None]:
        """(who, refusal): the token, and nothing else (a stop passes here only)."""
        _, peer = self._peer(request)
        who = f"{self.token_name}@{peer}"
        if not request.get("authed", False):
            return who, _error(401, "this write needs the operator token "
                                    "(Authorization: Bearer <token>)")
        return who, None

    async def _write_gate(self, request: web.Request) -> tuple[str, web.Response | None]:
        """Token, then the operator's rate limit, then the one-operator lock: every write but
        the stop passes here. Returns (who, refusal)."""
        who, refused = self._authenticate(request)
        if refused is not None:
            return who, refused
        if not self.write_limit.allow(self.token_name):
            return who, _error(429, "too many writes: at most 5 a second")
        host, _ = self._peer(request)
        client = request.headers.get("X-Console-Client", "")[:64] or host
        now = time.monotonic()
        op = self.operator
        if op is not None and op["client"] != client and now - op["last"] < OPERATOR_IDLE_S:
            return who, _error(409, f"another operator holds the console ({op['who']}, last "
                                    f"write {now - op['last']:.0f} s ago); it is free after "
                                    f"{OPERATOR_IDLE_S:.0f} s without writes")
        self.operator = {"client": client, "who": who, "last": now}
        return who, None

    async def _body(self, request: web.Request) -> str:
        """The body as text; a body that trickles in slower than BODY_TIMEOUT_S is 408."""
        try:
            # aiohttp refuses more than client_max_size (413)
            raw = await asyncio.wait_for(request.read(), BODY_TIMEOUT_S)
        except TimeoutError:
            raise web.HTTPRequestTimeout(text=json.dumps({"error": "request body too slow"}),
                                         content_type="application/json") from None
        return raw.decode("utf-8")

    # -- handlers ------------------------------------------------------------------------

    async def index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html",
                                headers={"Cache-Control": "no-store",
                                         "Content-Security-Policy": "default-src 'self'; "
                                         "connect-src 'self' ws: wss:; img-src 'self' data:",
                                         "X-Frame-Options": "DENY"})

    async def status(self, request: web.Request) -> web.Response:
        out = self.health()
        out["operator"] = self.operator["who"] if self.operator and (
            time.monotonic() - self.operator["last"] < OPERATOR_IDLE_S) else None
        out["recording"] = str(self.recording)
        out["channels"] = list(self.channels)
        out["columns"] = self.tail.columns
        return web.json_response(out)

    @property
    def live(self) -> dict[str, float]:
        """The values the loop uses now, read from its block (never a copy kept here)."""
        return dict(zip(self.order, self.mailbox.live_values(len(self.order)), strict=True))

    async def get_params(self, request: web.Request) -> web.Response:
        self._late_ack()
        live = self.live
        params = {}
        for name in self.order:
            t = self.tunables[name]
            params[name] = {"value": live[name], "unit": t.unit, "min": t.min,
                            "max": t.max, "min_exclusive": t.min_exclusive,
                            "tighten": t.tighten or None, "doc": t.doc, "type": "float"}
        pending = None if self.pending is None else {
            k: self.pending[k] for k in ("values", "who", "queued_unix")}
        return web.json_response({"params": params, "pending": pending,
                                  "late_ack": self.late})

    async def post_params(self, request: web.Request) -> web.Response:
        who, refused = await self._write_gate(request)
        if refused is not None:
            return refused
        try:
            changes = strict_json(await self._body(request))
        except (ValueError, UnicodeDecodeError) as exc:
            return _error(400, f"malformed JSON: {str(exc)[:200]}")
        return await self._change(changes, who)

    def _late_ack(self) -> None:
        """A change whose ack timed out: once the loop has taken it, its outcome (applied or
        refused, and at which cycle) is logged and shown by GET /api/params as ``late_ack``."""
        p = self.pending
        if p is None or self.mailbox.ack_seq() != p["seq"]:
            return
        self.pending = None
        ack = self.mailbox.ack(len(p["names"]))
        outcome = self._outcome(ack, p["names"], p["values"], p["who"])
        self.late = {"values": p["values"], "who": p["who"], "queued_unix": p["queued_unix"],
                     "status": outcome[0], **outcome[1]}
        log.warning("console.late_ack", **self.late)

    def _outcome(self, ack: dict[str, Any], names: list[str], values: dict[str, float],
                 who: str) -> tuple[int, dict[str, Any]]:
        """(HTTP status, body) of the loop's answer to a change."""
        status = ack["status"]
        if status == APPLIED:
            old = dict(zip(names, ack["old"], strict=True))
            for name in names:
                log.info("console.change", cycle=ack["cycle"], t_s=ack["t_s"], name=name,
                         old=old[name], new=values[name], who=who)
            return 200, {"applied_cycle": ack["cycle"], "t_s": ack["t_s"], "values": values,
                         "old": old}
        index = ack["index"]
        name = self.order[index] if index is not None and index < len(self.order) else None
        why = REFUSALS.get(status, f"refused (status {status})")
        if name is not None and status in (REFUSED_LOOSEN, REFUSED_INVALID):
            why = f"{name}: {ack['asked']!r} {why} ({ack['live']!r} {self.tunables[name].unit})"
        elif name is not None and status == REFUSED_TARGET:
            why = (f"the reference's target {ack['asked']:.6g} m (base + offset + amplitude) "
                   f"lies outside the live limit {name} = {ack['live']!r} m")
        elif status == REFUSED_LIMITS:
            why = f"{why} ({ack['asked']!r} >= {ack['live']!r} m)"
        log.warning("console.refused_by_loop", cycle=ack["cycle"], reason=why, who=who)
        code = 409 if status in (REFUSED_STATE, REFUSED_AUDIT, REFUSED_NO_BASE) else 400
        return code, {"error": f"refused by the loop: {why}", "refused_cycle": ack["cycle"]}

    async def _change(self, changes: Any, who: str) -> web.Response:
        # One lock from the check to the ack: a second client's change is checked against
        # the values the loop took for the first one (the loop checks again, and decides).
        async with self.change_lock:
            self._late_ack()
            if self.pending is not None or self.mailbox.busy():
                return _error(409, "a change is still waiting for the loop (GET /api/params "
                                   "shows it as pending)")
            row = self.last_row
            i = self.tail.index
            position = float(row[i["position_m"]]) if row is not None else None
            try:
                clean = check_changes(changes, self.tunables, self.live, position)
            except ChangeError as exc:
                return _error(400, str(exc))
            state = self.mailbox.loop_status()["state"]
            if state not in (STARTING, RUNNING):
                return _error(409, f"refused: the loop is {STATE_NAMES[state]}; changes are "
                                   "taken only while starting or running")
            names = list(clean)
            entries = [(self.order.index(n), clean[n]) for n in names]
            queued_ns = time.monotonic_ns()
            seq = self.mailbox.submit(entries, who)
            deadline = time.monotonic() + ACK_TIMEOUT_S
            while self.mailbox.ack_seq() != seq:
                if time.monotonic() > deadline:
                    self.pending = {"seq": seq, "names": names, "values": clean, "who": who,
                                    "queued_unix": time.time() - ACK_TIMEOUT_S}
                    return _error(504, "the loop has not taken the change yet; it stays "
                                       "pending until it does (GET /api/params shows it, and "
                                       "its outcome as late_ack)")
                await asyncio.sleep(0.001)
            ack = self.mailbox.ack(len(entries))
        code, out = self._outcome(ack, names, clean, who)
        if code != 200:
            return web.json_response(out, status=code)
        ls = self.mailbox.loop_status()
        if ls["start_ns"] and ls["period_ns"] and self.spec.get("clock") == "real":
            # the cycle running when the request was written: applied - queued = hand-over
            out["queued_cycle"] = (queued_ns - ls["start_ns"]) // ls["period_ns"]
        return web.json_response(out)

    async def post_stop(self, request: web.Request) -> web.Response:
        # the token alone: no rate limit, no operator lock can refuse a stop
        who, refused = self._authenticate(request)
        if refused is not None:
            return refused
        log.warning("console.stop", who=who)
        try:
            os.kill(self.loop_pid, signal.SIGTERM)  # exactly what Ctrl-C / SIGTERM does
        except OSError as exc:
            return _error(410, f"the loop process is gone: {exc}")
        return web.json_response({"stopping": True, "who": who, "note": (
            "controlled stop: the command ramps to 0 V over safety.stop_ramp_s, then the valve "
            "is disabled; this is NOT an emergency stop")})

    async def release(self, request: web.Request) -> web.Response:
        who, refused = await self._write_gate(request)
        if refused is not None:
            return refused
        self.operator = None
        return web.json_response({"released": True})

    async def events(self, request: web.Request) -> web.Response:
        return web.json_response({"events": read_events(self.recording)})

    # capture
    async def get_capture(self, request: web.Request) -> web.Response:
        return web.json_response(self.capture.status())

    async def post_capture(self, request: web.Request) -> web.Response:
        who, refused = await self._write_gate(request)
        if refused is not None:
            return refused
        try:
            spec = TriggerSpec.parse(strict_json(await self._body(request)),
                                     self.tail.columns, self.rate_hz)
        except (ValueError, UnicodeDecodeError) as exc:
            return _error(400, str(exc)[:300])
        self.capture.arm(spec)
        return web.json_response(self.capture.status())

    async def capture_force(self, request: web.Request) -> web.Response:
        who, refused = await self._write_gate(request)
        if refused is not None:
            return refused
        self.capture.force()
        return web.json_response(self.capture.status())

    async def capture_stop(self, request: web.Request) -> web.Response:
        who, refused = await self._write_gate(request)
        if refused is not None:
            return refused
        self.capture.disarm()
        return web.json_response(self.capture.status())

    # parameter sets
    def live_toml(self) -> str:
        return dumps(live_config(self.config, self.live),
                     "ehss-rt: live parameter set (run it with: ehss-rt run THIS_FILE)")

    async def get_live_set(self, request: web.Request) -> web.Response:
        return web.Response(text=self.live_toml(), content_type="application/toml")

    async def save_set(self, request: web.Request) -> web.Response:
        who, refused = await self._write_gate(request)
        if refused is not None:
            return refused
        self.sets_saved += 1
        path = self.recording.with_name(f"{self.recording.stem}.set-{self.sets_saved}.toml")
        text = self.live_toml()
        path.write_text(text)
        log.info("console.set_saved", path=str(path), who=who)
        return web.json_response({"path": str(path), "toml": text})

    async def load_set(self, request: web.Request) -> web.Response:
        who, refused = await self._write_gate(request)
        if refused is not None:
            return refused
        try:
            text = await self._body(request)
            fixed = not_live(text, self.config, self.tunables)
            changes = changes_from(text, self.tunables, self.live)
        except (ChangeError, UnicodeDecodeError) as exc:
            return _error(400, str(exc)[:300])
        if fixed:
            names = ", ".join(d["name"] for d in fixed[:8]) + (", ..." if len(fixed) > 8 else "")
            return _error(409, f"the set differs from the running config in keys that cannot "
                               f"change live ({names}); nothing applied: start a run with it, "
                               "or leave those keys out", not_live=fixed)
        if not changes:
            return web.json_response({"applied_cycle": None, "values": {},
                                      "note": "the set matches the live values"})
        return await self._change(changes, who)

    async def diff_sets(self, request: web.Request) -> web.Response:
        try:
            body = strict_json(await self._body(request))
            if not isinstance(body, dict) or not {"a", "b"} <= set(body):
                raise ValueError('expected {"a": TOML text or "live", "b": ...}')
            texts = [self.live_toml() if body[k] == "live" else body[k] for k in ("a", "b")]
            if not all(isinstance(t, str) for t in texts):
                raise ValueError("a and b must be TOML text")
            return web.json_response({"diff": diff(*texts, self.tunables)})
        except (ValueError, UnicodeDecodeError, ChangeError) as exc:
            return _error(400, str(exc)[:300])

    # WebSocket
    async def websocket(self, request: web.Request) -> web.StreamResponse:
        if not self._origin_ok(request):
            return _error(403, "cross-origin WebSocket refused")
        authed = bool(request.get("authed", False))
        anonymous = sum(not info["authed"] for info in self.clients.values())
        if len(self.clients) >= MAX_WS_CLIENTS or (
                not authed and anonymous >= MAX_WS_CLIENTS - WS_RESERVED_FOR_TOKEN):
            return _error(503, f"too many viewers (at most {MAX_WS_CLIENTS}, "
                               f"{WS_RESERVED_FOR_TOKEN} of them kept for pages with the token)")
        ws = web.WebSocketResponse(max_msg_size=4096, heartbeat=10.0)
        await ws.prepare(request)
        info: dict[str, Any] = {"queue": asyncio.Queue(WS_QUEUE), "dropped": 0,
                                "authed": authed}
        self.clients[ws] = info
        await ws.send_str(json.dumps({"type": "hello", "channels": list(self.channels),
                                      "rate_hz": self.rate_hz, "bucket": self.bucket,
                                      "health": self.health()}))
        sender = asyncio.create_task(self._send(ws, info))
        try:
            async for msg in ws:  # the page sends nothing the console acts on
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            sender.cancel()
            self.clients.pop(ws, None)
        return ws

    async def _send(self, ws: web.WebSocketResponse, info: dict[str, Any]) -> None:
        q: asyncio.Queue[str] = info["queue"]
        told = 0
        with contextlib.suppress(ConnectionError, asyncio.CancelledError):
            while True:
                text = await q.get()
                if info["dropped"] != told:  # this viewer fell behind: say how far
                    told = info["dropped"]
                    await ws.send_str(json.dumps({"type": "dropped", "updates": told}))
                await ws.send_str(text)

    def app(self) -> web.Application:
        app = web.Application(client_max_size=MAX_BODY_BYTES, middlewares=[self.guard])
        routes = [
            ("GET", "/", self.index),
            ("GET", "/favicon.ico", _no_content),
            ("GET", "/api/status", self.status),
            ("GET", "/api/params", self.get_params),
            ("POST", "/api/params", self.post_params),
            ("POST", "/api/stop", self.post_stop),
            ("POST", "/api/operator/release", self.release),
            ("GET", "/api/events", self.events),
            ("GET", "/api/capture", self.get_capture),
            ("POST", "/api/capture", self.post_capture),
            ("POST", "/api/capture/force", self.capture_force),
            ("POST", "/api/capture/stop", self.capture_stop),
            ("GET", "/api/sets/live", self.get_live_set),
            ("POST", "/api/sets/save", self.save_set),
            ("POST", "/api/sets/load", self.load_set),
            ("POST", "/api/sets/diff", self.diff_sets),
            ("GET", "/api/ws", self.websocket),
        ]
        allowed: dict[str, list[str]] = {}
        for method, path, handler in routes:
            app.router.add_route(method, path, handler, expect_handler=_expect)
            if method == "GET":
                app.router.add_route("HEAD", path, handler, expect_handler=_expect)
            allowed.setdefault(path, []).append(method)
        app.router.add_static("/static/", STATIC, show_index=False, expect_handler=_expect)

        async def unrouted(request: web.Request) -> web.Response:
            # in place of aiohttp's own 404/405, whose Expect handling is aiohttp's default
            methods = allowed.get(request.path)
            if methods:
                return web.json_response({"error": "method not allowed"}, status=405,
                                         headers={"Allow": ", ".join(methods)})
            return _error(404, "no such page or endpoint")

        app.router.add_route("*", "/{tail:.*}", unrouted, expect_handler=_expect)
        return app


async def _no_content(request: web.Request) -> web.Response:
    return web.Response(status=204)


async def _expect(request: web.Request) -> web.StreamResponse | None:
    """The Expect header (RFC 9110 10.1.1), answered before any middleware runs: aiohttp's
    default echoes an unknown value into its answer, a 500 when those bytes are not UTF-8."""
    if request.version >= (1, 1) and request.headers.get("Expect", "").lower() == "100-continue":
        await request.writer.write(b"HTTP/1.1 100 Continue\r\n\r\n")
        request.writer.output_size = 0  # as aiohttp's default: the body has not started
        return None
    return _error(417, "only Expect: 100-continue is understood")


def _finite(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _raise_fd_limit() -> None:
    """Open files up to the hard limit: a flood of connections (each closed after
    HEAD_TIMEOUT_S at most) must run out of the attacker's patience before our descriptors."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != hard:
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))


async def serve(spec: dict[str, Any], ppid: int) -> int:
    _raise_fd_limit()
    console = Console(spec)
    loop = asyncio.get_running_loop()
    runner = None
    url = "-"
    if spec["http"]:
        runner = web.AppRunner(console.app(), access_log=None, handle_signals=False,
                               keepalive_timeout=HEAD_TIMEOUT_S)
        await runner.setup()
        site = web.TCPSite(runner, spec["host"], spec["port"], reuse_address=True)
        try:
            await site.start()
        except OSError as exc:
            print(f"ehss-rt: error: console: cannot listen on {spec['host']}:{spec['port']}: "
                  f"{exc.strerror or exc}", file=sys.stderr)
            return 2
        sock = site._server.sockets[0]  # type: ignore[union-attr]
        console.port = sock.getsockname()[1]
        shown = spec["host"] if ":" not in spec["host"] else f"[{spec['host']}]"
        if shown in ("0.0.0.0", "[::]"):
            shown = "127.0.0.1"
        url = f"http://{shown}:{console.port}/"
    os.write(1, f"ready {url}\n".encode())
    os.close(1)

    def on_stdin() -> None:
        if not os.read(0, 4096):
            console.stopped.set()  # the loop process closed the pipe or died

    loop.add_reader(0, on_stdin)
    ticker = asyncio.create_task(console.ticker())
    while not console.stopped.is_set():
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(console.stopped.wait(), 0.5)
        if os.getppid() != ppid:
            console.stopped.set()
    console.tick()  # the last rows, for a capture waiting on them
    ticker.cancel()
    for ws in list(console.clients):
        with contextlib.suppress(Exception):
            await ws.close()
    if runner is not None:
        await runner.cleanup()
    console.mailbox.close()
    console.tail.close()
    if console.udp is not None:
        console.udp.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is the loop's to act on
    p = argparse.ArgumentParser(prog="python -m ehss_rt.console.server")
    p.add_argument("--ppid", type=int, required=True)
    a = p.parse_args(argv)
    line = sys.stdin.buffer.readline()
    if not line:
        return 1
    spec = json.loads(line)
    return asyncio.run(serve(spec, a.ppid))


if __name__ == "__main__":
    sys.exit(main())
