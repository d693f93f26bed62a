"""One serial port shared by the drivers that use it (ADC sensor and DAC valve transport).

A single I/O board often carries both the position ADC and the valve DAC on one UART, and a
serial port cannot be opened twice usefully (two readers would split the byte stream). So
ports are reference-counted by path: the first driver opens the port, later ones share it, and
the last close really closes it. Whoever services the link (the sensor, every cycle) drains
the receive side for everybody and hands each frame to the subscriber for its type.

pyserial opens and configures the port (termios, exclusive lock, low-latency flag); the hot
path then uses the already non-blocking file descriptor directly, because pyserial's
``read``/``write`` wrap every call in ``select`` and allocate per call, which is the cost this
module exists to avoid.
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import serial

from ehss_rt.drivers import serial_codec as codec

from ehss_rt.schema import ConfigError

# pyserial's PARITY_NONE / EVEN / ODD are these letters; pyserial itself is imported when a
# port opens, not when a valve config that merely lists this transport is loaded.
PARITIES = {"N": "N", "E": "E", "O": "O"}

SampleHandler = Callable[[int, float, int], None]  # (seq, value, stamp_ns)
StatusHandler = Callable[[int, int, int, int], None]  # (seq, flags, monitor counts, stamp_ns)
BadHandler = Callable[[int, int], None]  # (kind, bytes)


def wire_time_s(nbytes: int, baudrate: int, bits_per_byte: int = 10) -> float:
    """How long ``nbytes`` take on the wire (start + 8 data + stop = 10 bits by default)."""
    return nbytes * bits_per_byte / baudrate


class SerialLink:
    """An open port, its frame scanner and the subscribers of its frame types."""

    # More than this many bytes waiting at once means the reader fell behind (a stalled
    # cycle): only the newest bytes matter ("newest frame wins"), so older ones are dropped
    # unparsed instead of costing a millisecond of parsing in one cycle.
    BACKLOG_KEEP = 256
    # At most this many reads per call (up to 256 KiB): more means the input comes faster
    # than it can be read, and the call must still end (a total deadline on every read()).
    MAX_DRAIN_READS = 64
    # A read returning this much may have emptied a full line-discipline buffer: read again.
    REFILL_BYTES = 2048

    def __init__(self, settings: dict[str, Any]) -> None:
        self.settings = settings
        self.path = settings["port"]
        self.scanner = codec.FrameScanner(bytes(settings["sync"]), settings["ascii"],
                                          settings["ascii_checksum"])
        self.ser: serial.Serial | None = None
        self.fd = -1
        self.users = 0
        self.low_latency: bool | None = None  # None: not asked
        self.low_latency_note = ""
        self.error: str | None = None  # the port failed (disconnect): latched until reopened
        self._rxbuf = bytearray(4096)
        self._rxview = memoryview(self._rxbuf)
        self._probe = bytearray(4096)
        self._probe_view = memoryview(self._probe)
        self._backlog = bytearray()
        self._drained_ns = 0  # when service() last started and then found the port empty
        self.rx_after_ns = 0  # the previous such time, as seen by the frames of this call
        self._poll = select.poll()
        self.on_sample: SampleHandler | None = None
        self.on_status: StatusHandler | None = None
        self.on_bad: BadHandler | None = None
        # counters for the bench and for tests
        self.rx_bytes = 0
        self.tx_bytes = 0
        self.backlog_dropped = 0
        self.drain_capped = 0
        self.short_writes = 0

    def open(self) -> None:
        import serial

        s = self.settings
        self.ser = serial.Serial(
            port=s["port"], baudrate=s["baudrate"], bytesize=s["bytesize"],
            parity=PARITIES[s["parity"]], stopbits=s["stopbits"], timeout=0,
            write_timeout=0, exclusive=s["exclusive"] or None,
        )
        self.fd = self.ser.fileno()
        self._poll.register(self.fd, select.POLLIN | select.POLLHUP | select.POLLERR)
        self.error = None
        self.scanner.clear()
        # Whatever waits in the port was sent before this process looked: of unknown age.
        # Discard it, so every frame seen from now on was completed after this moment.
        self.ser.reset_input_buffer()
        self._drained_ns = self.rx_after_ns = time.monotonic_ns()
        if s["low_latency"]:
            try:
                self.ser.set_low_latency_mode(True)
                self.low_latency = True
            except (ValueError, NotImplementedError, OSError) as exc:
                # a pty, a USB CDC device or a non-Linux port has no serial_struct: not an
                # error, the driver just runs with the port's own latency
                self.low_latency = False
                self.low_latency_note = str(exc)

    def close(self) -> None:
        if self.ser is not None:
            try:
                self._poll.unregister(self.fd)
            except (KeyError, ValueError):
                pass
            try:
                self.ser.close()
            except OSError:  # serial.SerialException is an OSError (IOError) subclass
                pass
        self.ser = None
        self.fd = -1

    def _fail(self, reason: str) -> None:
        if self.error is None:
            self.error = reason

    def write(self, data: bytes) -> bool:
        """Queue ``data`` without blocking; False (and ``error``) if the port is gone."""
        if self.error is not None or self.fd < 0:
            return False
        try:
            n = os.write(self.fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._fail(f"port write failed: {exc.strerror or exc}")
            return False
        self.tx_bytes += n
        if n != len(data):
            # the output queue is full: the far end is not reading (or flow control holds
            # it). A partial frame is resynchronised away by the receiver's CRC check.
            self.short_writes += 1
            return False
        return True

    def wait_readable(self, timeout_ms: float) -> bool:
        """Block up to ``timeout_ms`` for input (releasing the GIL meanwhile).

        select, not poll: poll(2) counts in whole milliseconds and Python rounds up, so a
        300 us budget would become a 1 ms wait -- a whole cycle.
        """
        if self.fd < 0 or self.error is not None:
            return False
        try:
            return bool(select.select((self.fd,), (), (), timeout_ms * 1e-3)[0])
        except (OSError, ValueError):
            return False

    def _read_into(self, view: memoryview) -> int:
        """One non-blocking read: bytes read, 0 if none, -1 if the port failed."""
        try:
            return os.readv(self.fd, (view,))
        except BlockingIOError:
            return 0
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.ENXIO, errno.ENODEV):
                # the device went away under the read (USB unplugged, pty master closed)
                self._fail(f"port disconnected ({exc.strerror})")
            else:
                self._fail(f"port read failed: {exc.strerror or exc}")
            return -1

    def service(self) -> int:
        """Drain everything that has arrived (never blocks) and dispatch the newest of it.

        Reads until the port is empty, not one buffer's worth: after a stall the bytes at the
        front of the queue are the oldest, and a value parsed from them would be taken for the
        newest (a read short of ``REFILL_BYTES`` already found the port's buffer not full).
        Only the last ``BACKLOG_KEEP`` bytes are parsed ("newest frame wins"). The
        number of frames seen is returned; ``rx_after_ns`` is then when the previous call
        found the port empty, the earliest time any frame seen now can have been completed.
        """
        if self.fd < 0 or self.error is not None:
            return 0
        start = time.monotonic_ns()
        view = self._rxview
        n = self._read_into(view)
        if n < 0:
            return 0
        if n == 0:
            # pyserial sets VMIN = VTIME = 0, so an empty read returns 0, not EAGAIN; only a
            # hangup (USB unplugged, pty master closed) also shows as POLLHUP
            try:
                events = self._poll.poll(0)
            except OSError:
                events = []
            if events and events[0][1] & (select.POLLHUP | select.POLLERR | select.POLLNVAL):
                self._fail("port disconnected (hangup)")
            self.rx_after_ns = self._drained_ns
            self._drained_ns = start
            return 0
        # Read again until the port says empty: a tty hands over at most its line
        # discipline's buffer (4 KiB on Linux) per read and refills it from the kernel's queue
        # behind, so a large read is no proof of an empty port. A read well short of that
        # buffer found it not full: nothing was queued behind it (the common cycle: one read).
        m = self._read_into(self._probe_view) if n >= self.REFILL_BYTES else 0
        if m < 0:
            return 0
        keep = self.BACKLOG_KEEP
        scanner = self.scanner
        total = n + m
        first = False
        if m == 0 and n <= keep:
            scanner.feed(view[:n])
        else:
            data = self._backlog
            data[:] = view[:n]
            data += self._probe_view[:m]
            reads = 2
            while m > 0:
                if len(data) > 8 * keep:
                    del data[:len(data) - keep]
                reads += 1
                if reads > self.MAX_DRAIN_READS:
                    # the input arrives faster than it can be read: nothing seen in this
                    # call can be called the newest. Drop it; the sample ages into STALE.
                    self.drain_capped += 1
                    self.backlog_dropped += total
                    scanner.clear()
                    return 0
                m = self._read_into(self._probe_view)
                if m < 0:
                    return 0
                total += m
                data += self._probe_view[:m]
            self.backlog_dropped += max(0, total - keep)
            scanner.clear()
            scanner.feed(data[-keep:] if len(data) > keep else data)
            # a cut lands mid-frame: the first bytes are not the sender's garbage
            first = True
        self.rx_bytes += total
        self.rx_after_ns = self._drained_ns
        self._drained_ns = start
        stamp = time.monotonic_ns()
        frames = 0
        while True:
            kind = scanner.next()
            if kind == 0:
                break
            if kind == codec.BINARY:
                frames += 1
                if scanner.ftype == codec.SAMPLE:
                    if self.on_sample is not None:
                        self.on_sample(scanner.seq, float(scanner.fields[0]), stamp)
                elif scanner.ftype == codec.STATUS and self.on_status is not None:
                    f = scanner.fields
                    self.on_status(scanner.seq, f[0], f[1], stamp)
            elif kind == codec.ASCII:
                frames += 1
                if self.on_sample is not None:
                    self.on_sample(scanner.seq, scanner.value, stamp)
            elif first and kind == codec.GARBAGE:
                pass
            elif self.on_bad is not None:
                self.on_bad(kind, scanner.skipped if kind == codec.GARBAGE else 1)
            first = False
        return frames


_LINKS: dict[str, SerialLink] = {}
_LOCK = threading.Lock()

# the settings that must agree between drivers sharing a port
_SHARED = ("baudrate", "bytesize", "parity", "stopbits", "sync")


def acquire(settings: dict[str, Any]) -> SerialLink:
    """The open link for ``settings["port"]``, opening it if nobody has yet."""
    with _LOCK:
        link = _LINKS.get(settings["port"])
        if link is None:
            link = SerialLink(settings)
            link.open()
            _LINKS[settings["port"]] = link
        else:
            for key in _SHARED:
                if link.settings[key] != settings[key]:
                    raise ConfigError(f"{settings['port']}: {key} {settings[key]!r} differs from "
                                     f"{link.settings[key]!r} set by the driver sharing the port")
            # a later user may add ASCII parsing (the DAC acquires with binary only)
            if settings["ascii"] and not link.scanner.ascii_lines:
                link.scanner.ascii_lines = True
                link.scanner.ascii_checksum = settings["ascii_checksum"]
        link.users += 1
        return link


def release(link: SerialLink) -> None:
    with _LOCK:
        link.users -= 1
        if link.users <= 0:
            link.close()
            if _LINKS.get(link.path) is link:
                del _LINKS[link.path]


def link_options(default_port: str = "") -> dict[str, Any]:
    """The port keys every serial driver section has (they must agree on a shared port)."""
    from ehss_rt.schema import Key

    return {
        "port": Key(str, default_port, "serial device (or '@hil': the HIL server's pty)"),
        "baudrate": Key(int, 460800, "line speed", "Bd", min=1200, max=12_000_000),
        "bytesize": Key(int, 8, "data bits", "bit", choices=(7, 8)),
        "parity": Key(str, "N", "parity", choices=("N", "E", "O")),
        "stopbits": Key(int, 1, "stop bits", "bit", choices=(1, 2)),
        "exclusive": Key(bool, True, "flock the port so no second process can steal bytes"),
        "low_latency": Key(bool, True, "set ASYNC_LOW_LATENCY where the port supports it"),
        "sync": Key(list, list(codec.DEFAULT_SYNC), "binary frame sync bytes (first >= 0x80)"),
    }


def link_settings(options: dict[str, Any], ascii_lines: bool = False,
                  ascii_checksum: bool = True) -> dict[str, Any]:
    settings = {k: options[k] for k in ("port", "baudrate", "bytesize", "parity", "stopbits",
                                        "exclusive", "low_latency")}
    sync = options["sync"]
    if not (1 <= len(sync) <= 4) or not all(isinstance(b, int) and 0 <= b <= 255 for b in sync):
        raise ConfigError(f"sync: {sync!r} is not 1 to 4 byte values")
    if sync[0] < 0x80:
        raise ConfigError(f"sync: the first byte {sync[0]:#x} must be >= 0x80")
    settings["sync"] = bytes(sync)
    settings["ascii"] = ascii_lines
    settings["ascii_checksum"] = ascii_checksum
    return settings
