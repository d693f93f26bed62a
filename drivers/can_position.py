"""Position from a CANopen linear transmitter (CiA 406 style) over any python-can interface.

The transmitter sends its position in a TPDO (default COB-ID 0x180 + node), either on its own
event timer or after each SYNC. The SYNC can be produced here, from ``read()``: the SYNC is then
phase-locked to the control cycle, so the value that arrives was sampled at a fixed point of
the previous cycle (a free-running SYNC would beat against the loop and vary the age).

Watched every cycle, never blocking (reception: :mod:`drivers.can_bus`):

* the age of the newest PDO: STALE beyond ``stale_after_ms``, FAULT beyond ``fault_after_ms``;
* the heartbeat (0x700 + node): FAULT when none for ``heartbeat_timeout_ms`` or when the node
  says it is not operational (0x05);
* a boot-up message (0x700 + node, data [00]) after the node was seen: the node reset, and
  with it its PDO configuration and NMT state. FAULT, latched until the driver is reopened;
* the bus health from error frames (:class:`drivers.can_bus.BusHealth`): error passive or
  bus off is a FAULT with that reason;
* each PDO is dated between the previous empty read (``rx = "poll"``: the cycle's; notifier:
  the receive thread's) and its sighting, by counting event-timer periods
  (drivers/device_clock.py): a backlog drained after a stall is dated as old as the count
  says, never pulled fresh; more PDOs than periods passed is a FAULT (a node sending faster
  than configured cannot be dated), latched until reopened.

Only standard-id data frames of the configured COB-IDs are read (drivers/can_bus.py).
"""

from __future__ import annotations

import struct
import time
from typing import Any, ClassVar

from ehss_rt.drivers import can_bus
from ehss_rt.drivers.base import FAULT, STALE, Driver, PositionSample
from ehss_rt.drivers.device_clock import DeviceClock
from ehss_rt.drivers.sample_age import AgeLimits

from ehss_rt.schema import ConfigError, Key

_FORMATS = {(2, True): "h", (2, False): "H", (4, True): "i", (4, False): "I"}


def position_struct(size: int, signed: bool, byte_order: str) -> struct.Struct:
    return struct.Struct(("<" if byte_order == "little" else ">") + _FORMATS[(size, signed)])


def encode_position(counts: int, size: int, signed: bool, byte_order: str,
                    byte_offset: int = 0, dlc: int | None = None) -> bytearray:
    """The TPDO payload carrying ``counts`` (the transmitter's side; used by the HIL server)."""
    data = bytearray(dlc if dlc is not None else byte_offset + size)
    position_struct(size, signed, byte_order).pack_into(data, byte_offset, counts)
    return data


