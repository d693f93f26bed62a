"""Modbus TCP / RTU I/O: a position transmitter and an analog-output module (pymodbus, sync).

Two layers, kept apart so the first can be tested without any I/O:

* pure codecs: :class:`RegisterCodec` (INT16 / UINT16 / INT32 / UINT32 / FLOAT32, word and
  byte order), :class:`LinearScale` (raw <-> engineering units), :class:`AnalogScale`
  (volts <-> a DAC's raw code) and :func:`crc16`;
* drivers: :class:`ModbusPositionSensor` (a ``[sensor]`` driver) and
  :class:`ModbusAnalogOutput` (a valve transport, ``[valve.modbus]``; see
  ``drivers.atos_dhzo.AnalogOutputTransport``).

Every request has an explicit timeout and is sent once (``retries=0``): a retry would hide a
failing link and stretch the cycle by whole timeouts. A failed request -- Modbus exception
response, timeout, CRC error, disconnect -- becomes a FAULT sample or a transport fault with
the cause as its reason; nothing in the cycle raises. After a disconnect nothing reconnects
inside the cycle either (a connect can block for the whole timeout); ``open()`` does that.

pymodbus is imported in ``open()``, so loading a config that names another transport never
imports it.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from collections.abc import Sequence
from typing import Any, ClassVar

from ehss_rt.drivers.base import OK, Driver, PositionSample

from ehss_rt.schema import ConfigError, Key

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


def crc16(data: bytes) -> int:
    """Modbus RTU CRC-16 (poly 0xA001 reflected, init 0xFFFF); sent low byte first."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def rtu_frame_ok(frame: bytes) -> bool:
    return len(frame) >= 4 and crc16(frame[:-2]) == int.from_bytes(frame[-2:], "little")


EXCEPTION_NAMES = {
    1: "illegal function", 2: "illegal data address", 3: "illegal data value",
    4: "server device failure", 5: "acknowledge", 6: "server device busy",
    8: "memory parity error", 10: "gateway path unavailable",
    11: "gateway target failed to respond",
}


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
    "timeout_ms": Key(float, 20.0, "response timeout per request; no retries", "ms",
                      min=0.5, max=10000.0),
    "baudrate": Key(int, 115200, "RTU bit rate", "bit/s", min=300, max=4_000_000),
    "parity": Key(str, "N", "RTU parity", choices=("N", "E", "O")),
    "stopbits": Key(int, 1, "RTU stop bits", choices=(1, 2)),
    "bytesize": Key(int, 8, "RTU data bits", choices=(7, 8)),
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
# The shared client
# --------------------------------------------------------------------------------------------


