"""Modbus on the wire: requests framed by hand, every reply checked against its request, and
one request/reply exchange over TCP or RTU inside a total deadline.

Why not pymodbus's client: its sync client (3.13..3.16) restarts the receive timeout on
every ``recv`` and checks its deadline only after a chunk that does not complete a frame, so
a trickled reply blocks up to ~2x the timeout and a reply completing after the deadline is
returned; its reply is matched on transaction and unit id only (a function-code-6 echo
answers a function-code-4 read), and an RTU reply is never matched at all. Here:

* :class:`Request` -- one prepared request (the PDU bytes are built once; a write only
  patches its value) and :meth:`Request.check` -- is ``pdu`` *the* reply to it: function
  code (an exception reply becomes its code as the reason), byte count against the requested
  quantity, the echo of a write (address and value for FC 5/6, address and quantity for
  FC 15/16), the read part of FC 23.
* :func:`parse_tcp` / :func:`parse_rtu` -- pure scanners over a receive buffer: MBAP with
  transaction id (a reply to an earlier request is skipped), and RTU frames found by unit,
  length and CRC, anything else skipped. They never raise and never index past ``n``.
* :class:`TcpLink` / :class:`RtuLink` -- drain stale input, send, then wait with ``select``
  for the remaining time only: the deadline is the whole request, send to last byte, and a
  reply that completes after it is refused.

RTU has no transaction id. Register reads therefore rotate their length over
``rotate + 1`` quantities (the usual one and up to ``rotate`` registers more,
``Request.rotate``), and each send takes the length whose reply shape (unit, function code,
byte count) was used least recently on the line (:meth:`Link.choose_shape`): a late,
repeated or replayed answer to any of the previous requests has another shape and is
skipped, never taken as this one's answer, unless it comes from a send of the same shape --
for a request sent alone on its unit, ``rotate + 1`` sends of it back at the least. What
is left (docs/drivers-contract.md): a replay exactly that far back, and a write's echo,
which carries its address and value and nothing more. An FC 23 request can close the first
entirely: it writes a new number into a register it also reads (``Request.echo_at``), and
only a reply carrying that number back answers it.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import time

from ehss_rt.drivers.crc16 import crc16_modbus

READ_COILS = 1
READ_DISCRETE_INPUTS = 2
READ_HOLDING = 3
READ_INPUT = 4
WRITE_COIL = 5
WRITE_REGISTER = 6
WRITE_COILS = 15
WRITE_REGISTERS = 16
READ_WRITE_REGISTERS = 23

BIT_READS = (READ_COILS, READ_DISCRETE_INPUTS)
REGISTER_READS = (READ_HOLDING, READ_INPUT, READ_WRITE_REGISTERS)
ECHOES = (WRITE_COIL, WRITE_REGISTER, WRITE_COILS, WRITE_REGISTERS)

EXCEPTION_NAMES = {
    1: "illegal function", 2: "illegal data address", 3: "illegal data value",
    4: "server device failure", 5: "acknowledge", 6: "server device busy",
    8: "memory parity error", 10: "gateway path unavailable",
    11: "gateway target failed to respond",
}

# Verdicts of a scan / an exchange.
PENDING = 0  # no verdict yet: wait for more bytes
OK = 1  # the reply answers the request; its data is in Request.registers / .bits
FAULT = 2  # final: Request.reason says why

BUFFER_BYTES = 1024  # > the longest ADU (260 bytes TCP, 256 RTU) plus some stale frames
MBAP = struct.Struct(">HHHB")
U16 = struct.Struct(">H")


class Request:
    """One Modbus request, built once; ``check`` tells whether a PDU is its reply.

    ``quantity`` registers/bits read (FC 1-4, the read part of FC 23), or written (FC 15/16);
    ``write_address``/``write_quantity`` the written registers of FC 23. After a successful
    check, ``registers`` (16-bit ints) or ``bits`` hold the first ``quantity`` values -- lists
    owned by the request and updated in place.
    """

    __slots__ = ("unit", "fc", "address", "quantity", "write_address", "write_quantity",
                 "pdu", "registers", "bits", "reason", "rotate", "extra", "echo_at",
                 "echo_value", "_value_at", "_echo")

    def __init__(self, unit: int, fc: int, address: int, quantity: int = 1, *,
                 write_address: int = 0, write_quantity: int = 1, rotate: int = 0
                 ) -> None:
        if not 0 <= unit <= 247 or not 0 <= address <= 0xFFFF:
            raise ValueError(f"unit {unit} / address {address} out of range")
        limit = 2000 if fc in BIT_READS or fc == WRITE_COILS else 125
        if not 1 <= quantity <= limit:
            raise ValueError(f"quantity {quantity} out of 1..{limit} for function {fc}")
        self.unit = unit
        self.fc = fc
        self.address = address
        self.quantity = quantity
        self.write_address = write_address
        self.write_quantity = write_quantity
        self.registers = [0] * quantity if fc in REGISTER_READS else []
        self.bits = [False] * quantity if fc in BIT_READS else []
        self.reason = ""
        # RTU: a read may ask for up to ``rotate`` registers more (see the module docstring)
        self.rotate = max(0, min(rotate, 125 - quantity)) if fc in REGISTER_READS else 0
        self.extra = 0
        # FC 23 writing a sequence number into a register it also reads: the reply must
        # carry the number this send wrote (``echo_at``: its index in the read, -1: none)
        self.echo_at = -1
        self.echo_value = 0
        if fc in BIT_READS or fc in (READ_HOLDING, READ_INPUT):
            pdu = bytearray(struct.pack(">BHH", fc, address, quantity))
            self._value_at = -1
        elif fc in (WRITE_COIL, WRITE_REGISTER):
            pdu = bytearray(struct.pack(">BHH", fc, address, 0))
            self._value_at = 3
        elif fc == WRITE_REGISTERS:
            pdu = bytearray(struct.pack(">BHHB", fc, address, quantity, 2 * quantity))
            pdu += bytes(2 * quantity)
            self._value_at = 6
        elif fc == WRITE_COILS:
            nbytes = (quantity + 7) // 8
            pdu = bytearray(struct.pack(">BHHB", fc, address, quantity, nbytes))
            pdu += bytes(nbytes)
            self._value_at = 6
        elif fc == READ_WRITE_REGISTERS:
            if not 1 <= write_quantity <= 121:
                raise ValueError(f"FC 23 writes 1..121 registers, not {write_quantity}")
            pdu = bytearray(struct.pack(">BHHHHB", fc, address, quantity, write_address,
                                        write_quantity, 2 * write_quantity))
            pdu += bytes(2 * write_quantity)
            self._value_at = 10
        else:
            raise ValueError(f"function code {fc} is not supported")
        self.pdu = pdu
        # what a write's reply echoes: the request's bytes 1..4
        self._echo = bytes(pdu[1:5])

    # -- the request's bytes ----------------------------------------------------------------

    def set_word(self, value: int, index: int = 0) -> None:
        """Register ``index`` of a write (FC 6/16/23), 0..0xFFFF."""
        at = self._value_at + 2 * index
        pdu = self.pdu
        pdu[at] = (value >> 8) & 0xFF
        pdu[at + 1] = value & 0xFF
        if self.fc == WRITE_REGISTER:
            self._echo = bytes(pdu[1:5])

    def set_coil(self, on: bool) -> None:
        """FC 5: ON is 0xFF00, OFF 0x0000 (the only values the spec allows)."""
        self.pdu[3] = 0xFF if on else 0x00
        self.pdu[4] = 0x00
        self._echo = bytes(self.pdu[1:5])

    def read_quantity(self) -> int:
        """What this send asks for: ``quantity`` plus this send's ``extra`` registers."""
        return self.quantity + self.extra

    def set_extra(self, extra: int) -> None:
        """This send asks for ``extra`` registers more (0..``rotate``)."""
        self.extra = extra
        q = self.quantity + extra
        self.pdu[3] = (q >> 8) & 0xFF
        self.pdu[4] = q & 0xFF

    def shape(self, extra: int = -1) -> int:
        """What the reply looks like on an RTU line: unit, function code and (reads) the
        byte count or (writes) the echoed address, as one int -- of this send, or of a send
        asking for ``extra`` registers more."""
        if self.fc in BIT_READS:
            tail = self.expected_bytes()
        elif self.fc in REGISTER_READS:
            tail = 2 * (self.quantity + (self.extra if extra < 0 else extra))
        else:
            tail = self.address
        return (self.unit << 24) | (self.fc << 16) | tail

    # -- the reply ----------------------------------------------------------------------------

    def expected_bytes(self) -> int:
        """The reply's byte count (reads) -- what a correct reply must say."""
        if self.fc in BIT_READS:
            return (self.quantity + 7) // 8
        return 2 * self.read_quantity()

    def check(self, buf: bytes | bytearray | memoryview, start: int, end: int) -> int:
        """OK when ``buf[start:end]`` (a PDU: function code first) is this request's reply,
        else FAULT with ``reason``. Never raises, never reads outside ``start:end``."""
        size = end - start
        if size < 2:
            self.reason = f"bad response: {size}-byte PDU"
            return FAULT
        fc = buf[start]
        if fc == self.fc | 0x80:
            code = buf[start + 1]
            self.reason = (f"modbus exception {code} "
                           f"({EXCEPTION_NAMES.get(code, 'unknown')}) from unit {self.unit}")
            return FAULT
        if fc != self.fc:
            self.reason = f"bad response: function code {fc} answering {self.fc}"
            return FAULT
        if fc in ECHOES:
            if size != 5:
                self.reason = f"bad response: {size}-byte echo of function {fc}, expected 5"
                return FAULT
            echo = self._echo
            for i in range(4):
                if buf[start + 1 + i] != echo[i]:
                    self.reason = (f"bad response: function {fc} echo "
                                   f"{bytes(buf[start + 1:end]).hex()} for {echo.hex()}")
                    return FAULT
            return OK
        count = buf[start + 1]
        expected = self.expected_bytes()
        if count != expected:
            self.reason = (f"bad response: byte count {count} for {expected} "
                           f"(function {fc}, {self.read_quantity()} requested)")
            return FAULT
        if size != 2 + count:
            self.reason = f"bad response: {size - 2} data bytes, byte count says {count}"
            return FAULT
        at = start + 2
        if fc in BIT_READS:
            bits = self.bits
            for i in range(self.quantity):
                bits[i] = bool((buf[at + (i >> 3)] >> (i & 7)) & 1)
            return OK
        k = self.echo_at
        if k >= 0:
            seq = (buf[at + 2 * k] << 8) | buf[at + 2 * k + 1]
            if seq != self.echo_value:
                self.reason = (f"bad response: sequence register reads {seq} for "
                               f"{self.echo_value} (an earlier request's reply)")
                return FAULT
        regs = self.registers
        for i in range(self.quantity):
            regs[i] = (buf[at + 2 * i] << 8) | buf[at + 2 * i + 1]
        return OK


