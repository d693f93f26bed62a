"""Run recorder: one row of float64 values per control cycle, written by a separate process.

File format (``EHSSREC1``)
--------------------------
A recording is a header followed by raw rows; there is no trailer, so a file cut short by
``kill -9`` (of either process) or a full disk is still a valid recording::

    line 1   b"EHSSREC1\\n"                              (9 bytes, the magic and version)
    line 2   one line of ASCII JSON, right-padded with spaces, ending in b"\\n"
    data     rows of ncols little-endian IEEE-754 float64 values, row after row

Line 2 is padded so that the data starts at ``data_offset``, a multiple of 8 (the offset
just past the second newline). The JSON object holds at least::

    "format":      "EHSSREC1"
    "columns":     [name, ...]              (ncols names, in row order)
    "ncols":       int
    "dtype":       "<f8"
    "row_bytes":   8 * ncols
    "data_offset": int                      (also = length of lines 1-2 in bytes)
    "recorder":    {"rate_hz", "ring_slots", "created_unix", "writer_flush_s"}

plus every key of the ``header`` dict the caller passed (config, versions, real-time
status...). JSON may contain NaN/Infinity tokens (Python's json reads them). The number of
rows is ``(file_size - data_offset) // row_bytes``; a trailing partial row (the writer was
killed inside a write) is ignored. Reading with numpy alone::

    import json, os, numpy as np
    with open(path, "rb") as f:
        assert f.readline() == b"EHSSREC1\\n"
        header = json.loads(f.readline())
    ncols, off = len(header["columns"]), header["data_offset"]
    nrows = (os.path.getsize(path) - off) // (8 * ncols)
    data = np.fromfile(path, dtype="<f8", offset=off, count=nrows * ncols).reshape(-1, ncols)

Flags, indices and enum states are stored as float64 too (exact for integers < 2**53).

Real-time design
----------------
The control loop is the single producer of a ring of fixed-size rows in
``multiprocessing.shared_memory``; :mod:`ehss_rt.core.recorder_writer`, started with
``subprocess`` ((v)fork+exec, never a bare fork of a process that may hold locks or have
locked its memory), is the single consumer. A writer thread in the loop's process would
compete for the GIL and could hold it for milliseconds; a process cannot. ``append`` never
blocks and allocates nothing but a couple of ints: a full ring (the writer stalled for
longer than ``ring_seconds``) drops the row and counts it in ``overflows``. The writer
appends whole rows to the file every ~20 ms, and drains everything published before exiting
when the producer closes or dies, so after ``kill -9`` of the controller the file normally
holds every published row. ``append`` and ``close`` must be called from one thread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import logging
import os
import secrets
import select
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path, PurePath
from typing import Any, Protocol

import numpy as np

from ehss_rt.core import sidecar
from ehss_rt.core.recorder_writer import (
    CONTROL_BYTES,
    EV_HEAD_INDEX,
    EV_TAIL_INDEX,
    EVENT_BYTES,
    EVENT_HEAD,
    EVENT_SLOTS,
    EVENT_TEXTS,
    FLUSH_INTERVAL_S,
    HEAD_INDEX,
    READY,
    RING_OFFSET,
    TAIL_INDEX,
    store_order_refusal,
)
from ehss_rt.schema import ConfigError

__all__ = ["MAGIC", "AuditRing", "NullRecorder", "Recorder", "RunRecorder", "column",
           "encode_header", "events_path", "read_events", "read_header", "read_recording"]

log = logging.getLogger(__name__)

MAGIC = b"EHSSREC1\n"
FORMAT = "EHSSREC1"
RESERVED_KEYS = frozenset({"format", "columns", "ncols", "dtype", "row_bytes", "data_offset",
                           "recorder"})
SHM_PREFIX = "ehssrec_"
_START_TIMEOUT_S = 10.0
_CLOSE_TIMEOUT_S = 30.0
# A cached tail this far back makes every append take the slow path, which drops the row
# while the recorder is not open; the fast path therefore needs no "is open" test.
_CLOSED_TAIL = -(1 << 62)


class RunRecorder(Protocol):
    """What the loop needs: satisfied by both Recorder and NullRecorder."""

    rows_appended: int
    overflows: int

    def open(self) -> RunRecorder: ...
    def append(self, *values: float) -> None: ...
    def appender(self) -> Callable[..., None]: ...
    def close(self) -> int: ...


def _json_default(obj: Any) -> Any:
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, set | frozenset):
        return sorted(obj, key=repr)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return obj.tolist()
    raise TypeError(f"recording header: {type(obj).__name__} is not JSON serialisable: {obj!r}")


def encode_header(columns: Sequence[str], header: dict[str, Any],
                  recorder_info: dict[str, Any] | None = None) -> bytes:
    """Lines 1-2 of a recording, padded so that their length (data_offset) is a multiple of 8."""
    clash = RESERVED_KEYS.intersection(header)
    if clash:
        raise ValueError(f"recording header: keys {sorted(clash)} are reserved")
    meta: dict[str, Any] = {
        "format": FORMAT, "columns": list(columns), "ncols": len(columns), "dtype": "<f8",
        "row_bytes": 8 * len(columns), "data_offset": 0, "recorder": recorder_info or {},
    }
    meta.update(header)
    offset = 0
    for _ in range(10):  # data_offset is inside the text it measures: iterate to a fixed point
        meta["data_offset"] = offset
        body = json.dumps(meta, separators=(",", ":"), ensure_ascii=True,
                          default=_json_default).encode("ascii")
        needed = -(-(len(MAGIC) + len(body) + 1) // 8) * 8
        if needed == offset:
            return MAGIC + body + b" " * (offset - len(MAGIC) - len(body) - 1) + b"\n"
        offset = needed
    raise AssertionError("data_offset did not converge")  # digits grow by at most one


def read_header(path: str | Path) -> dict[str, Any]:
    """The JSON header of a recording (lines 1-2), validated."""
    with open(path, "rb") as f:
        if f.readline() != MAGIC:
            raise ValueError(f"{path}: not an EHSSREC1 recording")
        line = f.readline()
        if not line.endswith(b"\n"):
            raise ValueError(f"{path}: truncated header")
        header = json.loads(line)
        offset = f.tell()
    if header.get("data_offset") != offset or header.get("dtype") != "<f8":
        raise ValueError(f"{path}: inconsistent header (data_offset/dtype)")
    return header


def read_recording(path: str | Path, *, mmap: bool = False) -> tuple[dict[str, Any], np.ndarray]:
    """(header, rows x columns float64 array); a trailing partial row is ignored.

    Safe on a file that is still being written (it reads the whole rows present now). With
    ``mmap=True`` the array is a read-only memory map instead of a copy.
    """
    header = read_header(path)
    ncols, offset = len(header["columns"]), header["data_offset"]
    nrows = (os.path.getsize(path) - offset) // (8 * ncols)
    if nrows <= 0:
        return header, np.empty((0, ncols), dtype=np.float64)
    if mmap:
        data = np.memmap(path, dtype="<f8", mode="r", offset=offset, shape=(nrows, ncols))
    else:
        data = np.fromfile(path, dtype="<f8", count=nrows * ncols, offset=offset)
    return header, data.reshape(nrows, ncols)


def events_path(path: str | Path) -> Path:
    """The recording's event stream: ``<recording>.events``, one JSON object per line."""
    path = Path(path)
    return path.with_name(path.name + ".events")


