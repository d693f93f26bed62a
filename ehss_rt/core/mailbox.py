"""The parameter mailbox between the console process and the loop: one shared-memory block.

Why not a queue: ``multiprocessing.Queue``/``SimpleQueue`` hand data over through a pipe
guarded by a lock; ``get_nowait`` on the loop's side takes that lock, and a console that was
descheduled (or killed) while holding it would stall the cycle. Here nothing is shared but
plain memory, each field has one writer, and the loop's per-cycle cost is one byte read and
one int compare.

The loop is the judge of every change: it checks each value's range, refuses a limit that
would loosen against the value it is using now (``Binding.tighten``), asks the run's
``judge`` about rules across values (position limits in order, the reference's targets
inside them), applies all or nothing, audits the outcome (applied or refused, with the
reason) into the recording's event ring, and publishes the values it now uses in the block.
What the console checked before is a courtesy.

Layout (native byte order; every multi-byte field aligned)::

    byte 0      req_seq   uint8   written by the console, LAST, after the request's fields
    byte 8      req_n     uint64  number of entries
    byte 16     who_len   uint64
    byte 64     entries   MAX_ENTRIES x (index float64, value float64)
    byte 576    who       WHO_BYTES of UTF-8 ("operator@127.0.0.1:40312")
    byte 1024   ack_seq   uint64  written by the loop, LAST, after the other ack fields
    byte 1032   ack_status uint64 APPLIED or a REFUSED_* code
    byte 1040   ack_cycle uint64  the cycle whose control step first used the new values
    byte 1048   ack_t_s   float64
    byte 1056   ack_old   MAX_ENTRIES x float64 (the values replaced)
    byte 1312   ack_index uint64  a refusal: the tunable it names (its index; 2**64-1: none)
    byte 1320   ack_asked float64 a refusal: the value asked for (a reference's target)
    byte 1328   ack_live  float64 a refusal: the live value it was judged against
    byte 2048   state     uint64  the supervisor's state, written by the loop on a change
    byte 2056   start_ns  uint64  the loop's first deadline (CLOCK_MONOTONIC ns)
    byte 2064   period_ns uint64
    byte 2072   trip_len  uint64
    byte 2080   trip      TRIP_BYTES of UTF-8 (the latched trip, "kind: detail (cycle ...)")
    byte 3072   live_seq  uint64  odd while the loop rewrites the values below
    byte 3136   live      MAX_ENTRIES x float64: the value of each tunable the loop uses now

The sequence number is one byte on purpose: reading it returns a cached small int, so the
per-cycle poll allocates nothing. The console keeps at most one request in flight (it
writes a new one only once ``ack_seq`` equals the last ``req_seq``), so wrapping at 256 is
safe. Hand-over order relies on x86-64 store ordering, as the recorder's ring does: on any
other machine the mailbox refuses to start.
"""

from __future__ import annotations

import math
import os
import secrets
import struct
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing import resource_tracker, shared_memory
from typing import Any

from ehss_rt.core.recorder_writer import (
    EVENT_PARAM,
    EVENT_REFUSED,
    EVENT_STATE,
    EVENT_TEXTS,
    store_order_refusal,
)
from ehss_rt.core.safety import STATE_NAMES, STOPPING
from ehss_rt.schema import ConfigError

SIZE = 4096
MAX_ENTRIES = 32
WHO_BYTES = 256
TRIP_BYTES = 512
REQ_SEQ, REQ_N, WHO_LEN, ENTRIES, WHO = 0, 8, 16, 64, 576
ACK_SEQ, ACK_STATUS, ACK_CYCLE, ACK_T, ACK_OLD = 1024, 1032, 1040, 1048, 1056
ACK_INDEX, ACK_ASKED, ACK_LIVE = 1312, 1320, 1328
STATE, START_NS, PERIOD_NS, TRIP_LEN, TRIP = 2048, 2056, 2064, 2072, 2080
LIVE_SEQ, LIVE = 3072, 3136
NO_INDEX = (1 << 64) - 1

