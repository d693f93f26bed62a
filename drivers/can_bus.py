"""One python-can bus shared by the CAN drivers on it, with bounded, non-blocking reception.

The position transmitter and the valve's analog-output module sit on the same CAN bus, and
several interfaces (slcan on a serial port above all) cannot be opened twice. So buses are
reference-counted by (interface, channel): the first driver opens it, the last close shuts it.

Reception, two strategies (``rx``), both bounded so a cycle never waits on the bus:

* ``notifier``: a receive thread waits in ``bus.recv`` and appends each frame to a bounded
  deque (oldest dropped when full, counted). ``service()`` in the cycle pops what is there.
  The cycle pays only for the frames; the thread pays for the interface (slcan parses ASCII
  byte by byte) -- but it needs the GIL to do so, and competes with the loop. The thread
  waits in short ``recv`` calls (``RX_WAIT_S``) so it finds the bus empty between frames, and
  hands each frame on with the start of the last call that found it empty: the frame reached
  the interface after that, which bounds its age when the interface stamps at parse time
  (slcan) and the thread ran late (drivers/device_clock.py). ``can.Notifier`` hides those
  empty reads, so this thread is the project's own.
* ``poll``: ``service()`` calls ``bus.recv(0)`` up to ``rx_max_frames`` times within
  ``rx_budget_us``. No thread, no GIL contention, but the interface's parsing cost lands in
  the cycle. ``tools/bench_serial_can.py`` measures both.

Frame types: only classic standard-id (11-bit) data frames are data. Extended (29-bit),
remote and CAN FD frames are ignored (counted), whatever their id: an extended frame or an
error frame whose id happens to read 0x185 is not node 5's TPDO. Error frames feed the bus
health (:class:`BusHealth`), which the drivers on the bus report as a fault.

Frames are handed, in the cycle's thread, to the handler subscribed to their COB-ID.
Timestamps are CLOCK_MONOTONIC: the interface's own timestamp (``time.time()`` based in
python-can; kernel receive time on socketcan) mapped onto it, else the time of receipt.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import can

from ehss_rt.schema import ConfigError, Key

Handler = Callable[[bytearray, int], None]  # (data, stamp_ns)

NMT = 0x000
SYNC = 0x080
TPDO1 = 0x180
TPDO2 = 0x280
RPDO1 = 0x200
RPDO2 = 0x300
SDO_TX = 0x580  # server -> client
SDO_RX = 0x600  # client -> server
HEARTBEAT = 0x700

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PREOP = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMM = 0x82

BOOTUP = 0x00
STOPPED = 0x04
OPERATIONAL = 0x05
PRE_OPERATIONAL = 0x7F
STATE_NAMES = {BOOTUP: "boot-up", STOPPED: "stopped", OPERATIONAL: "operational",
               PRE_OPERATIONAL: "pre-operational"}


# The receive thread's recv timeout, and slcan's serial port timeout with a receive thread:
# shorter than the gap between two frames of a 1 kHz node (the fastest event timer), so an
# empty read is found between them and its start bounds the next frame's age. The thread
# sleeps in select meanwhile; on an idle bus it wakes this often.
RX_WAIT_S = 0.0005

# An error frame's class in the queue: its id with this bit, beyond any 29-bit id, so the
# dispatch stays one dict lookup for data frames.
ERROR_KEY = 1 << 30

# SocketCAN error frame classes (linux/can/error.h): python-can keeps them in the error
# frame's arbitration_id (the low 11 bits: the error frame carries no EFF flag).
ERR_CRTL = 0x004  # controller problem, detail in data[1]
ERR_BUSOFF = 0x040
ERR_RESTARTED = 0x100
ERR_CNT = 0x200  # TX / RX error counters in data[6] / data[7]
CRTL_RX_WARNING = 0x04
CRTL_TX_WARNING = 0x08
CRTL_RX_PASSIVE = 0x10
CRTL_TX_PASSIVE = 0x20
CRTL_ACTIVE = 0x40  # back to error active
ERROR_PASSIVE_COUNT = 128  # CAN 2.0: an error counter at 128 or more is error passive


class BusHealth:
    """The controller's state as error frames tell it (SocketCAN's encoding).

    * bus off (class BUSOFF): a fault, latched until the bus is reopened -- the controller
      stopped sending and receiving, frames were lost, and a restart does not bring them back;
    * error passive (class CRTL with RX/TX_PASSIVE, or an error counter >= 128 with CNT): a
      fault until a CRTL "back to error active" report;
    * warnings and every other error frame (protocol, ACK, bus errors, an interface's own
      encoding): counted, not a fault by themselves -- the PDO age and the heartbeat catch
      their effect.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.bus_off = False
        self.passive = False
        self.fault: str | None = None
        self.error_frames = 0
        self.warnings = 0

    def on_error_frame(self, err_class: int, data: bytearray) -> None:
        self.error_frames += 1
        d1 = data[1] if len(data) > 1 else 0
        if err_class & ERR_BUSOFF:
            self.bus_off = True
        if err_class & ERR_CRTL:
            if d1 & (CRTL_RX_PASSIVE | CRTL_TX_PASSIVE):
                self.passive = True
            elif d1 & CRTL_ACTIVE:
                self.passive = False
            if d1 & (CRTL_RX_WARNING | CRTL_TX_WARNING):
                self.warnings += 1
        if err_class & ERR_CNT and len(data) >= 8 and \
                max(data[6], data[7]) >= ERROR_PASSIVE_COUNT:
            self.passive = True
        if self.bus_off:
            self.fault = "CAN bus off (error frame): controller off the bus"
        elif self.passive:
            self.fault = "CAN controller error passive (error frame)"
        else:
            self.fault = None


