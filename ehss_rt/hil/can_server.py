"""The plant behind a CAN bus, reached through an emulated SLCAN adapter on a pty.

The controller opens the pty with python-can's own ``slcan`` interface, so its whole CAN stack
runs across the process boundary. This server is, at once:

* the adapter: the Lawicel/SLCAN ASCII protocol (``S<n>``, ``s``, ``O``, ``L``, ``C``, ``V``,
  ``v``, ``N``, ``F``, ``Z``; ``t``/``T``/``r``/``R`` frames, each acknowledged ``z``/``Z``),
  answering ``\\a`` (BEL) to what a real adapter refuses, e.g. a frame while the channel is
  closed or a bit rate change while it is open;
* the position transmitter (node ``[sensor] node_id``): boot-up, then pre-operational
  heartbeats; after NMT start, the position TPDO on its event timer or after each SYNC;
* the analog-output module (node ``[valve.can] node_id``): the reference RPDO (and enable byte
  or enable PDO) set the plant's command; optional fault and monitor TPDOs; the RPDO deadline
  watchdog (0x1400:05, armed by SDO) centres and disables the valve when RPDOs stop.

Both nodes answer expedited SDO downloads. Faults (``options["fault"] = "KIND@T"``, T in
seconds from the ready line): ``exit`` (the adapter is unplugged: the pty closes), ``stop``
(the adapter goes silent: no frames, no answers), ``heartbeat_lost`` (the transmitter stops its
heartbeat, PDOs continue), ``node_reset`` (the transmitter resets: a boot-up message, then
pre-operational -- heartbeats 0x7F, no PDOs), ``foreign_frames`` (beside each position PDO the
bus carries an extended (29-bit) frame and a remote frame with the PDO's id, the extended one
with all data bytes 0xFF: neither is the transmitter's position).
"""

from __future__ import annotations

import random
import time
from typing import Any

from ehss_rt.config import _validate
from ehss_rt.drivers import can_bus as cb
from ehss_rt.drivers.can_aout import CanAnalogOutput
from ehss_rt.drivers.can_position import CanPositionSensor, encode_position
from ehss_rt.hil.core import RealTimePlant
from ehss_rt.hil.pty_server import CAN_FAULTS, Fault, ReceivedLog, serve_device

OK = b"\r"
BEL = b"\a"
BITRATES = {"0": 10000, "1": 20000, "2": 50000, "3": 100000, "4": 125000, "5": 250000,
            "6": 500000, "7": 750000, "8": 1000000, "9": 83300}


def slcan_frame(can_id: int, data: bytes | bytearray) -> bytes:
    return f"t{can_id:03X}{len(data)}{bytes(data).hex().upper()}\r".encode()


class Node:
    """A CANopen slave's NMT state, heartbeat and object dictionary (what SDO can set)."""

    def __init__(self, node_id: int, heartbeat_ms: int) -> None:
        self.id = node_id
        self.state = cb.PRE_OPERATIONAL
        self.od: dict[tuple[int, int], int] = {(0x1017, 0): heartbeat_ms}
        self.next_hb = 0.0

    @property
    def heartbeat_s(self) -> float:
        return self.od.get((0x1017, 0), 0) * 1e-3

    def nmt(self, command: int) -> bool:
        """Apply an NMT command; True when the node resets (and must send a boot-up)."""
        if command == cb.NMT_START:
            self.state = cb.OPERATIONAL
        elif command == cb.NMT_STOP:
            self.state = cb.STOPPED
        elif command == cb.NMT_PREOP:
            self.state = cb.PRE_OPERATIONAL
        elif command in (cb.NMT_RESET_NODE, cb.NMT_RESET_COMM):
            self.state = cb.PRE_OPERATIONAL
            return True
        return False