APPLIED = 1
REFUSED_STATE = 2  # tripped, stopping or done
REFUSED_INVALID = 3  # not a tunable, or out of its range
REFUSED_LOOSEN = 4  # a limit would loosen against the value the loop uses now
REFUSED_LIMITS = 5  # safety.position_min_m would not stay below safety.position_max_m
REFUSED_TARGET = 6  # a reference target would lie outside the position limits
REFUSED_AUDIT = 7  # the recording's event ring has no room to audit it
REFUSED_NO_BASE = 8  # a relative reference has no base before enable: its levels are unknown
# Why, in words: the audit's reason and the console's message both start from these.
REFUSALS = {
    REFUSED_STATE: "the loop is tripped, stopping or done",
    REFUSED_INVALID: "not a tunable of this run, or out of its range",
    REFUSED_LOOSEN: "would loosen the limit the loop is using; limits may only be tightened "
                    "while live",
    REFUSED_LIMITS: "safety.position_min_m must stay below safety.position_max_m",
    REFUSED_TARGET: "the reference's target would lie outside the position limits",
    REFUSED_AUDIT: "the recording's event ring is full (the writer is behind); try again",
    REFUSED_NO_BASE: "the reference is taken from the position at enable, so its levels are "
                     "not known before: change the reference and the position limits once the "
                     "valve is enabled",
}
_REASONS = {status: text.encode() for status, text in REFUSALS.items()}
_STATE_BYTES = tuple(name.encode() for name in STATE_NAMES)
_NAME_BYTES = EVENT_TEXTS[0][1]

_U64 = struct.Struct("=Q")
_F64 = struct.Struct("=d")
_ENTRY = struct.Struct("=dd")
_REFUSAL = struct.Struct("=Qdd")

# judge(proposed values by tunable index, which indices change as a bit mask) ->
# (APPLIED, 0, 0.0, 0.0) or (REFUSED_*, the tunable it names, asked, live).
Judge = Callable[[list[float], int], tuple[int, int, float, float]]


@dataclass
class Binding:
    """One tunable as the loop process sees it: how to read and write the live value.
    ``tighten``: -1 = may only decrease while live, +1 = may only increase, 0 = either;
    ``lo_open``: ``lo`` itself is outside the range (a command limit of 0 V is none)."""

    name: str
    lo: float
    hi: float
    get: Callable[[], float]
    set: Callable[[float, float], None]  # (value, the cycle's t_s)
    tighten: int = 0
    lo_open: bool = False
    name_bytes: bytes = field(init=False, repr=False)

    def __post_init__(self) -> None:
        raw = self.name.encode("utf-8")[:_NAME_BYTES]
        self.name_bytes = raw.decode("utf-8", "ignore").encode("utf-8")  # whole characters


class NoAudit:
    """Before the recording is open: no room, so a change is refused rather than unaudited."""

    room = 0

    def free(self) -> int:
        return 0

    def put(self, *args: Any) -> None:
        return None

    def publish(self) -> None:
        return None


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

    def settle(self, k: int, t_s: float) -> None:
        return None

    def close(self) -> None:
        return None