def bus_options(default_node: int) -> dict[str, Any]:
    """The keys of every CAN driver section (the bus keys must agree on a shared bus)."""
    return {
        "interface": Key(str, "socketcan", "python-can interface (socketcan, slcan, virtual, "
                         "pcan, kvaser, ...)"),
        "channel": Key(str, "can0", "interface channel (slcan: serial port, or '@hil')"),
        "bitrate": Key(int, 500000, "CAN bit rate (0 = leave as configured, e.g. by ip link)",
                       "bit/s", min=0, max=1_000_000),
        "rx": Key(str, "notifier", "reception: notifier thread + bounded deque, or recv(0) "
                  "polled in the cycle", choices=("notifier", "poll")),
        "rx_buffer": Key(int, 256, "notifier deque length (oldest frames dropped beyond)",
                         "frames", min=4, max=100000),
        "rx_max_frames": Key(int, 16, "poll: most recv(0) calls per cycle", "frames", min=1,
                             max=10000),
        "rx_budget_us": Key(float, 300.0, "most time one cycle spends receiving", "us",
                            min=10.0, max=100000.0),
        "send_timeout_ms": Key(float, 0.0, "bus.send timeout (0 = never wait: a full queue "
                               "fails the send; slcan: pyserial raises spurious write timeouts "
                               "when a thread switch lands inside write)", "ms", min=0.0,
                               max=1000.0),
        "slcan": {
            "tty_baudrate": Key(int, 1_000_000, "serial speed to the adapter (USB CDC adapters "
                                "ignore it)", "Bd", min=9600, max=12_000_000),
            "sleep_after_open_s": Key(float, 0.05, "wait after opening the port (python-can's "
                                      "default 2 s is for adapters that reboot on open)", "s",
                                      min=0.0, max=10.0),
        },
        "node_id": Key(int, default_node, "CANopen node id", min=1, max=127),
        "nmt_start": Key(bool, True, "send NMT start (0x000 [01, node]) at open"),
        "sdo_timeout_ms": Key(float, 200.0, "SDO reply timeout at open", "ms", min=1.0,
                              max=10000.0),
        "open_timeout_s": Key(float, 2.0, "open() waits this long for the node to be "
                              "operational (and, for a sensor, a first PDO)", "s", min=0.0,
                              max=60.0),
        "rx_priority": Key(int, -1, "notifier: SCHED_FIFO priority of the receive thread "
                           "(-1 = the loop's, 0 = leave it)", min=-1, max=99),
    }


