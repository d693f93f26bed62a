"""The plant behind a serial I/O board (ADC + DAC) on a pty, in real time.

The board speaks the frames of :mod:`drivers.serial_codec`, framed as the client's config
says: ``[sensor]`` (driver "serial": binary or ASCII, stream or poll, calibration) and
``[valve.serial]`` (DAC scaling, status replies). It streams samples at ``stream_rate_hz`` or
answers each poll after the wire time of request and reply at the configured baud (a pty has
no baud, so the delay is added here to keep the timing honest). DAC frames set the plant's
command and enable; the CONFIG frame arms the board's comm watchdog, which centres and
disables the valve when DAC frames stop.

Faults (``options["fault"] = "KIND@T"``, T in seconds from the ready line): ``exit`` (the
board disappears: the pty closes), ``stop`` (silent: nothing sent, nothing answered),
``garbage`` (bad CRCs and stray bytes), ``ne43`` (the transmitter current drops to 2 mA, a
broken wire), ``freeze_seq`` (the sequence counter stops while values keep coming),
``backlog`` (the board's transmitter stalls for 600 ms at a time and then releases everything
it held at once: a burst of old frames, more than the pty takes at 1 kHz, as after a USB
adapter's hiccup), ``late_reply`` (every poll is answered 12 ms late: after the driver's
reply timeout, so the reply belongs to an older poll than the one outstanding), ``fast`` (the
board's clock runs at twice ``stream_rate_hz``: a board configured otherwise than the driver
says, each of whose frames the driver would count as one configured period).

Poll replies: a binary REQUEST's reply carries the request's sequence number (so a reply
names the poll it answers), and so does an ASCII ``?<seq>`` poll's reply line.
"""

from __future__ import annotations

import random
import time
from typing import Any

from ehss_rt.config import _validate
from ehss_rt.drivers import serial_codec as codec
from ehss_rt.drivers.serial_adc import SerialAdcSensor
from ehss_rt.drivers.serial_link import wire_time_s
from ehss_rt.hil.core import RealTimePlant
from ehss_rt.hil.pty_server import SERIAL_FAULTS, Fault, ReceivedLog, serve_device

BROKEN_WIRE_MA = 2.0
BACKLOG_HOLD_S = 0.6  # fault "backlog": the transmitter holds its output this long
LATE_REPLY_S = 0.012  # fault "late_reply": added to every poll's reply time


def _sensor_options(cfg: dict[str, Any]) -> dict[str, Any]:
    sensor = cfg["sensor"]
    if sensor.get("driver") == "serial":
        return sensor
    # a config whose sensor is elsewhere still gets a board with default ADC framing
    return _validate(SerialAdcSensor.OPTIONS, {}, "sensor")


def _dac_options(cfg: dict[str, Any]) -> dict[str, Any] | None:
    valve = cfg["valve"]
    if valve.get("driver") == "atos_dhzo" and valve.get("transport") == "serial":
        return valve["serial"]
    return None


