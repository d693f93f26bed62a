"""The parameter mailbox between the console process and the loop: one shared-memory block.

Why not a queue: ``multiprocessing.Queue``/``SimpleQueue`` hand data over through a pipe
guarded by a lock; ``get_nowait`` on the loop's side takes that lock, and a console that was
descheduled (or killed) while holding it would stall the cycle. Here nothing is shared but
plain memory, each field has one writer, and the loop's per-cycle cost is one byte read and
one int compare.

Layout (native byte order; every multi-byte field aligned)::

    byte 0      req_seq   uint8   written by the console, LAST, after the request's fields
    byte 8      req_n     uint64  number of entries
    byte 16     who_len   uint64
    byte 64     entries   MAX_ENTRIES x (index float64, value float64)
    byte 576    who       WHO_BYTES of UTF-8 ("operator@127.0.0.1:40312")
    byte 1024   ack_seq   uint64  written by the loop, LAST, after the other ack fields
    byte 1032   ack_status uint64 APPLIED | REFUSED_STATE | REFUSED_INVALID
    byte 1040   ack_cycle uint64  the cycle whose control step first used the new values
    byte 1048   ack_t_s   float64
    byte 1056   ack_old   MAX_ENTRIES x float64 (the values replaced)
    byte 2048   state     uint64  the supervisor's state, written by the loop on a change
    byte 2056   start_ns  uint64  the loop's first deadline (CLOCK_MONOTONIC ns)
    byte 2064   period_ns uint64
    byte 2072   trip_len  uint64
    byte 2080   trip      TRIP_BYTES of UTF-8 (the latched trip, "kind: detail (cycle ...)")

The sequence number is one byte on purpose: reading it returns a cached small int, so the
per-cycle poll allocates nothing. The console keeps at most one request in flight (it
writes a new one only once ``ack_seq`` equals the last ``req_seq``), so wrapping at 256 is
safe. Hand-over order relies on x86-64 store ordering, as the recorder's ring does.
"""

from __future__ import annotations

import math
import os
import secrets
import struct
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory
from typing import Any

from ehss_rt.core.safety import STATE_NAMES, STOPPING

SIZE = 4096
MAX_ENTRIES = 32
WHO_BYTES = 256
TRIP_BYTES = 512
REQ_SEQ, REQ_N, WHO_LEN, ENTRIES, WHO = 0, 8, 16, 64, 576
ACK_SEQ, ACK_STATUS, ACK_CYCLE, ACK_T, ACK_OLD = 1024, 1032, 1040, 1048, 1056
STATE, START_NS, PERIOD_NS, TRIP_LEN, TRIP = 2048, 2056, 2064, 2072, 2080

APPLIED = 1
REFUSED_STATE = 2  # tripped, stopping or done
REFUSED_INVALID = 3  # the loop's own range check failed (the console should have caught it)

_U64 = struct.Struct("=Q")
_F64 = struct.Struct("=d")
_ENTRY = struct.Struct("=dd")


@dataclass
class Binding:
    """One tunable as the loop process sees it: how to read and write the live value."""

    name: str
    lo: float
    hi: float
    get: Callable[[], float]
    set: Callable[[float, float], None]  # (value, the cycle's t_s)


def _attach(name: str) -> shared_memory.SharedMemory:
    """Map the loop's block and remove its name at once (both keep their mappings), so that
    nothing is left in /dev/shm whoever dies first; no resource tracker involved."""
    if sys.version_info >= (3, 13):
        shm = shared_memory.SharedMemory(name, track=False)  # type: ignore[call-arg]
    else:
        shm = shared_memory.SharedMemory(name)
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    _unlink(name)
    return shm


def _unlink(name: str) -> None:
    import _posixshmem  # the call SharedMemory.unlink makes, without the tracker

    try:
        _posixshmem.shm_unlink("/" + name.lstrip("/"))
    except FileNotFoundError:
        pass


class NullMailbox:
    """No console: the loop polls a byte that never changes (the same code path)."""

    def __init__(self) -> None:
        self.view = memoryview(bytearray(1))

    def started(self, start_ns: int, period_ns: int) -> None:
        return None

    def service(self, k: int, t_s: float, state: int) -> tuple[int, int]:
        return 0, state  # only a state change gets here: nothing to publish

    def close(self) -> None:
        return None


