"""Hostile Modbus peers: a raw-socket Modbus TCP server and a raw RTU slave on a pty.

Each parses requests itself, answers them from a :class:`modbus_spec.Device` and hands the
correct reply to a *mischief* -- a function that decides what really goes on the wire and
when: delayed, split, trickled, duplicated, replayed, corrupted, or replaced by a
well-formed reply that does not answer (wrong function code, unit, count, echo, no data).
Nothing here imports ehss_rt.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

from peers.modbus_spec import Device, crc16, mbap_adu, rtu_adu, rtu_request_len

Plan = list[tuple[float, bytes]]  # (seconds to wait first, bytes to send)


@dataclass
class Exchange:
    """One request as the peer saw it, and the means to answer it."""

    k: int  # 0-based request number on this peer
    unit: int
    pdu: bytes  # the request PDU
    reply_pdu: bytes  # the correct reply PDU
    frame: Callable[[int, bytes], bytes]  # (unit, pdu) -> an ADU answering this request
    corrupt: Callable[[bytes], bytes]  # an ADU with broken framing (CRC / MBAP)
    previous: bytes = b""  # the previous reply ADU as sent correctly

    @property
    def reply(self) -> bytes:
        return self.frame(self.unit, self.reply_pdu)

    @property
    def is_read(self) -> bool:
        return self.pdu[0] in (1, 2, 3, 4, 23)


Mischief = Callable[[Exchange], Plan]


def honest(ex: Exchange) -> Plan:
    return [(0.0, ex.reply)]


def late(delay_s: float) -> Mischief:
    return lambda ex: [(delay_s, ex.reply)]


def silent(ex: Exchange) -> Plan:
    return []


def split(pieces: int, gap_s: float) -> Mischief:
    def plan(ex: Exchange) -> Plan:
        r = ex.reply
        step = max(1, -(-len(r) // pieces))
        return [(0.0 if i == 0 else gap_s, r[i:i + step]) for i in range(0, len(r), step)]
    return plan


def trickle(gap_s: float) -> Mischief:
    return lambda ex: [(gap_s, ex.reply[i:i + 1]) for i in range(len(ex.reply))]


def half_then_silence(ex: Exchange) -> Plan:
    return [(0.0, ex.reply[:len(ex.reply) // 2])]


def duplicate(gap_s: float) -> Mischief:
    return lambda ex: [(0.0, ex.reply), (gap_s, ex.reply)]


def replay_previous(ex: Exchange) -> Plan:
    """The previous answer again, then this one: an old reply ahead of the right one."""
    return [(0.0, ex.previous), (0.0, ex.reply)] if ex.previous else [(0.0, ex.reply)]


def corrupt(ex: Exchange) -> Plan:
    return [(0.0, ex.corrupt(ex.reply))]


def wrong_fc(ex: Exchange) -> Plan:
    """A read answered by a well-formed write-single-register echo, a write by a read reply
    (function 4, one register)."""
    if ex.is_read:
        data = ex.reply_pdu[2:4] if len(ex.reply_pdu) >= 4 else b"\x00\x00"
        return [(0.0, ex.frame(ex.unit, b"\x06" + ex.pdu[1:3] + data))]
    return [(0.0, ex.frame(ex.unit, b"\x04\x02" + ex.pdu[3:5]))]


def wrong_unit(ex: Exchange) -> Plan:
    return [(0.0, ex.frame((ex.unit + 1) & 0xFF, ex.reply_pdu))]


def empty(ex: Exchange) -> Plan:
    """A read answered with byte count 0 and no data (writes answered honestly)."""
    if ex.is_read:
        return [(0.0, ex.frame(ex.unit, bytes([ex.pdu[0], 0])))]
    return honest(ex)


def short(ex: Exchange) -> Plan:
    """One register less than asked for, byte count consistent with it."""
    p = ex.reply_pdu
    if ex.is_read and len(p) >= 4 and p[0] in (3, 4, 23):
        return [(0.0, ex.frame(ex.unit, bytes([p[0], p[1] - 2]) + p[2:-2]))]
    return honest(ex)


def lying_count(ex: Exchange) -> Plan:
    """Byte count says two more bytes than the data holds."""
    p = ex.reply_pdu
    if ex.is_read and len(p) >= 2 and p[0] in (3, 4, 23):
        return [(0.0, ex.frame(ex.unit, bytes([p[0], p[1] + 2]) + p[2:]))]
    return honest(ex)


def wrong_echo(ex: Exchange) -> Plan:
    """A write echoed with another value (reads answered honestly)."""
    if not ex.is_read and len(ex.reply_pdu) == 5:
        p = ex.reply_pdu
        return [(0.0, ex.frame(ex.unit, p[:3] + bytes([p[3] ^ 0x01, p[4] ^ 0x10])))]
    return honest(ex)


def exception(code: int) -> Mischief:
    return lambda ex: [(0.0, ex.frame(ex.unit, bytes([ex.pdu[0] | 0x80, code])))]


def only(pred: Callable[[Exchange], bool], mischief: Mischief) -> Mischief:
    """``mischief`` where ``pred`` holds, honest elsewhere."""
    return lambda ex: mischief(ex) if pred(ex) else honest(ex)


@dataclass
class Peer:
    """What both peers share: the device, the mischief, the log of requests."""

    mischief: Mischief = honest
    device: Device = field(default_factory=Device)
    requests: list[tuple[float, int, bytes]] = field(default_factory=list)  # (t, unit, pdu)
    _previous: bytes = b""
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def _answer(self, unit: int, pdu: bytes, frame: Callable[[int, bytes], bytes],
                corrupt_fn: Callable[[bytes], bytes]) -> Plan:
        self.requests.append((time.monotonic(), unit, pdu))
        ex = Exchange(len(self.requests) - 1, unit, pdu, self.device.answer(pdu), frame,
                      corrupt_fn, self._previous)
        self._previous = ex.reply
        return self.mischief(ex)

    def _send(self, write: Callable[[bytes], None], plan: Plan) -> None:
        for delay, data in plan:
            if delay > 0 and self._stop.wait(delay):
                return
            if data:
                write(data)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


class TcpPeer(Peer):
    """A Modbus TCP server on 127.0.0.1 (ephemeral port), one connection at a time."""

    def __init__(self, mischief: Mischief = honest, device: Device | None = None) -> None:
        super().__init__(mischief, device or Device())
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.endpoint = f"127.0.0.1:{self.listener.getsockname()[1]}"
        self.conn: socket.socket | None = None

    def _run(self) -> None:
        self.listener.settimeout(0.1)
        while not self._stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except (TimeoutError, OSError):
                continue
            self.conn = conn
            self._serve(conn)

    def _serve(self, conn: socket.socket) -> None:
        buf = b""
        conn.settimeout(0.1)
        while not self._stop.is_set():
            try:
                chunk = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                conn.close()
                return
            buf += chunk
            while len(buf) >= 7:
                tid, _pid, length, unit = struct.unpack(">HHHB", buf[:7])
                if len(buf) < 6 + length:
                    break
                pdu, buf = buf[7:6 + length], buf[6 + length:]

                def frame(u: int, p: bytes, tid: int = tid) -> bytes:
                    return mbap_adu(tid, u, p)

                plan = self._answer(unit, pdu, frame, lambda a: a[:2] + b"\xde\xad" + a[4:])
                try:
                    self._send(conn.sendall, plan)
                except OSError:
                    return

    def stop(self) -> None:
        super().stop()
        for s in (self.conn, self.listener):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass


class RtuPeer(Peer):
    """A Modbus RTU slave on the master side of a pty; the driver opens ``endpoint``."""

    def __init__(self, mischief: Mischief = honest, device: Device | None = None) -> None:
        super().__init__(mischief, device or Device())
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.endpoint = os.ttyname(self.slave)

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                buf += os.read(self.master, 4096)
            except BlockingIOError:
                continue
            except OSError:
                time.sleep(0.01)  # no one has the slave open
                continue
            while True:
                n = rtu_request_len(buf)
                if n == 0:
                    if len(buf) >= 2 and buf[1] not in (1, 2, 3, 4, 5, 6, 15, 16, 23):
                        buf = buf[1:]  # not a request start: resynchronise
                        continue
                    break
                if len(buf) < n:
                    break
                frame_bytes, buf = buf[:n], buf[n:]
                if crc16(frame_bytes[:-2]) != struct.unpack("<H", frame_bytes[-2:])[0]:
                    continue  # a slave ignores a frame with a bad CRC

                def frame(u: int, p: bytes) -> bytes:
                    return rtu_adu(u, p)

                plan = self._answer(frame_bytes[0], frame_bytes[1:-2], frame,
                                    lambda a: a[:-1] + bytes([a[-1] ^ 0xFF]))
                try:
                    self._send(self._write, plan)
                except OSError:
                    return  # closed under us by stop()

    def _write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except BlockingIOError:
            pass  # the driver is not reading and the pty is full: a line drops it too

    def stop(self) -> None:
        super().stop()
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