def bus_settings(options: dict[str, Any], cfg: dict[str, Any]) -> dict[str, Any]:
    keys = ("interface", "channel", "bitrate", "rx", "rx_buffer", "rx_max_frames",
            "rx_budget_us", "send_timeout_ms")
    settings = {k: options[k] for k in keys}
    settings["slcan"] = dict(options["slcan"])
    priority = options["rx_priority"]
    if priority < 0:
        priority = cfg.get("loop", {}).get("priority", 0) \
            if cfg.get("loop", {}).get("clock", "real") == "real" else 0
    settings["rx_priority"] = priority
    return settings


class _Receiver:
    """The receive thread: recv, stamp, append to the bounded deque, never block the cycle.

    Each frame goes on with ``empty_ns``, the start of the last recv call that found nothing
    to return: the frame reached the interface after that moment. slcan returns None for a
    non-frame line (a 'z' transmit ack) when the wait ran out, with frames still behind it in
    the port: such a read counts as empty only when the port has no bytes waiting."""

    def __init__(self, shared: SharedBus, bus: can.BusABC) -> None:
        self.shared = shared
        self.bus = bus
        self.port = getattr(bus, "serialPortOrig", None)  # slcan's serial port, else None
        self.running = True
        self.thread = threading.Thread(target=self._run, name="ehss-rt-can-rx", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def stop(self, timeout: float) -> None:
        self.running = False
        if self.thread is not threading.current_thread():
            self.thread.join(timeout)

    def _realtime(self) -> None:
        # Drivers are opened before the loop raises its own priority, so this thread would
        # stay SCHED_OTHER and starve behind every FIFO task (the loop, a HIL server) for
        # tens of ms.
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.shared.rx_priority))
            self.shared.rx_sched = f"SCHED_FIFO {self.shared.rx_priority}"
        except (OSError, AttributeError) as exc:
            self.shared.rx_sched = f"not obtained: {exc}"

    def _run(self) -> None:
        shared = self.shared
        bus = self.bus
        port = self.port
        if shared.rx_priority:
            self._realtime()
        empty_ns = 0  # 0: no empty read yet, no bound
        monotonic_ns = time.monotonic_ns
        while self.running:
            start = monotonic_ns()
            try:
                msg = bus.recv(RX_WAIT_S)
                if msg is None:
                    if port is None or port.in_waiting == 0:
                        empty_ns = start
                    continue
            except Exception as exc:
                if self.running and shared.error is None:
                    shared.error = f"CAN receive failed: {exc}"
                return
            shared.enqueue(msg, empty_ns)


