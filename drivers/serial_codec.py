"""Frame formats of the serial ADC / DAC link, as pure functions (no I/O, no clock).

One UART link carries a position ADC and a valve-reference DAC (an MCU I/O board; the two may
also sit on separate ports). Two framings exist for the ADC; the DAC is binary only.

Binary frames (all integers little-endian)::

    sync (1-4 bytes, default A5 5A) | type u8 | seq u8 | payload | CRC-16/MODBUS u16

    type 0x01 SAMPLE   device->host  payload int32 counts                 (10 bytes total)
    type 0x02 REQUEST  host->device  payload none (poll: "send a sample")  (6 bytes)
    type 0x03 DAC      host->device  payload flags u8 (bit0 enable), int16 counts  (9 bytes)
    type 0x04 STATUS   device->host  payload flags u8 (bit0 enabled, bit1 valve fault,
                                      bit2 watchdog tripped), int16 monitor counts (9 bytes)
    type 0x05 CONFIG   host->device  payload u16 watchdog ms (0 = off), int16 safe counts
                                      (10 bytes)

The CRC covers type..payload (not the sync bytes, so a sync change does not change CRCs) and is
sent low byte first, as Modbus RTU sends it. ``seq`` counts conversions (SAMPLE) or commands
(DAC); a counter that stops moving while frames keep coming is a frozen converter.

ASCII lines (ADC only)::

    $<seq>,<value>*<CRC hex, 4 digits>\\r\\n     e.g.  $17,-123456*3F0A
    $<seq>,<value>\\r\\n                        when the checksum is off

``value`` is a decimal integer or float in ADC counts (a device that reports engineering units
uses an identity calibration); the CRC is CRC-16/MODBUS of the text between '$' and '*'.
A poll request is the line ``?<seq>\\r\\n`` (e.g. ``?17``); the reply's ``<seq>`` is the
poll's, so a reply names the poll it answers, as a binary reply echoes its REQUEST's seq.
A bare ``?\\r\\n`` (no number) is still recognised by the device side (seq -1): such a device
answers with its own counter, and the driver then rejects its replies (they match no poll).

A sync byte must be >= 0x80 so that a binary frame can never be taken for ASCII text: the
scanner below then handles a link carrying ASCII samples and binary DAC status frames at once.
"""

from __future__ import annotations

import struct

from ehss_rt.drivers.crc16 import crc16_modbus  # re-exported: serial_dac uses codec.crc16_modbus

from ehss_rt.schema import ConfigError

SAMPLE = 0x01
REQUEST = 0x02
DAC = 0x03
STATUS = 0x04
CONFIG = 0x05

# payload length by frame type: the scanner needs it to know where the CRC is
PAYLOAD_LEN: dict[int, int] = {SAMPLE: 4, REQUEST: 0, DAC: 3, STATUS: 3, CONFIG: 4}

DEFAULT_SYNC = b"\xa5\x5a"

DAC_ENABLE = 0x01
STATUS_ENABLED = 0x01
STATUS_FAULT = 0x02
STATUS_WATCHDOG = 0x04



def encode_ascii_request(seq: int) -> bytes:
    """The ASCII poll line carrying ``seq`` (0..255), which the reply echoes."""
    return b"?%d\r\n" % (seq & 0xFF)


_I32 = struct.Struct("<i")
_DAC = struct.Struct("<Bh")
_CONFIG = struct.Struct("<Hh")
_CRC = struct.Struct("<H")


def frame_len(ftype: int, sync_len: int = 2) -> int:
    return sync_len + 2 + PAYLOAD_LEN[ftype] + 2


def _frame(ftype: int, seq: int, payload: bytes, sync: bytes) -> bytes:
    body = bytes((ftype, seq & 0xFF)) + payload
    return sync + body + _CRC.pack(crc16_modbus(body))


def encode_sample(seq: int, counts: int, sync: bytes = DEFAULT_SYNC) -> bytes:
    return _frame(SAMPLE, seq, _I32.pack(counts), sync)


def encode_request(seq: int, sync: bytes = DEFAULT_SYNC) -> bytes:
    return _frame(REQUEST, seq, b"", sync)


