"""CRC-16/MODBUS, the one implementation of the project (Modbus RTU frames, the serial ADC /
DAC frames).

Poly 0x8005 reflected (0xA001), init 0xFFFF, no final XOR; sent low byte first. Table-driven
(one lookup per byte); indices instead of a slice so a frame can be checked inside its
receive buffer without copying it out first.
"""

from __future__ import annotations


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _crc_table()


def crc16_modbus(data: bytes | bytearray | memoryview, start: int = 0,
                 end: int | None = None) -> int:
    """CRC-16/MODBUS of ``data[start:end]``."""
    crc = 0xFFFF
    table = _TABLE
    for i in range(start, len(data) if end is None else end):
        crc = (crc >> 8) ^ table[(crc ^ data[i]) & 0xFF]
    return crc