def read_events(path: str | Path) -> list[dict[str, Any]]:
    """The events of a recording (live parameter changes, state changes), oldest first; a
    last line cut short by a kill is ignored. No event stream: an empty list."""
    try:
        text = events_path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    events = []
    for line in text.splitlines():
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return events


def column(data: np.ndarray, header: dict[str, Any], name: str) -> np.ndarray:
    """One column of ``data`` (a view) by name."""
    try:
        index = header["columns"].index(name)
    except ValueError:
        raise KeyError(f"no column {name!r}; columns are {header['columns']}") from None
    return data[:, index]


_APPENDER_TEMPLATE = """\
def factory(rec, pack_into, ring, ctrl, nslots, row_bytes, x):
    def append({names}):
        head = rec.rows_appended
        if head - rec._tail >= nslots and rec._ring_full(head):
            return
        pack_into(ring, (head % nslots) * row_bytes, {names}{extra})
        head += 1
        ctrl[{head_index}] = head
        rec.rows_appended = head
    return append
"""


def appender_source(n_args: int, n_extra: int = 0) -> str:
    """The source :func:`_make_appender` compiles: ``n_args`` positional parameters, then
    ``n_extra`` values read from the list ``x`` in place (the auxiliary channels,
    ehss_rt.core.daq): no tuple is built, and with no extra values the code is that of a
    recorder without them."""
    names = ", ".join(f"v{i}" for i in range(n_args))
    extra = "".join(f", x[{i}]" for i in range(n_extra))
    return _APPENDER_TEMPLATE.format(names=names, extra=extra, head_index=HEAD_INDEX)