def encode_dac(seq: int, counts: int, enable: bool, sync: bytes = DEFAULT_SYNC) -> bytes:
    return _frame(DAC, seq, _DAC.pack(DAC_ENABLE if enable else 0, counts), sync)


def encode_status(seq: int, flags: int, monitor_counts: int, sync: bytes = DEFAULT_SYNC) -> bytes:
    return _frame(STATUS, seq, _DAC.pack(flags, monitor_counts), sync)


def encode_config(watchdog_ms: int, safe_counts: int, seq: int = 0,
                  sync: bytes = DEFAULT_SYNC) -> bytes:
    return _frame(CONFIG, seq, _CONFIG.pack(watchdog_ms, safe_counts), sync)


def decode_payload(ftype: int, buf: bytes | bytearray | memoryview,
                   offset: int) -> tuple[int, ...]:
    """The payload fields of a frame of ``ftype`` whose payload starts at ``offset``."""
    if ftype == SAMPLE:
        return _I32.unpack_from(buf, offset)
    if ftype == DAC or ftype == STATUS:
        return _DAC.unpack_from(buf, offset)
    if ftype == CONFIG:
        return _CONFIG.unpack_from(buf, offset)
    return ()


def decode_frame(frame: bytes, sync: bytes = DEFAULT_SYNC) -> tuple[int, int, tuple[int, ...]]:
    """(type, seq, payload fields) of one whole binary frame; ValueError if it is not one."""
    n = len(sync)
    if frame[:n] != sync or len(frame) < n + 4:
        raise ValueError("no sync")
    ftype = frame[n]
    if ftype not in PAYLOAD_LEN or len(frame) != frame_len(ftype, n):
        raise ValueError(f"bad type or length: {ftype:#x}, {len(frame)} bytes")
    end = len(frame) - 2
    if crc16_modbus(frame, n, end) != _CRC.unpack_from(frame, end)[0]:
        raise ValueError("bad CRC")
    return ftype, frame[n + 1], decode_payload(ftype, frame, n + 2)


def encode_ascii(seq: int, value: int | float, checksum: bool = True) -> bytes:
    text = f"{seq & 0xFF},{value}".encode()
    if checksum:
        return b"$" + text + f"*{crc16_modbus(text):04X}\r\n".encode()
    return b"$" + text + b"\r\n"


def decode_ascii(line: bytes | bytearray, checksum: bool = True) -> tuple[int, float]:
    """(seq, value) of one line without its line ending; ValueError if malformed."""
    if not line or line[0] != 0x24:  # '$'
        raise ValueError("no '$'")
    star = line.find(b"*")
    if checksum:
        if star < 0 or len(line) - star != 5:
            raise ValueError("no checksum")
        if crc16_modbus(line, 1, star) != int(line[star + 1:], 16):
            raise ValueError("bad CRC")
        text = line[1:star]
    else:
        text = line[1:star] if star >= 0 else line[1:]
    seq_text, comma, value_text = bytes(text).partition(b",")
    if not comma:
        raise ValueError("no ','")
    seq = int(seq_text)
    if not 0 <= seq <= 255:
        raise ValueError("seq out of range")
    value = float(value_text)
    if value != value or value in (float("inf"), float("-inf")):
        raise ValueError("value not finite")
    return seq, value


# What the scanner reports. Kind codes keep the hot path free of string compares.
BINARY = 1
ASCII = 2
BAD_CRC = 3
GARBAGE = 4
BAD_LINE = 5
ASCII_POLL = 6  # a "?<seq>" request line (device side); seq -1 if it carries none