class Mailbox:
    """The loop's end: created (and owned) by the loop process, polled once per cycle.
    ``audit`` is the recording's event ring (:class:`ehss_rt.core.recorder.AuditRing`), set
    once the recording is open; ``judge`` checks rules that span several values, for a
    change that touches one of the tunables in the bit mask ``watched``."""

    def __init__(self, bindings: Sequence[Binding], supervisor: Any,
                 judge: Judge | None = None, watched: int = 0) -> None:
        refusal = store_order_refusal("--console (the parameter mailbox)")
        if refusal is not None:
            raise ConfigError(refusal)
        if len(bindings) > MAX_ENTRIES:
            raise ValueError(f"at most {MAX_ENTRIES} tunables")
        self.bindings = list(bindings)
        # what the cycle needs of each binding, in one tuple (one lookup, not five)
        self.specs = [(b.lo, b.hi, b.tighten, b.get, b.set, b.lo_open) for b in self.bindings]
        self.names = [b.name_bytes for b in self.bindings]
        self.supervisor = supervisor
        self.judge = judge
        self.watched = watched if judge is not None else 0  # the bits that need the judge
        self.audit: Any = NoAudit()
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
        # the request being handled (see service): its step, entries, refusal, cycle
        self.step = 0
        self.entries: list[tuple[int, float, float]] = []  # (index, new, old)
        self.refusal: tuple[int, int, float, float] | None = None
        self.applied_at = (0, 0.0)
        self.state_seen = supervisor.state
        _U64.pack_into(self.buf, STATE, supervisor.state)
        self.values = [b.get() for b in self.bindings]  # as published in the block
        self._publish([(j, v, v) for j, v in enumerate(self.values)])

    def started(self, start_ns: int, period_ns: int) -> None:
        _U64.pack_into(self.buf, START_NS, start_ns)
        _U64.pack_into(self.buf, PERIOD_NS, period_ns)

    def service(self, k: int, t_s: float, state: int) -> tuple[int, int]:
        """Called at the cycle boundary when the request byte or the supervisor's ``state``
        changed; returns (the request seen, the state seen) for the loop's next compares.

        A request is handled in five steps, one per cycle, so that no cycle carries the whole
        cost (each is a dozen lines of Python, and they run cold): judge it; apply it (this
        cycle's control step is the first to use it: ``ack_cycle``); publish the values now
        in use; audit; acknowledge. The request counts as seen only after the last step, so
        the loop's compare keeps calling until then. Only the first two come before the new
        values are used (the hand-over stays at most two cycles)."""
        seq = self.buf[REQ_SEQ]
        if seq != self.seen_seq:
            step = self.step
            self.step = step + 1
            if step == 0:
                self._judge()
            elif step == 1:
                self._apply(k, t_s)
            elif step == 2:
                self._publish(self.entries)
            elif step == 3:
                self._audit()
            else:
                self._acknowledge(seq)
                self.seen_seq = seq
                self.step = 0
        if state != self.state_seen:
            self._state_changed(k, t_s)
        return self.seen_seq, self.state_seen

    def settle(self, k: int, t_s: float) -> None:
        """The run has ended (cycle ``k``): finish the request in hand before the recording
        closes, so that a change already applied is still audited and acknowledged; one only
        judged is refused (the loop is done)."""
        step = self.step
        if step == 0:
            return
        if step == 1:  # judged only
            self.applied_at = (k, t_s)
            if self.refusal is None:
                j, value, old = self.entries[0]
                self._refuse(REFUSED_STATE, j, value, old)
        if step <= 2:
            self._publish(self.entries)
        if step <= 3:
            self._audit()
        self._acknowledge(self.buf[REQ_SEQ])
        self.seen_seq = self.buf[REQ_SEQ]
        self.step = 0

    def _publish(self, entries: Sequence[tuple[int, float, float]]) -> None:
        """Step 3: the values the loop uses now, read back from the live objects, for the
        console: a sequence count around them (odd while rewriting), so a reader never takes
        a half-written set."""
        buf, values, specs = self.buf, self.values, self.specs
        seq = _U64.unpack_from(buf, LIVE_SEQ)[0]
        _U64.pack_into(buf, LIVE_SEQ, seq + 1)
        for j, _, _ in entries:
            values[j] = value = specs[j][3]()
            _F64.pack_into(buf, LIVE + 8 * j, value)
        _U64.pack_into(buf, LIVE_SEQ, seq + 2)

    def _refuse(self, status: int, index: int, asked: float, live: float) -> None:
        self.refusal = (status, index, asked, live)
        self.entries.clear()

    def _judge(self) -> None:
        """Step 1: decide on the request in the block; nothing changes yet. A refusal is
        kept as (status, the tunable it names, asked, live)."""
        buf, specs = self.buf, self.specs
        n = _U64.unpack_from(buf, REQ_N)[0]
        self.refusal = None
        entries = self.entries
        entries.clear()
        if not 0 < n <= MAX_ENTRIES:
            return self._refuse(REFUSED_INVALID, NO_INDEX, float(n), math.nan)
        if self.supervisor.state >= STOPPING or self.audit.room < n:
            status = REFUSED_STATE if self.supervisor.state >= STOPPING else REFUSED_AUDIT
            index, value = _ENTRY.unpack_from(buf, ENTRIES)  # the audit names the first one
            j = int(index) if math.isfinite(index) and 0 <= index < len(specs) else -1
            return self._refuse(status, NO_INDEX if j < 0 else j, value,
                                math.nan if j < 0 else specs[j][3]())
        mask = 0
        for i in range(n):
            index, value = _ENTRY.unpack_from(buf, ENTRIES + 16 * i)
            j = int(index) if 0.0 <= index < len(specs) else -1  # NaN compares false
            if j < 0:
                return self._refuse(REFUSED_INVALID, NO_INDEX, index, math.nan)
            lo, hi, tighten, get, _, lo_open = specs[j]
            now = get()  # what the loop uses now, not what anybody cached
            if not lo <= value <= hi or (lo_open and value == lo):  # also false for NaN
                return self._refuse(REFUSED_INVALID, j, value, now)
            if (tighten < 0 and value > now) or (tighten > 0 and value < now):
                return self._refuse(REFUSED_LOOSEN, j, value, now)
            entries.append((j, value, now))
            mask |= 1 << j
        if mask & self.watched:  # a rule across values may be concerned: ask the judge
            proposed = self.values.copy()
            for j, value, _ in entries:
                proposed[j] = value
            status, j, asked, live = self.judge(proposed, mask)  # type: ignore[misc]
            if status != APPLIED:
                return self._refuse(status, j, asked, live)
        return None

    def _apply(self, k: int, t_s: float) -> None:
        """Step 2, the next cycle: apply all of the entries before this cycle's control step
        (only the mailbox changes these values, so the judgement and the old values it read
        still hold; a trip in between refuses it)."""
        self.applied_at = (k, t_s)
        entries = self.entries
        if not entries:
            return
        if self.supervisor.state >= STOPPING:
            j, value, old = entries[0]
            return self._refuse(REFUSED_STATE, j, value, old)
        specs = self.specs
        for j, value, _ in entries:
            specs[j][4](value, t_s)
        return None

    def _audit(self) -> None:
        """Step 4: the outcome into the recording's event ring, as raw numbers (the writer
        formats them)."""
        buf, audit = self.buf, self.audit
        k, t_s = self.applied_at
        who = buf[WHO:WHO + min(WHO_BYTES, _U64.unpack_from(buf, WHO_LEN)[0])]
        refusal = self.refusal
        if refusal is None:
            names, values = self.names, self.values
            for j, _, old in self.entries:
                audit.put(EVENT_PARAM, k, t_s, old, values[j], names[j], who)
        elif audit.free() > 0:  # a refusal is audited too (if there is room)
            status, index, asked, live = refusal
            name = self.names[index] if index < len(self.names) else b""
            audit.put(EVENT_REFUSED, k, t_s, live, asked, name, who, extra=_REASONS[status])
        audit.publish()
        who.release()

    def _acknowledge(self, seq: int) -> None:
        """Step 5: the ack, its sequence number last."""
        buf = self.buf
        k, t_s = self.applied_at
        refusal = self.refusal
        if refusal is None:
            i = ACK_OLD
            for _, _, old in self.entries:
                _F64.pack_into(buf, i, old)
                i += 8
            _REFUSAL.pack_into(buf, ACK_INDEX, NO_INDEX, 0.0, 0.0)
            _U64.pack_into(buf, ACK_STATUS, APPLIED)
        else:
            status, index, asked, live = refusal
            _REFUSAL.pack_into(buf, ACK_INDEX, index, asked, live)
            _U64.pack_into(buf, ACK_STATUS, status)
        _U64.pack_into(buf, ACK_CYCLE, k)
        _F64.pack_into(buf, ACK_T, t_s)
        _U64.pack_into(buf, ACK_SEQ, seq)  # last: the console reads the fields above after it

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
        if self.audit.free() > 0:
            self.audit.put(EVENT_STATE, k, t_s, float(old), float(new), b"state", b"loop",
                           _STATE_BYTES[old], _STATE_BYTES[new], raw)
            self.audit.publish()

    def close(self) -> None:
        self.view.release()
        buf, self.buf = self.buf, None
        if buf is not None:
            buf.release()
        self.shm.close()
        _unlink(self.name)