# --------------------------------------------------------------------------------------------
# Scanners (pure)
# --------------------------------------------------------------------------------------------


def parse_tcp(req: Request, tid: int, buf: bytes | bytearray | memoryview, n: int) -> int:
    """The verdict on ``buf[:n]``, the bytes received since ``req`` was sent with ``tid``.

    A complete frame with another transaction id is a late answer to an earlier request and
    is skipped; the frame with ``tid`` is the answer (another unit, or a wrong reply, is a
    FAULT). A header that is not MBAP means the stream is out of step: FAULT.
    """
    n = min(n, len(buf))
    pos = 0
    while n - pos >= 7:
        r_tid = (buf[pos] << 8) | buf[pos + 1]
        pid = (buf[pos + 2] << 8) | buf[pos + 3]
        length = (buf[pos + 4] << 8) | buf[pos + 5]
        if pid != 0 or not 2 <= length <= 254:
            req.reason = (f"bad response: malformed frame (MBAP protocol id {pid}, "
                          f"length {length})")
            return FAULT
        end = pos + 6 + length
        if end > n:
            return PENDING
        if r_tid == tid:
            unit = buf[pos + 6]
            if unit != req.unit:
                req.reason = f"bad response: unit {unit} answering unit {req.unit}"
                return FAULT
            return req.check(buf, pos + 7, end)
        pos = end  # an earlier request's answer, arriving late: skipped
    return PENDING