class SerialBoard:
    """The board's behaviour, apart from the pty loop: bytes in, bytes out, due times."""

    def __init__(self, cfg: dict[str, Any], plant: RealTimePlant, fault: Fault,
                 log: ReceivedLog, t0: float) -> None:
        from ehss_rt.drivers.serial_adc import Calibration

        self.plant = plant
        self.fault = fault
        self.log = log
        self.t0 = t0
        s = _sensor_options(cfg)
        self.sync = bytes(s["sync"])
        self.ascii = s["framing"] == "ascii"
        self.checksum = s["ascii_checksum"]
        self.poll = s["mode"] == "poll"
        self.period = 1.0 / s["stream_rate_hz"]
        self.cal = Calibration(s["adc"], s["transmitter"])
        self.ma = s["adc"]["signal"] == "ma"
        self.noise = s["hil_noise_counts"]
        self.rng = random.Random(cfg["plant"]["seed"])
        sample_len = (len(codec.encode_ascii(255, -2_000_000, self.checksum)) if self.ascii
                      else codec.frame_len(codec.SAMPLE, len(self.sync)))
        request_len = (len(codec.encode_ascii_request(255)) if self.ascii
                       else codec.frame_len(codec.REQUEST, len(self.sync)))
        self.reply_delay = wire_time_s(sample_len + request_len, s["baudrate"])
        dac = _dac_options(cfg)
        self.dac = dac
        if dac is not None:
            self.dac_fs_v = dac["full_scale_v"]
            self.dac_fs_counts = dac["full_scale_counts"]
            self.status_reply = dac["status_reply"]
        self.tau = max(cfg["plant"]["tau_s"], 1e-4)
        self.scanner = codec.FrameScanner(self.sync, ascii_requests=self.ascii and self.poll)
        self.seq = 0
        self.next_sample = 0.0
        self.grid0 = 0.0  # the board clock's zero: conversion slot k is at grid0 + k period
        self.slot0 = 0  # the slot number at grid0 (fault "fast" restarts the grid)
        self.fast = False
        self.replies_due: list[tuple[float, int | None]] = []  # (due, request seq)
        self.held = bytearray()  # fault "backlog": what the stalled transmitter holds
        self.hold_until = 0.0
        self.watchdog_s = 0.0
        self.safe_counts = 0
        self.last_dac = 0.0
        self.watchdog_tripped = False
        self.enabled = False
        self.command_v = 0.0
        self.monitor_v = 0.0
        self.monitor_t = 0.0
        self.garbage_toggle = False
        self.out = bytearray()

    # -- device -> host ------------------------------------------------------------------------

    def _t(self, now: float) -> float:
        return now - self.t0

    def _sample_bytes(self, now: float, slot: int | None = None,
                      request_seq: int | None = None) -> bytes:
        t = self._t(now)
        if not self.fault.active("freeze_seq", t):
            # streaming: the number of the conversion slot on the board's own clock, so a
            # slot this process missed (it is not hardware) shows as a gap, as a board that
            # could not send a conversion would show it; polling: the request's own number
            # (a bare ASCII "?" carries none: one conversion per request)
            if request_seq is not None:
                self.seq = request_seq
            else:
                self.seq = (slot if slot is not None else self.seq + 1) & 0xFF
        if self.fault.active("ne43", t) and self.ma:
            signal = BROKEN_WIRE_MA
        else:
            signal = self.cal.signal_for_position(self.plant.position_m())
        counts = self.cal.counts_for_signal(signal)
        if self.noise:
            counts += self.rng.randint(-self.noise, self.noise)
        if self.ascii:
            frame = codec.encode_ascii(self.seq, counts, self.checksum)
        else:
            frame = codec.encode_sample(self.seq, counts, self.sync)
        if self.fault.active("garbage", t):
            # alternate a frame with a broken CRC and a burst of stray bytes
            self.garbage_toggle = not self.garbage_toggle
            if self.garbage_toggle:
                damaged = bytearray(frame)
                damaged[-3] ^= 0x5A
                return bytes(damaged)
            return b"\x13\x37\x00\xff garbage \x01"
        return frame

    def due(self, now: float) -> float:
        """The next time something must be sent."""
        nxt = now + 0.05
        if not self.poll:
            nxt = min(nxt, self.next_sample)
        if self.replies_due:
            nxt = min(nxt, self.replies_due[0][0])
        if self.hold_until:
            nxt = min(nxt, self.hold_until)
        if self.watchdog_s and not self.watchdog_tripped and self.last_dac:
            nxt = min(nxt, self.last_dac + self.watchdog_s)
        return nxt

    def tick(self, now: float) -> None:
        t = self._t(now)
        if self.fault.active("stop", t):
            self.replies_due.clear()
            return
        if self.fault.active("fast", t) and not self.fast:
            # the board's clock at twice the configured rate from now on, its counter going on
            self.fast = True
            self.slot0 += int((now - self.grid0) / self.period) + 1
            self.grid0 = self.next_sample = now
            self.period /= 2.0
        if not self.poll and now >= self.next_sample:
            # one frame for the newest slot; slots missed while this process was not
            # scheduled are skipped, not sent late in a burst
            slot = int((now - self.grid0) / self.period)
            self.out += self._sample_bytes(now, self.slot0 + slot)
            self.next_sample = self.grid0 + (slot + 1) * self.period
        while self.replies_due and self.replies_due[0][0] <= now:
            _, request_seq = self.replies_due.pop(0)
            self.out += self._sample_bytes(now, request_seq=request_seq)
        if self.fault.active("backlog", t):
            # the transmitter stalls: everything queued stays in its FIFO until released
            self.held += self.out
            self.out.clear()
            if not self.hold_until:
                self.hold_until = now + BACKLOG_HOLD_S
            elif now >= self.hold_until:
                self.out += self.held
                self.held.clear()
                self.hold_until = now + BACKLOG_HOLD_S
        if (self.watchdog_s and self.last_dac and not self.watchdog_tripped
                and now - self.last_dac > self.watchdog_s):
            # the board's own watchdog: no DAC frame in time, so centre and disable
            self.watchdog_tripped = True
            self.command_v = self.safe_counts * self.dac_fs_v / self.dac_fs_counts \
                if self.dac is not None else 0.0
            self.enabled = False
            self.plant.set_command(self.command_v)
            self.plant.set_enabled(False)
            self.log.write(self.command_v, False)  # as the Modbus server: the output's changes

    def power_loss(self) -> None:
        """The board loses power: its outputs fall to 0 V and off, as a real one's do."""
        self.command_v = 0.0
        self.enabled = False
        self.plant.set_command(0.0)
        self.plant.set_enabled(False)
        self.log.write(0.0, False)

    # -- host -> device ------------------------------------------------------------------------

    def feed(self, data: bytes, now: float) -> None:
        t = self._t(now)
        if self.fault.active("stop", t):
            return
        scanner = self.scanner
        scanner.feed(data)
        while True:
            kind = scanner.next()
            if kind == 0:
                break
            if kind == codec.ASCII_POLL or (kind == codec.BINARY
                                            and scanner.ftype == codec.REQUEST):
                if self.poll:
                    delay = self.reply_delay
                    if self.fault.active("late_reply", t):
                        delay += LATE_REPLY_S
                    self.replies_due.append((now + delay, scanner.seq if scanner.seq >= 0
                                             else None))
            elif kind == codec.BINARY and scanner.ftype == codec.DAC and self.dac is not None:
                flags, counts = scanner.fields
                self._dac(scanner.seq, bool(flags & codec.DAC_ENABLE), counts, now)
            elif kind == codec.BINARY and scanner.ftype == codec.CONFIG:
                watchdog_ms, safe_counts = scanner.fields
                self.watchdog_s = watchdog_ms * 1e-3
                self.safe_counts = safe_counts

    def _dac(self, seq: int, enable: bool, counts: int, now: float) -> None:
        volts = counts * self.dac_fs_v / self.dac_fs_counts
        self.last_dac = now
        self.watchdog_tripped = False
        self.plant.set_command(volts)
        if enable != self.enabled:
            self.plant.set_enabled(enable)
        self.enabled = enable
        self.command_v = volts
        self.log.write(volts, enable)
        # spool monitor: the amplifier's first-order lag behind the reference
        dt = now - self.monitor_t if self.monitor_t else 0.0
        self.monitor_t = now
        target = volts if enable else 0.0
        self.monitor_v += (target - self.monitor_v) * min(1.0, dt / self.tau)
        if self.status_reply:
            flags = (codec.STATUS_ENABLED if enable else 0)
            mon = round(self.monitor_v * self.dac_fs_counts / self.dac_fs_v)
            mon = max(-32768, min(32767, mon))
            self.out += codec.encode_status(seq, flags, mon, self.sync)


def serve(cfg: dict[str, Any], options: dict[str, Any]) -> int:
    def make_board(cfg: dict[str, Any], plant: Any, fault: Fault, log: ReceivedLog,
                   t0: float) -> SerialBoard:
        board = SerialBoard(cfg, plant, fault, log, t0)
        board.next_sample = board.grid0 = time.monotonic()
        return board

    return serve_device("serial", cfg, options, SERIAL_FAULTS, make_board)
