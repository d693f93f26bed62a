"""The plant behind Modbus TCP or Modbus RTU, answering as the rig's I/O modules would.

The register map is the client's own: the run config's ``[sensor]`` (driver "modbus") says
where and how the position transmitter publishes the position, ``[valve.modbus]`` where the
analog-output module takes the valve reference and, if wired, its enable, fault, e-stop,
monitor and watchdog. A HIL config therefore tests the very map the rig will use.

pymodbus's server (asyncio, the SimDevice datastore of pymodbus >= 3.13) answers requests;
an ``action`` hook reads the plant for every read of the position / monitor registers and
hands every write of the reference / enable to it. The plant steps in real time in its own
thread (:class:`ehss_rt.hil.core.RealTimePlant`).

RTU runs over a pty pair: the server holds the master and the controller opens the slave
path (the endpoint). pymodbus's serial server needs a path to open, so it gets the slave of a
second pty and a small thread copies bytes between the two masters as they come.

Options (see ``ehss-rt plant-server``): ``host``, ``port`` (TCP, 0 = any free port),
``unit`` (ignored: each device answers as the unit its side of the config names, so a
sensor and an output module can share one line as two units), ``received`` (a CSV path: one
line ``t_s,volts,enabled`` per write of the reference or the enable, flushed; volts relative
to the valve's centre, as the plant gets them; t_s on the plant's clock) and ``fault``
("KIND@T": from T s after ready, stop = the line is cut (requests have no effect and get no
answer; the module's watchdog, if armed, runs out), exception = every request answered with
exception 4, garbage = every answer corrupted (bad CRC on RTU, bad MBAP on TCP), exit = the
module loses power: its outputs fall to 0 V / off and the process exits (the client sees a
disconnect), burnout = the position reads the sensor's
first burnout code; and four that test a client's reply checks -- late = every answer
leaves 1.5 x the client's timeout after its request (the request itself takes effect at
once), trickle = every answer is sent byte by byte, spread over 2 x the timeout, wrong_fc =
a read is answered with a well-formed function-6 echo and a write with a function-4 read
reply, empty = a read is answered with a well-formed reply with byte count 0, replay = every read
is answered with the read answer this server sent before it, byte for byte, as a gateway
answering from a stale cache would: on the rig map (a read and a write per cycle) the
previous cycle's answer, two requests earlier, which RTU carries no transaction id to tell
by).

Function codes: 1-6, 15, 16 and 23 (read/write multiple registers: a coupler that takes
the valve reference and returns the position in one request, ``[valve.modbus] read_write``).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import math
import os
import select
import signal
import socket
import sys
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TextIO

from ehss_rt.config import ConfigError
from ehss_rt.drivers.crc16 import crc16_modbus
from ehss_rt.drivers.modbus_io import AnalogScale, LinearScale, RegisterCodec
from ehss_rt.hil.core import RealTimePlant

FAULT_KINDS = ("stop", "exception", "garbage", "exit", "burnout", "late", "trickle",
               "wrong_fc", "empty", "replay")
WIRE_KINDS = ("late", "trickle")  # shaped on the way out, by the bridge in front of the server

FC_READ = {1: "c", 2: "d", 3: "h", 4: "i", 23: "h"}
FC_WRITE = {5: "c", 15: "c", 6: "h", 16: "h", 23: "h"}
READ_REPLIES = (1, 2, 3, 4, 23)
ECHO_REPLIES = (5, 6, 15, 16)
BLOCKS = ("c", "d", "h", "i")  # pymodbus SimDevice's 4-block order
TABLE_BLOCK = {"input": "i", "holding": "h", "coil": "c", "discrete_input": "d"}


def parse_fault(text: str | None) -> tuple[str, float] | None:
    if not text:
        return None
    kind, sep, at = text.partition("@")
    try:
        # "signal": from SIGUSR1 on (see ModbusPlant.arm_on_signal)
        t = float("inf") if at == "signal" else (float(at) if sep else 0.0)
    except ValueError:
        raise ConfigError(f"--fault {text!r}: expected KIND@SECONDS") from None
    if kind not in FAULT_KINDS or t < 0.0:
        raise ConfigError(f"--fault {text!r}: KIND is one of {', '.join(FAULT_KINDS)}, "
                          f"T >= 0")
    return kind, t


@dataclass
class _Field:
    """A value the server computes on read, at ``address`` of one block."""

    block: str
    address: int
    count: int


class PlantModbus:
    """The register map of one run config, wired to a real-time plant."""

    def __init__(self, cfg: dict[str, Any], plant: RealTimePlant, options: dict[str, Any]
                 ) -> None:
        sensor, valve = cfg["sensor"], cfg["valve"]
        if sensor["driver"] != "modbus":
            raise ConfigError("plant-server modbus: sensor.driver must be 'modbus'")
        if valve["driver"] != "atos_dhzo" or valve["transport"] != "modbus":
            raise ConfigError("plant-server modbus: valve.driver must be 'atos_dhzo' with "
                              "transport 'modbus'")
        self.plant = plant
        ao = valve["modbus"]
        # RTU reads may ask for up to rotation_registers more than they need (the drivers'
        # reply matching): the registers after each field exist, as they must on the rig
        self.read_pad = 1 + max(sensor.get("rotation_registers", 0),
                                ao.get("rotation_registers", 0))
        self.sensor_unit: int = sensor["unit"]
        self.valve_unit: int = ao["unit"]
        # position
        self.pos_codec = RegisterCodec(sensor["format"], sensor["word_order"],
                                       sensor["byte_order"])
        if sensor["scaling"] == "two_point":
            self.pos_scale = LinearScale.two_point(sensor["raw_1"], sensor["position_1_m"],
                                                   sensor["raw_2"], sensor["position_2_m"])
        else:
            self.pos_scale = LinearScale(sensor["gain_m"], sensor["offset_m"])
        self.position = _Field(TABLE_BLOCK[sensor["table"]], sensor["address"],
                               self.pos_codec.count)
        self.burnout_codes = list(sensor["burnout_codes"])
        # auxiliary channels (ehss_rt.core.daq) on the sensor's unit: the plant's pressures,
        # spool and temperature, as the channel's transmitter and input would publish them
        self.aux: list[tuple[_Field, Callable[[], list[int]]]] = [
            self._aux_field(entry) for entry in sensor.get("aux", [])]
        # the valve reference, relative to centre, from the module's raw code
        unipolar = valve["reference"] == "unipolar"
        self.centre_v = 5.0 if unipolar else 0.0
        self.volts_per_command = 0.5 if unipolar else 1.0
        self.ao_address: int = ao["address"]
        self.ao_codec = RegisterCodec(ao["format"], "big", ao["byte_order"])
        self.ao_scale = AnalogScale(ao["volts_lo"], ao["volts_hi"], ao["raw_lo"], ao["raw_hi"],
                                    ao["invert"])
        en = ao["enable"]
        self.enable_kind: str = en["kind"]
        self.enable_address: int = en["address"]
        self.enable_on: int = en["on_value"]
        self.enable_active_low: bool = en["active_low"]
        mon = ao["monitor"]
        self.monitor = (_Field(TABLE_BLOCK[mon["table"]], mon["address"], 1)
                        if mon["table"] != "none" else None)
        self.monitor_codec = RegisterCodec(mon["format"])
        self.monitor_scale = AnalogScale(mon["volts_lo"], mon["volts_hi"], mon["raw_lo"],
                                         mon["raw_hi"])
        self.monitor_gain: float = valve["monitor_gain"]
        wd = ao["watchdog"]
        self.watchdog_address: int = wd["address"]
        self.watchdog_count_s: float = wd["count_ms"] * 1e-3
        self.watchdog_s = math.inf  # armed when the client writes the watchdog register
        self.watchdog_expired = False
        self.last_request = time.monotonic()
        self.read_answer = b""  # the last read answer, as sent correctly (fault "replay")
        # static inputs: the valve's fault output inactive, the e-stop chain closed
        self.static: dict[tuple[int, str, int], int | bool] = {}
        for name in ("fault", "estop"):
            sig = ao[name]
            if sig["kind"] != "none":
                block = TABLE_BLOCK[sig["kind"]]
                on = sig["active_low"]  # inactive level: 1 when active low
                value: int | bool = on if block in "cd" else (sig["mask"] if on else 0)
                self.static[(self.valve_unit, block, sig["address"])] = value
        self.command_v = 0.0
        self.enabled = self.enable_kind == "none"  # no enable line: the valve is always on
        self.fault: tuple[str, float] | None = parse_fault(options.get("fault"))
        if self.fault and self.fault[0] == "burnout" and not self.burnout_codes:
            raise ConfigError("--fault burnout: sensor.burnout_codes is empty")
        if self.fault and self.fault[1] == float("inf"):
            # The fault matrix injects at a known cycle of the loop by sending SIGUSR1.
            kind = self.fault[0]
            signal.signal(signal.SIGUSR1,
                          lambda signum, frame: setattr(self, "fault", (kind, float("-inf"))))
        self.t_ready = time.monotonic()
        self.rtu = False  # set by the entry point: garbage breaks the CRC on RTU
        timeout_s = max(sensor["timeout_ms"], ao["timeout_ms"]) * 1e-3
        self.late_s = 1.5 * timeout_s
        self.trickle_s = 2.0 * timeout_s
        self.received: TextIO | None = None
        if options.get("received"):
            self.received = open(options["received"], "a", buffering=1)  # noqa: SIM115
        self._check_layout()

    def _aux_field(self, entry: dict[str, Any]) -> tuple[_Field, Callable[[], list[int]]]:
        from ehss_rt.core.daq import AuxChannel, plant_value

        channel = AuxChannel(entry, 0)
        codec = RegisterCodec(entry["format"], entry["word_order"])
        lo_raw, hi_raw = -math.inf, math.inf
        if entry["input"] == "current":  # a transmitter saturates at 3.8 / 20.5 mA (NE43)
            per_ma = (entry["raw_hi"] - entry["raw_lo"]) / 16.0
            a, b = entry["raw_lo"] - 0.2 * per_ma, entry["raw_lo"] + 16.5 * per_ma
            lo_raw, hi_raw = min(a, b), max(a, b)

        def regs() -> list[int]:
            raw = channel.to_raw(self.plant.read(lambda sim: plant_value(sim, entry)))
            raw = lo_raw if raw < lo_raw else (hi_raw if raw > hi_raw else raw)
            return codec.encode(codec.clamp(raw))

        return _Field(TABLE_BLOCK[entry["table"]], entry["address"], codec.count), regs

    # -- layout -----------------------------------------------------------------------------

    def _fields(self) -> list[tuple[int, str, int, int]]:
        """(unit, block, address, count) of everything the clients may touch."""
        out = [(self.sensor_unit, self.position.block, self.position.address,
                self.position.count)]
        out += [(self.sensor_unit, f.block, f.address, f.count) for f, _ in self.aux]
        out.append((self.valve_unit, "h", self.ao_address, 1))
        if self.enable_kind != "none":
            out.append((self.valve_unit, "c" if self.enable_kind == "coil" else "h",
                        self.enable_address, 1))
        if self.monitor is not None:
            out.append((self.valve_unit, self.monitor.block, self.monitor.address, 1))
        if self.watchdog_address >= 0:
            out.append((self.valve_unit, "h", self.watchdog_address, 1))
        for (unit, block, address) in self.static:
            out.append((unit, block, address, 1))
        return out

    def _check_layout(self) -> None:
        seen: dict[tuple[int, str, int], int] = {}
        for i, (unit, block, address, count) in enumerate(self._fields()):
            for a in range(address, address + count):
                if seen.setdefault((unit, block, a), i) != i:
                    raise ConfigError(f"plant-server modbus: two signals share unit {unit} "
                                      f"{block} register {a}")

    def devices(self, sensor_status: tuple[str, int] | None = None) -> list[Any]:
        from pymodbus.simulator import DataType, SimData, SimDevice

        sizes: dict[int, dict[str, int]] = {}
        for unit, block, address, count in self._fields():
            per = sizes.setdefault(unit, dict.fromkeys(BLOCKS, 1))
            per[block] = max(per[block], address + count + self.read_pad)
        if sensor_status is not None:
            block, address = sensor_status
            per = sizes[self.sensor_unit]
            per[block] = max(per[block], address + 1 + self.read_pad)
        devices = []
        for unit, per in sizes.items():
            tables: list[list[Any]] = []
            for block in BLOCKS:
                n = per[block]
                if block in "cd":
                    bits = [False] * (-(-n // 16) * 16)
                    for (u, b, a), v in self.static.items():
                        if u == unit and b == block:
                            bits[a] = bool(v)
                    tables.append([SimData(0, values=bits, datatype=DataType.BITS)])
                else:
                    regs = [0] * n
                    for (u, b, a), v in self.static.items():
                        if u == unit and b == block:
                            regs[a] = int(v)
                    tables.append([SimData(0, values=regs, datatype=DataType.REGISTERS)])
            devices.append(SimDevice(unit, simdata=(tables[0], tables[1], tables[2], tables[3]),
                                     action=functools.partial(self.action, unit)))
        return devices

    # -- faults -----------------------------------------------------------------------------

    def fault_now(self) -> str:
        if self.fault is None:
            return ""
        kind, at = self.fault
        return kind if time.monotonic() - self.t_ready >= at else ""

    def trace_packet(self, sending: bool, data: bytes) -> bytes:
        """Every packet in and out of the server: the watchdog's heartbeat, and where stop /
        garbage act (on the bytes, as a broken module or line would)."""
        kind = self.fault_now()
        if not sending:
            if kind != "stop":  # a cut line: nothing reaches the module, its watchdog runs
                self.last_request = time.monotonic()
                self.watchdog_expired = False
            return data
        if kind == "stop":
            return b""
        if kind == "garbage" and data:
            if self.rtu:
                return data[:-1] + bytes([data[-1] ^ 0xFF])  # break the CRC
            return data[:2] + b"\xde\xad" + data[4:]  # MBAP protocol id must be 0
        if kind in ("wrong_fc", "empty") and data:
            return self._rewrite(kind, data)
        at = 1 if self.rtu else 7
        if len(data) > at and data[at] in READ_REPLIES:
            previous, self.read_answer = self.read_answer, data
            if kind == "replay":
                return previous
        return data

    def _rewrite(self, kind: str, data: bytes) -> bytes:
        """A well-formed reply that does not answer the request (framing kept valid)."""
        head, pdu = (data[:1], data[1:-2]) if self.rtu else (data[:7], data[7:])
        if len(pdu) < 2:
            return data
        fc = pdu[0]
        if kind == "empty":
            if fc not in READ_REPLIES:
                return data
            pdu = bytes((fc, 0))
        elif fc in READ_REPLIES:  # a write echo answering a read
            value = pdu[2:4] if len(pdu) >= 4 else b"\x00\x00"
            pdu = b"\x06\x00\x00" + value
        elif fc in ECHO_REPLIES:  # a read reply acknowledging a write
            pdu = b"\x04\x02" + pdu[3:5]
        else:
            return data
        if self.rtu:
            frame = head + pdu
            crc = crc16_modbus(frame)
            return frame + bytes((crc & 0xFF, crc >> 8))
        return head[:4] + (len(pdu) + 1).to_bytes(2, "big") + head[6:7] + pdu

    def shape(self, data: bytes) -> list[tuple[float, bytes]]:
        """The wire faults: (seconds after the chunk arrived, bytes) for an outgoing chunk."""
        kind = self.fault_now()
        if kind == "late":
            return [(self.late_s, data)]
        if kind == "trickle" and data:
            gap = self.trickle_s / len(data)
            return [((i + 1) * gap, data[i:i + 1]) for i in range(len(data))]
        return [(0.0, data)]

    # -- the plant behind the registers -------------------------------------------------------

    def _log(self) -> None:
        if self.received is not None:
            with self.plant.lock:
                t = self.plant.sim.t_s
            self.received.write(f"{t:.6f},{self.command_v:.6f},{int(self.enabled)}\n")

    def _position_regs(self) -> list[int]:
        if self.fault_now() == "burnout":
            raw: float = self.burnout_codes[0]
        else:
            raw = self.pos_scale.to_raw(self.plant.position_m())
        return self.pos_codec.encode(self.pos_codec.clamp(raw))

    def _monitor_regs(self) -> list[int]:
        u = self.command_v if self.enabled else 0.0
        volts = self.centre_v + self.monitor_gain * self.volts_per_command * u
        return self.monitor_codec.encode(self.monitor_scale.volts_to_raw(volts))

    def _write(self, unit: int, block: str, address: int, values: list[Any]) -> None:
        if unit != self.valve_unit:
            return
        end = address + len(values)
        changed = False
        if block == "h" and address <= self.ao_address < end:
            word = int(values[self.ao_address - address])
            raw = self.ao_codec.decode([word])
            phys = self.ao_scale.raw_to_volts(raw)
            self.command_v = (phys - self.centre_v) / self.volts_per_command
            changed = True
        if self.enable_kind != "none" and address <= self.enable_address < end:
            v = values[self.enable_address - address]
            if self.enable_kind == "coil" and block == "c":
                self.enabled = bool(v) != self.enable_active_low
                changed = True
            elif self.enable_kind == "holding" and block == "h":
                self.enabled = int(v) == self.enable_on
                changed = True
        if block == "h" and address <= self.watchdog_address < end:
            counts = int(values[self.watchdog_address - address])
            self.watchdog_s = counts * self.watchdog_count_s if counts else math.inf
        if changed:
            self._apply()

    def _apply(self) -> None:
        self.plant.set_command(self.command_v)
        self.plant.set_enabled(self.enabled)
        self._log()

    def watchdog_poll(self) -> None:
        """The module's communication watchdog: silence for its time -> outputs safe."""
        if self.watchdog_expired or time.monotonic() - self.last_request < self.watchdog_s:
            return
        self.watchdog_expired = True
        self.command_v = 0.0
        if self.enable_kind != "none":
            self.enabled = False
        self._apply()

    def power_loss(self) -> None:
        """The module dies: its outputs fall to 0 V and off (as a real one's do unpowered)."""
        self.command_v = 0.0
        if self.enable_kind != "none":
            self.enabled = False
        self._apply()
        if self.received is not None:
            self.received.flush()

    async def action(self, unit: int, function_code: int, start_address: int, address: int,
                     count: int, registers: list[int], set_values: list[Any] | None
                     ) -> Any:
        from pymodbus.constants import ExcCodes

        kind = self.fault_now()
        if kind == "exception":
            return ExcCodes.DEVICE_FAILURE
        if kind == "stop":
            return None  # the request never arrived (trace_packet drops the answer too)
        if set_values is not None and function_code in FC_WRITE:
            self._write(unit, FC_WRITE[function_code], address, list(set_values))
            return None
        block = FC_READ.get(function_code)
        if block is None or block in "cd":
            return None  # bits are static here (fault inactive, e-stop closed)
        fields: list[tuple[_Field, Any]] = []
        if unit == self.sensor_unit:
            fields.append((self.position, self._position_regs))
            fields += self.aux
        if unit == self.valve_unit and self.monitor is not None:
            fields.append((self.monitor, self._monitor_regs))
        for fld, make in fields:
            if fld.block == block and address < fld.address + fld.count and \
                    fld.address < address + count:
                regs = make()
                base = fld.address - start_address
                registers[base:base + len(regs)] = regs
        return None