def rtu_frame_len(buf: bytes | bytearray | memoryview, i: int, n: int) -> int:
    """The length of the RTU frame starting at ``buf[i]`` by its function code (0: not a
    known frame, -1: not enough bytes to tell)."""
    if i + 1 >= n:
        return -1
    fc = buf[i + 1]
    if fc & 0x80:
        return 5
    if fc in BIT_READS or fc in REGISTER_READS:
        return 5 + buf[i + 2] if i + 2 < n else -1
    if fc in ECHOES:
        return 8
    return 0


def parse_rtu(req: Request, buf: bytes | bytearray | memoryview, n: int) -> int:
    """The verdict on ``buf[:n]``: OK / FAULT (an exception reply) once a CRC-valid frame of
    ``req``'s unit answers it; PENDING otherwise, with ``req.reason`` saying what was skipped
    (a wrong reply, a late one of the other length, CRC errors, noise)."""
    n = min(n, len(buf))
    i = 0
    skipped = ""
    crc_errors = 0
    unit = req.unit
    while i + 4 <= n:
        if buf[i] != unit:
            i += 1
            continue
        length = rtu_frame_len(buf, i, n)
        if length <= 0 or i + length > n:
            i += 1  # not a frame start, or not complete yet (a later offset may be)
            continue
        end = i + length - 2
        if crc16_modbus(buf, i, end) != buf[end] | (buf[end + 1] << 8):
            crc_errors += 1
            i += 1
            continue
        verdict = req.check(buf, i + 1, end)
        if verdict == OK or buf[i + 1] == req.fc | 0x80:
            return verdict
        if not skipped:
            skipped = req.reason.replace("bad response: ", "")
        i += length
    first = rtu_frame_len(buf, 0, n) if n >= 4 and buf[0] != unit else 0
    if not skipped and 4 <= first <= n and \
            crc16_modbus(buf, 0, first - 2) == buf[first - 2] | (buf[first - 1] << 8):
        skipped = f"unit {buf[0]} answering unit {unit}"
    if skipped:
        req.reason = f"bad response: skipped a frame that does not answer ({skipped})"
    elif crc_errors:
        req.reason = f"bad response: CRC error ({n} bytes, no valid frame)"
    elif n:
        req.reason = f"bad response: malformed frame ({n} bytes, no valid frame)"
    else:
        req.reason = ""
    return PENDING


