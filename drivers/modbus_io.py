"""Modbus TCP / RTU I/O: a position transmitter and an analog-output module.

Three layers, kept apart so the first two can be tested without any I/O:

* pure codecs: :class:`RegisterCodec` (INT16 / UINT16 / INT32 / UINT32 / FLOAT32, word and
  byte order), :class:`LinearScale` (raw <-> engineering units), :class:`AnalogScale`
  (volts <-> a DAC's raw code);
* the wire (``drivers/modbus_wire.py``): requests, reply validation against the request,
  TCP and RTU exchanges with a total deadline;
* drivers: :class:`ModbusPositionSensor` (a ``[sensor]`` driver) and
  :class:`ModbusAnalogOutput` (a valve transport, ``[valve.modbus]``; see
  ``drivers.atos_dhzo.AnalogOutputTransport``).

The contract (docs/drivers-contract.md): every request is sent once (a retry would hide a
failing link and stretch the cycle by whole timeouts); ``timeout_ms`` bounds the whole call,
send to last byte, whatever the peer does; a reply is taken only if it answers *this*
request (function code, unit, byte count, write echo; TCP transaction id; RTU CRC and
rotating read length); anything else -- Modbus exception, timeout, CRC error, a foreign
or malformed reply, a disconnect, even a bug -- becomes a FAULT sample or a transport fault
with the cause as its reason. Nothing raises out of ``read()``, the transport's calls or
``close()``; nothing reconnects inside the cycle (``open()`` does that).

``[valve.modbus] read_write = true`` writes the reference with function code 23 and reads
the sensor's registers in the same request (a shared coupler): the sensor's next ``read()``
takes that reading, stamped when it was taken, instead of sending its own request -- one
transaction per cycle -- while it is younger than one loop period plus the write's timeout
(after a stall it sends its own request).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Sequence
from typing import Any, ClassVar

from ehss_rt.drivers.base import OK, Driver, PositionSample
from ehss_rt.drivers.modbus_wire import (
    EXCEPTION_NAMES,
    READ_COILS,
    READ_DISCRETE_INPUTS,
    READ_HOLDING,
    READ_INPUT,
    READ_WRITE_REGISTERS,
    WRITE_COIL,
    WRITE_REGISTER,
    WRITE_REGISTERS,
    Link,
    Request,
    RtuLink,
    TcpLink,
)
from ehss_rt.drivers.modbus_wire import OK as REPLY_OK

from ehss_rt.core.daq import AuxBank
from ehss_rt.schema import ConfigError, Key

__all__ = ["EXCEPTION_NAMES", "AnalogScale", "LinearScale", "ModbusAnalogOutput",
           "ModbusBus", "ModbusPositionSensor", "RegisterCodec"]

# --------------------------------------------------------------------------------------------
# Pure codecs
# --------------------------------------------------------------------------------------------

FORMATS: dict[str, tuple[str, int]] = {  # name -> (struct code, registers)
    "int16": ("h", 1),
    "uint16": ("H", 1),
    "int32": ("i", 2),
    "uint32": ("I", 2),
    "float32": ("f", 2),
}
ORDERS = ("big", "little")

_FLOAT = struct.Struct(">f")
_INT_RANGE = {
    "int16": (-0x8000, 0x7FFF),
    "uint16": (0, 0xFFFF),
    "int32": (-0x8000_0000, 0x7FFF_FFFF),
    "uint32": (0, 0xFFFF_FFFF),
}


def _swap16(word: int) -> int:
    return ((word & 0xFF) << 8) | ((word >> 8) & 0xFF)


class RegisterCodec:
    """A value <-> the holding/input registers that carry it.

    ``word_order`` is the order of the 16-bit registers of a 32-bit value ("big": most
    significant register first, the Modbus convention; "little": the "word-swapped" order
    many PLCs and transmitters use). ``byte_order`` is the order of the two bytes inside each
    register ("little" = byte-swapped); Modbus itself sends big.
    """

    __slots__ = ("fmt", "word_order", "byte_order", "count", "_swap_words", "_swap_bytes",
                 "_lo", "_hi")

    def __init__(self, fmt: str, word_order: str = "big", byte_order: str = "big") -> None:
        if fmt not in FORMATS:
            raise ValueError(f"unknown register format {fmt!r} (known: {', '.join(FORMATS)})")
        if word_order not in ORDERS or byte_order not in ORDERS:
            raise ValueError("word_order and byte_order are 'big' or 'little'")
        self.fmt = fmt
        self.word_order = word_order
        self.byte_order = byte_order
        self.count = FORMATS[fmt][1]
        self._swap_words = word_order == "little"
        self._swap_bytes = byte_order == "little"
        self._lo, self._hi = _INT_RANGE.get(fmt, (0, 0))

    def decode(self, regs: Sequence[int], offset: int = 0) -> int | float:
        """The value in ``regs[offset:offset + count]`` (16-bit unsigned register values)."""
        if self.count == 1:
            word = regs[offset] & 0xFFFF
            if self._swap_bytes:
                word = _swap16(word)
            if self.fmt == "int16" and word & 0x8000:
                return word - 0x10000
            return word
        hi = regs[offset] & 0xFFFF
        lo = regs[offset + 1] & 0xFFFF
        if self._swap_words:
            hi, lo = lo, hi
        if self._swap_bytes:
            hi, lo = _swap16(hi), _swap16(lo)
        u = (hi << 16) | lo
        if self.fmt == "uint32":
            return u
        if self.fmt == "int32":
            return u - 0x1_0000_0000 if u & 0x8000_0000 else u
        return _FLOAT.unpack(u.to_bytes(4, "big"))[0]

    def encode(self, value: int | float) -> list[int]:
        """The registers for ``value``; ValueError if the format cannot hold it."""
        if self.fmt == "float32":
            try:
                u = int.from_bytes(_FLOAT.pack(float(value)), "big")
            except OverflowError:
                raise ValueError(f"{value!r} does not fit float32") from None
        else:
            if isinstance(value, float):
                if not value.is_integer():
                    raise ValueError(f"{value!r} is not an integer ({self.fmt})")
                value = int(value)
            if not self._lo <= value <= self._hi:
                raise ValueError(f"{value!r} is outside {self.fmt} [{self._lo}, {self._hi}]")
            u = value & (0xFFFF if self.count == 1 else 0xFFFF_FFFF)
        if self.count == 1:
            return [_swap16(u) if self._swap_bytes else u]
        hi, lo = u >> 16, u & 0xFFFF
        if self._swap_bytes:
            hi, lo = _swap16(hi), _swap16(lo)
        return [lo, hi] if self._swap_words else [hi, lo]

    def clamp(self, value: float) -> int | float:
        """``value`` saturated (and for integer formats rounded) to what the format holds --
        what a transmitter does at the ends of its range."""
        if self.fmt == "float32":
            return value
        raw = round(value)
        return self._lo if raw < self._lo else (self._hi if raw > self._hi else raw)


def decode_registers(regs: Sequence[int], fmt: str, word_order: str = "big",
                     byte_order: str = "big") -> int | float:
    return RegisterCodec(fmt, word_order, byte_order).decode(regs)


def encode_value(value: int | float, fmt: str, word_order: str = "big",
                 byte_order: str = "big") -> list[int]:
    return RegisterCodec(fmt, word_order, byte_order).encode(value)


class LinearScale:
    """Engineering value = offset + gain * raw (and back)."""

    __slots__ = ("gain", "offset")

    def __init__(self, gain: float, offset: float = 0.0) -> None:
        if gain == 0.0 or not math.isfinite(gain) or not math.isfinite(offset):
            raise ValueError("scale gain must be finite and non-zero, offset finite")
        self.gain = gain
        self.offset = offset

    @classmethod
    def two_point(cls, raw_1: float, value_1: float, raw_2: float, value_2: float
                  ) -> LinearScale:
        """The line through (raw_1, value_1) and (raw_2, value_2) -- a calibration."""
        if raw_1 == raw_2:
            raise ValueError("two-point scaling needs two different raw values")
        gain = (value_2 - value_1) / (raw_2 - raw_1)
        return cls(gain, value_1 - gain * raw_1)

    def to_value(self, raw: float) -> float:
        return self.offset + self.gain * raw

    def to_raw(self, value: float) -> float:
        return (value - self.offset) / self.gain


class AnalogScale:
    """Volts <-> the raw code of an analog channel, e.g. 0..65535 for -10..+10 V.

    ``invert`` mirrors the voltage inside its range (v -> lo + hi - v), for a channel wired
    with the opposite polarity. ``volts_to_raw`` saturates at the range ends, as the DAC does.
    """

    __slots__ = ("volts_lo", "volts_hi", "raw_lo", "raw_hi", "invert", "_k", "_rmin", "_rmax",
                 "_vmin", "_vmax")

    def __init__(self, volts_lo: float, volts_hi: float, raw_lo: int, raw_hi: int,
                 invert: bool = False) -> None:
        if volts_lo == volts_hi or raw_lo == raw_hi:
            raise ValueError("an analog range needs two different volts and two different raw "
                             "values")
        self.volts_lo, self.volts_hi = float(volts_lo), float(volts_hi)
        self.raw_lo, self.raw_hi = int(raw_lo), int(raw_hi)
        self.invert = invert
        self._k = (self.raw_hi - self.raw_lo) / (self.volts_hi - self.volts_lo)
        self._rmin, self._rmax = min(self.raw_lo, self.raw_hi), max(self.raw_lo, self.raw_hi)
        self._vmin, self._vmax = min(self.volts_lo, self.volts_hi), max(self.volts_lo,
                                                                       self.volts_hi)

    @property
    def lsb_v(self) -> float:
        """One raw count in volts."""
        return abs(1.0 / self._k)

    def volts_to_raw(self, volts: float) -> int:
        if self.invert:
            volts = self.volts_lo + self.volts_hi - volts
        v = self._vmin if volts < self._vmin else (self._vmax if volts > self._vmax else volts)
        raw = round(self.raw_lo + (v - self.volts_lo) * self._k)
        return self._rmin if raw < self._rmin else (self._rmax if raw > self._rmax else raw)

    def raw_to_volts(self, raw: float) -> float:
        volts = self.volts_lo + (raw - self.raw_lo) / self._k
        return self.volts_lo + self.volts_hi - volts if self.invert else volts


def parse_endpoint(mode: str, endpoint: str) -> tuple[str, int]:
    """("host", port) for TCP ("host:port", "[v6]:port", or "host" for port 502); for RTU
    the device path and 0."""
    if mode == "rtu":
        return endpoint, 0
    host, port = endpoint, 502
    if endpoint.startswith("["):
        host, _, rest = endpoint[1:].partition("]")
        if rest.startswith(":"):
            port = int(rest[1:])
    elif endpoint.count(":") == 1:
        host, _, p = endpoint.partition(":")
        port = int(p)
    return host, port


# --------------------------------------------------------------------------------------------
# Config schema shared by the sensor and the output module
# --------------------------------------------------------------------------------------------

CONNECTION: dict[str, Any] = {
    "mode": Key(str, "tcp", "Modbus TCP or Modbus RTU (serial)", choices=("tcp", "rtu")),
    "endpoint": Key(str, "127.0.0.1:502", "TCP: host:port; RTU: serial device path. The "
                    "string @hil is replaced by the HIL server's endpoint"),
    "unit": Key(int, 1, "Modbus unit / device id (slave address)", min=0, max=247),
    "timeout_ms": Key(float, 20.0, "bound of each driver call, send to last byte; no "
                      "retries", "ms",
                      min=0.5, max=10000.0),
    "baudrate": Key(int, 115200, "RTU bit rate", "bit/s", min=300, max=4_000_000),
    "parity": Key(str, "N", "RTU parity", choices=("N", "E", "O")),
    "stopbits": Key(int, 1, "RTU stop bits", choices=(1, 2)),
    "bytesize": Key(int, 8, "RTU data bits", choices=(7, 8)),
    "alternate_length": Key(bool, True, "RTU: register reads rotate their length (up to "
                            "rotation_registers more), each send taking the reply shape used "
                            "least recently on the line, so a late, repeated or replayed "
                            "answer never passes as this one's (RTU has no transaction id); "
                            "false for a device that refuses the registers after the last"),
    "rotation_registers": Key(int, 3, "RTU, alternate_length: how many registers past the "
                              "last one a read may ask for (each read then has this many + 1 "
                              "reply lengths; a replay is caught unless it is that many sends "
                              "of the same read old)", min=1, max=16),
}

REGISTER_TABLES = ("input", "holding")


def _digital(kinds: tuple[str, ...], doc: str, active_low: bool = False) -> dict[str, Key]:
    return {
        "kind": Key(str, "none", doc, choices=kinds),
        "address": Key(int, 0, "0-based protocol address", min=0, max=65535),
        "mask": Key(int, 0xFFFF, "register kinds: the bits that mean 'active'", min=1,
                    max=0xFFFF),
        "active_low": Key(bool, active_low, "the signal is active when the bit/bits are 0"),
    }


INPUT_KINDS = ("none", "discrete_input", "coil", "input", "holding")


def _check_orders(where: str, options: dict[str, Any]) -> RegisterCodec:
    try:
        return RegisterCodec(options["format"], options.get("word_order", "big"),
                             options.get("byte_order", "big"))
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None


# --------------------------------------------------------------------------------------------
# The shared line
# --------------------------------------------------------------------------------------------


class ModbusBus:
    """One connection per endpoint, shared by every driver that names it.

    A serial port can be opened once, and an RS-485 line has one master polling every device
    on it; many TCP modules also limit their connections. So the sensor and the output module
    on the same endpoint share one link; each keeps its own unit id, requests and timeout.

    ``shared_*`` carry the position registers that the output module's FC 23 write read,
    for the sensor's next ``read()`` (``shared_fresh`` until it takes them, and only while
    younger than ``shared_max_age_ns``).
    """

    _buses: ClassVar[dict[tuple[str, str], ModbusBus]] = {}
    CONNECT_TIMEOUT_S = 3.0  # open() only, never in the cycle

    def __init__(self, conn: dict[str, Any]) -> None:
        self.conn = dict(conn)
        self.mode: str = conn["mode"]
        self.endpoint: str = conn["endpoint"]
        host, port = parse_endpoint(self.mode, self.endpoint)
        self.link: Link
        if self.mode == "tcp":
            self.link = TcpLink(host, port, self.endpoint)
        else:
            self.link = RtuLink(host, conn["baudrate"], conn["bytesize"], conn["parity"],
                                conn["stopbits"])
        self.users = 0
        self.shared_registers: list[int] = []
        self.shared_stamp_ns = 0
        self.shared_max_age_ns = 0  # the oldest shared reading the sensor may take
        self.shared_fresh = False

    @classmethod
    def acquire(cls, conn: dict[str, Any]) -> ModbusBus:
        key = (conn["mode"], conn["endpoint"])
        bus = cls._buses.get(key)
        if bus is None:
            bus = cls._buses[key] = cls(conn)
        elif conn["mode"] == "rtu" and any(
                bus.conn[k] != conn[k] for k in ("baudrate", "parity", "stopbits", "bytesize")):
            raise ConfigError(f"{conn['endpoint']}: two drivers name the same serial line "
                              f"with different settings")
        if not bus.connected:  # first user, or the link died since: connect (not in a cycle)
            bus.link.close()
            bus.link.open(max(cls.CONNECT_TIMEOUT_S, 2e-3 * conn["timeout_ms"]))
        bus.users += 1
        return bus

    def release(self) -> None:
        self.users -= 1
        if self.users <= 0:
            self.users = 0
            self.close()
            ModbusBus._buses.pop((self.mode, self.endpoint), None)

    @property
    def connected(self) -> bool:
        return self.link.connected

    def close(self) -> None:
        self.link.close()

    def request(self, req: Request, deadline_ns: int, timeout_ms: float) -> bool:
        """True when ``req`` was answered by its reply (data in ``req``) before
        ``deadline_ns``; False with ``req.reason``. Never raises; never reconnects."""
        return self.link.exchange(req, deadline_ns, timeout_ms) == REPLY_OK


class _DigitalInput:
    """One boolean signal: a discrete input, a coil, or bits of a register."""

    __slots__ = ("kind", "mask", "active_low", "req", "_bits")

    FUNCTIONS: ClassVar[dict[str, tuple[int, bool]]] = {
        "discrete_input": (READ_DISCRETE_INPUTS, True),
        "coil": (READ_COILS, True),
        "input": (READ_INPUT, False),
        "holding": (READ_HOLDING, False),
    }

    def __init__(self, options: dict[str, Any], unit: int, rotate: int) -> None:
        self.kind = options["kind"]
        self.mask = options["mask"]
        self.active_low = options["active_low"]
        fc, self._bits = self.FUNCTIONS.get(self.kind, (0, False))
        self.req = Request(unit, fc, options["address"], 1, rotate=rotate) if fc else None

    @property
    def wired(self) -> bool:
        return self.req is not None

    def read(self, bus: ModbusBus, timeout_ms: float) -> tuple[bool | None, str]:
        req = self.req
        assert req is not None
        if not bus.request(req, time.monotonic_ns() + int(timeout_ms * 1e6), timeout_ms):
            return None, req.reason
        raw = req.bits[0] if self._bits else bool(req.registers[0] & self.mask)
        return raw != self.active_low, ""


def _rotate(options: dict[str, Any]) -> int:
    """How many registers more an RTU read may ask for (0: none, TCP or switched off)."""
    if options["mode"] == "rtu" and options["alternate_length"]:
        return int(options["rotation_registers"])
    return 0


# One read request carries at most 125 registers (FC 3/4, the read of FC 23); an RTU read
# may ask for up to 16 more (rotation_registers).
AUX_SPAN_MAX = 125 - 16


def _aux_overlaps(options: dict[str, Any], cfg: dict[str, Any], count: int) -> None:
    """Two signals on one register of the sensor's unit: refused (one line, exit 2)."""
    used: dict[tuple[str, int], str] = {}

    def claim(table: str, address: int, n: int, what: str) -> None:
        for a in range(address, address + n):
            other = used.setdefault((table, a), what)
            if other != what:
                raise ConfigError(f"sensor.aux: {what} and {other} overlap at {table} "
                                  f"register {a}")

    claim(options["table"], options["address"], count, "the position")
    st = options["status"]
    if st["table"] != "none":
        claim(st["table"], st["address"], 1, "sensor.status")
    if options.get("sequence_register", -1) >= 0:
        claim("holding", options["sequence_register"], 1, "sensor.sequence_register")
    ao = cfg.get("valve", {}).get("modbus")
    if isinstance(ao, dict) and all(ao.get(k) == options[k] for k in ("mode", "endpoint",
                                                                        "unit")):
        claim("holding", ao["address"], 1, "valve.modbus.address")
        if ao["monitor"]["table"] != "none":
            claim(ao["monitor"]["table"], ao["monitor"]["address"], 1, "valve.modbus.monitor")
        if ao["watchdog"]["address"] >= 0:
            claim("holding", ao["watchdog"]["address"], 1, "valve.modbus.watchdog")
        if ao["enable"]["kind"] == "holding":
            claim("holding", ao["enable"]["address"], 1, "valve.modbus.enable")
    for e in options.get("aux", []):
        claim(e["table"], e["address"], FORMATS[e["format"]][1], f"channel {e['name']!r}")


