"""A serial ADC board on a real pty, written from the frame spec, not from the driver.

The spec (the board's side of the link)::

    binary frame:  sync A5 5A | type u8 | seq u8 | payload | CRC-16/MODBUS u16, low byte first
                   (the CRC covers type..payload; integers little-endian)
    SAMPLE  0x01   board -> host, payload int32 counts
    REQUEST 0x02   host -> board, no payload: "send a sample"; the reply echoes its seq
    ASCII line:    $<seq>,<value>*<CRC-16/MODBUS of the text between '$' and '*', 4 hex>\\r\\n
    ASCII poll:    ?<seq>\\r\\n   the reply line's <seq> echoes it

CRC-16/MODBUS: polynomial 0x8005 reflected (0xA001), initial value 0xFFFF, no final XOR;
check value of "123456789" is 0x4B37. Computed here bit by bit, as the catalogue defines it.

Everything the board does is raw bytes on the pty master with explicit timing, so a test can
stall, burst, reorder, duplicate, split and delay exactly as it wants.
"""

from __future__ import annotations

import os
import threading
import time
import tty

SYNC = b"\xa5\x5a"
SAMPLE = 0x01
REQUEST = 0x02


def crc16_modbus(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def sample_frame(seq: int, counts: int, sync: bytes = SYNC) -> bytes:
    body = bytes((SAMPLE, seq & 0xFF)) + counts.to_bytes(4, "little", signed=True)
    return sync + body + crc16_modbus(body).to_bytes(2, "little")


def ascii_line(seq: int, value: int, checksum: bool = True) -> bytes:
    text = f"{seq & 0xFF},{value}".encode()
    if checksum:
        return b"$" + text + f"*{crc16_modbus(text):04X}\r\n".encode()
    return b"$" + text + b"\r\n"


def valid_samples(stream: bytes, sync: bytes = SYNC) -> set[tuple[int, int]]:
    """Every (seq, counts) of a well-formed SAMPLE frame anywhere in ``stream``, found by
    trying every offset: the reference a decoder's output is checked against."""
    out = set()
    n = len(sync) + 2 + 4 + 2
    for i in range(len(stream) - n + 1):
        f = stream[i:i + n]
        if f[:len(sync)] != sync or f[len(sync)] != SAMPLE:
            continue
        body = f[len(sync):-2]
        if crc16_modbus(body) == int.from_bytes(f[-2:], "little"):
            out.add((body[1], int.from_bytes(body[2:6], "little", signed=True)))
    return out


def valid_lines(stream: bytes, checksum: bool = True) -> set[tuple[int, float]]:
    """Every (seq, value) of a well-formed ASCII line anywhere in ``stream``."""
    out = set()
    for start in range(len(stream)):
        if stream[start] != 0x24:
            continue
        end = stream.find(b"\n", start)
        if end < 0:
            continue
        line = stream[start + 1:end].rstrip(b"\r")
        if checksum:
            text, star, crc = line.partition(b"*")
            if not star or len(crc) != 4:
                continue
            try:
                if int(crc, 16) != crc16_modbus(text):
                    continue
            except ValueError:
                continue
        else:
            text = line
        seq_text, comma, value_text = text.partition(b",")
        try:
            seq, value = int(seq_text), float(value_text)
        except ValueError:
            continue
        if comma and 0 <= seq <= 255 and value == value and abs(value) != float("inf"):
            out.add((seq, value))
    return out


def polls_in(data: bytes, sync: bytes = SYNC) -> list[int | None]:
    """The polls in what the host sent: a binary REQUEST's seq, or None for an ASCII '?'."""
    out: list[int | None] = []
    i = 0
    n = len(sync) + 2 + 2
    while i < len(data):
        if data[i:i + len(sync)] == sync and len(data) - i >= n \
                and data[i + len(sync)] == REQUEST:
            body = data[i + len(sync):i + n - 2]
            if crc16_modbus(body) == int.from_bytes(data[i + n - 2:i + n], "little"):
                out.append(body[1])
                i += n
                continue
        if data[i] == 0x3F:  # '?<seq>\r\n'
            end = data.find(b"\n", i)
            digits = data[i + 1:end].rstrip(b"\r") if end > 0 else b""
            out.append(int(digits) if digits.isdigit() else None)
            i = end + 1 if end > 0 else i + 1
            continue
        i += 1
    return out


class PtyPeer:
    """The board's end of a pty: raw bytes, non-blocking, nothing buffered on this side."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.dropped = 0

    def write(self, data: bytes) -> int:
        """Write what the pty takes now; the rest is lost, as on a UART without flow control."""
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        self.dropped += len(data) - n
        return n

    def trickle(self, data: bytes, gap_s: float, chunk: int = 1) -> None:
        for i in range(0, len(data), chunk):
            self.write(data[i:i + chunk])
            time.sleep(gap_s)

    def read(self) -> bytes:
        try:
            return os.read(self.master, 65536)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


# counts carry the frame's conversion index: a test recovers when any value was taken
COUNTS_BASE = 500_000  # 5 mA at the driver's default 10 nA/count: inside NE43's range


class Streamer:
    """A board streaming SAMPLE frames at ``rate_hz`` from its own thread.

    Frame k carries seq k mod 256 and counts COUNTS_BASE + k, and ``taken[k]`` is when it was
    converted (just before its bytes were written), so a test knows every value's true age.
    ``hold()`` makes the transmitter stall (frames queue up); ``release()`` sends the queue.
    """

    def __init__(self, peer: PtyPeer, rate_hz: float = 1000.0) -> None:
        self.peer = peer
        self.period = 1.0 / rate_hz
        self.taken: list[int] = []
        self.held = bytearray()
        self.holding = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Streamer:
        self._thread.start()
        return self

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            k = len(self.taken)
            self.taken.append(time.monotonic_ns())
            frame = sample_frame(k, COUNTS_BASE + k)
            with self._lock:
                if self.holding:
                    self.held += frame
                else:
                    self.peer.write(frame)
            nxt += self.period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                nxt = time.monotonic()  # this thread was late: slots lost, not sent in a burst

    def hold(self) -> None:
        with self._lock:
            self.holding = True

    def release(self) -> None:
        with self._lock:
            self.holding = False
            self.peer.write(bytes(self.held))
            self.held.clear()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


class Poller:
    """A board answering polls from its own thread: after ``delay_s``, echoing the poll's
    seq (binary REQUEST or ASCII ``?<seq>``), optionally a wrong seq, or twice.

    Reply k answers the k-th poll seen and carries counts COUNTS_BASE + k; ``asked[k]`` is
    when that poll was seen, so the value's true age is known.
    """

    def __init__(self, peer: PtyPeer, ascii: bool = False, delay_s: float = 0.0,
                 seq_offset: int = 0, duplicate: bool = False) -> None:
        self.peer = peer
        self.ascii = ascii
        self.delay_s = delay_s
        self.seq_offset = seq_offset
        self.duplicate = duplicate
        self.asked: list[int] = []
        self._due: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Poller:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            for seq in polls_in(self.peer.read()):
                k = len(self.asked)
                self.asked.append(time.monotonic_ns())
                counts = COUNTS_BASE + k
                echo = ((seq or 0) + self.seq_offset) & 0xFF
                reply = ascii_line(echo, counts) if self.ascii else sample_frame(echo, counts)
                self._due.append((now + self.delay_s, reply))
                if self.duplicate:
                    self._due.append((now + self.delay_s, reply))
            while self._due and self._due[0][0] <= time.monotonic():
                self.peer.write(self._due.pop(0)[1])
            time.sleep(0.0002)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