class FrameScanner:
    """Finds frames in a byte stream: feed bytes, then take events until there are none.

    Resynchronises after garbage by searching for the first sync byte again (binary) or for
    '$' (ASCII); a frame with a bad CRC costs only its first byte, so a real frame starting
    inside it is still found. The buffer is bounded: a stream with no frame in it at all is
    dropped rather than grown without limit.
    """

    MAX_BUFFER = 4096
    MAX_LINE = 64

    def __init__(self, sync: bytes = DEFAULT_SYNC, ascii_lines: bool = False,
                 ascii_checksum: bool = True, ascii_requests: bool = False) -> None:
        if not sync or sync[0] < 0x80:
            raise ConfigError("the first sync byte must be >= 0x80 (not ASCII)")
        self.sync = bytes(sync)
        self.ascii_lines = ascii_lines
        self.ascii_checksum = ascii_checksum
        self.ascii_requests = ascii_requests  # the device side: recognise "?" poll lines
        self.buf = bytearray()
        self.pos = 0
        # the newest event, fields reused (no tuple per frame)
        self.kind = 0
        self.ftype = 0
        self.seq = 0
        self.fields: tuple[int, ...] = ()
        self.value = 0.0
        self.skipped = 0  # garbage bytes in the last GARBAGE event

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        buf = self.buf
        if self.pos:
            del buf[: self.pos]
            self.pos = 0
        buf += data
        if len(buf) > self.MAX_BUFFER:
            del buf[: len(buf) - self.MAX_BUFFER]

    def clear(self) -> None:
        self.buf.clear()
        self.pos = 0

    def next(self) -> int:
        """The kind of the next event (0 = need more bytes); its data are in the attributes."""
        buf = self.buf
        n = len(buf)
        pos = self.pos
        sync = self.sync
        s0 = sync[0]
        slen = len(sync)
        start = pos
        while pos < n:
            b = buf[pos]
            if b == s0:
                if n - pos < slen + 1:
                    break  # wait for the type byte
                if buf[pos:pos + slen] != sync:
                    pos += 1
                    continue
                ftype = buf[pos + slen]
                plen = PAYLOAD_LEN.get(ftype)
                if plen is None:
                    pos += 1
                    continue
                if start != pos:
                    return self._garbage(start, pos)
                end = pos + slen + 2 + plen
                if n < end + 2:
                    break
                crc = buf[end] | (buf[end + 1] << 8)
                if crc16_modbus(buf, pos + slen, end) != crc:
                    self.pos = pos + 1
                    self.kind = BAD_CRC
                    return BAD_CRC
                self.ftype = ftype
                self.seq = buf[pos + slen + 1]
                self.fields = decode_payload(ftype, buf, pos + slen + 2)
                self.pos = end + 2
                self.kind = BINARY
                return BINARY
            if b == 0x24 and self.ascii_lines:  # '$'
                if start != pos:
                    return self._garbage(start, pos)
                nl = buf.find(b"\n", pos, pos + self.MAX_LINE)
                if nl < 0:
                    if n - pos >= self.MAX_LINE:
                        pos += 1  # a '$' with no line end in reach: garbage
                        continue
                    break
                stop = nl - 1 if nl > pos and buf[nl - 1] == 0x0D else nl
                self.pos = nl + 1
                try:
                    self.seq, self.value = decode_ascii(buf[pos:stop], self.ascii_checksum)
                except ValueError:
                    self.kind = BAD_LINE
                    return BAD_LINE
                self.kind = ASCII
                return ASCII
            if b == 0x3F and self.ascii_requests:  # '?'
                if start != pos:
                    return self._garbage(start, pos)
                nl = buf.find(b"\n", pos, pos + 6)
                if nl < 0:
                    if n - pos >= 6:  # no "?<up to 3 digits>\r\n" here: garbage
                        pos += 1
                        continue
                    break
                digits = bytes(buf[pos + 1:nl]).rstrip(b"\r")
                self.pos = nl + 1
                self.seq = int(digits) if digits.isdigit() and int(digits) <= 255 else -1
                self.kind = ASCII_POLL
                return ASCII_POLL
            pos += 1
        if start != pos:
            return self._garbage(start, pos)
        self.pos = pos
        return 0

    def _garbage(self, start: int, pos: int) -> int:
        # Line ends between ASCII lines are not garbage: the format allows "\r\n" after '*'.
        skipped = 0
        buf = self.buf
        for i in range(start, pos):
            if buf[i] != 0x0D and buf[i] != 0x0A:
                skipped += 1
        self.pos = pos
        if not skipped:
            return self.next()
        self.skipped = skipped
        self.kind = GARBAGE
        return GARBAGE
