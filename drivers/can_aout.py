"""Valve reference through a CANopen analog-output module (CiA 401 style): an RPDO.

The reference is an INT16 in an RPDO (default COB-ID 0x200 + node), scaled so that
``full_scale_counts`` is ``full_scale_v``. The valve enable is either a byte of the same frame
(``enable = "byte"``: one frame carries both, so they can never disagree), a digital-output
RPDO of its own (``enable = "pdo"``, default 0x300 + node, as CiA 401 maps digital outputs
separately), or not wired (``"none"``).

Optional inputs of the same module, each in a TPDO of its own: the valve's fault output (a
digital input bit) and the spool monitor (an analog input, same scaling). Optional heartbeat
watch: the module's heartbeat lost, not operational or reset -- then writes are refused
(False + ``fault``) because a module that is not operational ignores its RPDOs.

The module's own watchdog (``watchdog_ms``, set by SDO at open): the RPDO event timer 0x1400:05
makes it a deadline -- no RPDO for that long and the module applies its error value (0x6443 /
0x6444 = 0 V). That holds the valve at centre when this process dies or the bus goes quiet,
which nothing on the controller side can do once it is gone.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

from ehss_rt.drivers import can_bus

from ehss_rt.schema import ConfigError, Key

INT16_MAX = 32767


def volts_to_counts(volts: float, full_scale_v: float, full_scale_counts: int) -> int:
    counts = round(volts * full_scale_counts / full_scale_v)
    return -INT16_MAX - 1 if counts < -INT16_MAX - 1 else (INT16_MAX if counts > INT16_MAX
                                                           else counts)


class CanAnalogOutput:
    OPTIONS: ClassVar[dict[str, Any]] = {
        **can_bus.bus_options(default_node=2),
        "ao_cob_id": Key(int, None, "analog output RPDO COB-ID (default 0x200 + node_id)",
                         min=1, max=0x7FF, optional=True),
        "ao_byte_offset": Key(int, 0, "INT16 reference's first byte in the RPDO", "byte",
                              min=0, max=6),
        "full_scale_v": Key(float, 10.0, "output at full_scale_counts", "V", min=0.1,
                            max=100.0),
        "full_scale_counts": Key(int, INT16_MAX, "counts for full_scale_v", "counts", min=1,
                                 max=INT16_MAX),
        "enable": Key(str, "byte", "valve enable: a byte of the AO frame, a digital output "
                      "PDO, or not wired", choices=("byte", "pdo", "none")),
        "enable_byte": Key(int, 2, "enable = byte: its offset in the AO frame (1 = on)",
                           "byte", min=0, max=7),
        "enable_cob_id": Key(int, None, "enable = pdo: digital output RPDO (default 0x300 + "
                             "node_id)", min=1, max=0x7FF, optional=True),
        "enable_bit": Key(int, 0, "enable = pdo: output bit in its first byte", min=0, max=7),
        "fault_cob_id": Key(int, None, "TPDO with the valve fault input (unset = not wired)",
                            min=1, max=0x7FF, optional=True),
        "fault_bit": Key(int, 0, "fault input bit in that TPDO's first byte", min=0, max=7),
        "fault_active_low": Key(bool, True, "fault when the input is 0 (a broken wire then "
                                "reads as a fault)"),
        "monitor_cob_id": Key(int, None, "TPDO with the spool monitor INT16 (unset = not "
                              "wired)", min=1, max=0x7FF, optional=True),
        "monitor_byte_offset": Key(int, 0, "monitor INT16's first byte", "byte", min=0, max=6),
        "inputs_timeout_ms": Key(float, 100.0, "fault / monitor TPDO older than this: "
                                 "unreadable (None)", "ms", min=1.0, max=60000.0),
        "heartbeat_timeout_ms": Key(float, 0.0, "module heartbeat watch (0 = not watched)",
                                    "ms", min=0.0, max=60000.0),
        "sdo_setup": Key(bool, False, "at open, set the module's watchdog by SDO"),
        "watchdog_ms": Key(int, 50, "module RPDO deadline (0x1400:05): no RPDO this long and "
                           "it outputs watchdog_volts", "ms", min=0, max=65535),
        "watchdog_volts": Key(float, 0.0, "output after the deadline (0x6444 error value)",
                              "V", min=-10.0, max=10.0),
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.options = options
        self.settings = can_bus.bus_settings(options, cfg)
        self.node = options["node_id"]
        self.ao_id = options["ao_cob_id"] or can_bus.RPDO1 + self.node
        self.enable_mode = options["enable"]
        self.en_id = options["enable_cob_id"] or can_bus.RPDO2 + self.node
        self.ao_off = options["ao_byte_offset"]
        dlc = self.ao_off + 2
        if self.enable_mode == "byte":
            eb = options["enable_byte"]
            if self.ao_off <= eb < self.ao_off + 2:
                raise ConfigError("valve.can: enable_byte overlaps the reference INT16")
            dlc = max(dlc, eb + 1)
        self.frame = bytearray(dlc)
        self.en_frame = bytearray(1)
        self.fs_v = options["full_scale_v"]
        self.fs_counts = options["full_scale_counts"]
        self.inputs_ns = int(options["inputs_timeout_ms"] * 1e6)
        self.heartbeat = can_bus.Heartbeat(self.node, options["heartbeat_timeout_ms"])
        self.hb_id = can_bus.HEARTBEAT + self.node
        self.shared: can_bus.SharedBus | None = None
        self.fault: str | None = None
        self.enabled = False
        self.counts = 0
        self._subscribed: list[int] = []
        self._r_fault_old = f"valve fault input TPDO older than {options['inputs_timeout_ms']} ms"
        self._r_monitor_old = f"spool monitor TPDO older than {options['inputs_timeout_ms']} ms"
        self._reset_inputs()

    def _reset_inputs(self) -> None:
        self.fault_input: int | None = None
        self.fault_ns = 0
        self.monitor_counts: int | None = None
        self.monitor_ns = 0
        self.writes = 0

    # -- open / close -------------------------------------------------------------------------

    def open(self) -> None:
        if self.shared is not None:
            return
        self._reset_inputs()
        self.heartbeat.reset()
        shared = can_bus.acquire(self.settings)
        subscribed: list[int] = []
        try:
            for can_id, handler in ((self.hb_id, self.heartbeat.on_frame),
                                    (self.options["fault_cob_id"], self._on_fault),
                                    (self.options["monitor_cob_id"], self._on_monitor)):
                if can_id is not None:
                    shared.subscribe(can_id, handler)
                    subscribed.append(can_id)
        except ValueError:
            for can_id in subscribed:
                shared.unsubscribe(can_id)
            can_bus.release(shared)
            raise
        self._subscribed = subscribed
        self.shared = shared
        o = self.options
        if o["sdo_setup"]:
            safe = volts_to_counts(o["watchdog_volts"], self.fs_v, self.fs_counts)
            timeout_s = o["sdo_timeout_ms"] * 1e-3
            for index, sub, value, size in (
                (0x6443, 1, 1, 1),  # analog output error mode: apply the error value
                (0x6444, 1, safe, 4),  # analog output error value (INT32)
                (0x1400, 5, o["watchdog_ms"], 2),  # RPDO1 event timer = deadline
            ):
                error = shared.sdo_download(self.node, index, sub, value, size, timeout_s)
                if error is not None:
                    self.close()
                    raise ConnectionError(f"valve.can: {error}")
        if o["nmt_start"]:
            shared.send(can_bus.NMT, bytes((can_bus.NMT_START, self.node)))
        hb = self.heartbeat
        if hb.watched:
            # as the sensor: a heartbeat sent before the NMT start may still say pre-op
            deadline = time.monotonic() + o["open_timeout_s"]
            while hb.state != can_bus.OPERATIONAL and time.monotonic() < deadline \
                    and shared.error is None:
                shared.wait(0.002)
        self.heartbeat.start(time.monotonic_ns())
        self.enabled = False
        self.counts = 0

    def close(self) -> None:
        shared = self.shared
        if shared is None:
            return
        self.shared = None
        try:
            for can_id in self._subscribed:
                shared.unsubscribe(can_id)
            can_bus.release(shared)
        except Exception:  # noqa: S110 - closing must not raise; the bus is let go either way
            pass

    # -- inputs -------------------------------------------------------------------------------

    def _on_fault(self, data: bytearray, stamp_ns: int) -> None:
        if data:
            self.fault_input = (data[0] >> self.options["fault_bit"]) & 1
            self.fault_ns = stamp_ns

    def _on_monitor(self, data: bytearray, stamp_ns: int) -> None:
        off = self.options["monitor_byte_offset"]
        if len(data) >= off + 2:
            self.monitor_counts = int.from_bytes(data[off:off + 2], "little", signed=True)
            self.monitor_ns = stamp_ns

    def _service(self, now: int) -> can_bus.SharedBus | None:
        shared = self.shared
        if shared is None:
            self.fault = "bus not open"
            return None
        # the sensor on the same bus usually serviced it a moment ago in this cycle
        if now - shared.last_service_ns > 200_000:
            shared.service()
        if shared.error is not None:
            self.fault = shared.error
            return None
        return shared

    # -- the cycle ------------------------------------------------------------------------------

    def _send_ao(self, shared: can_bus.SharedBus) -> bool:
        frame = self.frame
        c = self.counts & 0xFFFF
        off = self.ao_off
        frame[off] = c & 0xFF
        frame[off + 1] = c >> 8
        if self.enable_mode == "byte":
            frame[self.options["enable_byte"]] = 1 if self.enabled else 0
        if not shared.send(self.ao_id, frame):
            self.fault = shared.send_error
            return False
        if shared.health.bus_off:
            # sent to a controller that is off the bus: it cannot have reached the module
            self.fault = shared.health.fault
            return False
        self.writes += 1
        return True

    def write_volts(self, volts: float) -> bool:
        try:
            now = time.monotonic_ns()
            shared = self._service(now)
            if shared is None:
                return False
            problem = self.heartbeat.problem(now)
            if problem is not None:
                self.fault = problem
                return False
            if not -1e300 < volts < 1e300:
                self.fault = "reference is not finite"
                return False
            self.counts = volts_to_counts(volts, self.fs_v, self.fs_counts)
            if not self._send_ao(shared):
                return False
            self.fault = None
            return True
        except Exception as exc:  # the cycle must go on
            self.fault = f"CAN AO error: {type(exc).__name__}: {exc}"
            return False

    def set_enable(self, on: bool) -> bool:
        try:
            now = time.monotonic_ns()
            shared = self._service(now)
            if shared is None:
                return False
            self.enabled = bool(on)
            if self.enable_mode == "none":
                return True
            if self.enable_mode == "byte":
                ok = self._send_ao(shared)
            else:
                bit = 1 << self.options["enable_bit"]
                self.en_frame[0] = bit if on else 0
                ok = shared.send(self.en_id, self.en_frame)
                if not ok:
                    self.fault = shared.send_error
                elif shared.health.bus_off:
                    ok = False
                    self.fault = shared.health.fault
            if ok:
                self.fault = None
            return ok
        except Exception as exc:
            self.fault = f"CAN AO error: {type(exc).__name__}: {exc}"
            return False

    def read_fault(self) -> bool | None:
        try:
            return self._read_fault()
        except Exception as exc:  # the cycle must go on: unreadable, with the reason
            self.fault = f"CAN AO error: {type(exc).__name__}: {exc}"
            return None

    def read_monitor_volts(self) -> float | None:
        try:
            return self._read_monitor_volts()
        except Exception as exc:
            self.fault = f"CAN AO error: {type(exc).__name__}: {exc}"
            return None

    def _read_fault(self) -> bool | None:
        if self.options["fault_cob_id"] is None:
            return None
        now = time.monotonic_ns()
        if self._service(now) is None:
            return None
        if self.fault_input is None or now - self.fault_ns > self.inputs_ns:
            self.fault = self._r_fault_old
            return None
        active = self.fault_input == 0 if self.options["fault_active_low"] else \
            self.fault_input == 1
        return active

    def _read_monitor_volts(self) -> float | None:
        if self.options["monitor_cob_id"] is None:
            return None
        now = time.monotonic_ns()
        if self._service(now) is None:
            return None
        if self.monitor_counts is None or now - self.monitor_ns > self.inputs_ns:
            self.fault = self._r_monitor_old
            return None
        return self.monitor_counts * self.fs_v / self.fs_counts