# --------------------------------------------------------------------------------------------
# Links: one exchange inside a total deadline
# --------------------------------------------------------------------------------------------


class Link:
    """What TCP and RTU share: the receive buffer, the deadline loop, the reasons."""

    name = ""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.fd = -1
        self.buf = bytearray(BUFFER_BYTES)
        self.view = memoryview(self.buf)
        self.tx = bytearray(300)
        self.txview = memoryview(self.tx)
        # RTU rotation (Request.shape): the number of the send that last used each reply
        # shape on this line; one entry per shape the line's requests can take, so it stops
        # growing after the first sends
        self.shape_used: dict[int, int] = {}
        self.sends = 0

    @property
    def connected(self) -> bool:
        return self.fd >= 0

    def disconnected(self, req: Request, why: str = "") -> int:
        self.close()
        req.reason = f"disconnected ({self.name} {self.endpoint}{': ' + why if why else ''})"
        return FAULT

    def close(self) -> None:
        raise NotImplementedError

    # the transport's own parts
    def _frame(self, req: Request) -> int:
        raise NotImplementedError

    def _recv(self, at: int) -> int:
        """Bytes read into ``buf[at:]``; 0: the peer hung up; -1: nothing after all."""
        raise NotImplementedError

    def _send(self, data: memoryview) -> int:
        raise NotImplementedError

    def _verdict(self, req: Request, n: int) -> int:
        raise NotImplementedError

    def _before_send(self, deadline_ns: int) -> None:
        pass

    DRAIN_READS_MAX = 64  # a peer that floods the line cannot hold the drain

    def choose_shape(self, req: Request) -> None:
        """Before a send: of the lengths ``req`` may ask for, the one whose reply shape was
        sent least recently on this line (never, or longest ago), then remember it. Any
        reply still to come from an earlier request then has another shape, unless it is
        older than every other candidate's last use."""
        used = self.shape_used
        if req.rotate:
            best_extra = 0
            oldest = self.sends + 1
            for extra in range(req.rotate + 1):
                last = used.get(req.shape(extra), -1)  # -1: never sent
                if last < oldest:
                    oldest = last
                    best_extra = extra
            req.set_extra(best_extra)
        used[req.shape()] = self.sends
        self.sends += 1

    def _drain(self) -> bool:
        """Throw away whatever arrived since the last exchange (a late answer, a duplicate,
        the rest of a garbled frame); False when the peer hung up."""
        fd = self.fd
        buf = self.buf
        for _ in range(self.DRAIN_READS_MAX):
            if not select.select((fd,), (), (), 0)[0]:
                break
            k = self._recv_raw(buf)
            if k == 0:
                return False
            if k < 0:
                break
        return True

    def _recv_raw(self, buf: bytearray) -> int:
        raise NotImplementedError

    def exchange(self, req: Request, deadline_ns: int, timeout_ms: float = 0.0) -> int:
        """Send ``req`` and wait for its reply until ``deadline_ns`` (CLOCK_MONOTONIC).
        OK (data in ``req``) or FAULT (``req.reason``; ``timeout_ms`` only names the bound
        in it). Never raises."""
        if self.fd < 0:
            req.reason = f"disconnected ({self.name} {self.endpoint})"
            return FAULT
        try:
            return self._exchange(req, deadline_ns, timeout_ms)
        except OSError as exc:
            return self.disconnected(req, f"{type(exc).__name__}: {exc}")
        except Exception as exc:  # noqa: BLE001 - the cycle must not raise
            req.reason = f"{type(exc).__name__}: {exc}"
            return FAULT

    def _exchange(self, req: Request, deadline_ns: int, timeout_ms: float) -> int:
        mono = time.monotonic_ns
        if not self._drain():
            return self.disconnected(req, "closed by the peer")
        self._before_send(deadline_ns)
        self.choose_shape(req)
        size = self._frame(req)
        out = self.txview[:size]
        fd = self.fd
        sent = 0
        while sent < size:
            k = self._send(out[sent:])
            sent += k
            if sent < size:
                remaining = deadline_ns - mono()
                if remaining <= 0:
                    req.reason = f"timeout: request not sent within the deadline ({self.name})"
                    return FAULT
                select.select((), (fd,), (), remaining * 1e-9)
        n = 0
        req.reason = ""
        while True:
            remaining = deadline_ns - mono()
            if remaining <= 0:
                break
            if not select.select((fd,), (), (), remaining * 1e-9)[0]:
                continue
            k = self._recv(n)
            if k <= 0:
                if k == 0:
                    return self.disconnected(req, "closed by the peer")
                continue
            t_rx = mono()
            n += k
            verdict = self._verdict(req, n)
            if verdict != PENDING:
                if t_rx > deadline_ns:  # complete only after the deadline: not an answer
                    req.reason = (f"timeout: the reply completed "
                                  f"{(t_rx - deadline_ns) * 1e-6:.1f} ms after the deadline")
                    return FAULT
                return verdict
            if n >= BUFFER_BYTES:
                req.reason = f"bad response: {n} bytes and no reply in them"
                return FAULT
        detail = req.reason
        within = f"within {timeout_ms:g} ms" if timeout_ms else "within the deadline"
        req.reason = (f"timeout: no valid reply {within} ({n} bytes received)" if n
                      else f"timeout: no response {within}")
        if detail:
            req.reason = f"{detail}; {req.reason}"
        return FAULT