class ModbusBus:
    """One pymodbus sync client per endpoint, shared by every driver that names it.

    A serial port can be opened once (pymodbus locks it), and an RS-485 line has one master
    polling every device on it; many TCP modules also limit their connections. So the sensor
    and the output module on the same endpoint share one client; each keeps its own unit id.
    """

    _buses: ClassVar[dict[tuple[str, str], ModbusBus]] = {}

    def __init__(self, conn: dict[str, Any]) -> None:
        self.conn = dict(conn)
        self.mode: str = conn["mode"]
        self.endpoint: str = conn["endpoint"]
        self.timeout_s = conn["timeout_ms"] * 1e-3
        self.users = 0
        self.client: Any = None
        self.rx: bytes = b""  # what arrived for the request under way (see classify)
        self.exc_types: tuple[type[BaseException], ...] = ()
        self.conn_exc: type[BaseException] = ConnectionError
        self.io_exc: type[BaseException] = OSError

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
            bus.close()
            bus._connect()
        bus.users += 1
        return bus

    def release(self) -> None:
        self.users -= 1
        if self.users <= 0:
            self.users = 0
            self.close()
            ModbusBus._buses.pop((self.mode, self.endpoint), None)

    def _trace(self, sending: bool, data: bytes) -> bytes:
        # pymodbus hands every packet out and every received buffer in through here; keeping a
        # reference (no copy) lets a timeout say whether bytes did arrive (a CRC error or
        # garbage) or nothing did (a real timeout).
        self.rx = b"" if sending else data
        return data

    def _connect(self) -> None:
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient
        from pymodbus.exceptions import ConnectionException, ModbusIOException

        self.conn_exc, self.io_exc = ConnectionException, ModbusIOException
        pm_log = logging.getLogger("pymodbus.logging")
        if pm_log.level == logging.NOTSET:
            # Each failure is already reported in a sample's or fault's reason; pymodbus's own
            # error line would be a write to stderr inside the cycle.
            pm_log.setLevel(logging.CRITICAL)
        host, port = parse_endpoint(self.mode, self.endpoint)
        client: Any
        if self.mode == "tcp":
            client = ModbusTcpClient(host, port=port, timeout=self.timeout_s, retries=0,
                                     trace_packet=self._trace)
        else:
            c = self.conn
            client = ModbusSerialClient(host, baudrate=c["baudrate"], bytesize=c["bytesize"],
                                        parity=c["parity"], stopbits=c["stopbits"],
                                        timeout=self.timeout_s, retries=0,
                                        trace_packet=self._trace)
        if not client.connect():
            client.close()
            raise ConnectionError(f"Modbus {self.mode.upper()} {self.endpoint}: cannot connect")
        if self.mode == "tcp" and client.socket is not None:
            # One small request, one small answer: never let Nagle hold a request back.
            client.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client = client

    @property
    def connected(self) -> bool:
        return self.client is not None and self.client.connected

    def close(self) -> None:
        if self.client is not None:
            try:
                self.client.close()
            except Exception:  # noqa: BLE001 - closing must not raise
                pass
            self.client = None

    def classify(self, exc: BaseException) -> str:
        """A one-line cause for a failed request."""
        if isinstance(exc, self.conn_exc) or isinstance(exc, ConnectionError):
            return f"disconnected ({self.mode.upper()} {self.endpoint})"
        if isinstance(exc, self.io_exc):
            text = str(exc)
            if "No response" in text or "no response" in text:
                rx = self.rx
                if rx:
                    if self.mode == "rtu":
                        kind = "CRC error" if len(rx) >= 4 and not rtu_frame_ok(rx) else (
                            "malformed frame")
                        return f"bad response: {kind} ({len(rx)} bytes)"
                    return f"bad response: malformed frame ({len(rx)} bytes)"
                if not self.connected:
                    return f"disconnected ({self.mode.upper()} {self.endpoint})"
                return f"timeout: no response within {self.timeout_s * 1e3:g} ms"
            return f"bad response: {text}"
        if isinstance(exc, OSError):
            return f"disconnected ({exc.__class__.__name__}: {exc})"
        return f"{exc.__class__.__name__}: {exc}"

    def request(self, fn_name: str, address: int, unit: int, **kw: Any) -> tuple[Any, str]:
        """(response, "") or (None, reason). Never raises; never reconnects."""
        client = self.client
        if client is None or not client.connected:
            return None, f"disconnected ({self.mode.upper()} {self.endpoint})"
        self.rx = b""
        try:
            rr = getattr(client, fn_name)(address, device_id=unit, **kw)
        except Exception as exc:  # noqa: BLE001 - the cycle must not raise
            return None, self.classify(exc)
        if rr.isError():
            code = getattr(rr, "exception_code", 0)
            return None, (f"modbus exception {code} "
                          f"({EXCEPTION_NAMES.get(code, 'unknown')}) from unit {unit}")
        return rr, ""