# --------------------------------------------------------------------------------------------
# The pty pair for RTU
# --------------------------------------------------------------------------------------------


Shape = Callable[[bytes], list[tuple[float, bytes]]]


class _Bridge:
    """Copies bytes between the controller and the pymodbus server in a thread; what the
    server sends may be shaped on the way (``shape``: pieces and when they leave, after the
    chunk arrived, each never before the previous one) -- the late and trickle faults."""

    def __init__(self, shape: Shape | None) -> None:
        self.shape = shape
        self.peer: dict[int, int] = {}  # fd -> the fd its bytes go to
        self.from_server: set[int] = set()
        self.pending: list[tuple[float, int, bytes]] = []  # (when, to fd, bytes), in order
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="modbus-bridge", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def pair(self, controller: int, server: int) -> None:
        self.peer[controller] = server
        self.peer[server] = controller
        self.from_server.add(server)

    def unpair(self, fd: int) -> None:
        other = self.peer.pop(fd, None)
        if other is not None:
            self.peer.pop(other, None)
        self.from_server.discard(fd)
        self.from_server.discard(other if other is not None else -1)

    def _listeners(self) -> list[int]:
        return []

    def _accept(self, fd: int) -> None:
        pass

    def _closed(self, fd: int) -> None:
        pass

    def _forward(self, fd: int, data: bytes) -> None:
        to = self.peer[fd]
        if fd not in self.from_server or self.shape is None:
            os.write(to, data)
            return
        now = time.monotonic()
        last = self.pending[-1][0] if self.pending else now
        for offset, piece in self.shape(data):
            last = max(now + offset, last)
            self.pending.append((last, to, piece))

    def _flush(self) -> float:
        """Send what is due; the time to the next piece (at most 0.1 s)."""
        now = time.monotonic()
        while self.pending and self.pending[0][0] <= now:
            _, to, piece = self.pending.pop(0)
            with contextlib.suppress(OSError):
                os.write(to, piece)
        return min(0.1, self.pending[0][0] - now) if self.pending else 0.1

    def _run(self) -> None:
        while not self._stop.is_set():
            wait = self._flush()
            try:
                fds = [*self._listeners(), *self.peer]
                ready, _, _ = select.select(fds, [], [], max(0.0, wait))
                for fd in ready:
                    if fd in self._listeners():
                        self._accept(fd)
                        continue
                    if fd not in self.peer:
                        continue
                    data = os.read(fd, 4096)
                    if data:
                        self._forward(fd, data)
                    else:
                        self._closed(fd)
            except OSError:
                if self._stop.is_set():
                    return
                time.sleep(0.001)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