class CanPositionSensor(Driver):
    OPTIONS: ClassVar[dict[str, Any]] = {
        **can_bus.bus_options(default_node=1),
        "pdo_cob_id": Key(int, None, "position TPDO COB-ID (default 0x180 + node_id)",
                          min=1, max=0x7FF, optional=True),
        "byte_offset": Key(int, 0, "position's first byte in the PDO", "byte", min=0, max=6),
        "size": Key(int, 4, "position field width", "byte", choices=(2, 4)),
        "signed": Key(bool, False, "position is a signed integer"),
        "byte_order": Key(str, "little", "CANopen is little-endian; some devices are not",
                          choices=("little", "big")),
        "scale_m_per_count": Key(float, 1e-6, "metres per count (CiA 406 resolution, 0x6005)",
                                 "m", min_exclusive=True, min=0.0),
        "offset_m": Key(float, 0.0, "position at zero counts", "m"),
        "transmission": Key(str, "event", "event: the node's event timer; sync: after each SYNC",
                            choices=("event", "sync")),
        "event_timer_ms": Key(int, 1, "device TPDO event timer (0x1800:05; the HIL server "
                              "uses it)", "ms", min=1, max=65535),
        "sync_period_us": Key(float, 0.0, "SYNC produced from read() at this period "
                              "(0 = none: another node is the SYNC producer)", "us", min=0.0,
                              max=1e6),
        "heartbeat_period_ms": Key(int, 100, "device producer heartbeat time (0x1017; the HIL "
                                   "server uses it)", "ms", min=0, max=65535),
        "heartbeat_timeout_ms": Key(float, 300.0, "no heartbeat this long: FAULT (0 = not "
                                    "watched)", "ms", min=0.0, max=60000.0),
        "stale_after_ms": Key(float, 3.0, "newest PDO older than this: STALE", "ms", min=0.1,
                              max=10000.0),
        "fault_after_ms": Key(float, 20.0, "newest PDO older than this: FAULT", "ms", min=0.1,
                              max=60000.0),
        "hil_noise_counts": Key(int, 0, "HIL server only: +- this many counts of noise on each "
                                "PDO, as a real transmitter's last count flickers (the rig "
                                "ignores it)", "counts", min=0, max=1_000_000),
        "sdo_setup": Key(bool, False, "at open, write transmission type, event timer and "
                         "heartbeat time by SDO (before NMT start)"),
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.options = options
        self.settings = can_bus.bus_settings(options, cfg)
        self.node = options["node_id"]
        self.pdo_id = options["pdo_cob_id"] or can_bus.TPDO1 + self.node
        self.hb_id = can_bus.HEARTBEAT + self.node
        self.offset = options["byte_offset"]
        self.size = options["size"]
        self.need = self.offset + self.size
        if self.need > 8:
            raise ConfigError("sensor: byte_offset + size exceeds the 8 data bytes of a frame")
        self.unpack_from = position_struct(self.size, options["signed"],
                                           options["byte_order"]).unpack_from
        self.scale = options["scale_m_per_count"]
        self.offset_m = options["offset_m"]
        self.ages = AgeLimits(options["stale_after_ms"], options["fault_after_ms"], "PDO")
        self.stale_ns = self.ages.stale_ns
        self.fault_ns = self.ages.fault_ns
        self.sync_ns = int(options["sync_period_us"] * 1000)
        self.heartbeat = can_bus.Heartbeat(self.node, options["heartbeat_timeout_ms"])
        # one PDO per event-timer period (or per SYNC): see drivers/device_clock.py
        period_ns = self.sync_ns if options["transmission"] == "sync" and self.sync_ns else \
            int(options["event_timer_ms"] * 1e6)
        # A PDO carries no sequence number: frames lost unseen (an overflowing receive queue, a
        # stalled adapter) cannot be told from frames held back, so a sighting more than two
        # periods later than counted restarts the estimate at the sighting. Counting on over a
        # loss would date the value up to fault_after_ms too early, and the supervisor, which
        # takes speed over the samples' own stamps, would see the whole gap's travel as a spike.
        # The previous empty read (the cycle's poll, or the receive thread's) bounds each value
        # (device_clock.py): the stamp is pulled toward its sighting only while that bound is
        # within stale_after_ms
        self.clock = DeviceClock(period_ns, min(self.fault_ns, 2 * period_ns), self.stale_ns)
        self.send_slack_ns = min(period_ns, 5_000_000)
        self.shared: can_bus.SharedBus | None = None
        self.sample = PositionSample()
        self._r_restart = "SYNC restarted, waiting for its PDO"
        self._r_short = f"PDO shorter than {self.need} bytes"
        self._r_too_fast = (f"node {self.node} sends PDOs faster than one per "
                            f"{period_ns / 1e6:g} ms (more PDOs than time passed): their "
                            f"values cannot be dated")
        self._reset()

    def _reset(self) -> None:
        self.pdos = 0
        self.short_pdos = 0
        self.syncs = 0
        self.sync_errors = 0
        self.next_sync_ns = 0
        self.last_read_ns = 0
        self.sync_restart_ns = 0
        self.opened_ns = 0
        self.short = False
        self.heartbeat.reset()
        self.clock.reset()
        self.sample = PositionSample()

    # -- open / close -------------------------------------------------------------------------

    def open(self) -> None:
        if self.shared is not None:
            return
        self._reset()
        shared = can_bus.acquire(self.settings)
        try:
            shared.subscribe(self.pdo_id, self._on_pdo)
            shared.subscribe(self.hb_id, self.heartbeat.on_frame)
        except ValueError:
            can_bus.release(shared)
            raise
        self.shared = shared
        o = self.options
        timeout_s = o["sdo_timeout_ms"] * 1e-3
        if o["sdo_setup"]:
            ttype = 1 if o["transmission"] == "sync" else 254
            for index, sub, value, size in (
                (0x1800, 2, ttype, 1),
                (0x1800, 5, o["event_timer_ms"], 2),
                (0x1017, 0, o["heartbeat_period_ms"], 2),
            ):
                error = shared.sdo_download(self.node, index, sub, value, size, timeout_s)
                if error is not None:
                    self.close()
                    raise ConnectionError(f"sensor: {error}")
        if o["nmt_start"]:
            shared.send(can_bus.NMT, bytes((can_bus.NMT_START, self.node)))
        self.opened_ns = time.monotonic_ns()
        self.heartbeat.start(self.opened_ns)
        # A heartbeat sent before the NMT start arrives may still say pre-operational: wait
        # for one that says operational, or the first cycles would fault on a stale state.
        hb = self.heartbeat
        deadline = time.monotonic() + o["open_timeout_s"]
        while (self.pdos == 0 or (hb.watched and hb.state != can_bus.OPERATIONAL)) \
                and time.monotonic() < deadline and shared.error is None:
            self.read()
            time.sleep(0.001)
        # the wait above is not part of the run: heartbeat grace starts now
        self.heartbeat.start(time.monotonic_ns())

    def close(self) -> None:
        shared = self.shared
        if shared is None:
            return
        self.shared = None
        try:
            shared.unsubscribe(self.pdo_id)
            shared.unsubscribe(self.hb_id)
            can_bus.release(shared)
        except Exception:  # noqa: S110 - closing must not raise; the bus is let go either way
            pass

    # -- reception ------------------------------------------------------------------------------

    def _on_pdo(self, data: bytearray, stamp_ns: int) -> None:
        if len(data) < self.need:
            self.short_pdos += 1
            self.short = True
            return
        self.short = False
        self.pdos += 1
        sample = self.sample
        sample.position_m = self.unpack_from(data, self.offset)[0] * self.scale + self.offset_m
        # no value seen now can be older than the previous empty read allows (one period of
        # slack for the node's own send latency); 0 until the bus was first seen empty
        after = self.shared.rx_after_ns if self.shared is not None else 0
        sample.stamp_ns = self.clock.stamp(stamp_ns, 1, 0,
                                           after - self.send_slack_ns if after else 0)

    # -- the cycle ------------------------------------------------------------------------------

    def read(self) -> PositionSample:
        sample = self.sample
        try:
            shared = self.shared
            if shared is None:
                sample.status = FAULT
                sample.reason = "bus not open"
                return sample
            now = time.monotonic_ns()
            if self.sync_ns and now - self.last_read_ns > self.stale_ns:
                # read() was not called for a while (open of another driver, start-up): no
                # SYNC went out, so no PDO came back. Not the node's fault -- age counts again
                # from this restart of the SYNC.
                self.sync_restart_ns = now
                self.clock.restart()  # the PDOs stopped with the SYNCs: no period to count
            self.last_read_ns = now
            if self.sync_ns and now >= self.next_sync_ns:
                # SYNC first, then drain: the reply is collected by the next cycle's read
                if shared.send(can_bus.SYNC, b""):
                    self.syncs += 1
                else:
                    self.sync_errors += 1
                self.next_sync_ns = (self.next_sync_ns + self.sync_ns
                                     if now - self.next_sync_ns < self.sync_ns
                                     else now + self.sync_ns)
            shared.service()
            now = time.monotonic_ns()
            stamp = sample.stamp_ns
            hb = self.heartbeat.problem(now)
            bus_fault = shared.fault
            if bus_fault is not None:
                sample.age_ns = now - stamp if stamp else 0
                sample.status = FAULT
                sample.reason = bus_fault
            elif hb is not None:
                sample.age_ns = now - stamp if stamp else 0
                sample.status = FAULT
                sample.reason = hb
            elif self.clock.too_fast:
                sample.age_ns = now - stamp if stamp else 0
                sample.status = FAULT
                sample.reason = self._r_too_fast
            elif 0 < stamp < self.sync_restart_ns and now - self.sync_restart_ns <= self.fault_ns:
                sample.age_ns = now - stamp
                sample.status = STALE
                sample.reason = self._r_restart
            elif self.short:
                self.ages.classify(sample, now, self.opened_ns, self._r_short)
            else:
                self.ages.classify(sample, now, self.opened_ns)
        except Exception as exc:  # the cycle must go on; the supervisor trips on FAULT
            sample.status = FAULT
            sample.reason = f"CAN position driver error: {type(exc).__name__}: {exc}"
        return sample