class SharedBus:
    def __init__(self, settings: dict[str, Any]) -> None:
        self.settings = settings
        self.key = (settings["interface"], settings["channel"])
        self.bus: can.BusABC | None = None
        self.notifier: _Receiver | None = None
        self.poll = settings["rx"] == "poll"
        # (key, data, stamp_ns, the receive thread's last empty read before it: 0 = unknown)
        self.rx_queue: collections.deque[tuple[int, bytearray, int, int]] = collections.deque(
            maxlen=settings["rx_buffer"])
        self.max_frames = settings["rx_max_frames"]
        self.budget_ns = int(settings["rx_budget_us"] * 1000)
        self.send_timeout = settings["send_timeout_ms"] * 1e-3
        self.rx_priority = settings["rx_priority"]
        self.rx_sched = "not requested" if self.poll or not self.rx_priority else "pending"
        self.handlers: dict[int, Handler] = {}
        self.health = BusHealth()
        self.users = 0
        self.error: str | None = None  # reception failed for good (adapter gone)
        self.send_error: str | None = None  # the last send that failed (None after a success)
        self.last_service_ns = 0
        self._drained_ns = 0  # poll: when service() last started and then found the bus empty
        # the earliest time the frame being handed over can have reached the interface (poll:
        # the previous empty service(); notifier: the thread's empty read before it; 0: unknown)
        self.rx_after_ns = 0
        self._wall_offset_ns = time.time_ns() - time.monotonic_ns()
        self._messages: dict[int, can.Message] = {}
        self.rx_frames = 0
        self.rx_ignored = 0  # extended, remote and FD frames: never data here
        self.rx_overflows = 0
        self.rx_budget_hits = 0
        self.tx_frames = 0
        self.tx_errors = 0

    def open(self) -> None:
        import can

        s = self.settings
        kwargs: dict[str, Any] = {}
        if s["bitrate"]:
            kwargs["bitrate"] = s["bitrate"]
        if s["interface"] == "slcan":
            kwargs["tty_baudrate"] = s["slcan"]["tty_baudrate"]
            kwargs["sleep_after_open"] = s["slcan"]["sleep_after_open_s"]
            # poll: a zero serial timeout, or recv(0) would still wait 1 ms in read(1) when
            # nothing is there; the receive thread sleeps in select between bytes, but for
            # less than a frame gap so that it sees the port empty (RX_WAIT_S)
            kwargs["timeout"] = 0.0 if self.poll else RX_WAIT_S
        self.bus = can.Bus(interface=s["interface"], channel=s["channel"], **kwargs)
        self.error = None
        self.health.reset()
        if not self.poll:
            self.notifier = _Receiver(self, self.bus)
            self.notifier.start()

    def close(self) -> None:
        if self.notifier is not None:
            try:
                self.notifier.stop(timeout=1.0)
            except Exception:  # closing must not raise
                pass
            self.notifier = None
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:
                pass
            self.bus = None

    def stamp_of(self, msg: can.Message) -> int:
        now = time.monotonic_ns()
        ts = msg.timestamp
        if ts:
            stamp = int(ts * 1e9) - self._wall_offset_ns
            if now - 1_000_000_000 < stamp <= now:
                return stamp
        return now

    def key_of(self, msg: can.Message) -> int:
        """The dispatch key of a received frame: its id for a standard data frame,
        ``ERROR_KEY | class`` for an error frame, -1 for a frame that is never data here."""
        if msg.is_error_frame:
            return ERROR_KEY | (msg.arbitration_id & 0x1FFFFFFF)
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            self.rx_ignored += 1
            return -1
        return msg.arbitration_id

    def enqueue(self, msg: can.Message, after_ns: int = 0) -> None:
        """Receive thread side: classify, stamp, append to the bounded deque; never blocks.
        ``after_ns``: the earliest time the frame can have reached the interface (0: unknown).

        Also how a test or the fault matrix hands the bus a frame its interface cannot carry
        (SLCAN has no error frames): the same path a received frame takes."""
        key = self.key_of(msg)
        if key < 0:
            return
        q = self.rx_queue
        if len(q) == q.maxlen:
            self.rx_overflows += 1
        q.append((key, msg.data, self.stamp_of(msg), after_ns))

    def _dispatch_other(self, key: int, data: bytearray) -> None:
        if key & ERROR_KEY:
            self.health.on_error_frame(key & 0x7FF, data)

    @property
    def fault(self) -> str | None:
        """Why the drivers on this bus cannot trust it: reception failed, or error frames
        say the controller is error passive or off the bus."""
        return self.error or self.health.fault

    def subscribe(self, can_id: int, handler: Handler) -> None:
        if can_id in self.handlers and self.handlers[can_id] is not handler:
            raise ConfigError(f"COB-ID {can_id:#05x} is already read by another driver")
        self.handlers[can_id] = handler

    def unsubscribe(self, can_id: int) -> None:
        self.handlers.pop(can_id, None)

    def service(self) -> int:
        """Hand what has arrived to the handlers; bounded in frames and time. Never raises."""
        start = time.monotonic_ns()
        self.last_service_ns = start
        handlers = self.handlers
        n = 0
        q = self.rx_queue
        while q:  # bounded by the deque's length (the receive thread, or enqueue())
            can_id, data, stamp, after = q.popleft()
            # the handlers date their values no earlier than this bound (device_clock.py)
            self.rx_after_ns = after
            handler = handlers.get(can_id)
            if handler is not None:
                handler(data, stamp)
            elif can_id & ERROR_KEY:
                self._dispatch_other(can_id, data)
            n += 1
        if not self.poll:
            self.rx_frames += n
            return n
        # poll: a frame seen now reached the interface after the last call that found it empty
        self.rx_after_ns = self._drained_ns
        bus = self.bus
        if bus is None or self.error is not None:
            return 0
        # re-read the wall/monotonic offset once per cycle: NTP may slew the wall clock
        self._wall_offset_ns = time.time_ns() - start
        deadline = start + self.budget_ns
        empty = 0
        for _ in range(self.max_frames):
            try:
                msg = bus.recv(0.0)
            except Exception as exc:
                self.error = f"CAN receive failed: {exc}"
                break
            if msg is None:
                # slcan also returns None for a non-frame line (a 'z' transmit ack), so one
                # None is not proof of an empty queue
                empty += 1
                if empty >= 2:
                    self._drained_ns = start
                    break
                continue
            empty = 0
            n += 1
            key = self.key_of(msg)
            handler = handlers.get(key)
            if handler is not None:
                handler(msg.data, self.stamp_of(msg))
            elif key >= 0 and key & ERROR_KEY:
                self._dispatch_other(key, msg.data)
            if time.monotonic_ns() > deadline:
                self.rx_budget_hits += 1
                break
        self.rx_frames += n
        return n

    def send(self, can_id: int, data: bytes | bytearray) -> bool:
        """Send one standard frame; False (and ``send_error``) on failure. Never raises.

        One Message per COB-ID is kept and refilled: python-can interfaces encode the frame
        inside ``send`` (the virtual bus copies it), so reusing it saves an allocation.
        """
        bus = self.bus
        if bus is None:
            self.send_error = "bus not open"
            return False
        msg = self._messages.get(can_id)
        if msg is None:  # the first frame to this COB-ID only
            import can

            msg = can.Message(arbitration_id=can_id, is_extended_id=False, data=data)
            self._messages[can_id] = msg
        else:
            msg.data[:] = data
            msg.dlc = len(data)
        try:
            # always the same timeout: slcan reconfigures the port when it changes
            bus.send(msg, timeout=self.send_timeout)
        except Exception as exc:
            self.tx_errors += 1
            cause = f" ({exc.__cause__})" if exc.__cause__ is not None else ""
            self.send_error = f"CAN send failed: {exc}{cause}"
            return False
        self.tx_frames += 1
        self.send_error = None
        return True

    def wait(self, seconds: float) -> None:
        """Outside the cycle only (open): let frames arrive, then service them."""
        time.sleep(seconds)
        self.service()

    def sdo_download(self, node: int, index: int, sub: int, value: int, size: int,
                     timeout_s: float) -> str | None:
        """Expedited SDO write (CiA 301); None on success, else the reason. Open time only."""
        if size not in (1, 2, 4):
            raise ConfigError("expedited SDO: size must be 1, 2 or 4")
        reply: list[bytearray] = []
        cmd = 0x23 | ((4 - size) << 2)  # expedited, size indicated
        data = bytearray(8)
        data[0] = cmd
        data[1] = index & 0xFF
        data[2] = (index >> 8) & 0xFF
        data[3] = sub
        data[4:4 + size] = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")

        def on_reply(d: bytearray, stamp_ns: int) -> None:
            if len(d) >= 4 and d[1] == data[1] and d[2] == data[2] and d[3] == sub:
                reply.append(bytearray(d))

        rx_id = SDO_TX + node
        previous = self.handlers.pop(rx_id, None)
        self.handlers[rx_id] = on_reply
        try:
            if not self.send(SDO_RX + node, data):
                return self.send_error
            deadline = time.monotonic() + timeout_s
            while not reply and time.monotonic() < deadline:
                self.wait(0.002)
        finally:
            self.handlers.pop(rx_id, None)
            if previous is not None:
                self.handlers[rx_id] = previous
        if not reply:
            return f"SDO {index:#06x}:{sub} to node {node}: no reply in {timeout_s * 1e3:.0f} ms"
        if reply[0][0] == 0x80:
            code = int.from_bytes(reply[0][4:8], "little")
            return f"SDO {index:#06x}:{sub} to node {node}: abort {code:#010x}"
        if reply[0][0] != 0x60:
            return f"SDO {index:#06x}:{sub} to node {node}: unexpected reply {reply[0][0]:#x}"
        return None