class PtyBridge(_Bridge):
    """Controller <-> pty A master ==copy== pty B master <-> pymodbus serial server."""

    def __init__(self, shape: Shape | None = None) -> None:
        super().__init__(shape)
        self.master_a, self.slave_a = os.openpty()
        self.master_b, self.slave_b = os.openpty()
        for fd in (self.slave_a, self.slave_b):
            tty.setraw(fd)  # no echo, no line editing: bytes pass as they are
        self.endpoint = os.ttyname(self.slave_a)
        self.server_port = os.ttyname(self.slave_b)
        self.pair(self.master_a, self.master_b)

    def _closed(self, fd: int) -> None:
        time.sleep(0.001)  # a pty master reads EOF while its slave is closed: wait for it

    def close(self) -> None:
        super().close()
        for fd in (self.master_a, self.slave_a, self.master_b, self.slave_b):
            with contextlib.suppress(OSError):
                os.close(fd)


class TcpBridge(_Bridge):
    """Controller <-> this listening socket ==copy== the pymodbus TCP server (only in front
    of a server with a wire fault: late or trickled answers)."""

    def __init__(self, host: str, port: int, shape: Shape) -> None:
        super().__init__(shape)
        self.listener = socket.create_server((host, port))
        self.host, self.port = self.listener.getsockname()[:2]
        self.server_address: tuple[str, int] = ("127.0.0.1", 0)
        self.socks: dict[int, socket.socket] = {}

    def _listeners(self) -> list[int]:
        return [self.listener.fileno()]

    def _accept(self, fd: int) -> None:
        conn, _ = self.listener.accept()
        upstream = socket.create_connection(self.server_address, timeout=5.0)
        for sock in (conn, upstream):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.socks[sock.fileno()] = sock
        self.pair(conn.fileno(), upstream.fileno())

    def _closed(self, fd: int) -> None:
        other = self.peer.get(fd)
        self.unpair(fd)
        for f in (fd, other):
            sock = self.socks.pop(f, None) if f is not None else None
            if sock is not None:
                sock.close()

    def close(self) -> None:
        super().close()
        for sock in (*self.socks.values(), self.listener):
            with contextlib.suppress(OSError):
                sock.close()


