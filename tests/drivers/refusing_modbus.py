"""A Modbus TCP I/O coupler on 127.0.0.1 that can start refusing: written from the Modbus
Application Protocol specification (v1.1b3) and the Modbus TCP implementation guide, with
raw sockets, sharing nothing with the project's driver or server.

Until it is told to refuse it answers as a plain coupler: input register 0 holds a constant
position code, input register 1 mirrors holding register 0 (the valve's monitor follows the
reference), discrete inputs read 0 (no valve fault), and every write is stored and echoed.
From then on every request is answered with exception 4 (server device failure): the module
refuses the reference, the centring and the disable alike. It is told by an event, never by
the wall clock (a loaded machine must not move the moment): ``refuse = True`` (set by the
test, or at construction), or ``refuse_after_enable = N``, N requests after the first write
that switched coil 0 (the valve's enable) on.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

EXC_DEVICE_FAILURE = 4


class RefusingCoupler:
    def __init__(self, position_code: int, refuse: bool = False,
                 refuse_after_enable: int | None = None,
                 empty_bit_replies: bool = False) -> None:
        self.position_code = position_code
        self.refuse = refuse
        self.refuse_after_enable = refuse_after_enable
        self._since_enable = -1  # requests answered since the enable coil went on
        # A well-formed reply with no data (byte count 0) to every bit read: the short reply
        # that once raised IndexError out of the valve driver.
        self.empty_bit_replies = empty_bit_replies
        self.holding: dict[int, int] = {}
        self.coils: dict[int, bool] = {}
        self.first_request = 0.0
        self.writes: list[tuple[float, int, int, int, bool]] = []  # t, fc, address, value, ok
        self.refused = 0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen(4)
        self.endpoint = f"127.0.0.1:{self._sock.getsockname()[1]}"
        self._stop = False
        self._threads: list[threading.Thread] = []

    def __enter__(self) -> RefusingCoupler:
        t = threading.Thread(target=self._accept, daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop = True
        self._sock.close()

    def refusing(self) -> bool:
        if not self.refuse and self._since_enable >= 0 and self.refuse_after_enable is not None:
            self._since_enable += 1
            self.refuse = self._since_enable > self.refuse_after_enable
        return self.refuse

    def _accept(self) -> None:
        while not self._stop:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()
            self._threads.append(t)

    @staticmethod
    def _recv(conn: socket.socket, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = conn.recv(n - len(buf))
            if not chunk:
                raise ConnectionError
            buf += chunk
        return buf

    def _serve(self, conn: socket.socket) -> None:
        with conn:
            while not self._stop:
                try:
                    tid, pid, length, unit = struct.unpack(">HHHB", self._recv(conn, 7))
                    pdu = self._recv(conn, length - 1)
                except (ConnectionError, OSError):
                    return
                if not self.first_request:
                    self.first_request = time.monotonic()
                reply = self._answer(pdu)
                conn.sendall(struct.pack(">HHHB", tid, pid, len(reply) + 1, unit) + reply)

    def _answer(self, pdu: bytes) -> bytes:
        fc = pdu[0]
        if self.refusing():
            self.refused += 1
            if fc in (5, 6, 15, 16):
                self.writes.append((time.monotonic(), fc, *struct.unpack(">HH", pdu[1:5]),
                                    False))
            return bytes([fc | 0x80, EXC_DEVICE_FAILURE])
        address, qty = struct.unpack(">HH", pdu[1:5])
        if fc in (1, 2) and self.empty_bit_replies:
            return bytes([fc, 0])
        if fc in (1, 2):  # coils / discrete inputs: qty bits, LSB first
            bits = [self.coils.get(address + i, False) if fc == 1 else False
                    for i in range(qty)]
            data = bytes(sum(1 << j for j in range(8) if i + j < qty and bits[i + j])
                         for i in range(0, qty, 8))
            return bytes([fc, len(data)]) + data
        if fc in (3, 4):
            regs = [self._register(fc, address + i) for i in range(qty)]
            return bytes([fc, 2 * qty]) + struct.pack(f">{qty}H", *regs)
        if fc == 5:  # qty is the value: 0xFF00 on, 0x0000 off
            self.coils[address] = qty == 0xFF00
            if address == 0 and qty == 0xFF00 and self._since_enable < 0:
                self._since_enable = 0
            self.writes.append((time.monotonic(), fc, address, qty, True))
            return pdu[:5]
        if fc == 6:
            self.holding[address] = qty
            self.writes.append((time.monotonic(), fc, address, qty, True))
            return pdu[:5]
        if fc == 16:
            values = struct.unpack(f">{qty}H", pdu[6:6 + 2 * qty])
            for i, v in enumerate(values):
                self.holding[address + i] = v
            self.writes.append((time.monotonic(), fc, address, values[0], True))
            return pdu[:5]
        return bytes([fc | 0x80, 1])  # illegal function

    def _register(self, fc: int, address: int) -> int:
        if fc == 4 and address == 0:
            return self.position_code & 0xFFFF
        if fc == 4 and address == 1:  # the monitor follows the reference
            return self.holding.get(0, 0)
        return self.holding.get(address, 0) if fc == 3 else 0