def _make_appender(rec: Recorder, pack_into: Callable[..., None], ring: memoryview,
                   ctrl: memoryview, nslots: int, row_bytes: int,
                   extra_values: list[float] | None = None) -> Callable[..., None]:
    """Compile ``append`` for exactly ``ncols - len(extra_values)`` positional parameters.

    ``def append(*values)`` builds a tuple per call and forwards it through the generic
    call path; named parameters avoid both (~300 ns/call less for 24 columns, ~450 ns
    instead of ~750 ns; tools/bench_recorder.py), and the rest are closure cells.
    """
    n_extra = len(extra_values) if extra_values is not None else 0
    n_args = row_bytes // 8 - n_extra
    src = appender_source(n_args, n_extra)
    namespace: dict[str, Any] = {}
    exec(compile(src, f"<ehss_rt.core.recorder append, {row_bytes // 8} columns>", "exec"),
         namespace)
    fn: Callable[..., None] = namespace["factory"](rec, pack_into, ring, ctrl, nslots,
                                                    row_bytes, extra_values)
    fn.__doc__ = "Append one row (exactly one value per column); never blocks."
    return fn


class AuditRing:
    """The loop's end of the recording's event ring: fixed binary records (raw numbers and
    pre-encoded text) that the writer formats (:func:`ehss_rt.core.recorder_writer.format_event`).

    ``put`` packs one record into the next slot, ``publish`` makes all put so far visible to
    the writer with one counter store (the records first, the counter last, as for rows).
    The caller checks ``room`` (or ``free()``) first (a change is refused rather than left
    unaudited) and gives texts that fit their fields (:data:`EVENT_TEXTS`); nothing here
    blocks, formats or allocates beyond the slice objects of the copies."""

    def __init__(self, ctrl: memoryview, events: memoryview) -> None:
        self.ctrl, self.events = ctrl, events
        self.head = ctrl[EV_HEAD_INDEX]
        self.tail = ctrl[EV_TAIL_INDEX]
        # slots free as of the last publish(): a lower bound (the writer only frees more),
        # read by the cycle that judges a change without touching the shared counter
        self.room = EVENT_SLOTS - (self.head - self.tail)
        (self._name, _), (self._who, _), (self._old, _), (self._new, _), (self._extra, _) = (
            EVENT_TEXTS)

    def free(self) -> int:
        """Slots free now (the writer's tail read afresh)."""
        self.tail = self.ctrl[EV_TAIL_INDEX]
        self.room = EVENT_SLOTS - (self.head - self.tail)
        return self.room

    def put(self, kind: int, cycle: int, t_s: float, old: float, new: float, name: bytes,
            who: bytes | memoryview, old_text: bytes = b"", new_text: bytes = b"",
            extra: bytes = b"") -> None:
        events = self.events
        at = (self.head % EVENT_SLOTS) * EVENT_BYTES
        EVENT_HEAD.pack_into(events, at, kind, cycle, t_s, old, new, len(name), len(who),
                             len(old_text), len(new_text), len(extra))
        o = at + self._name
        events[o:o + len(name)] = name
        o = at + self._who
        events[o:o + len(who)] = who
        if old_text:
            o = at + self._old
            events[o:o + len(old_text)] = old_text
            o = at + self._new
            events[o:o + len(new_text)] = new_text
        if extra:
            o = at + self._extra
            events[o:o + len(extra)] = extra
        self.head += 1

    def publish(self) -> None:
        ctrl = self.ctrl
        ctrl[EV_HEAD_INDEX] = self.head
        self.room = EVENT_SLOTS - (self.head - ctrl[EV_TAIL_INDEX])