class TcpLink(Link):
    """Modbus TCP: MBAP header, transaction id per request, TCP_NODELAY, non-blocking."""

    name = "TCP"

    def __init__(self, host: str, port: int, endpoint: str) -> None:
        super().__init__(endpoint)
        self.host, self.port = host, port
        self.sock: socket.socket | None = None
        self.tid = 0

    def open(self, timeout_s: float) -> None:
        """Connect (outside the cycle: it may block for ``timeout_s``); ConnectionError."""
        try:
            sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
        except OSError as exc:
            raise ConnectionError(f"Modbus TCP {self.endpoint}: cannot connect: {exc}"
                                  ) from None
        # One small request, one small answer: never let Nagle hold a request back.
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self.sock = sock
        self.fd = sock.fileno()

    def close(self) -> None:
        sock, self.sock, self.fd = self.sock, None, -1
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def _frame(self, req: Request) -> int:
        self.tid = (self.tid + 1) & 0xFFFF
        pdu = req.pdu
        size = 7 + len(pdu)
        MBAP.pack_into(self.tx, 0, self.tid, 0, len(pdu) + 1, req.unit)
        self.tx[7:size] = pdu
        return size

    def _send(self, data: memoryview) -> int:
        assert self.sock is not None
        try:
            return self.sock.send(data)
        except BlockingIOError:  # the peer stopped reading: wait for room, within the deadline
            return 0

    def _recv(self, at: int) -> int:
        assert self.sock is not None
        try:
            return self.sock.recv_into(self.view[at:], BUFFER_BYTES - at)
        except BlockingIOError:
            return -1

    def _recv_raw(self, buf: bytearray) -> int:
        assert self.sock is not None
        try:
            return self.sock.recv_into(buf)
        except BlockingIOError:
            return -1

    def _verdict(self, req: Request, n: int) -> int:
        return parse_tcp(req, self.tid, self.buf, n)