_BUSES: dict[tuple[str, str], SharedBus] = {}
_LOCK = threading.Lock()
_MUST_AGREE = ("bitrate", "rx", "slcan", "rx_priority")


def acquire(settings: dict[str, Any]) -> SharedBus:
    key = (settings["interface"], settings["channel"])
    with _LOCK:
        shared = _BUSES.get(key)
        if shared is None:
            shared = SharedBus(settings)
            shared.open()
            _BUSES[key] = shared
        else:
            for name in _MUST_AGREE:
                if shared.settings[name] != settings[name]:
                    raise ConfigError(f"CAN {key[0]}:{key[1]}: {name} {settings[name]!r} differs "
                                     f"from {shared.settings[name]!r} set by the driver sharing "
                                     "the bus")
        shared.users += 1
        return shared


def release(shared: SharedBus) -> None:
    with _LOCK:
        shared.users -= 1
        if shared.users <= 0:
            shared.close()
            if _BUSES.get(shared.key) is shared:
                del _BUSES[shared.key]


class Heartbeat:
    """A node's heartbeat as seen by a consumer: lost, wrong state, or reset mid-run."""

    def __init__(self, node: int, timeout_ms: float) -> None:
        self.node = node
        self.timeout_ns = int(timeout_ms * 1e6)
        self.watched = timeout_ms > 0
        self.reset()
        self._r_lost = f"node {node} heartbeat lost (none for {timeout_ms:g} ms)"
        self._r_reset = f"node {node} reset (boot-up message seen mid-run)"

    def reset(self) -> None:
        self.state = -1
        self.last_ns = 0
        self.since_ns = 0  # watch start: grace until the first heartbeat
        self.booted = False  # a boot-up came after the node had been seen: latched
        self.count = 0

    def start(self, now_ns: int) -> None:
        self.since_ns = now_ns

    def on_frame(self, data: bytearray, stamp_ns: int) -> None:
        if not data:
            return
        state = data[0] & 0x7F  # bit 7 is the node-guarding toggle bit
        if state == BOOTUP and self.count:
            self.booted = True
        self.state = state
        self.last_ns = stamp_ns
        self.count += 1

    def problem(self, now_ns: int) -> str | None:
        """None when the node is alive and operational, else the reason."""
        if self.booted:
            return self._r_reset
        if not self.watched:
            return None
        if now_ns - (self.last_ns or self.since_ns) > self.timeout_ns:
            return self._r_lost
        if self.state != OPERATIONAL and self.last_ns:
            name = STATE_NAMES.get(self.state, f"state {self.state:#x}")
            return f"node {self.node} is {name}, not operational"
        return None