class PositionLayout:
    """Where the sensor's value (and an adjacent status word) sit in one register read."""

    # A status register at most this many registers away is read in the same request.
    SPAN_MAX = 16

    def __init__(self, options: dict[str, Any], count: int) -> None:
        st = options["status"]
        self.fc = READ_HOLDING if options["table"] == "holding" else READ_INPUT
        self.first: int = options["address"]
        self.count = count
        self.status_offset = -1  # the status's index in the reply, when it is in it
        self.status_fc = 0  # a separate request for the status, when it is not adjacent
        self.status_address: int = st["address"]
        if st["table"] != "none":
            lo_addr = min(self.first, st["address"])
            hi_addr = max(self.first + count, st["address"] + 1)
            if st["table"] == options["table"] and hi_addr - lo_addr <= self.SPAN_MAX:
                self.first, self.count = lo_addr, hi_addr - lo_addr
                self.status_offset = st["address"] - lo_addr
            else:
                self.status_fc = READ_HOLDING if st["table"] == "holding" else READ_INPUT
        # A sequence register (a scratch holding register next to the position): the read
        # becomes FC 23, writing a new number into it and reading it back with the position
        self.sequence_offset = -1
        seq = options.get("sequence_register", -1)
        if seq >= 0:
            lo = min(self.first, seq)
            hi = max(self.first + self.count, seq + 1)
            if options["table"] != "holding" or hi - lo > self.SPAN_MAX:
                raise ConfigError(f"sensor.sequence_register: {seq} must be a holding register "
                                  f"within {self.SPAN_MAX} of the position (sensor.table = "
                                  f"'holding'): one FC 23 request writes and reads it")
            if self.status_offset >= 0:
                self.status_offset += self.first - lo
            self.first, self.count = lo, hi - lo
            self.sequence_offset = seq - lo
        # Auxiliary channels (ehss_rt.core.daq) in the position's table join its request
        # (FC 23 included, which builds this same layout): (channel index, reply offset)
        self.aux_offsets: list[tuple[int, int]] = []
        same = [(i, e) for i, e in enumerate(options.get("aux", []))
                if e["table"] == options["table"]]
        if same:
            lo = min(self.first, *(e["address"] for _, e in same))
            hi = max(self.first + self.count,
                     *(e["address"] + FORMATS[e["format"]][1] for _, e in same))
            if hi - lo > AUX_SPAN_MAX:
                raise ConfigError(f"sensor.aux: the position and the channels in {options['table']}"
                                  f" registers span {hi - lo} registers, at most {AUX_SPAN_MAX} "
                                  "(one request)")
            for name in ("status_offset", "sequence_offset"):
                if getattr(self, name) >= 0:
                    setattr(self, name, getattr(self, name) + self.first - lo)
            self.first, self.count = lo, hi - lo
            self.aux_offsets = [(i, e["address"] - lo) for i, e in same]
        self.value_offset: int = options["address"] - self.first