# --------------------------------------------------------------------------------------------
# Entry points (ehss_rt.hil.PROTOCOLS)
# --------------------------------------------------------------------------------------------


def _sensor_status(cfg: dict[str, Any]) -> tuple[str, int] | None:
    st = cfg["sensor"]["status"]
    return None if st["table"] == "none" else (TABLE_BLOCK[st["table"]], st["address"])


PLANT_RATE_MIN_HZ = 1000.0
SERVER_FIFO_PRIORITY = 70  # below the control loop's default 80: the loop preempts its plant
SERVER_NICE = -10


def _prefer_the_server(rtu: bool) -> None:
    """An I/O module answers in bounded time; a server process queued behind whatever else
    the host runs does not, and its late answers show up as the controller's overruns and
    timeouts. TCP: SCHED_FIFO below the loop. RTU: only a higher CFS weight -- pty data is
    moved by a kworker, and an RT server (with an RT loop) starves it: answers stall for
    tens of ms. Either quietly does without when not allowed."""
    with contextlib.suppress(OSError, AttributeError):
        if rtu:
            os.setpriority(os.PRIO_PROCESS, 0, SERVER_NICE)
        else:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(SERVER_FIFO_PRIORITY))


def serve_tcp(cfg: dict[str, Any], options: dict[str, Any]) -> int:
    return asyncio.run(_serve(cfg, options, rtu=False))


