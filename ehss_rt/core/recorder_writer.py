"""Writer process of the run recorder: drains the shared-memory ring into the recording file.

Started by :meth:`ehss_rt.core.recorder.Recorder.open` as ``python -m ehss_rt.core.recorder_writer``
(fork+exec through subprocess, never a bare fork of the real-time process). It imports only
the standard library so that it starts fast and shares nothing with the controller.

Shared-memory layout (all counters native uint64, each on its own 64-byte cache line so the
producer's stores to ``head`` do not bounce the line the writer stores ``tail`` into)::

    byte 0     head      rows published by the producer (written only by the producer)
    byte 64    tail      rows written to the file (written only by the writer)
    byte 128   ev_head   audit events published by the producer
    byte 192   ev_tail   audit events written to the event stream by the writer
    byte 256   events    EVENT_SLOTS x EVENT_BYTES, event i in slot i % EVENT_SLOTS
    RING_OFFSET ring     nslots x row_bytes, row i lives in slot i % nslots

The audit events (live changes, refusals, state changes) travel as fixed binary records,
raw numbers and pre-encoded text (:data:`EVENT_HEAD`, :data:`EVENT_TEXTS`): the cycle that
applies a change only packs them; this process formats them as JSON lines
(:func:`format_event`) and appends them to ``<recording>.events``, whose format (one JSON
object per line) is unchanged from the release that formatted them in the cycle.

The producer fills slot ``head % nslots`` and only then stores ``head + 1``; the writer
writes slots ``[tail, head)`` to the file and only then stores the new ``tail``. On x86-64
(TSO) the stores are seen in program order, and an aligned 8-byte counter store is a single
instruction, so neither side ever sees a torn counter or an unfilled row. A weakly-ordered
CPU (aarch64) would need a barrier between the row and the counter that CPython cannot
express, so on any other machine (:func:`machine`) the ring and the console's mailbox refuse
to start (:func:`store_order_refusal`).

Lifecycle: the writer unlinks the shared-memory name as soon as it has mapped it (both
processes keep their mappings), so nothing is left in /dev/shm whoever dies first. It then
prints ``ready``, and every FLUSH_INTERVAL_S appends all published rows to the file with
``os.write`` of whole rows. It stops when its stdin (a pipe whose only write end is held by
the producer) reaches EOF -- a clean close or the producer's death, including ``kill -9`` --
or when its parent pid changes (the producer died but a forked child still holds the pipe),
or on SIGTERM; in every case it first drains everything published, then fsyncs and exits.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import select
import signal
import struct
import sys
from multiprocessing import resource_tracker, shared_memory

HEAD_INDEX = 0  # uint64 index of head in the control block (byte 0)
TAIL_INDEX = 8  # uint64 index of tail (byte 64)
EV_HEAD_INDEX = 16  # byte 128
EV_TAIL_INDEX = 24  # byte 192
CONTROL_BYTES = 256
EVENT_SLOTS = 512  # a full ring refuses the change (the mailbox checks room first)
EVENT_BYTES = 1024
RING_OFFSET = CONTROL_BYTES + EVENT_SLOTS * EVENT_BYTES
FLUSH_INTERVAL_S = 0.02
READY = b"ready\n"

# One event record: kind, cycle, t_s, old, new, then the byte lengths of the texts below.
EVENT_HEAD = struct.Struct("=QQdddHHHHH")
# (offset, size) in the record of: name, who, old as text, new as text, extra (a state
# change's old and new are names; extra is a refusal's reason or a trip's detail).
EVENT_TEXTS = ((64, 64), (128, 256), (384, 32), (416, 32), (448, 512))
EVENT_PARAM, EVENT_REFUSED, EVENT_STATE = 1, 2, 3
_EVENT_KINDS = {EVENT_PARAM: ("param", ""), EVENT_REFUSED: ("param_refused", "reason"),
                EVENT_STATE: ("state", "detail")}
TSO_MACHINES = frozenset({"x86_64", "AMD64"})


def machine() -> str:
    """The CPU architecture (the one seam tests replace to try another one)."""
    return platform.machine()


def store_order_refusal(what: str) -> str | None:
    """Why ``what`` (a lock-free block) cannot run on this machine, or None on x86-64."""
    arch = machine()
    if arch in TSO_MACHINES:
        return None
    return (f"{what} relies on x86-64 store ordering (a lock-free shared-memory block); this "
            f"machine is {arch or 'unknown'}: not supported")


def _text(record: memoryview, field: int, length: int) -> str:
    offset, size = EVENT_TEXTS[field]
    return bytes(record[offset:offset + min(length, size)]).decode("utf-8", "replace")


def _number(x: float) -> float | None:
    return x if math.isfinite(x) else None  # the file stays strict JSON


def format_event(record: memoryview) -> bytes:
    """One binary event record as the JSON line of ``<recording>.events``."""
    kind, cycle, t_s, old, new, *lengths = EVENT_HEAD.unpack_from(record, 0)
    texts = [_text(record, i, n) for i, n in enumerate(lengths)]
    name, extra_key = _EVENT_KINDS.get(kind, (f"unknown-{kind}", "detail"))
    event: dict[str, object] = {"kind": name, "cycle": cycle, "t_s": _number(t_s),
                                "name": texts[0], "old": texts[2] or _number(old),
                                "new": texts[3] or _number(new), "who": texts[1]}
    if texts[4]:
        event[extra_key] = texts[4]
    return (json.dumps(event, separators=(",", ":")) + "\n").encode("utf-8")

_stop_requested = False


def _on_sigterm(signum: int, frame: object) -> None:
    global _stop_requested
    _stop_requested = True  # acted on at the next poll timeout: drain first, then exit


def attach_and_unlink(name: str) -> shared_memory.SharedMemory:
    """Map an existing block and remove its name, without involving a resource tracker.

    Before 3.13 attaching registers the block with a tracker process that would unlink it
    (and warn) when this process exits (bpo-38119); this process is ours alone, so switching
    registration off here affects nobody else.
    """
    if sys.version_info >= (3, 13):
        shm = shared_memory.SharedMemory(name, track=False)  # type: ignore[call-arg]
        shm.unlink()
        return shm
    register, unregister = resource_tracker.register, resource_tracker.unregister
    resource_tracker.register = resource_tracker.unregister = lambda *a: None  # type: ignore
    try:
        shm = shared_memory.SharedMemory(name)
        shm.unlink()
    finally:
        resource_tracker.register, resource_tracker.unregister = register, unregister
    return shm


def _write_all(fd: int, view: memoryview) -> None:
    while len(view):
        view = view[os.write(fd, view):]


class _EventSink:
    """The recording's event stream: the event ring's records formatted as JSON lines and
    appended to ``<recording>.events`` (created on the first event only)."""

    def __init__(self, path: str, ctrl: memoryview, events: memoryview) -> None:
        self.path = path
        self.fd = -1
        self.ctrl, self.events = ctrl, events
        self.tail = ctrl[EV_TAIL_INDEX]

    def drain(self) -> None:
        head = self.ctrl[EV_HEAD_INDEX]
        if self.tail == head:
            return
        lines = []
        for i in range(self.tail, head):
            offset = (i % EVENT_SLOTS) * EVENT_BYTES
            lines.append(format_event(self.events[offset:offset + EVENT_BYTES]))
        if self.fd < 0:
            self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC,
                              0o644)
        _write_all(self.fd, memoryview(b"".join(lines)))
        self.tail = head
        self.ctrl[EV_TAIL_INDEX] = head  # only now may the producer reuse those slots

    def close(self) -> None:
        if self.fd >= 0:
            os.fsync(self.fd)
            os.close(self.fd)
            self.fd = -1


def run(shm_name: str, path: str, nslots: int, row_bytes: int, ppid: int,
        flush_interval_s: float = FLUSH_INTERVAL_S, fsync_interval_s: float = 0.0) -> int:
    """Drain the ring into ``path`` until the producer goes away; returns an exit status."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CLOEXEC)
    shm = attach_and_unlink(shm_name)
    buf = shm.buf
    ctrl = buf[:CONTROL_BYTES].cast("Q")
    event_ring = buf[CONTROL_BYTES:RING_OFFSET]
    ring = buf[RING_OFFSET:RING_OFFSET + nslots * row_bytes]
    status = 0
    try:
        os.write(1, READY)
        tail = ctrl[TAIL_INDEX]
        poller = select.poll()
        poller.register(0, select.POLLIN | select.POLLHUP | select.POLLERR)
        timeout_ms = max(1, int(flush_interval_s * 1000))
        fsync_every = max(1, int(fsync_interval_s / flush_interval_s)) if fsync_interval_s else 0
        ticks = 0
        producer_gone = False
        events = _EventSink(path + ".events", ctrl, event_ring)
        while True:
            head = ctrl[HEAD_INDEX]
            while tail < head:
                first = tail % nslots
                n = min(head - tail, nslots - first)
                _write_all(fd, ring[first * row_bytes:(first + n) * row_bytes])
                tail += n
                ctrl[TAIL_INDEX] = tail  # only now may the producer reuse those slots
            events.drain()  # after the rows drained above: the cycles they name are in
            if producer_gone:
                break  # that was the final drain
            ticks += 1
            if fsync_every and ticks % fsync_every == 0:
                os.fsync(fd)
            if poller.poll(timeout_ms):
                if not os.read(0, 65536):
                    producer_gone = True  # EOF: close() or the producer died; drain once more
            elif _stop_requested or os.getppid() != ppid:
                producer_gone = True
        os.fsync(fd)
        events.close()
    except OSError as exc:  # disk full, I/O error: the rows so far stay whole and readable
        print(f"ehss_rt.core.recorder_writer: {path}: {exc}", file=sys.stderr)
        status = 1
    finally:
        ring.release()
        event_ring.release()
        ctrl.release()
        with contextlib.suppress(BufferError):  # a view in a propagating traceback
            shm.close()
        os.close(fd)
    return status


def main(argv: list[str] | None = None) -> int:
    # The writer lives in its own session, but a Ctrl-C aimed at the controller must still
    # never cut its final drain short.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    p = argparse.ArgumentParser(prog="python -m ehss_rt.core.recorder_writer")
    p.add_argument("--shm", required=True)
    p.add_argument("--path", required=True)
    p.add_argument("--slots", type=int, required=True)
    p.add_argument("--row-bytes", type=int, required=True)
    p.add_argument("--ppid", type=int, required=True)
    p.add_argument("--flush-interval", type=float, default=FLUSH_INTERVAL_S)
    p.add_argument("--fsync-interval", type=float, default=0.0)
    a = p.parse_args(argv)
    return run(a.shm, a.path, a.slots, a.row_bytes, a.ppid, a.flush_interval, a.fsync_interval)


if __name__ == "__main__":
    sys.exit(main())