# --------------------------------------------------------------------------------------------
# Position sensor
# --------------------------------------------------------------------------------------------


class ModbusPositionSensor(Driver):
    """A linear position transmitter (or an analog-input module reading one) over Modbus.

    Each ``read()`` is one request (two when the status register is not next to the value;
    both inside one ``timeout_ms``): the position registers, decoded, checked against the
    burnout codes and the valid raw range, scaled to metres. ``stamp_ns`` is the midpoint of
    request and answer. With ``[valve.modbus] read_write`` the output module's FC 23 write
    reads the registers, and ``read()`` takes that reading when there is a new one.
    """

    OPTIONS: ClassVar[dict[str, Any]] = {
        **CONNECTION,
        "table": Key(str, "input", "register table holding the position",
                     choices=REGISTER_TABLES),
        "address": Key(int, 0, "0-based address of the (first) position register", min=0,
                       max=65535),
        "format": Key(str, "int32", "how the registers encode the value",
                      choices=tuple(FORMATS)),
        "word_order": Key(str, "big", "32-bit values: big = high word first", choices=ORDERS),
        "byte_order": Key(str, "big", "inside a register: big = Modbus standard, little = "
                          "byte-swapped", choices=ORDERS),
        "scaling": Key(str, "linear", "linear: offset_m + gain_m * raw; two_point: through "
                       "(raw_1, position_1_m) and (raw_2, position_2_m)",
                       choices=("linear", "two_point")),
        "gain_m": Key(float, 1e-6, "metres per raw count (linear)", "m"),
        "offset_m": Key(float, 0.0, "metres at raw 0 (linear)", "m"),
        "raw_1": Key(float, 0.0, "first calibration point, raw (two_point)"),
        "position_1_m": Key(float, 0.0, "first calibration point (two_point)", "m"),
        "raw_2": Key(float, 65535.0, "second calibration point, raw (two_point)"),
        "position_2_m": Key(float, 0.3, "second calibration point (two_point)", "m"),
        "burnout_codes": Key(list, [], "raw values that mean a broken wire / sensor fault "
                             "(e.g. [0, 65535] or [32767])"),
        "raw_valid_min": Key(float, None, "raw below this is a fault (none: no check)",
                             optional=True),
        "raw_valid_max": Key(float, None, "raw above this is a fault (none: no check)",
                             optional=True),
        "sequence_register": Key(int, -1, "a spare holding register next to the position "
                                 "(within 16) that the driver may write: each read is then "
                                 "FC 23, writing a new number into it and reading it back, so "
                                 "no earlier request's reply can pass as this one's however "
                                 "late (RTU has no transaction id); -1: none", min=-1,
                                 max=65535),
        "status": {
            "table": Key(str, "none", "module / channel status register (none: no status)",
                         choices=("none", *REGISTER_TABLES)),
            "address": Key(int, 0, "0-based address of the status register", min=0,
                           max=65535),
            "fault_mask": Key(int, 0xFFFF, "status bits that mean the value is bad", min=1,
                              max=0xFFFF),
        },
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.options = options
        self.conn = {k: options[k] for k in CONNECTION}
        self.unit: int = options["unit"]
        self.timeout_ms: float = options["timeout_ms"]
        self.timeout_ns = int(self.timeout_ms * 1e6)
        self.codec = _check_orders("sensor", options)
        try:
            if options["scaling"] == "two_point":
                self.scale = LinearScale.two_point(options["raw_1"], options["position_1_m"],
                                                   options["raw_2"], options["position_2_m"])
            else:
                self.scale = LinearScale(options["gain_m"], options["offset_m"])
        except ValueError as exc:
            raise ConfigError(f"sensor.scaling: {exc}") from None
        codes = options["burnout_codes"]
        if not all(isinstance(c, int | float) and not isinstance(c, bool) for c in codes):
            raise ConfigError(f"sensor.burnout_codes: expected a list of numbers, got {codes!r}")
        self.burnout = frozenset(codes)
        lo, hi = options["raw_valid_min"], options["raw_valid_max"]
        self.raw_min = -math.inf if lo is None else lo
        self.raw_max = math.inf if hi is None else hi
        try:
            parse_endpoint(options["mode"], options["endpoint"])
        except ValueError:
            raise ConfigError(f"sensor.endpoint: {options['endpoint']!r} is not host:port"
                              ) from None
        self.layout = lay = PositionLayout(options, self.codec.count)
        self.first, self.count = lay.first, lay.count
        self.status_offset, self.value_offset = lay.status_offset, lay.value_offset
        self.status_mask: int = options["status"]["fault_mask"]
        rotate = _rotate(options)
        if lay.sequence_offset >= 0:
            self.req = Request(self.unit, READ_WRITE_REGISTERS, lay.first, lay.count,
                               write_address=lay.first + lay.sequence_offset, rotate=rotate)
            self.req.echo_at = lay.sequence_offset
        else:
            self.req = Request(self.unit, lay.fc, lay.first, lay.count, rotate=rotate)
        self.sequence = 0  # the number the next read writes into the sequence register
        self.status_req = (Request(self.unit, lay.status_fc, lay.status_address, 1,
                                   rotate=rotate) if lay.status_fc else None)
        self.sample = PositionSample()
        self.bus: ModbusBus | None = None
        self.last_raw: int | float = 0
        # Auxiliary channels on this unit: those in the position's table ride on its
        # request; the others take one more request per cycle, within the same deadline.
        self.aux = AuxBank.from_config(cfg)
        self._regs: list[int] | None = None  # the position request's registers this cycle
        self._stamp_ns = 0
        self._deadline_ns = 0
        self._aux_reason = "not read"
        if self.aux is not None:
            entries = options["aux"]
            _aux_overlaps(options, cfg, self.codec.count)
            self.aux_codecs = [RegisterCodec(e["format"], e["word_order"]) for e in entries]
            other = [(i, e) for i, e in enumerate(entries) if e["table"] != options["table"]]
            self.aux_req: Request | None = None
            self.aux_other: list[tuple[int, int]] = []
            if other:
                lo = min(e["address"] for _, e in other)
                hi = max(e["address"] + FORMATS[e["format"]][1] for _, e in other)
                if hi - lo > AUX_SPAN_MAX:
                    raise ConfigError(f"sensor.aux: the channels in {other[0][1]['table']} "
                                      f"registers span {hi - lo}, at most {AUX_SPAN_MAX}")
                fc = READ_HOLDING if other[0][1]["table"] == "holding" else READ_INPUT
                self.aux_req = Request(self.unit, fc, lo, hi - lo, rotate=rotate)
                self.aux_other = [(i, e["address"] - lo) for i, e in other]

    def open(self) -> None:
        if self.bus is None:
            self.bus = ModbusBus.acquire(self.conn)

    def close(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None:
            bus.release()

    def read(self) -> PositionSample:
        # (drivers.base.Driver guards read() and close() against a bug's exception)
        sample = self._read_position()
        if self.aux is not None:
            self._read_aux()
        return sample

    def _read_aux(self) -> None:
        """The auxiliary channels: from the position's registers, and the other table's
        request. A channel's failure is its own: the position's sample is not touched."""
        aux = self.aux
        assert aux is not None
        channels, codecs = aux.channels, self.aux_codecs
        mono = time.monotonic_ns
        regs, stamp = self._regs, self._stamp_ns
        if regs is None:
            for i, _ in self.layout.aux_offsets:
                channels[i].fail(self._aux_reason)
        else:
            age = mono() - stamp
            for i, offset in self.layout.aux_offsets:
                channels[i].take_raw(codecs[i].decode(regs, offset), stamp, age)
        req = self.aux_req
        if req is not None:
            bus = self.bus
            sent = mono()
            if bus is not None and bus.request(req, self._deadline_ns, self.timeout_ms):
                stamp = (sent + mono()) // 2
                age = mono() - stamp
                regs = req.registers
                for i, offset in self.aux_other:
                    channels[i].take_raw(codecs[i].decode(regs, offset), stamp, age)
            else:
                reason = req.reason if bus is not None else "not open"
                for i, _ in self.aux_other:
                    channels[i].fail(reason)
        aux.finish()

    def _read_position(self) -> PositionSample:
        sample = self.sample
        bus = self.bus
        self._regs = None
        if bus is None:
            self._aux_reason = "not open"
            sample.fault("not open")
            return sample
        mono = time.monotonic_ns
        sent = mono()
        deadline = sent + self.timeout_ns
        self._deadline_ns = deadline
        # Read by the valve's FC 23 write since the last read(), and still within its bound
        # (one loop period plus the write's timeout): after a stall the reading of the old
        # transaction is not this cycle's position -- the sensor asks for a fresh one.
        shared = bus.shared_fresh and sent - bus.shared_stamp_ns <= bus.shared_max_age_ns
        bus.shared_fresh = False
        if shared:
            regs = bus.shared_registers
            stamp = bus.shared_stamp_ns
        else:
            req = self.req
            if req.echo_at >= 0:  # a number this reply must carry back (1..0xFFFF)
                self.sequence = self.sequence % 0xFFFF + 1
                req.set_word(self.sequence)
                req.echo_value = self.sequence
            if not bus.request(req, deadline, self.timeout_ms):
                self._aux_reason = req.reason
                sample.fault(req.reason)
                return sample
            # The module took the value while the request was in flight: the midpoint is
            # the best estimate of when, and halves the jitter a receive-time stamp carries.
            stamp = (sent + mono()) // 2
            regs = req.registers
        self._regs, self._stamp_ns = regs, stamp
        if self.status_offset >= 0:
            status = regs[self.status_offset]
            if status & self.status_mask:
                sample.fault(f"module status 0x{status:04X}")
                return sample
        elif self.status_req is not None:
            st = self.status_req
            if not bus.request(st, deadline, self.timeout_ms):
                sample.fault(st.reason)
                return sample
            status = st.registers[0]
            if status & self.status_mask:
                sample.fault(f"module status 0x{status:04X}")
                return sample
        raw = self.codec.decode(regs, self.value_offset)
        self.last_raw = raw
        if raw in self.burnout:
            sample.fault(f"burnout code {raw!r} (open circuit or sensor fault)")
            return sample
        if not self.raw_min <= raw <= self.raw_max:  # also catches a NaN float
            sample.fault(f"raw {raw!r} outside the valid range [{self.raw_min}, {self.raw_max}]")
            return sample
        sample.set(self.scale.to_value(raw), stamp, OK, "")
        sample.age_ns = mono() - stamp
        return sample


# --------------------------------------------------------------------------------------------
# Analog output module (a valve transport)
# --------------------------------------------------------------------------------------------


class ModbusAnalogOutput(Driver):
    """An analog output channel of a Modbus I/O module, plus the valve's digital lines.

    The reference goes to a holding register as a raw DAC code (``raw_lo..raw_hi`` for
    ``volts_lo..volts_hi``), with FC 6, 16, or 23 (``read_write``: the sensor's registers
    are read in the same request). Optional, each its own sub-table: an enable output (coil
    or holding register), the valve's fault output and an external e-stop (discrete input,
    coil or register bits), the valve's monitor output (an analog input), and the module's
    own communication watchdog, armed in ``open()``. No call raises: a failure sets
    ``fault`` and returns False / None.
    """

    OPTIONS: ClassVar[dict[str, Any]] = {
        **CONNECTION,
        "address": Key(int, 0, "0-based holding register of the analog output", min=0,
                       max=65535),
        "format": Key(str, "uint16", "the raw code's format", choices=("uint16", "int16")),
        "byte_order": Key(str, "big", "inside the register: big = Modbus standard",
                          choices=ORDERS),
        "volts_lo": Key(float, -10.0, "output voltage at raw_lo", "V", min=-10.5, max=10.5),
        "volts_hi": Key(float, 10.0, "output voltage at raw_hi", "V", min=-10.5, max=10.5),
        "raw_lo": Key(int, 0, "raw code for volts_lo", min=-32768, max=65535),
        "raw_hi": Key(int, 65535, "raw code for volts_hi", min=-32768, max=65535),
        "invert": Key(bool, False, "polarity: mirror the voltage inside its range"),
        "write_multiple": Key(bool, False, "write with function 16 (some modules refuse 6)"),
        "read_write": Key(bool, False, "write with function 23 and read the sensor's position "
                          "registers in the same request (one transaction per cycle); needs "
                          "the sensor on this endpoint and unit, in holding registers"),
        "enable": {
            "kind": Key(str, "none", "the valve's enable input, driven by the module",
                        choices=("none", "coil", "holding")),
            "address": Key(int, 0, "0-based coil / holding register", min=0, max=65535),
            "on_value": Key(int, 1, "holding: value that enables", min=0, max=0xFFFF),
            "off_value": Key(int, 0, "holding: value that disables", min=0, max=0xFFFF),
            "active_low": Key(bool, False, "coil: the valve is enabled when the coil is off"),
        },
        "fault": _digital(INPUT_KINDS, "the valve's fault output, read by the module"),
        "estop": _digital(INPUT_KINDS, "external e-stop input (normally closed: active_low)",
                          active_low=True),
        "monitor": {
            "table": Key(str, "none", "the valve's monitor output, read by an analog input",
                         choices=("none", *REGISTER_TABLES)),
            "address": Key(int, 0, "0-based register of the analog input", min=0, max=65535),
            "format": Key(str, "uint16", "raw format", choices=("uint16", "int16")),
            "volts_lo": Key(float, -10.0, "input voltage at raw_lo", "V"),
            "volts_hi": Key(float, 10.0, "input voltage at raw_hi", "V"),
            "raw_lo": Key(int, 0, "raw code at volts_lo", min=-32768, max=65535),
            "raw_hi": Key(int, 65535, "raw code at volts_hi", min=-32768, max=65535),
        },
        "watchdog": {
            "address": Key(int, -1, "holding register of the module's communication "
                           "watchdog time, written in open() (-1: armed in the module's own "
                           "configuration, or none)", min=-1, max=65535),
            "timeout_ms": Key(float, 100.0, "no request for this long -> the module sets its "
                              "outputs to their safe values (0 V, enable off)", "ms",
                              min=1.0, max=600000.0),
            "count_ms": Key(float, 100.0, "one count of the watchdog register", "ms", min=0.001),
        },
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.options = options
        self.conn = {k: options[k] for k in CONNECTION}
        self.unit: int = options["unit"]
        self.timeout_ms: float = options["timeout_ms"]
        self.timeout_ns = int(self.timeout_ms * 1e6)
        self.codec = _check_orders("valve.modbus", options)
        try:
            self.scale = AnalogScale(options["volts_lo"], options["volts_hi"], options["raw_lo"],
                                     options["raw_hi"], options["invert"])
            mon = options["monitor"]
            self.monitor_codec = RegisterCodec(mon["format"])
            self.monitor_scale = AnalogScale(mon["volts_lo"], mon["volts_hi"], mon["raw_lo"],
                                             mon["raw_hi"])
        except ValueError as exc:
            raise ConfigError(f"valve.modbus: {exc}") from None
        for raw in (options["raw_lo"], options["raw_hi"]):
            try:
                self.codec.encode(raw)
            except ValueError as exc:
                raise ConfigError(f"valve.modbus.raw_lo/raw_hi: {exc}") from None
        self.address: int = options["address"]
        unit = self.unit
        rotate = _rotate(options)
        if options["read_write"]:
            lay = self._read_write_layout(options, cfg)
            self.write_req = Request(unit, READ_WRITE_REGISTERS, lay.first, lay.count,
                                     write_address=self.address, write_quantity=1,
                                     rotate=rotate)
        elif options["write_multiple"]:
            self.write_req = Request(unit, WRITE_REGISTERS, self.address, 1)
        else:
            self.write_req = Request(unit, WRITE_REGISTER, self.address, 1)
        self.read_write: bool = options["read_write"]
        # FC 23: the reading is stamped mid-write and taken by the next cycle's read(): one
        # period later, plus at most this write's timeout. Older means the loop stalled.
        self.shared_max_age_ns = int(1e9 / cfg.get("loop", {}).get("rate_hz", 1000.0)) \
            + self.timeout_ns
        en = options["enable"]
        self.enable_kind: str = en["kind"]
        self.enable_values = (en["off_value"], en["on_value"])
        self.enable_active_low: bool = en["active_low"]
        self.enable_req = (Request(unit, WRITE_COIL, en["address"]) if self.enable_kind == "coil"
                           else Request(unit, WRITE_REGISTER, en["address"]))
        self.fault_in = _DigitalInput(options["fault"], unit, rotate)
        self.estop_in = _DigitalInput(options["estop"], unit, rotate)
        self.monitor_table: str = mon["table"]
        self.monitor_req = (Request(unit, READ_HOLDING if mon["table"] == "holding"
                                    else READ_INPUT, mon["address"], 1, rotate=rotate)
                            if mon["table"] != "none" else None)
        self.watchdog = options["watchdog"]
        self.fault: str | None = None
        self.bus: ModbusBus | None = None
        self.last_raw = 0

    @staticmethod
    def _read_write_layout(options: dict[str, Any], cfg: dict[str, Any]) -> PositionLayout:
        """The sensor's read, for FC 23 -- refused unless one request can carry it."""
        sensor = cfg.get("sensor", {})
        where = "valve.modbus.read_write"
        if sensor.get("driver") != "modbus":
            raise ConfigError(f"{where}: needs sensor.driver = 'modbus'")
        for key in ("mode", "endpoint", "unit"):
            if sensor.get(key) != options[key]:
                raise ConfigError(f"{where}: the sensor's {key} ({sensor.get(key)!r}) must be "
                                  f"the output module's ({options[key]!r}): one coupler")
        if sensor.get("table") != "holding":
            raise ConfigError(f"{where}: FC 23 reads holding registers; sensor.table is "
                              f"{sensor.get('table')!r}")
        lay = PositionLayout(sensor, FORMATS[sensor["format"]][1])
        if lay.status_fc:
            raise ConfigError(f"{where}: the sensor's status register must be next to the "
                              f"position, in holding registers (one request)")
        if lay.first <= options["address"] < lay.first + lay.count:
            raise ConfigError(f"{where}: the output register {options['address']} lies "
                              f"inside the sensor's registers")
        return lay

    def open(self) -> None:
        if self.bus is not None:
            return
        self.bus = ModbusBus.acquire(self.conn)
        wd = self.watchdog
        if wd["address"] >= 0:
            value = max(1, math.ceil(wd["timeout_ms"] / wd["count_ms"]))
            req = Request(self.unit, WRITE_REGISTER, wd["address"])
            req.set_word(min(value, 0xFFFF))
            if not self.bus.request(req, time.monotonic_ns() + self.timeout_ns,
                                    self.timeout_ms):
                self.close()
                raise ConnectionError(f"valve.modbus: arming the module watchdog failed: "
                                      f"{req.reason}")

    def close(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None:
            bus.release()

    # The transport's calls are not the roles' methods that drivers.base.Driver guards: each
    # catches what a bug might raise itself, so that the valve driver sees a fault.

    def _failed(self, reason: str) -> bool:
        self.fault = reason
        return False

    def write_volts(self, volts: float) -> bool:
        try:
            return self._write_volts(volts)
        except Exception as exc:  # noqa: BLE001 - a last line of defence: a bug is a fault
            return self._failed(f"{type(exc).__name__}: {exc}")

    def _write_volts(self, volts: float) -> bool:
        bus = self.bus
        if bus is None:
            return self._failed("not open")
        raw = self.scale.volts_to_raw(volts)
        self.last_raw = raw
        req = self.write_req
        req.set_word(self.codec.encode(raw)[0])
        sent = time.monotonic_ns()
        if self.read_write:
            bus.shared_fresh = False
        if not bus.request(req, sent + self.timeout_ns, self.timeout_ms):
            return self._failed(req.reason)
        if self.read_write:  # the sensor's registers, for its next read()
            bus.shared_registers = req.registers
            bus.shared_stamp_ns = (sent + time.monotonic_ns()) // 2
            bus.shared_max_age_ns = self.shared_max_age_ns
            bus.shared_fresh = True
        self.fault = None
        return True

    def set_enable(self, on: bool) -> bool:
        if self.enable_kind == "none":
            return True
        try:
            bus = self.bus
            if bus is None:
                return self._failed("not open")
            req = self.enable_req
            if self.enable_kind == "coil":
                req.set_coil(on != self.enable_active_low)
            else:
                req.set_word(self.enable_values[1 if on else 0])
            if not bus.request(req, time.monotonic_ns() + self.timeout_ns, self.timeout_ms):
                return self._failed(req.reason)
            self.fault = None
            return True
        except Exception as exc:  # noqa: BLE001
            return self._failed(f"{type(exc).__name__}: {exc}")

    def _read_input(self, signal: _DigitalInput) -> bool | None:
        if not signal.wired:
            return None
        try:
            if self.bus is None:
                self.fault = "not open"
                return None
            value, reason = signal.read(self.bus, self.timeout_ms)
            self.fault = reason or None
            return value
        except Exception as exc:  # noqa: BLE001
            self.fault = f"{type(exc).__name__}: {exc}"
            return None

    def read_fault(self) -> bool | None:
        return self._read_input(self.fault_in)

    def read_estop(self) -> bool | None:
        return self._read_input(self.estop_in)

    def read_monitor_volts(self) -> float | None:
        req = self.monitor_req
        if req is None:
            return None
        try:
            if self.bus is None:
                self.fault = "not open"
                return None
            if not self.bus.request(req, time.monotonic_ns() + self.timeout_ns,
                                    self.timeout_ms):
                self.fault = req.reason
                return None
            self.fault = None
            return self.monitor_scale.raw_to_volts(self.monitor_codec.decode(req.registers))
        except Exception as exc:  # noqa: BLE001
            self.fault = f"{type(exc).__name__}: {exc}"
            return None
