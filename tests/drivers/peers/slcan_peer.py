"""A CANopen position node behind an SLCAN (Lawicel ASCII) adapter on a real pty, written from
the SLCAN command set and CiA 301, not from the driver.

SLCAN, the adapter -> host lines used here: ``t<id: 3 hex><dlc: 1 digit><data: 2 hex per
byte>\\r`` (a standard data frame, no adapter time stamp: the host can only date a frame when
it parses it). Host -> adapter commands (``S6``, ``O``, ``C``, ``t...``) end in ``\\r`` and are
read and dropped here: the node needs none of them.

The node streams its position TPDO (0x180 + node, 4 bytes little-endian) on an absolute
1/rate schedule -- a late thread skips slots, it never bursts -- and a heartbeat (0x700 + node,
state 0x05 operational) every 100 ms. TPDO k carries counts k, and ``taken[k]`` is when it
was written, so a test knows every value's true age.
"""

from __future__ import annotations

import os
import threading
import time
import tty

TPDO1 = 0x180
HEARTBEAT = 0x700
OPERATIONAL = 0x05


def slcan_frame(can_id: int, data: bytes) -> bytes:
    return f"t{can_id:03X}{len(data)}{data.hex().upper()}\r".encode()


class SlcanNode:
    def __init__(self, node_id: int, rate_hz: float = 1000.0, heartbeat_s: float = 0.1
                 ) -> None:
        self.node_id = node_id
        self.period_s = 1.0 / rate_hz
        self.heartbeat_s = heartbeat_s
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.taken: list[int] = []
        self.dropped = 0  # bytes the full pty did not take (frames lost, as on a full FIFO)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> SlcanNode:
        self._thread.start()
        return self

    def _write(self, data: bytes) -> None:
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        self.dropped += len(data) - n

    def _run(self) -> None:
        start = time.monotonic()
        next_pdo = start
        next_hb = start
        while not self._stop.is_set():
            try:
                os.read(self.master, 4096)  # the host's commands: dropped
            except (BlockingIOError, OSError):
                pass
            now = time.monotonic()
            if now >= next_hb:
                self._write(slcan_frame(HEARTBEAT + self.node_id, bytes([OPERATIONAL])))
                next_hb += self.heartbeat_s
            if now >= next_pdo:
                k = len(self.taken)
                self.taken.append(time.monotonic_ns())
                self._write(slcan_frame(TPDO1 + self.node_id, k.to_bytes(4, "little")))
                next_pdo += self.period_s
                if next_pdo < now:  # this thread was late: the slots are lost, not burst
                    next_pdo = now + self.period_s
            time.sleep(max(0.0, min(next_pdo, next_hb) - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