class RtuLink(Link):
    """Modbus RTU on a serial port (pyserial opens and configures it; bytes go through its
    file descriptor with ``select``, so every wait is bounded by the request's deadline)."""

    name = "RTU"

    def __init__(self, path: str, baudrate: int, bytesize: int, parity: str, stopbits: int
                 ) -> None:
        super().__init__(path)
        self.settings = {"baudrate": baudrate, "bytesize": bytesize, "parity": parity,
                         "stopbits": stopbits}
        self.port: object | None = None
        # The inter-frame silence: 3.5 characters, fixed at 1.75 ms above 19200 baud.
        bits = 1 + bytesize + (parity != "N") + stopbits
        self.t35_ns = 1_750_000 if baudrate > 19200 else int(3.5 * bits / baudrate * 1e9)
        self.last_io_ns = 0

    def open(self, timeout_s: float) -> None:
        import serial

        try:
            port = serial.Serial(self.endpoint, timeout=0, exclusive=True, **self.settings)
        except (OSError, ValueError, serial.SerialException) as exc:
            raise ConnectionError(f"Modbus RTU {self.endpoint}: cannot open: {exc}") from None
        self.port = port
        self.fd = port.fileno()
        os.set_blocking(self.fd, False)

    def close(self) -> None:
        port, self.port, self.fd = self.port, None, -1
        if port is not None:
            try:
                port.close()  # type: ignore[attr-defined]
            except Exception:  # noqa: BLE001 - closing must not raise
                pass

    def _before_send(self, deadline_ns: int) -> None:
        # Keep the line silent for t3.5 after the last byte (the slaves' frame delimiter).
        wait_ns = self.last_io_ns + self.t35_ns - time.monotonic_ns()
        if wait_ns > 0:
            time.sleep(min(wait_ns, max(0, deadline_ns - time.monotonic_ns())) * 1e-9)

    def _frame(self, req: Request) -> int:
        pdu = req.pdu
        tx = self.tx
        tx[0] = req.unit
        size = 1 + len(pdu)
        tx[1:size] = pdu
        crc = crc16_modbus(tx, 0, size)
        tx[size] = crc & 0xFF
        tx[size + 1] = crc >> 8
        return size + 2

    def _send(self, data: memoryview) -> int:
        try:
            k = os.write(self.fd, data)
        except BlockingIOError:
            return 0
        self.last_io_ns = time.monotonic_ns()
        return k

    def _recv(self, at: int) -> int:
        try:
            k = os.readv(self.fd, (self.view[at:],))
        except BlockingIOError:
            return -1  # select said readable, nothing came
        self.last_io_ns = time.monotonic_ns()
        return k

    def _recv_raw(self, buf: bytearray) -> int:
        try:
            return os.readv(self.fd, (buf,))
        except BlockingIOError:
            return -1

    def _verdict(self, req: Request, n: int) -> int:
        return parse_rtu(req, self.buf, n)

