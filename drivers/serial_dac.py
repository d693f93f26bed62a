"""Valve reference through a serial DAC: one binary CRC frame per write, enable bit inside.

Frame formats: :mod:`drivers.serial_codec` (DAC 0x03, CONFIG 0x05, STATUS 0x04). The port may
be shared with the ADC of the same I/O board (:mod:`drivers.serial_link`).

Each ``write_volts`` / ``set_enable`` sends one DAC frame carrying both the reference and the
enable, so the board can never hold a reference from one command and an enable from another.
At open a CONFIG frame sets the board's comm watchdog: no DAC frame for ``watchdog_ms`` and
the board outputs ``watchdog_volts`` with the enable off -- the valve centres even when this
process is gone, which no code on this side can guarantee.

With ``status_reply`` the board answers each DAC frame with a STATUS frame (valve fault input,
spool monitor counts) carrying that DAC frame's sequence number; without it ``read_fault`` /
``read_monitor_volts`` return None. A STATUS is taken only if it answers a DAC frame this
driver sent since open, and that frame went out after the one the held status answers; its
age counts from the DAC frame it answers, so an old reply is never fresh. Anything else is
counted (``foreign_statuses``) and ignored. (An 8-bit counter cannot tell a reply more than
255 DAC frames late from a current one.)
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

from ehss_rt.drivers import serial_codec as codec
from ehss_rt.drivers import serial_link

from ehss_rt.schema import ConfigError, Key

INT16_MAX = 32767


class SerialDacOutput:
    # its fault input is the STATUS answering a DAC frame: after a pause in the writes (open
    # to the loop's first cycles) it is not stale for a reason of the valve's (atos_dhzo)
    INPUTS_FOLLOW_WRITES: ClassVar[bool] = True
    OPTIONS: ClassVar[dict[str, Any]] = {
        **serial_link.link_options(),
        "full_scale_v": Key(float, 10.0, "output at full_scale_counts", "V", min=0.1,
                            max=100.0),
        "full_scale_counts": Key(int, INT16_MAX, "DAC counts for full_scale_v", "counts",
                                 min=1, max=INT16_MAX),
        "watchdog_ms": Key(int, 50, "board comm watchdog (0 = off): no DAC frame this long "
                           "and it outputs watchdog_volts, enable off", "ms", min=0,
                           max=65535),
        "watchdog_volts": Key(float, 0.0, "output after the watchdog trips", "V", min=-10.0,
                              max=10.0),
        "status_reply": Key(bool, True, "board answers each DAC frame with a STATUS frame"),
        "status_timeout_ms": Key(float, 20.0, "newest STATUS older than this: inputs "
                                 "unreadable", "ms", min=0.1, max=60000.0),
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.options = options
        self.settings = serial_link.link_settings(options)
        self.sync = self.settings["sync"]
        self.fs_v = options["full_scale_v"]
        self.fs_counts = options["full_scale_counts"]
        self.status_reply = options["status_reply"]
        self.status_ns = int(options["status_timeout_ms"] * 1e6)
        self.link: serial_link.SerialLink | None = None
        self.fault: str | None = None
        n = len(self.sync)
        self._frame = bytearray(codec.frame_len(codec.DAC, n))
        self._frame[:n] = self.sync
        self._frame[n] = codec.DAC
        self._body = n  # CRC covers type..payload
        self._r_status_old = f"no DAC status for {options['status_timeout_ms']} ms"
        self._reset()

    def _reset(self) -> None:
        self.seq = 0
        self.enabled = False
        self.counts = 0
        self.status_flags: int | None = None
        self.monitor_counts = 0
        self.status_seq = -1
        self.status_stamp_ns = 0
        self.writes = 0
        self.statuses = 0
        self.foreign_statuses = 0
        self._sent_ns = [0] * 256  # when the DAC frame with each sequence number went out

    def counts_for(self, volts: float) -> int:
        counts = round(volts * self.fs_counts / self.fs_v)
        return -INT16_MAX if counts < -INT16_MAX else (INT16_MAX if counts > INT16_MAX
                                                       else counts)

    # -- open / close -------------------------------------------------------------------------

    def open(self) -> None:
        if self.link is not None:
            return
        if not self.settings["port"]:
            raise ConfigError("valve.serial.port: no serial port configured")
        link = serial_link.acquire(self.settings)
        if link.on_status is not None:
            serial_link.release(link)
            raise ConfigError(f"{self.settings['port']}: another DAC already uses this port")
        self._reset()
        link.on_status = self._on_status
        self.link = link
        o = self.options
        config = codec.encode_config(o["watchdog_ms"], self.counts_for(o["watchdog_volts"]),
                                     sync=self.sync)
        if not link.write(config):
            self.close()
            raise ConnectionError(f"valve.serial: cannot write to {self.settings['port']}: "
                                  f"{link.error or 'output queue full'}")

    def close(self) -> None:
        link = self.link
        if link is None:
            return
        self.link = None
        try:
            link.on_status = None
            serial_link.release(link)
        except Exception:  # noqa: S110 - closing must not raise; the port is let go either way
            pass

    def _on_status(self, seq: int, flags: int, monitor: int, stamp_ns: int) -> None:
        sent = self._sent_ns[seq]
        if not sent or sent <= self.status_stamp_ns:
            # answers no frame we sent, or one sent no later than the one the status we hold
            # answers: a late or repeated reply
            self.foreign_statuses += 1
            return
        stamp_ns = sent  # the board read its inputs after this DAC frame reached it
        self.status_seq = seq
        self.status_flags = flags
        self.monitor_counts = monitor
        self.status_stamp_ns = stamp_ns
        self.statuses += 1

    # -- the cycle ------------------------------------------------------------------------------

    def _send(self) -> bool:
        link = self.link
        if link is None:
            self.fault = "port not open"
            return False
        frame = self._frame
        b = self._body
        self.seq = (self.seq + 1) & 0xFF
        frame[b + 1] = self.seq
        frame[b + 2] = codec.DAC_ENABLE if self.enabled else 0
        c = self.counts & 0xFFFF
        frame[b + 3] = c & 0xFF
        frame[b + 4] = c >> 8
        crc = codec.crc16_modbus(frame, b, b + 5)
        frame[b + 5] = crc & 0xFF
        frame[b + 6] = crc >> 8
        self._sent_ns[self.seq] = time.monotonic_ns()
        if not link.write(frame):
            self.fault = link.error or "DAC frame not sent: output queue full"
            return False
        self.writes += 1
        self.fault = None
        return True

    def write_volts(self, volts: float) -> bool:
        try:
            if not -1e300 < volts < 1e300:
                self.fault = "reference is not finite"
                return False
            self.counts = self.counts_for(volts)
            return self._send()
        except Exception as exc:  # the cycle must go on
            self.fault = f"serial DAC error: {type(exc).__name__}: {exc}"
            return False

    def set_enable(self, on: bool) -> bool:
        try:
            self.enabled = bool(on)
            return self._send()
        except Exception as exc:
            self.fault = f"serial DAC error: {type(exc).__name__}: {exc}"
            return False

    def _fresh_status(self) -> bool:
        link = self.link
        if link is None:
            self.fault = "port not open"
            return False
        link.service()
        if link.error is not None:
            self.fault = link.error
            return False
        if self.status_flags is None or time.monotonic_ns() - self.status_stamp_ns > \
                self.status_ns:
            self.fault = self._r_status_old
            return False
        return True

    def read_fault(self) -> bool | None:
        if not self.status_reply:
            return None
        try:
            if not self._fresh_status():
                return None
            flags = self.status_flags or 0
            if flags & codec.STATUS_WATCHDOG:
                # the board dropped the output on its own: as bad as a valve fault
                self.fault = "DAC board comm watchdog tripped (output forced to watchdog_volts)"
                return True
            return bool(flags & codec.STATUS_FAULT)
        except Exception as exc:
            self.fault = f"serial DAC error: {type(exc).__name__}: {exc}"
            return None

    def read_monitor_volts(self) -> float | None:
        if not self.status_reply:
            return None
        try:
            if not self._fresh_status():
                return None
            return self.monitor_counts * self.fs_v / self.fs_counts
        except Exception as exc:
            self.fault = f"serial DAC error: {type(exc).__name__}: {exc}"
            return None
