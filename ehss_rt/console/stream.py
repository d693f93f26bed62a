"""The console's view of the loop: tail the recording, keep recent rows, decimate, stream.

The recorder's writer process appends whole rows to the recording every ~20 ms; this reads
what is new (as the status line does), so the loop does nothing at all for the console's
view. If the console falls behind by more than its history, the oldest rows are skipped and
counted (``dropped``): it never holds anything up.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
import warnings
from typing import Any

import numpy as np

from ehss_rt.core.recorder import read_header
from ehss_rt.core.signals import LIVE_CHANNELS


def wait_header(path: str, timeout_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return read_header(path)
        except (OSError, ValueError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)


class RowRing:
    """The last ``capacity`` rows, addressed by their global row number (0 = first row)."""

    def __init__(self, capacity: int, ncol: int) -> None:
        self.capacity = capacity
        self.data = np.full((capacity, ncol), math.nan)
        self.total = 0  # rows appended so far

    def append(self, rows: np.ndarray) -> None:
        n = len(rows)
        if n >= self.capacity:
            rows = rows[-self.capacity:]
            self.total += n - self.capacity
            n = self.capacity
        start = self.total % self.capacity
        first = min(n, self.capacity - start)
        self.data[start:start + first] = rows[:first]
        if first < n:
            self.data[:n - first] = rows[first:]
        self.total += n

    @property
    def oldest(self) -> int:
        return max(0, self.total - self.capacity)

    def get(self, g0: int, g1: int) -> np.ndarray:
        """Rows [g0, g1) (clipped to what is held), in order."""
        g0, g1 = max(g0, self.oldest), min(g1, self.total)
        if g1 <= g0:
            return self.data[:0]
        idx = np.arange(g0, g1) % self.capacity
        return self.data[idx]

    def last(self, n: int) -> np.ndarray:
        return self.get(self.total - n, self.total)


class Tail:
    """New whole rows of a recording that is being written."""

    def __init__(self, path: str, history_s: float = 30.0) -> None:
        self.path = path
        self.header = wait_header(path)
        self.columns: list[str] = list(self.header["columns"])
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.ncol = len(self.columns)
        self.row_bytes = 8 * self.ncol
        self.offset = int(self.header["data_offset"])
        self.rate_hz = float(self.header.get("rate_hz", 1000.0))
        self.ring = RowRing(max(1000, int(history_s * self.rate_hz)), self.ncol)
        self.fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
        self.rows_read = 0  # rows of the file consumed (read or skipped)
        self.dropped = 0  # rows skipped because the console fell behind
        self.max_rows = self.ring.capacity

    def poll(self) -> np.ndarray:
        rows = (os.fstat(self.fd).st_size - self.offset) // self.row_bytes
        new = rows - self.rows_read
        if new <= 0:
            return np.empty((0, self.ncol))
        if new > self.max_rows:  # behind by more than the history: skip the oldest
            self.dropped += new - self.max_rows
            self.rows_read = rows - self.max_rows
            new = self.max_rows
        raw = os.pread(self.fd, new * self.row_bytes, self.offset + self.rows_read * self.row_bytes)
        got = len(raw) // self.row_bytes
        data = np.frombuffer(raw[:got * self.row_bytes], dtype="<f8").reshape(got, self.ncol)
        self.rows_read += got
        self.ring.append(data)
        return data

    def close(self) -> None:
        os.close(self.fd)


def _list(a: np.ndarray) -> list[float | None]:
    return [x if x == x and abs(x) != math.inf else None for x in a.tolist()]


def decimate(rows: np.ndarray, index: dict[str, int], bucket: int,
             channels: tuple[str, ...] = LIVE_CHANNELS) -> dict[str, Any]:
    """Min and max of each channel over buckets of ``bucket`` rows, stamped with the first
    row's loop time and cycle (NaN-aware: a bucket all NaN stays null)."""
    n = len(rows)
    starts = np.arange(0, n, bucket)
    out: dict[str, Any] = {
        "t": _list(rows[starts, index["t_s"]]),
        "cycle": [int(c) for c in rows[starts, index["cycle"]].tolist()],
        "mn": {}, "mx": {},
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for ch in channels:
            col = rows[:, index[ch]]
            out["mn"][ch] = _list(np.fmin.reduceat(col, starts))
            out["mx"][ch] = _list(np.fmax.reduceat(col, starts))
    return out


class UdpStream:
    """PlotJuggler's UDP JSON: one object per datagram with a ``timestamp`` (loop time, s).
    At most ``hz`` datagrams a second (every n-th row); a non-blocking socket: a datagram
    that cannot go now is dropped and counted, never waited for."""

    def __init__(self, host: str, port: int, rate_hz: float, hz: float,
                 index: dict[str, int], channels: tuple[str, ...] = LIVE_CHANNELS) -> None:
        self.target = (host, port)
        self.channels = (*channels, "state")
        self.every = max(1, round(rate_hz / hz))
        self.index = index
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET,
                                  socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sent = 0
        self.dropped = 0
        self.next_row = 0  # global row number of the next row to send

    def feed(self, rows: np.ndarray, first_row: int) -> None:
        idx = self.index
        start = max(0, self.next_row - first_row)
        for i in range(start, len(rows), self.every):
            r = rows[i]
            obj: dict[str, Any] = {"timestamp": float(r[idx["t_s"]]),
                                   "cycle": int(r[idx["cycle"]])}
            for ch in self.channels:
                v = float(r[idx[ch]])
                if math.isfinite(v):
                    obj[ch] = v
            try:
                self.sock.sendto(json.dumps(obj).encode(), self.target)
                self.sent += 1
            except OSError:  # full buffer, nobody listening (ECONNREFUSED): drop
                self.dropped += 1
            self.next_row = first_row + i + self.every

    def close(self) -> None:
        self.sock.close()