class CanRig:
    """Adapter + transmitter + AO module; bytes in from the pty, bytes out, due times."""

    def __init__(self, cfg: dict[str, Any], plant: RealTimePlant, fault: Fault,
                 log: ReceivedLog, t0: float) -> None:
        self.plant = plant
        self.fault = fault
        self.log = log
        self.t0 = t0
        s = cfg["sensor"] if cfg["sensor"].get("driver") == "can" else \
            _validate(CanPositionSensor.OPTIONS, {}, "sensor")
        valve = cfg["valve"]
        a = valve["can"] if valve.get("driver") == "atos_dhzo" and \
            valve.get("transport") == "can" else _validate(CanAnalogOutput.OPTIONS, {}, "can")
        self.s = s
        self.a = a
        self.sensor = Node(s["node_id"], s["heartbeat_period_ms"])
        self.sensor.od[(0x1800, 2)] = 1 if s["transmission"] == "sync" else 254
        self.sensor.od[(0x1800, 5)] = s["event_timer_ms"]
        self.ao = Node(a["node_id"], s["heartbeat_period_ms"])
        self.nodes = {self.sensor.id: self.sensor, self.ao.id: self.ao}
        self.pdo_id = s["pdo_cob_id"] or cb.TPDO1 + self.sensor.id
        self.pos_dlc = max(s["byte_offset"] + s["size"], 4)
        self.ao_id = a["ao_cob_id"] or cb.RPDO1 + self.ao.id
        self.en_id = a["enable_cob_id"] or cb.RPDO2 + self.ao.id
        self.noise = s["hil_noise_counts"]
        self.rng = random.Random(cfg["plant"]["seed"])
        self.channel_open = False
        self.bitrate = 0
        self.rx = bytearray()
        self.out = bytearray()
        self.next_pdo = 0.0
        self.next_inputs = 0.0
        self.enabled = False
        self.command_v = 0.0
        self.monitor_v = 0.0
        self.monitor_t = 0.0
        self.last_rpdo = 0.0
        self.watchdog_tripped = False
        self.tau = max(cfg["plant"]["tau_s"], 1e-4)
        self.reset_done = False
        self.frames_in = 0
        self.frames_out = 0

    def _t(self, now: float) -> float:
        return now - self.t0

    def silent(self, now: float) -> bool:
        return self.fault.active("stop", self._t(now))

    # -- to the bus (i.e. to the controller through the adapter) ---------------------------------

    def send(self, can_id: int, data: bytes | bytearray) -> None:
        if self.channel_open:  # a closed adapter channel receives nothing from the bus
            self.out += slcan_frame(can_id, data)
            self.frames_out += 1

    def _position_pdo(self) -> None:
        s = self.s
        counts = round((self.plant.position_m() - s["offset_m"]) / s["scale_m_per_count"])
        if self.noise:
            counts += self.rng.randint(-self.noise, self.noise)
        size = s["size"]
        if s["signed"]:
            lim = 1 << (8 * size - 1)
            counts = max(-lim, min(lim - 1, counts))
        else:
            counts = max(0, min((1 << (8 * size)) - 1, counts))
        self.send(self.pdo_id, encode_position(counts, size, s["signed"], s["byte_order"],
                                               s["byte_offset"], self.pos_dlc))
        if self.channel_open and self.fault.active("foreign_frames", self._t(time.monotonic())):
            dlc = self.pos_dlc
            self.out += f"T{self.pdo_id:08X}{dlc}{'FF' * dlc}\r".encode()  # extended
            self.out += f"r{self.pdo_id:03X}{dlc}\r".encode()  # remote
            self.frames_out += 2

    def due(self, now: float) -> float:
        nxt = now + 0.05
        for node in self.nodes.values():
            if node.heartbeat_s:
                nxt = min(nxt, node.next_hb)
        if self.sensor.state == cb.OPERATIONAL and self.sensor.od[(0x1800, 2)] >= 254:
            nxt = min(nxt, self.next_pdo)
        if self.a["fault_cob_id"] or self.a["monitor_cob_id"]:
            nxt = min(nxt, self.next_inputs)
        deadline = self.ao.od.get((0x1400, 5), 0) * 1e-3
        if deadline and self.last_rpdo and not self.watchdog_tripped:
            nxt = min(nxt, self.last_rpdo + deadline)
        return nxt

    def tick(self, now: float) -> None:
        t = self._t(now)
        if self.silent(now):
            return
        sensor = self.sensor
        if self.fault.active("node_reset", t) and not self.reset_done:
            self.reset_done = True
            sensor.nmt(cb.NMT_RESET_NODE)
            self.send(cb.HEARTBEAT + sensor.id, b"\x00")  # boot-up
            sensor.next_hb = now + sensor.heartbeat_s
        for node in self.nodes.values():
            if node.heartbeat_s and now >= node.next_hb:
                node.next_hb += node.heartbeat_s
                if node.next_hb < now:
                    node.next_hb = now + node.heartbeat_s
                if node is sensor and self.fault.active("heartbeat_lost", t):
                    continue
                self.send(cb.HEARTBEAT + node.id, bytes((node.state,)))
        period = sensor.od[(0x1800, 5)] * 1e-3
        if sensor.state == cb.OPERATIONAL and sensor.od[(0x1800, 2)] >= 254 and period:
            # A transmitter's event timer is hardware: it never skips a period. When this
            # process was not scheduled, the PDOs it owes go out now, back to back (a
            # controller counting PDOs to date them stays right); only after a stall of a
            # second does it give up and rejoin the grid.
            while now >= self.next_pdo:
                self._position_pdo()
                self.next_pdo += period
                if self.next_pdo < now - 1.0:
                    self.next_pdo = now + period
        else:
            self.next_pdo = now
        if (self.a["fault_cob_id"] or self.a["monitor_cob_id"]) and now >= self.next_inputs:
            self.next_inputs = now + 0.01
            if self.ao.state == cb.OPERATIONAL:
                self._inputs(now)
        deadline = self.ao.od.get((0x1400, 5), 0) * 1e-3
        if deadline and self.last_rpdo and not self.watchdog_tripped \
                and now - self.last_rpdo > deadline:
            # the module's RPDO deadline: apply the error value, valve disabled
            self.watchdog_tripped = True
            error_counts = self.ao.od.get((0x6444, 1), 0)
            if error_counts & 0x80000000:
                error_counts -= 1 << 32
            self.command_v = error_counts * self.a["full_scale_v"] / self.a["full_scale_counts"]
            self.enabled = False
            self.plant.set_command(self.command_v)
            self.plant.set_enabled(False)
            self.log.write(self.command_v, False)  # as the Modbus server: the output's changes

    def power_loss(self) -> None:
        """The AO module loses power: its outputs fall to 0 V and off, as a real one's do."""
        self.command_v = 0.0
        self.enabled = False
        self.plant.set_command(0.0)
        self.plant.set_enabled(False)
        self.log.write(0.0, False)

    def _inputs(self, now: float) -> None:
        a = self.a
        dt = now - self.monitor_t if self.monitor_t else 0.0
        self.monitor_t = now
        target = self.command_v if self.enabled else 0.0
        self.monitor_v += (target - self.monitor_v) * min(1.0, dt / self.tau)
        if a["fault_cob_id"]:
            healthy = 1 if a["fault_active_low"] else 0
            self.send(a["fault_cob_id"], bytes((healthy << a["fault_bit"],)))
        if a["monitor_cob_id"]:
            counts = round(self.monitor_v * a["full_scale_counts"] / a["full_scale_v"])
            counts = max(-32768, min(32767, counts))
            data = bytearray(a["monitor_byte_offset"] + 2)
            data[a["monitor_byte_offset"]:] = counts.to_bytes(2, "little", signed=True)
            self.send(a["monitor_cob_id"], data)

    # -- from the controller ------------------------------------------------------------------

    def feed(self, data: bytes, now: float) -> None:
        if self.silent(now):
            return
        self.rx += data
        while True:
            end = self.rx.find(b"\r")
            if end < 0:
                if len(self.rx) > 256:
                    self.rx.clear()  # no command is that long: resynchronise
                break
            line = bytes(self.rx[:end])
            del self.rx[:end + 1]
            self.out += self.command(line.lstrip(b"\n"), now)

    def command(self, line: bytes, now: float) -> bytes:
        """One SLCAN command line (without its CR) -> the adapter's answer."""
        if not line:
            return OK  # an empty line: python-can and slcand send CRs to flush
        c = chr(line[0])
        if c in "tTrR":
            if not self.channel_open:
                return BEL
            try:
                ext = c in "TR"
                n = 8 if ext else 3
                can_id = int(line[1:1 + n], 16)
                dlc = int(line[1 + n:2 + n])
                data = b"" if c in "rR" else bytes.fromhex(line[2 + n:2 + n + 2 * dlc].decode())
                if dlc > 8 or len(data) != (0 if c in "rR" else dlc):
                    return BEL
            except ValueError:
                return BEL
            if not ext and c == "t":
                self.frames_in += 1
                self.on_frame(can_id, data, now)
            return b"Z\r" if ext else b"z\r"
        if c == "S":
            if self.channel_open or line[1:2].decode() not in BITRATES:
                return BEL
            self.bitrate = BITRATES[line[1:2].decode()]
            return OK
        if c == "s":
            return BEL if self.channel_open else OK
        if c in "OL":
            if self.channel_open:
                return BEL
            self.channel_open = True
            return OK
        if c == "C":
            if not self.channel_open:
                return BEL
            self.channel_open = False
            return OK
        if c == "V":
            return b"V1013\r"
        if c == "v":
            return b"v1013\r"
        if c == "N":
            return b"NHIL1\r"
        if c == "F":
            return b"F00\r" if self.channel_open else BEL
        if c in "ZQXWMm":
            return OK
        return BEL

    def on_frame(self, can_id: int, data: bytes, now: float) -> None:
        if can_id == cb.NMT and len(data) >= 2:
            for node in self.nodes.values():
                if data[1] in (0, node.id):
                    before = node.state
                    if node.nmt(data[0]):
                        self.send(cb.HEARTBEAT + node.id, b"\x00")
                    elif node.state != before and node.heartbeat_s:
                        # as CANopenNode does: a state change is announced at once
                        self.send(cb.HEARTBEAT + node.id, bytes((node.state,)))
                        node.next_hb = now + node.heartbeat_s
            return
        if can_id == cb.SYNC:
            sensor = self.sensor
            if sensor.state == cb.OPERATIONAL and sensor.od[(0x1800, 2)] <= 240:
                self._position_pdo()
            return
        if cb.SDO_RX < can_id <= cb.SDO_RX + 127 and len(data) == 8:
            node = self.nodes.get(can_id - cb.SDO_RX)
            if node is not None:
                self._sdo(node, data)
            return
        ao = self.ao
        if ao.state != cb.OPERATIONAL:
            return  # only an operational node acts on PDOs
        a = self.a
        if can_id == self.ao_id:
            off = a["ao_byte_offset"]
            if len(data) < off + 2:
                return
            counts = int.from_bytes(data[off:off + 2], "little", signed=True)
            volts = counts * a["full_scale_v"] / a["full_scale_counts"]
            enabled = self.enabled
            if a["enable"] == "byte" and len(data) > a["enable_byte"]:
                enabled = bool(data[a["enable_byte"]] & 1)
            elif a["enable"] == "none":
                enabled = True
            self._valve(volts, enabled, now)
        elif can_id == self.en_id and a["enable"] == "pdo" and data:
            self._valve(self.command_v, bool(data[0] >> a["enable_bit"] & 1), now)

    def _valve(self, volts: float, enabled: bool, now: float) -> None:
        self.last_rpdo = now
        self.watchdog_tripped = False
        self.plant.set_command(volts)
        if enabled != self.enabled:
            self.plant.set_enabled(enabled)
        self.command_v = volts
        self.enabled = enabled
        self.log.write(volts, enabled)

    def _sdo(self, node: Node, data: bytes) -> None:
        index = data[1] | (data[2] << 8)
        sub = data[3]
        cmd = data[0]
        reply = bytearray(8)
        reply[1:4] = data[1:4]
        if cmd & 0xE0 == 0x20 and cmd & 0x02:  # expedited download
            size = 4 - ((cmd >> 2) & 3) if cmd & 0x01 else 4
            node.od[(index, sub)] = int.from_bytes(data[4:4 + size], "little")
            reply[0] = 0x60
        elif cmd & 0xE0 == 0x40:  # expedited upload
            value = node.od.get((index, sub))
            if value is None:
                reply[0] = 0x80
                reply[4:8] = (0x06020000).to_bytes(4, "little")  # object does not exist
            else:
                reply[0] = 0x43
                reply[4:8] = (value & 0xFFFFFFFF).to_bytes(4, "little")
        else:
            reply[0] = 0x80
            reply[4:8] = (0x05040001).to_bytes(4, "little")  # command specifier not valid
        self.send(cb.SDO_TX + node.id, reply)


def serve(cfg: dict[str, Any], options: dict[str, Any]) -> int:
    def make_rig(cfg: dict[str, Any], plant: Any, fault: Fault, log: ReceivedLog,
                 t0: float) -> CanRig:
        rig = CanRig(cfg, plant, fault, log, t0)
        now = time.monotonic()
        for node in rig.nodes.values():
            node.next_hb = now
        return rig

    return serve_device("can", cfg, options, CAN_FAULTS, make_rig)
