"""Modbus written from the specification (Modbus Application Protocol V1.1b3, Modbus over
Serial Line V1.02), for the hostile test peers. Imports nothing from ehss_rt: the peers must
not share the driver's assumptions.

A :class:`Device` answers a request PDU from its register bank; the peers add the framing
(MBAP or RTU) and their mischief.
"""

from __future__ import annotations

import struct
from collections.abc import Callable


def crc16(data: bytes) -> int:
    """CRC-16 of Modbus over Serial Line, section 6.2.2: preset 0xFFFF, XOR each byte into
    the low byte, 8 shifts right, XOR 0xA001 after a shift that drops a 1."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            lsb = crc & 1
            crc >>= 1
            if lsb:
                crc ^= 0xA001
    return crc


def rtu_adu(unit: int, pdu: bytes) -> bytes:
    body = bytes([unit]) + pdu
    return body + struct.pack("<H", crc16(body))  # CRC low byte first


def mbap_adu(tid: int, unit: int, pdu: bytes) -> bytes:
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


def rtu_request_len(buf: bytes) -> int:
    """Length of the RTU request at the start of ``buf`` (0 = unknown yet / unknown FC)."""
    if len(buf) < 2:
        return 0
    fc = buf[1]
    if fc in (1, 2, 3, 4, 5, 6):
        return 8
    if fc in (15, 16):
        return 9 + buf[6] + 2 if len(buf) > 6 else 0
    if fc == 23:
        return 11 + buf[10] + 2 if len(buf) > 10 else 0
    return 0


class Device:
    """A register bank: holding and input registers, coils and discrete inputs, each a
    function of the address unless written. ``reads`` counts the read requests answered --
    tests put it into the data to tell replies apart."""

    def __init__(self, value: Callable[[str, int], int] | None = None) -> None:
        self.value = value or (lambda table, address: (address * 7 + 3) & 0xFFFF)
        self.written: dict[tuple[str, int], int] = {}
        self.writes: list[tuple[int, int, list[int]]] = []  # (fc, address, values)

    def get(self, table: str, address: int) -> int:
        return self.written.get((table, address), self.value(table, address))

    def answer(self, pdu: bytes) -> bytes:
        """The correct reply PDU to ``pdu`` (an exception for what it does not know)."""
        fc = pdu[0]
        try:
            if fc in (1, 2):
                address, count = struct.unpack(">HH", pdu[1:5])
                table = "coil" if fc == 1 else "discrete"
                bits = [self.get(table, address + i) & 1 for i in range(count)]
                data = bytearray((count + 7) // 8)
                for i, b in enumerate(bits):
                    data[i // 8] |= b << (i % 8)
                return bytes([fc, len(data)]) + bytes(data)
            if fc in (3, 4):
                address, count = struct.unpack(">HH", pdu[1:5])
                table = "holding" if fc == 3 else "input"
                regs = [self.get(table, address + i) for i in range(count)]
                return bytes([fc, 2 * count]) + struct.pack(f">{count}H", *regs)
            if fc == 5:
                address, value = struct.unpack(">HH", pdu[1:5])
                self.written[("coil", address)] = 1 if value == 0xFF00 else 0
                self.writes.append((fc, address, [value]))
                return pdu[:5]
            if fc == 6:
                address, value = struct.unpack(">HH", pdu[1:5])
                self.written[("holding", address)] = value
                self.writes.append((fc, address, [value]))
                return pdu[:5]
            if fc == 16:
                address, count, nbytes = struct.unpack(">HHB", pdu[1:6])
                values = list(struct.unpack(f">{count}H", pdu[6:6 + nbytes]))
                for i, v in enumerate(values):
                    self.written[("holding", address + i)] = v
                self.writes.append((fc, address, values))
                return pdu[:5]
            if fc == 23:  # the write is done before the read (spec 6.17)
                r_addr, r_count, w_addr, w_count, nbytes = struct.unpack(">HHHHB", pdu[1:10])
                values = list(struct.unpack(f">{w_count}H", pdu[10:10 + nbytes]))
                for i, v in enumerate(values):
                    self.written[("holding", w_addr + i)] = v
                self.writes.append((fc, w_addr, values))
                regs = [self.get("holding", r_addr + i) for i in range(r_count)]
                return bytes([fc, 2 * r_count]) + struct.pack(f">{r_count}H", *regs)
        except struct.error:
            return bytes([fc | 0x80, 3])  # illegal data value
        return bytes([fc | 0x80, 1])  # illegal function
