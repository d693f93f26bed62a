"""What the pty-based plant servers (serial, CAN) share: the pty, the ready line, faults, logs.

The server holds the pty master and reports the slave's path as its endpoint; the controller
opens that path as if it were a USB serial device. The server keeps a slave descriptor open
itself so that the master stays usable while the controller is between open and close.
"""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable
from types import FrameType
from typing import Any, TextIO

from ehss_rt.hil.core import RealTimePlant

SERIAL_FAULTS = ("exit", "stop", "garbage", "ne43", "freeze_seq", "backlog", "late_reply",
                 "fast")
CAN_FAULTS = ("exit", "stop", "heartbeat_lost", "node_reset", "foreign_frames")


class Fault:
    """``"KIND@T"``: misbehave as KIND from T seconds after the server got ready;
    ``"KIND@signal"``: from the moment the server receives SIGUSR1 (the fault matrix sends
    it at a known cycle of the loop, so detection is counted from the real injection)."""

    def __init__(self, spec: str | None, allowed: tuple[str, ...]) -> None:
        self.kind = ""
        self.at_s = 0.0
        if spec:
            kind, _, at = spec.partition("@")
            if kind not in allowed:
                raise ValueError(f"fault {spec!r}: kind must be one of {', '.join(allowed)}")
            if at == "signal":
                self.at_s = float("inf")
                signal.signal(signal.SIGUSR1, self._arm)
            else:
                try:
                    self.at_s = float(at) if at else 0.0
                except ValueError:
                    raise ValueError(f"fault {spec!r}: T must be a number of seconds"
                                     ) from None
            self.kind = kind

    def _arm(self, signum: int, frame: Any) -> None:
        self.at_s = float("-inf")

    def active(self, kind: str, t_s: float) -> bool:
        return self.kind == kind and t_s >= self.at_s


class ReceivedLog:
    """One flushed CSV line per valve write received: ``t_s,volts,enabled`` (no header,
    appended, t_s on the plant's clock: as the Modbus server writes it)."""

    def __init__(self, path: str | None, plant: Any = None) -> None:
        self.fh: TextIO | None = None
        self.plant = plant
        if path:
            self.fh = open(path, "a", buffering=1)  # noqa: SIM115 - closed in close()

    def write(self, volts: float, enabled: bool) -> None:
        if self.fh is not None:
            plant = self.plant
            if plant is not None:
                with plant.lock:
                    t = plant.sim.t_s
            else:
                t = time.monotonic()
            self.fh.write(f"{t:.6f},{volts:.6f},{int(enabled)}\n")
            self.fh.flush()

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()
            self.fh = None


def open_pty() -> tuple[int, int, str]:
    """(master fd, slave fd, slave path): raw (no echo, no line discipline), master
    non-blocking so a controller that stops reading makes the server drop, not stall."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def stop_on_sigterm() -> threading.Event:
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def announce(protocol: str, endpoint: str, **extra: Any) -> float:
    """Print the ready line; returns the time (monotonic) faults and logs count from."""
    print(json.dumps({"ready": True, "protocol": protocol, "endpoint": endpoint, **extra}),
          flush=True)
    return time.monotonic()


def write_all(fd: int, data: bytes) -> bool:
    """A write to the master that never blocks; False when the buffer is full (dropped)."""
    try:
        return os.write(fd, data) == len(data)
    except BlockingIOError:
        return False
    except OSError:
        return False


def eprint(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


SERVER_NICE = -10


def realtime(cfg: dict[str, Any]) -> str:
    """Best-effort scheduling for the server, which stands in for hardware with its own clock.

    A higher CFS weight (nice -10), not SCHED_FIFO: the bytes written to a pty master reach
    the slave through a kernel worker thread that runs at normal priority, and a real-time
    server (with the controller's real-time loop on the other core) starves it -- frames then
    arrive tens of milliseconds late, in bursts. (The Modbus RTU server found the same.)
    """
    if cfg["loop"]["priority"] <= 0:
        return "not requested"
    try:
        os.setpriority(os.PRIO_PROCESS, 0, SERVER_NICE)
        return f"ok (nice {SERVER_NICE})"
    except (OSError, AttributeError) as exc:
        return f"not obtained: {exc}"


def serve_device(protocol: str, cfg: dict[str, Any], options: dict[str, Any],
                 faults: tuple[str, ...], make_device: Callable[..., Any]) -> int:
    """Run a pty device (the serial board, the SLCAN adapter) until SIGTERM.

    ``make_device(cfg, plant, fault, log, t0)`` builds it; the device takes bytes with
    ``feed(data, now)``, does its periodic work in ``tick(now)``, says when it next needs to
    run with ``due(now)``, queues what it sends in ``out`` and drops its outputs in
    ``power_loss()``.
    """
    try:
        fault = Fault(options.get("fault"), faults)
    except ValueError as exc:
        eprint(f"{protocol} plant server: {exc}")
        return 2
    stop = stop_on_sigterm()
    plant = RealTimePlant(cfg)
    log = ReceivedLog(options.get("received"), plant)
    master, slave, path = open_pty()
    rt = realtime(cfg)
    plant.start()
    t0 = announce(protocol, path, realtime=rt)
    device = make_device(cfg, plant, fault, log, t0)
    dropped = 0  # writes the pty refused (its buffer full): reported at exit
    try:
        while not stop.is_set():
            now = time.monotonic()
            if fault.active("exit", now - t0):
                device.power_loss()
                break  # closing the pty master: the port hangs up, the adapter is unplugged
            # select, not poll: poll(2) has millisecond resolution, a 1 kHz stream needs better
            wait_s = max(0.0, device.due(now) - now)
            try:
                ready = select.select((master,), (), (), wait_s)[0]
            except InterruptedError:
                continue
            now = time.monotonic()
            if ready:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    data = b""  # EIO: no client has the slave open right now
                    time.sleep(0.001)
                if data:
                    device.feed(data, now)
            device.tick(now)
            if device.out:
                if not write_all(master, bytes(device.out)):  # the controller is not reading
                    dropped += 1
                device.out.clear()
    finally:
        if dropped:
            eprint(f"plant server: {dropped} writes dropped (the controller fell behind reading)")
        plant.stop()
        log.close()
        os.close(master)
        os.close(slave)
    return 0
