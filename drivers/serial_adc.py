"""Position from a serial ADC: binary CRC frames or ASCII lines, streamed or polled.

The transmitter's analog signal (0..10 V or 4..20 mA) is digitised by an ADC board that sends
counts over a UART (frame formats: :mod:`drivers.serial_codec`). Two calibrations turn counts
into metres, each two-point linear: the ADC's (counts at two known inputs) and the
transmitter's (signal at two known positions), so either can be redone on its own.

``read()`` never blocks beyond ``poll_wait_us`` and never raises. Streaming: the newest
complete frame wins (a backlog is skipped). Polling: the request goes out in one cycle; the
reply is awaited at most ``poll_wait_us`` (0 = pipelined: the reply is collected next cycle,
one period old). Status:

* FAULT: port gone; NE43 current out of range; sequence counter frozen; a run of bad frames;
  no valid frame for ``fault_after_ms``.
* STALE: the newest valid frame is older than ``stale_after_ms`` (or none yet).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

from ehss_rt.drivers import serial_codec as codec
from ehss_rt.drivers import serial_link
from ehss_rt.drivers.base import FAULT, OK, STALE, Driver, PositionSample
from ehss_rt.drivers.device_clock import DeviceClock

from ehss_rt.schema import Key


def two_point(x_lo: float, y_lo: float, x_hi: float, y_hi: float) -> tuple[float, float]:
    """(gain, offset) of the line through two calibration points: y = gain * x + offset."""
    if x_hi == x_lo:
        raise ValueError("two-point calibration: the two points have the same input")
    gain = (y_hi - y_lo) / (x_hi - x_lo)
    return gain, y_lo - gain * x_lo


class Calibration:
    """counts -> signal (V or mA) -> metres, and the inverse (for the HIL server)."""

    def __init__(self, adc: dict[str, Any], transmitter: dict[str, Any]) -> None:
        self.signal = adc["signal"]
        self.sig_gain, self.sig_offset = two_point(adc["counts_lo"], adc["signal_lo"],
                                                   adc["counts_hi"], adc["signal_hi"])
        self.pos_gain, self.pos_offset = two_point(
            transmitter["signal_lo"], transmitter["position_lo_m"],
            transmitter["signal_hi"], transmitter["position_hi_m"])
        self.ne43 = self.signal == "ma" and adc["ne43"]
        self.ne43_low = adc["ne43_low_ma"]
        self.ne43_high = adc["ne43_high_ma"]

    def signal_of(self, counts: float) -> float:
        return counts * self.sig_gain + self.sig_offset

    def position_of(self, signal: float) -> float:
        return signal * self.pos_gain + self.pos_offset

    def signal_for_position(self, position_m: float) -> float:
        return (position_m - self.pos_offset) / self.pos_gain

    def counts_for_signal(self, signal: float) -> int:
        return round((signal - self.sig_offset) / self.sig_gain)


ADC_OPTIONS: dict[str, Key] = {
    "signal": Key(str, "ma", "what the transmitter outputs", choices=("ma", "volts")),
    "counts_lo": Key(float, 0.0, "ADC reading at signal_lo", "counts"),
    "signal_lo": Key(float, 0.0, "first calibration input", "mA or V"),
    "counts_hi": Key(float, 2_000_000.0, "ADC reading at signal_hi", "counts"),
    "signal_hi": Key(float, 20.0, "second calibration input", "mA or V"),
    "ne43": Key(bool, True, "NAMUR NE43 current check (signal = ma only)"),
    "ne43_low_ma": Key(float, 3.6, "at or below: broken wire / transmitter failed", "mA",
                       min=0.0, max=4.0),
    "ne43_high_ma": Key(float, 21.0, "at or above: short circuit / transmitter failed", "mA",
                        min=20.0, max=30.0),
}

TRANSMITTER_OPTIONS: dict[str, Key] = {
    "signal_lo": Key(float, 4.0, "transmitter output at position_lo_m", "mA or V"),
    "position_lo_m": Key(float, 0.0, "first calibration position", "m"),
    "signal_hi": Key(float, 20.0, "transmitter output at position_hi_m", "mA or V"),
    "position_hi_m": Key(float, 0.3, "second calibration position", "m"),
}


class SerialAdcSensor(Driver):
    OPTIONS: ClassVar[dict[str, Any]] = {
        **serial_link.link_options(),
        "framing": Key(str, "binary", "binary CRC frames or ASCII lines",
                       choices=("binary", "ascii")),
        "ascii_checksum": Key(bool, True, "ASCII lines carry '*CRC16'"),
        "mode": Key(str, "stream", "stream: device sends at its rate; poll: request/reply",
                    choices=("stream", "poll")),
        "stream_rate_hz": Key(float, 1000.0, "device's streaming rate (device setting; the HIL "
                              "server streams at it)", "Hz", min=1.0, max=20000.0),
        "poll_wait_us": Key(float, 0.0, "how long read() may wait for a poll reply "
                            "(0 = pipelined, reply used next cycle)", "us", min=0.0,
                            max=5000.0),
        "reply_timeout_ms": Key(float, 5.0, "a poll unanswered this long is re-sent", "ms",
                                min=0.1, max=1000.0),
        "stale_after_ms": Key(float, 3.0, "newest frame older than this: STALE", "ms",
                              min=0.1, max=10000.0),
        "fault_after_ms": Key(float, 20.0, "no valid frame for this long: FAULT", "ms",
                              min=0.1, max=60000.0),
        "seq_freeze_frames": Key(int, 5, "frames in a row with an unchanged sequence counter: "
                                 "FAULT (frozen converter)", min=2, max=100000),
        "bad_frames_fault": Key(int, 10, "bad frames (CRC, garbage, bad line) in a row with no "
                                "good one: FAULT", min=1, max=100000),
        "open_timeout_s": Key(float, 2.0, "open() waits this long for a first valid frame",
                              "s", min=0.0, max=60.0),
        "hil_noise_counts": Key(int, 0, "HIL server only: +- this many counts of noise on each "
                                "sample, as a real converter's last counts flicker (the rig "
                                "ignores it)", "counts", min=0, max=1_000_000),
        "adc": ADC_OPTIONS,
        "transmitter": TRANSMITTER_OPTIONS,
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.options = options
        self.cal = Calibration(options["adc"], options["transmitter"])
        self.settings = serial_link.link_settings(options, options["framing"] == "ascii",
                                                  options["ascii_checksum"])
        self.poll = options["mode"] == "poll"
        self.stream = not self.poll
        self.clock = DeviceClock(int(1e9 / options["stream_rate_hz"]),
                                 int(options["fault_after_ms"] * 1e6))
        self.poll_wait_ns = int(options["poll_wait_us"] * 1000)
        self.reply_timeout_ns = int(options["reply_timeout_ms"] * 1e6)
        self.stale_ns = int(options["stale_after_ms"] * 1e6)
        self.fault_ns = int(options["fault_after_ms"] * 1e6)
        self.freeze_frames = options["seq_freeze_frames"]
        self.bad_fault = options["bad_frames_fault"]
        if options["framing"] == "binary":
            frame_bytes = codec.frame_len(codec.SAMPLE, len(self.settings["sync"]))
        else:
            frame_bytes = len(codec.encode_ascii(255, -2_000_000, options["ascii_checksum"]))
        self.frame_bytes = frame_bytes
        # the value was converted before its last byte left the device: date it back by
        # the frame's wire time (the device's own conversion delay is unknown here)
        self.wire_ns = int(serial_link.wire_time_s(frame_bytes, options["baudrate"]) * 1e9)
        sync = self.settings["sync"]
        self._requests = [codec.encode_request(i, sync) for i in range(256)] \
            if options["framing"] == "binary" else [codec.ASCII_REQUEST] * 256
        self.sample = PositionSample()
        self.link: serial_link.SerialLink | None = None
        # fixed reasons: built once so a stale run allocates nothing per cycle
        self._r_no_sample = "no valid frame yet"
        self._r_stale = f"newest frame older than {options['stale_after_ms']} ms"
        self._r_timeout = f"no valid frame for {options['fault_after_ms']} ms"
        self._r_not_open = "port not open"
        self._r_restart = "polling restarted, waiting for a reply"
        self._reset()

    def _reset(self) -> None:
        self.have_seq = False
        self.last_seq = -1
        self.repeats = 0
        self.bad_run = 0
        self.last_bad = ""
        self.signal_fault: str | None = None
        self.outstanding = False
        self.req_seq = 0
        self.req_sent_ns = 0
        self.last_read_ns = 0
        self.poll_restart_ns = 0
        self.opened_ns = 0
        self.frames = 0  # valid frames with a new sequence number
        self.seq_gaps = 0  # frames lost, from sequence numbers
        self.repeated = 0  # frames with an unchanged sequence number
        self.crc_errors = 0
        self.bad_lines = 0
        self.garbage_bytes = 0
        self.timeouts = 0  # poll requests that got no reply in reply_timeout_ms
        self.polls = 0
        self.sample = PositionSample()
        self.clock.reset()

    # -- open / close -------------------------------------------------------------------------

    def open(self) -> None:
        if self.link is not None:
            return
        if not self.settings["port"]:
            raise ValueError("sensor.port: no serial port configured")
        link = serial_link.acquire(self.settings)
        if link.on_sample is not None:
            serial_link.release(link)
            raise ValueError(f"{self.settings['port']}: another sensor already reads this port")
        self._reset()
        link.on_sample = self._on_sample
        link.on_bad = self._on_bad
        self.link = link
        self.opened_ns = time.monotonic_ns()
        deadline = self.opened_ns + int(self.options["open_timeout_s"] * 1e9)
        while self.frames == 0 and time.monotonic_ns() < deadline and link.error is None:
            self.read()
            link.wait_readable(5.0)

    def close(self) -> None:
        link = self.link
        if link is None:
            return
        self.link = None
        link.on_sample = None
        link.on_bad = None
        serial_link.release(link)

    # -- frame handlers (called from link.service(), inside read()) ----------------------------

    def _on_sample(self, seq: int, value: float, stamp_ns: int) -> None:
        self.outstanding = False
        self.bad_run = 0
        if self.have_seq and seq == self.last_seq:
            self.repeated += 1
            self.repeats += 1
            return
        gap = (seq - self.last_seq - 1) & 0xFF if self.have_seq else -1
        if gap > 0:
            self.seq_gaps += gap
        self.have_seq = True
        self.last_seq = seq
        self.repeats = 0
        self.frames += 1
        cal = self.cal
        signal = value * cal.sig_gain + cal.sig_offset
        if cal.ne43 and (signal <= cal.ne43_low or signal >= cal.ne43_high):
            kind = "broken wire" if signal <= cal.ne43_low else "short circuit"
            self.signal_fault = f"NE43: {signal:.2f} mA out of range ({kind})"
            return
        self.signal_fault = None
        sample = self.sample
        sample.position_m = signal * cal.pos_gain + cal.pos_offset
        # streaming: on the board's clock (drivers/device_clock.py), the sequence counter
        # says how many conversions lie between this value and the previous one
        seen = stamp_ns - self.wire_ns
        sample.stamp_ns = self.clock.stamp(seen, gap + 1, 256) if self.stream else seen

    def _on_bad(self, kind: int, nbytes: int) -> None:
        self.bad_run += 1
        if kind == codec.BAD_CRC:
            self.crc_errors += 1
            self.last_bad = "bad CRC"
        elif kind == codec.BAD_LINE:
            self.bad_lines += 1
            self.last_bad = "malformed line"
        else:
            self.garbage_bytes += nbytes
            self.last_bad = "garbage bytes"

    # -- the cycle -------------------------------------------------------------------------------

    def read(self) -> PositionSample:
        sample = self.sample
        try:
            link = self.link
            if link is None:
                sample.status = FAULT
                sample.reason = self._r_not_open
                return sample
            if self.poll:
                now = time.monotonic_ns()
                if now - self.last_read_ns > self.stale_ns:
                    # read() was not called for a while (start-up): nobody polled, so the
                    # newest reply is old through no fault of the device
                    self.poll_restart_ns = now - self.wire_ns
                self.last_read_ns = now
            link.service()
            if self.poll and link.error is None:
                now = time.monotonic_ns()
                if self.outstanding and now - self.req_sent_ns > self.reply_timeout_ns:
                    self.timeouts += 1
                    self.outstanding = False
                if not self.outstanding:
                    self.req_seq = (self.req_seq + 1) & 0xFF
                    if link.write(self._requests[self.req_seq]):
                        self.outstanding = True
                        self.req_sent_ns = now
                        self.polls += 1
                if self.poll_wait_ns:
                    deadline = now + self.poll_wait_ns
                    while self.outstanding and link.error is None:
                        left = deadline - time.monotonic_ns()
                        if left <= 0:
                            break
                        if link.wait_readable(left * 1e-6):
                            link.service()
            now = time.monotonic_ns()
            stamp = sample.stamp_ns
            sample.age_ns = now - stamp if stamp else 0
            if link.error is not None:
                sample.status = FAULT
                sample.reason = link.error
            elif self.signal_fault is not None:
                sample.status = FAULT
                sample.reason = self.signal_fault
            elif self.repeats + 1 >= self.freeze_frames:
                sample.status = FAULT
                sample.reason = (f"sequence counter frozen at {self.last_seq} for "
                                 f"{self.repeats + 1} frames")
            elif self.bad_run >= self.bad_fault:
                sample.status = FAULT
                sample.reason = f"{self.bad_run} bad frames in a row (last: {self.last_bad})"
            elif 0 < stamp < self.poll_restart_ns and now - self.poll_restart_ns <= self.fault_ns:
                sample.status = STALE
                sample.reason = self._r_restart
            elif not stamp:
                if now - self.opened_ns > self.fault_ns:
                    sample.status = FAULT
                    sample.reason = self._r_timeout
                else:
                    sample.status = STALE
                    sample.reason = self._r_no_sample
            elif sample.age_ns > self.fault_ns:
                sample.status = FAULT
                sample.reason = self._r_timeout
            elif sample.age_ns > self.stale_ns:
                sample.status = STALE
                sample.reason = self._r_stale
            else:
                sample.status = OK
                sample.reason = ""
        except Exception as exc:  # the cycle must go on; the supervisor trips on FAULT
            sample.status = FAULT
            sample.reason = f"serial ADC driver error: {exc!r}"
        return sample