def serve_rtu(cfg: dict[str, Any], options: dict[str, Any]) -> int:
    return asyncio.run(_serve(cfg, options, rtu=True))


async def _serve(cfg: dict[str, Any], options: dict[str, Any], rtu: bool) -> int:
    from pymodbus.server import ModbusSerialServer, ModbusTcpServer

    # The rig's plant is continuous whatever the controller's rate: step it at least at 1 kHz.
    plant = RealTimePlant(cfg, rate_hz=max(cfg["loop"]["rate_hz"], PLANT_RATE_MIN_HZ))
    registers = PlantModbus(cfg, plant, options)
    registers.rtu = rtu
    devices = registers.devices(_sensor_status(cfg))
    bridge: PtyBridge | TcpBridge | None = None
    server: Any
    wire_fault = registers.fault is not None and registers.fault[0] in WIRE_KINDS
    shape = registers.shape if wire_fault else None
    host, port = options.get("host") or "127.0.0.1", int(options.get("port") or 0)
    if rtu:
        bridge = PtyBridge(shape)
        ao = cfg["valve"]["modbus"]
        server = ModbusSerialServer(devices, port=bridge.server_port,
                                    baudrate=ao["baudrate"], bytesize=ao["bytesize"],
                                    parity=ao["parity"], stopbits=ao["stopbits"],
                                    trace_packet=registers.trace_packet)
    else:
        if shape is not None:
            bridge = TcpBridge(host, port, shape)
            host, port = "127.0.0.1", 0
        server = ModbusTcpServer(devices, address=(host, port),
                                 trace_packet=registers.trace_packet)
    _prefer_the_server(rtu)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    plant.start()
    if registers.enabled:
        plant.set_enabled(True)
    try:
        await server.serve_forever(background=True)
        if rtu:
            assert isinstance(bridge, PtyBridge)
            bridge.start()
            endpoint = bridge.endpoint
        else:
            host, port = server.transport.sockets[0].getsockname()[:2]
            endpoint = f"{host}:{port}"
            if isinstance(bridge, TcpBridge):
                bridge.server_address = (host, port)
                bridge.start()
                endpoint = f"{bridge.host}:{bridge.port}"
        registers.t_ready = time.monotonic()
        print(json.dumps({"ready": True, "protocol": "modbus-rtu" if rtu else "modbus-tcp",
                          "endpoint": endpoint}), flush=True)
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=0.01)
            registers.watchdog_poll()
            if registers.fault_now() == "exit":  # read each time: SIGUSR1 may arm it
                registers.power_loss()
                sys.stdout.flush()
                os._exit(0)  # no goodbye: the client must see the line drop
    finally:
        with contextlib.suppress(Exception):
            await server.shutdown()
        plant.stop()
        if bridge is not None:
            bridge.close()
        if registers.received is not None:
            registers.received.close()
    return 0