class Mailbox:
    """The loop's end: created (and owned) by the loop process, polled once per cycle."""

    def __init__(self, bindings: Sequence[Binding], supervisor: Any,
                 event: Callable[[dict[str, Any]], None]) -> None:
        self.bindings = list(bindings)
        self.supervisor = supervisor
        self.event = event  # writes one audit event into the recording (never blocks)
        name = f"ehsscon_{os.getpid()}_{secrets.token_hex(4)}"
        if sys.version_info >= (3, 13):
            self.shm = shared_memory.SharedMemory(name, create=True, size=SIZE,  # type: ignore
                                                  track=False)
        else:
            self.shm = shared_memory.SharedMemory(name, create=True, size=SIZE)
            # we unlink it ourselves (or the console does, once it has mapped it)
            resource_tracker.unregister(self.shm._name, "shared_memory")  # type: ignore
        self.name = name
        self.buf = self.shm.buf
        self.buf[:SIZE] = bytes(SIZE)
        self.view = self.buf[:1]  # what the loop reads every cycle
        self.seen_seq = 0
        self.state_seen = supervisor.state
        _U64.pack_into(self.buf, STATE, supervisor.state)

    def started(self, start_ns: int, period_ns: int) -> None:
        _U64.pack_into(self.buf, START_NS, start_ns)
        _U64.pack_into(self.buf, PERIOD_NS, period_ns)

    def service(self, k: int, t_s: float, state: int) -> tuple[int, int]:
        """Called at the cycle boundary when the request byte or the supervisor's ``state``
        changed; returns (the request seen, the state seen) for the loop's next compares."""
        seq = self.buf[REQ_SEQ]
        if seq != self.seen_seq:
            self._apply(seq, k, t_s)
            self.seen_seq = seq
        if state != self.state_seen:
            self._state_changed(k, t_s)
        return self.seen_seq, self.state_seen

    def _apply(self, seq: int, k: int, t_s: float) -> None:
        buf = self.buf
        n = _U64.unpack_from(buf, REQ_N)[0]
        who_len = min(WHO_BYTES, _U64.unpack_from(buf, WHO_LEN)[0])
        who = bytes(buf[WHO:WHO + who_len]).decode("utf-8", "replace")
        status = APPLIED
        entries: list[tuple[Binding, float]] = []
        if self.supervisor.state >= STOPPING:
            status = REFUSED_STATE
        elif not 0 < n <= MAX_ENTRIES:
            status = REFUSED_INVALID
        else:
            for i in range(n):
                index, value = _ENTRY.unpack_from(buf, ENTRIES + 16 * i)
                j = int(index) if math.isfinite(index) else -1
                if not 0 <= j < len(self.bindings):
                    status = REFUSED_INVALID
                    break
                b = self.bindings[j]
                if not b.lo <= value <= b.hi:  # also false for NaN
                    status = REFUSED_INVALID
                    break
                entries.append((b, value))
        if status != APPLIED:
            entries = []  # all or nothing
        olds = [b.get() for b, _ in entries]
        if entries:
            for b, value in entries:  # all of them before this cycle's control step
                b.set(value, t_s)
        for i, old in enumerate(olds):
            _F64.pack_into(buf, ACK_OLD + 8 * i, old)
        _U64.pack_into(buf, ACK_STATUS, status)
        _U64.pack_into(buf, ACK_CYCLE, k)
        _F64.pack_into(buf, ACK_T, t_s)
        _U64.pack_into(buf, ACK_SEQ, seq)  # last: the console reads the fields above after it
        for (b, value), old in zip(entries, olds, strict=True):
            self.event({"kind": "param", "cycle": k, "t_s": t_s, "name": b.name, "old": old,
                        "new": value, "who": who})

    def _state_changed(self, k: int, t_s: float) -> None:
        sup = self.supervisor
        old, new = self.state_seen, sup.state
        self.state_seen = new
        trip = getattr(sup, "trip", None)
        detail = str(trip) if trip is not None else ""
        raw = detail.encode("utf-8")[:TRIP_BYTES]
        self.buf[TRIP:TRIP + len(raw)] = raw
        _U64.pack_into(self.buf, TRIP_LEN, len(raw))
        _U64.pack_into(self.buf, STATE, new)
        event: dict[str, Any] = {"kind": "state", "cycle": k, "t_s": t_s, "name": "state",
                                 "old": STATE_NAMES[old], "new": STATE_NAMES[new],
                                 "who": "loop"}
        if detail:
            event["detail"] = detail
        self.event(event)

    def close(self) -> None:
        self.view.release()
        buf, self.buf = self.buf, None
        if buf is not None:
            buf.release()
        self.shm.close()
        _unlink(self.name)


class MailboxClient:
    """The console's end: writes requests, reads acks and the loop's status fields."""

    def __init__(self, name: str) -> None:
        self.shm = _attach(name)
        self.buf = self.shm.buf

    def ack_seq(self) -> int:
        return int(_U64.unpack_from(self.buf, ACK_SEQ)[0])

    def req_seq(self) -> int:
        return int(self.buf[REQ_SEQ])

    def busy(self) -> bool:
        """A request the loop has not handled yet."""
        return self.ack_seq() != self.req_seq()

    def submit(self, entries: Sequence[tuple[int, float]], who: str) -> int:
        """Write a request; returns its sequence number. Call only when not busy()."""
        if not 0 < len(entries) <= MAX_ENTRIES:
            raise ValueError(f"1..{MAX_ENTRIES} entries per change")
        buf = self.buf
        for i, (index, value) in enumerate(entries):
            _ENTRY.pack_into(buf, ENTRIES + 16 * i, float(index), float(value))
        raw = who.encode("utf-8")[:WHO_BYTES]
        buf[WHO:WHO + len(raw)] = raw
        _U64.pack_into(buf, WHO_LEN, len(raw))
        _U64.pack_into(buf, REQ_N, len(entries))
        seq = (self.req_seq() + 1) % 256
        buf[REQ_SEQ] = seq  # last: the loop acts on this byte
        return seq

    def ack(self, n: int) -> dict[str, Any]:
        buf = self.buf
        return {"status": int(_U64.unpack_from(buf, ACK_STATUS)[0]),
                "cycle": int(_U64.unpack_from(buf, ACK_CYCLE)[0]),
                "t_s": _F64.unpack_from(buf, ACK_T)[0],
                "old": [_F64.unpack_from(buf, ACK_OLD + 8 * i)[0] for i in range(n)]}

    def loop_status(self) -> dict[str, Any]:
        buf = self.buf
        n = min(TRIP_BYTES, _U64.unpack_from(buf, TRIP_LEN)[0])
        return {"state": int(_U64.unpack_from(buf, STATE)[0]),
                "start_ns": int(_U64.unpack_from(buf, START_NS)[0]),
                "period_ns": int(_U64.unpack_from(buf, PERIOD_NS)[0]),
                "trip": bytes(buf[TRIP:TRIP + n]).decode("utf-8", "replace") or None}

    def close(self) -> None:
        buf, self.buf = self.buf, None
        if buf is not None:
            buf.release()
        self.shm.close()