class _DigitalInput:
    """One boolean signal: a discrete input, a coil, or bits of a register."""

    __slots__ = ("kind", "address", "mask", "active_low", "_fn", "_bits")

    FUNCTIONS: ClassVar[dict[str, tuple[str, bool]]] = {
        "discrete_input": ("read_discrete_inputs", True),
        "coil": ("read_coils", True),
        "input": ("read_input_registers", False),
        "holding": ("read_holding_registers", False),
    }

    def __init__(self, options: dict[str, Any]) -> None:
        self.kind = options["kind"]
        self.address = options["address"]
        self.mask = options["mask"]
        self.active_low = options["active_low"]
        self._fn, self._bits = self.FUNCTIONS.get(self.kind, ("", False))

    @property
    def wired(self) -> bool:
        return self.kind != "none"

    def read(self, bus: ModbusBus, unit: int) -> tuple[bool | None, str]:
        rr, reason = bus.request(self._fn, self.address, unit, count=1)
        if rr is None:
            return None, reason
        raw = bool(rr.bits[0]) if self._bits else bool(rr.registers[0] & self.mask)
        return raw != self.active_low, ""


# --------------------------------------------------------------------------------------------
# Position sensor
# --------------------------------------------------------------------------------------------


class ModbusPositionSensor(Driver):
    """A linear position transmitter (or an analog-input module reading one) over Modbus.

    Each ``read()`` is one request (two when the status register is not next to the value):
    the position registers, decoded, checked against the burnout codes and the valid raw
    range, scaled to metres. ``stamp_ns`` is the midpoint of request and answer.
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
        "status": {
            "table": Key(str, "none", "module / channel status register (none: no status)",
                         choices=("none", *REGISTER_TABLES)),
            "address": Key(int, 0, "0-based address of the status register", min=0,
                           max=65535),
            "fault_mask": Key(int, 0xFFFF, "status bits that mean the value is bad", min=1,
                              max=0xFFFF),
        },
    }

    # A status register at most this many registers away is read in the same request.
    SPAN_MAX = 16

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.options = options
        self.conn = {k: options[k] for k in CONNECTION}
        self.unit: int = options["unit"]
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
        self.read_fn = f"read_{options['table']}_registers"
        st = options["status"]
        self.status_mask: int = st["fault_mask"]
        self.status_fn = ""  # a separate request for the status, when it is not adjacent
        self.status_offset = -1  # its index in the position response, when it is
        self.first = options["address"]
        self.count = self.codec.count
        if st["table"] != "none":
            lo_addr = min(self.first, st["address"])
            hi_addr = max(self.first + self.codec.count, st["address"] + 1)
            if st["table"] == options["table"] and hi_addr - lo_addr <= self.SPAN_MAX:
                self.first, self.count = lo_addr, hi_addr - lo_addr
                self.status_offset = st["address"] - lo_addr
            else:
                self.status_fn = f"read_{st['table']}_registers"
        self.value_offset = options["address"] - self.first
        self.status_address: int = st["address"]
        self.sample = PositionSample()
        self.bus: ModbusBus | None = None
        self.last_raw: int | float = 0

    def open(self) -> None:
        if self.bus is None:
            self.bus = ModbusBus.acquire(self.conn)

    def close(self) -> None:
        if self.bus is not None:
            self.bus.release()
            self.bus = None

    def read(self) -> PositionSample:
        sample = self.sample
        bus = self.bus
        if bus is None:
            sample.fault("not open")
            return sample
        sent = time.monotonic_ns()
        rr, reason = bus.request(self.read_fn, self.first, self.unit, count=self.count)
        if rr is None:
            sample.fault(reason)
            return sample
        # The module took the value while the request was in flight: the midpoint is the best
        # estimate of when, and halves the jitter a receive-time stamp would carry.
        stamp = (sent + time.monotonic_ns()) // 2
        regs = rr.registers
        if len(regs) < self.count:
            sample.fault(f"bad response: {len(regs)} registers, expected {self.count}")
            return sample
        if self.status_offset >= 0:
            status = regs[self.status_offset]
            if status & self.status_mask:
                sample.fault(f"module status 0x{status:04X}")
                return sample
        elif self.status_fn:
            st, reason = bus.request(self.status_fn, self.status_address, self.unit, count=1)
            if st is None:
                sample.fault(reason)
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
        sample.age_ns = time.monotonic_ns() - stamp
        return sample


# --------------------------------------------------------------------------------------------
# Analog output module (a valve transport)
# --------------------------------------------------------------------------------------------


class ModbusAnalogOutput(Driver):
    """An analog output channel of a Modbus I/O module, plus the valve's digital lines.

    The reference goes to a holding register as a raw DAC code (``raw_lo..raw_hi`` for
    ``volts_lo..volts_hi``). Optional, each its own sub-table: an enable output (coil or
    holding register), the valve's fault output and an external e-stop (discrete input, coil
    or register bits), the valve's monitor output (an analog input), and the module's own
    communication watchdog, armed in ``open()``.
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
        self.write_multiple: bool = options["write_multiple"]
        en = options["enable"]
        self.enable_kind: str = en["kind"]
        self.enable_address: int = en["address"]
        self.enable_values = (en["off_value"], en["on_value"])
        self.enable_active_low: bool = en["active_low"]
        self.fault_in = _DigitalInput(options["fault"])
        self.estop_in = _DigitalInput(options["estop"])
        self.monitor_table: str = mon["table"]
        self.monitor_fn = f"read_{mon['table']}_registers"
        self.monitor_address: int = mon["address"]
        self.watchdog = options["watchdog"]
        self.fault: str | None = None
        self.bus: ModbusBus | None = None
        self.last_raw = 0

    def open(self) -> None:
        if self.bus is not None:
            return
        self.bus = ModbusBus.acquire(self.conn)
        wd = self.watchdog
        if wd["address"] >= 0:
            value = max(1, math.ceil(wd["timeout_ms"] / wd["count_ms"]))
            rr, reason = self.bus.request("write_register", wd["address"], self.unit,
                                          value=min(value, 0xFFFF))
            if rr is None:
                self.close()
                raise ConnectionError(f"valve.modbus: arming the module watchdog failed: "
                                      f"{reason}")

    def close(self) -> None:
        if self.bus is not None:
            self.bus.release()
            self.bus = None

    def write_volts(self, volts: float) -> bool:
        bus = self.bus
        if bus is None:
            self.fault = "not open"
            return False
        raw = self.scale.volts_to_raw(volts)
        self.last_raw = raw
        word = self.codec.encode(raw)[0]
        if self.write_multiple:
            rr, reason = bus.request("write_registers", self.address, self.unit, values=[word])
        else:
            rr, reason = bus.request("write_register", self.address, self.unit, value=word)
        if rr is None:
            self.fault = reason
            return False
        self.fault = None
        return True

    def set_enable(self, on: bool) -> bool:
        if self.enable_kind == "none":
            return True
        bus = self.bus
        if bus is None:
            self.fault = "not open"
            return False
        if self.enable_kind == "coil":
            rr, reason = bus.request("write_coil", self.enable_address, self.unit,
                                     value=on != self.enable_active_low)
        else:
            rr, reason = bus.request("write_register", self.enable_address, self.unit,
                                     value=self.enable_values[1 if on else 0])
        if rr is None:
            self.fault = reason
            return False
        self.fault = None
        return True

    def _read_input(self, signal: _DigitalInput) -> bool | None:
        if not signal.wired:
            return None
        if self.bus is None:
            self.fault = "not open"
            return None
        value, reason = signal.read(self.bus, self.unit)
        self.fault = reason or None
        return value

    def read_fault(self) -> bool | None:
        return self._read_input(self.fault_in)

    def read_estop(self) -> bool | None:
        return self._read_input(self.estop_in)

    def read_monitor_volts(self) -> float | None:
        if self.monitor_table == "none":
            return None
        if self.bus is None:
            self.fault = "not open"
            return None
        rr, reason = self.bus.request(self.monitor_fn, self.monitor_address, self.unit, count=1)
        if rr is None:
            self.fault = reason
            return None
        self.fault = None
        return self.monitor_scale.raw_to_volts(self.monitor_codec.decode(rr.registers))