class Recorder:
    """Records one row of floats per control cycle to ``path`` through a writer process.

    ``open()`` writes the header and starts the writer; ``append(v0, v1, ...)`` publishes a
    row (one value per column, floats or ints); ``close()`` drains and returns the number of
    rows in the file. After ``open()``, ``append`` is an instance attribute compiled for the
    exact column count (see :func:`_make_appender`); ``appender()`` returns that same
    function for binding to a local in the loop. Outside open..close appends are dropped
    and counted in ``overflows``.

    Cost of one 24-column append (tools/bench_recorder.py, 2-vCPU VM, CPython 3.11): ~0.5 us
    with warm caches (a bare ``pack_into`` is ~0.37 us, ``NullRecorder.append`` ~0.1 us);
    a loop that sleeps between cycles comes back to cold caches and pays ~5 us per cycle
    more than with NullRecorder, like for any other code it runs.
    """

    rows_appended: int  # rows published to the ring (== rows the file will hold)
    overflows: int  # rows dropped: ring full, or recorder not open

    def __init__(self, path: str | Path, columns: Sequence[str], header: dict[str, Any],
                 ring_seconds: float = 20.0, rate_hz: float = 1000.0, *,
                 overwrite: bool = False, fsync_interval_s: float = 0.0,
                 extra_values: list[float] | None = None) -> None:
        refusal = store_order_refusal("the recorder's ring")
        if refusal is not None:
            raise ConfigError(refusal)
        columns = list(columns)
        if not columns or not all(isinstance(c, str) for c in columns):
            raise ValueError("columns must be a non-empty sequence of str")
        if len(set(columns)) != len(columns):
            raise ValueError(f"duplicate column names in {columns}")
        if not (ring_seconds > 0 and rate_hz > 0):
            raise ValueError("ring_seconds and rate_hz must be > 0")
        # The last len(extra_values) columns come from this list (updated in place by the
        # sensor), not from the append call's arguments.
        self.extra_values = extra_values
        if extra_values is not None and not 0 < len(extra_values) < len(columns):
            raise ValueError("extra_values must be shorter than the columns and not empty")
        self.path = Path(path)
        self.columns = columns
        self.header = dict(header)
        self.rate_hz = float(rate_hz)
        self.nslots = max(2, int(round(ring_seconds * rate_hz)))
        self.row_bytes = 8 * len(columns)
        self.overwrite = overwrite
        self.fsync_interval_s = fsync_interval_s
        self.rows_appended = 0
        self.overflows = 0
        self.rows_written: int | None = None  # set by close()
        self.writer_returncode: int | None = None  # set by close()
        self.audit: AuditRing | None = None  # the event ring's producer end, while open
        self._tail = _CLOSED_TAIL
        self._struct = struct.Struct(f"<{len(columns)}d")
        self._shm: shared_memory.SharedMemory | None = None
        self._ctrl: memoryview | None = None
        self._ring: memoryview | None = None
        self._events: memoryview | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._shm_name_ours = False  # True until the writer has unlinked the shm name
        self._data_offset = 0
        self._state = "new"

    # -- hot path -------------------------------------------------------------------------

    def append(self, *values: float) -> None:
        """Append one row. Generic version: replaced by a compiled one while open."""
        head = self.rows_appended
        if head - self._tail >= self.nslots and self._ring_full(head):
            return
        self._struct.pack_into(self._ring, (head % self.nslots) * self.row_bytes, *values)
        head += 1
        self._ctrl[HEAD_INDEX] = head  # type: ignore[index]
        self.rows_appended = head

    def _ring_full(self, head: int) -> bool:
        """Slow path, taken when the cached tail says the ring may be full: True = drop."""
        ctrl = self._ctrl
        if ctrl is not None:
            self._tail = ctrl[TAIL_INDEX]
            if head - self._tail < self.nslots:
                return False
        self.overflows += 1
        return True

    def appender(self) -> Callable[..., None]:
        """The fastest append for this recorder, to bind to a local; valid until close()
        (afterwards it drops rows like ``append``)."""
        if self._state != "open":
            raise RuntimeError("appender() needs an open recorder")
        return self.__dict__["append"]

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def writer_pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def open(self) -> Recorder:
        if self._state != "new":
            raise RuntimeError(f"recorder already {self._state}")
        info = {"rate_hz": self.rate_hz, "ring_slots": self.nslots,
                "created_unix": time.time(), "writer_flush_s": FLUSH_INTERVAL_S}
        head_bytes = encode_header(self.columns, self.header, info)
        self._data_offset = len(head_bytes)
        with open(self.path, "wb" if self.overwrite else "xb") as f:
            f.write(head_bytes)
        with contextlib.suppress(FileNotFoundError):  # a new recording: a new event stream
            events_path(self.path).unlink()
        try:
            self._start_writer()
        except BaseException:
            if self._proc is not None and self._proc.poll() is None:
                self._proc.kill()
            self._teardown()
            with contextlib.suppress(OSError):
                self.path.unlink()
            self._state = "closed"
            raise
        self.audit = AuditRing(self._ctrl, self._events)  # type: ignore[arg-type]
        self.append = _make_appender(  # type: ignore[method-assign]
            self, self._struct.pack_into, self._ring, self._ctrl,  # type: ignore[arg-type]
            self.nslots, self.row_bytes, self.extra_values)
        self._state = "open"
        self._tail = 0  # last: enables the fast path
        return self

    def _start_writer(self) -> None:
        name = f"{SHM_PREFIX}{os.getpid()}_{secrets.token_hex(4)}"
        size = RING_OFFSET + self.nslots * self.row_bytes
        if sys.version_info >= (3, 13):
            shm = shared_memory.SharedMemory(name, create=True, size=size,  # type: ignore
                                             track=False)
        else:
            shm = shared_memory.SharedMemory(name, create=True, size=size)
        self._shm, self._shm_name_ours = shm, True
        # Touch every page now so that the first lap of appends takes no page faults.
        zeros = bytes(min(size, 1 << 20))
        for start in range(0, size, len(zeros)):
            end = min(size, start + len(zeros))
            shm.buf[start:end] = zeros[:end - start]
        self._ctrl = shm.buf[:CONTROL_BYTES].cast("Q")
        self._events = shm.buf[CONTROL_BYTES:RING_OFFSET]
        self._ring = shm.buf[RING_OFFSET:size]
        # Opened after the loop has pinned itself and gone real-time: the writer goes off
        # its CPU and out of the real-time class (the one side-process policy).
        self._proc = sidecar.start(
            [sys.executable, "-m", "ehss_rt.core.recorder_writer", "--shm", name,
             "--path", os.path.abspath(self.path), "--slots", str(self.nslots),
             "--row-bytes", str(self.row_bytes), "--ppid", str(os.getpid()),
             "--flush-interval", str(FLUSH_INTERVAL_S),
             "--fsync-interval", str(self.fsync_interval_s)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            # Own session: a Ctrl-C or SIGHUP aimed at the controller's terminal must not
            # kill the writer before its final drain.
            start_new_session=True)
        assert self._proc.stdout is not None
        fd, got, deadline = self._proc.stdout.fileno(), b"", time.monotonic() + _START_TIMEOUT_S
        while not got.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise RuntimeError(f"recorder writer did not start within {_START_TIMEOUT_S} s")
            chunk = os.read(fd, 64)
            if not chunk:
                raise RuntimeError(f"recorder writer failed to start (exit status "
                                   f"{self._proc.wait()}; see its stderr)")
            got += chunk
        if got != READY:
            raise RuntimeError(f"recorder writer: unexpected handshake {got!r}")
        self._proc.stdout.close()  # the writer never writes there again
        self._shm_name_ours = False  # the writer has unlinked it
        if sys.version_info < (3, 13):
            # ... so our resource tracker must not try to unlink it (and warn) at exit.
            resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]

    def close(self) -> int:
        """Drain, stop the writer and return the number of rows in the file. Idempotent."""
        if self._state == "closed":
            return self.rows_written or 0
        was_open = self._state == "open"
        self._state = "closed"
        self._tail = _CLOSED_TAIL  # from now on appends are dropped before touching the ring
        # The compiled append refers back to self: drop it so the recorder is freed by
        # reference counting even with the collector frozen; the class method drops too.
        self.__dict__.pop("append", None)
        if not was_open:
            self.rows_written = 0
            return 0
        self._teardown()
        rows = (self.path.stat().st_size - self._data_offset) // self.row_bytes
        self.rows_written = rows
        if self.writer_returncode != 0 or rows != self.rows_appended or self.overflows:
            log.error("recording %s: %d rows written of %d appended, %d dropped, writer exit "
                      "status %s", self.path, rows, self.rows_appended, self.overflows,
                      self.writer_returncode)
        return rows

    def _teardown(self) -> None:
        proc, shm = self._proc, self._shm
        self.audit = None
        if proc is not None:
            if proc.stdin is not None:
                with contextlib.suppress(OSError):
                    proc.stdin.close()  # EOF: the writer drains everything published and exits
            try:
                self.writer_returncode = proc.wait(_CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.error("recorder writer %d did not exit within %s s; killing it",
                          proc.pid, _CLOSE_TIMEOUT_S)
                proc.kill()
                self.writer_returncode = proc.wait()
            if proc.stdout is not None and not proc.stdout.closed:
                proc.stdout.close()
        for view in (self._ring, self._events, self._ctrl):
            if view is not None:
                view.release()  # also invalidates the copies held by compiled appenders
        self._ring = self._events = self._ctrl = None
        if shm is not None:
            shm.close()
            if self._shm_name_ours:  # the writer died or hung before unlinking it
                try:
                    shm.unlink()
                except FileNotFoundError:  # ... or just after
                    if sys.version_info < (3, 13):
                        resource_tracker.unregister(shm._name,  # type: ignore[attr-defined]
                                                    "shared_memory")
                self._shm_name_ours = False
            self._shm = None

    def __enter__(self) -> Recorder:
        return self.open() if self._state == "new" else self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _drop(*values: float) -> None:
    return None


class NullRecorder:
    """Recording off: the Recorder API, doing nothing."""

    rows_appended: int
    overflows: int

    def __init__(self, path: str | Path | None = None, columns: Sequence[str] = (),
                 header: dict[str, Any] | None = None, ring_seconds: float = 20.0,
                 rate_hz: float = 1000.0, **_: Any) -> None:
        self.path = Path(path) if path is not None else None
        self.columns = list(columns)
        self.rows_appended = 0
        self.overflows = 0
        self.rows_written: int | None = None
        self.writer_pid: int | None = None

    def open(self) -> NullRecorder:
        return self

    def append(self, *values: float) -> None:
        return None

    def appender(self) -> Callable[..., None]:
        return _drop

    def close(self) -> int:
        self.rows_written = 0
        return 0

    def __enter__(self) -> NullRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