# The loop rewrites its live values in microseconds; a rewrite still open after this long
# means the loop was stopped or descheduled inside it (SIGSTOP, a stalled VM), and a reader
# gives up rather than hold the console's event loop.
LIVE_READ_TIMEOUT_S = 0.05


class LiveValuesStalled(TimeoutError):
    """The loop's live values cannot be read consistently now."""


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
        index, asked, live = _REFUSAL.unpack_from(buf, ACK_INDEX)
        return {"status": int(_U64.unpack_from(buf, ACK_STATUS)[0]),
                "cycle": int(_U64.unpack_from(buf, ACK_CYCLE)[0]),
                "t_s": _F64.unpack_from(buf, ACK_T)[0],
                "old": [_F64.unpack_from(buf, ACK_OLD + 8 * i)[0] for i in range(n)],
                "index": None if index == NO_INDEX else int(index), "asked": asked,
                "live": live}

    def live_values(self, n: int) -> list[float]:
        """The first ``n`` tunables' values as the loop uses them now (a consistent set);
        :class:`LiveValuesStalled` when the loop stays inside a rewrite (stopped or stalled
        mid-publish): the caller answers that, it never spins on."""
        buf = self.buf
        deadline = time.monotonic() + LIVE_READ_TIMEOUT_S
        while True:
            before = _U64.unpack_from(buf, LIVE_SEQ)[0]
            if before % 2 == 0:
                values = [_F64.unpack_from(buf, LIVE + 8 * j)[0] for j in range(n)]
                if _U64.unpack_from(buf, LIVE_SEQ)[0] == before:
                    return values
            if time.monotonic() > deadline:
                raise LiveValuesStalled(
                    f"the loop has been inside an update of its live values for more than "
                    f"{LIVE_READ_TIMEOUT_S * 1e3:.0f} ms (stopped or stalled mid-publish)")
            os.sched_yield()  # the loop is inside its rewrite: a few microseconds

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
