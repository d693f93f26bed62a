"""Position from a serial ADC: binary CRC frames or ASCII lines, streamed or polled.

The transmitter's analog signal (0..10 V or 4..20 mA) is digitised by an ADC board that sends
counts over a UART (frame formats: :mod:`drivers.serial_codec`). Two calibrations turn counts
into metres, each two-point linear: the ADC's (counts at two known inputs) and the
transmitter's (signal at two known positions), so either can be redone on its own.

``read()`` never raises and never blocks longer than ``poll_wait_us`` plus the time to drain
the port (bounded: :data:`serial_link.SerialLink.MAX_DRAIN_CHUNKS`). What it guarantees:

* Streaming, newest wins however long the backlog: the port is drained to empty each cycle
  and only the newest valid frame counts. Its stamp is the oldest time consistent with the
  device's sequence counter and with the previous drain (drivers/device_clock.py): a value
  whose age cannot be known is dated as old as it may be, never as fresh.
* Sequence numbers, window rule: the forward distance ``d = (seq - last) mod 256`` of a frame
  decides. ``d == 0``: a duplicate (counted; ``seq_freeze_frames`` of them in a row is a frozen
  converter). ``1 <= d < 128``: new, ``d - 1`` frames lost. ``d >= 128``: older than the last
  one (reordered or replayed): rejected and counted, never taken as a 250-frame gap. After
  more than 128 device periods without a frame the window means nothing and the next frame
  is taken as new (its stamp is then bounded by the drain, as above).
* Polling: one poll outstanding at a time, with a deadline (``reply_timeout_ms``). Every poll
  carries a sequence number (binary REQUEST seq, ASCII ``?<seq>``) and its reply must echo
  it: a late reply to an older poll can never pass for the current one's, however late.
  A reply after its deadline, to another poll, or to none is discarded and counted
  (``late_replies``). The value is stamped when its poll was sent: its age counts from the
  question, not the answer. A timed-out poll refreshes nothing, so the value ages into STALE
  and FAULT; the next poll (a new number) goes out at once.

Status (the age rule is :mod:`drivers.sample_age`, shared with the CAN sensor):

* FAULT: port gone; NE43 current out of range; sequence counter frozen; a run of bad frames;
  no valid frame for ``fault_after_ms``; a board streaming faster than ``stream_rate_hz``
  (more frames counted than time passed, drivers/device_clock.py: latched until reopened).
* STALE: the newest valid frame is older than ``stale_after_ms`` (or none yet).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

from ehss_rt.drivers import serial_codec as codec
from ehss_rt.drivers import serial_link
from ehss_rt.drivers.base import FAULT, STALE, Driver, PositionSample
from ehss_rt.drivers.device_clock import DeviceClock
from ehss_rt.drivers.sample_age import AgeLimits

from ehss_rt.schema import ConfigError, Key


def two_point(x_lo: float, y_lo: float, x_hi: float, y_hi: float) -> tuple[float, float]:
    """(gain, offset) of the line through two calibration points: y = gain * x + offset."""
    if x_hi == x_lo:
        raise ConfigError("two-point calibration: the two points have the same input")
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
        "reply_timeout_ms": Key(float, 5.0, "a poll unanswered this long has timed out (a "
                                "reply after it is discarded); then the next poll goes out",
                                "ms", min=0.1, max=1000.0),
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
        self.binary = options["framing"] == "binary"
        self.period_ns = int(1e9 / options["stream_rate_hz"])
        # pulled toward its sighting only while the previous drain is within the stale limit
        self.clock = DeviceClock(self.period_ns, int(options["fault_after_ms"] * 1e6),
                                 int(options["stale_after_ms"] * 1e6))
        # A board sends a conversion within one of its periods, an adapter with the low-latency
        # flag passes it on within a millisecond or so: bounded at 5 ms for slow streams.
        self.send_slack_ns = min(self.period_ns, 5_000_000)
        # beyond this long without a frame the 8-bit sequence window cannot order frames
        self.window_ns = 128 * self.period_ns
        self.poll_wait_ns = int(options["poll_wait_us"] * 1000)
        self.reply_timeout_ns = int(options["reply_timeout_ms"] * 1e6)
        self.ages = AgeLimits(options["stale_after_ms"], options["fault_after_ms"],
                              "valid frame")
        self.stale_ns = self.ages.stale_ns
        self.fault_ns = self.ages.fault_ns
        self.freeze_frames = options["seq_freeze_frames"]
        self.bad_fault = options["bad_frames_fault"]
        if self.binary:
            frame_bytes = codec.frame_len(codec.SAMPLE, len(self.settings["sync"]))
        else:
            frame_bytes = len(codec.encode_ascii(255, -2_000_000, options["ascii_checksum"]))
        self.frame_bytes = frame_bytes
        # the value was converted before its last byte left the device: date it back by
        # the frame's wire time (the device's own conversion delay is unknown here)
        self.wire_ns = int(serial_link.wire_time_s(frame_bytes, options["baudrate"]) * 1e9)
        sync = self.settings["sync"]
        self._requests = [codec.encode_request(i, sync) for i in range(256)] \
            if self.binary else [codec.encode_ascii_request(i) for i in range(256)]
        self.sample = PositionSample()
        self.link: serial_link.SerialLink | None = None
        # fixed reasons: built once so a stale run allocates nothing per cycle
        self._r_not_open = "port not open"
        self._r_too_fast = (f"the board streams faster than stream_rate_hz = "
                            f"{options['stream_rate_hz']:g} Hz (more frames than time "
                            f"passed): its values cannot be dated")
        self._r_restart = ("polling restarted, waiting for a reply" if self.poll else
                           "reading restarted, waiting for a frame taken since")
        self._r_poll_stale = (f"poll reply timed out ({options['reply_timeout_ms']} ms); "
                              f"newest value older than {options['stale_after_ms']} ms")
        self._r_poll_fault = (f"poll replies timed out: no valid reply for "
                              f"{options['fault_after_ms']} ms")
        # a pause in read() longer than this is a restart (see read())
        self.restart_after_ns = int(options["stale_after_ms"] * 1e6) if self.poll \
            else self.window_ns
        self.restart_slack_ns = 0 if self.poll else self.wire_ns + self.send_slack_ns
        self._reset()

    def _reset(self) -> None:
        self.have_seq = False
        self.last_seq = -1
        self.last_seen_ns = 0
        self.repeats = 0
        self.bad_run = 0
        self.last_bad = ""
        self.signal_fault: str | None = None
        self.outstanding = False
        self.req_seq = 0
        self.req_sent_ns = 0
        self.timeout_run = 0
        self.last_read_ns = 0
        self.restart_ns = 0
        self.opened_ns = 0
        self.frames = 0  # valid frames accepted as new values
        self.seq_gaps = 0  # frames lost, from sequence numbers
        self.repeated = 0  # frames with an unchanged sequence number (duplicates)
        self.out_of_order = 0  # frames older than the newest (window rule), rejected
        self.late_replies = 0  # poll replies after their deadline, or to no outstanding poll
        self.crc_errors = 0
        self.bad_lines = 0
        self.garbage_bytes = 0
        self.timeouts = 0  # polls that got no reply in reply_timeout_ms
        self.polls = 0
        self.sample = PositionSample()
        self.clock.reset()

    # -- open / close -------------------------------------------------------------------------

    def open(self) -> None:
        if self.link is not None:
            return
        if not self.settings["port"]:
            raise ConfigError("sensor.port: no serial port configured")
        link = serial_link.acquire(self.settings)
        if link.on_sample is not None:
            serial_link.release(link)
            raise ConfigError(f"{self.settings['port']}: another sensor already reads this port")
        self._reset()
        link.on_sample = self._on_sample
        link.on_bad = self._on_bad
        self.link = link
        self.opened_ns = self.last_read_ns = time.monotonic_ns()
        deadline = self.opened_ns + int(self.options["open_timeout_s"] * 1e9)
        while self.frames == 0 and time.monotonic_ns() < deadline and link.error is None:
            self.read()
            link.wait_readable(5.0)

    def close(self) -> None:
        try:
            link = self.link
            if link is None:
                return
            self.link = None
            link.on_sample = None
            link.on_bad = None
            serial_link.release(link)
        except Exception:  # noqa: S110 - closing must not raise; the port is gone either way
            pass

    # -- frame handlers (called from link.service(), inside read()) ----------------------------

    def _on_sample(self, seq: int, value: float, stamp_ns: int) -> None:
        self.bad_run = 0
        if self.poll:
            self._on_reply(seq, value, stamp_ns)
            return
        gap = -1
        if self.have_seq and stamp_ns - self.last_seen_ns <= self.window_ns:
            d = (seq - self.last_seq) & 0xFF
            if d == 0:
                self.repeated += 1
                self.repeats += 1
                return
            if d >= 128:  # behind the newest: reordered or replayed, not a long gap
                self.out_of_order += 1
                return
            gap = d - 1
            self.seq_gaps += gap
        self.have_seq = True
        self.last_seq = seq
        self.last_seen_ns = stamp_ns
        self.repeats = 0
        if self._accept(value):
            # on the board's clock (drivers/device_clock.py): the counter says how many
            # conversions lie between this value and the previous one; the previous drain
            # says how early it can have been completed (send_slack_ns for a board or an
            # adapter that passes a conversion on a little late)
            link = self.link
            after = link.rx_after_ns if link is not None else 0
            earliest = after - self.wire_ns - self.send_slack_ns if after else 0
            self.sample.stamp_ns = self.clock.stamp(stamp_ns - self.wire_ns, gap + 1, 256,
                                                    earliest)

    def _on_reply(self, seq: int, value: float, stamp_ns: int) -> None:
        if not self.outstanding or seq != self.req_seq \
                or stamp_ns - self.req_sent_ns > self.reply_timeout_ns:
            # late (its poll timed out), a duplicate, or not ours: discard
            self.late_replies += 1
            return
        self.outstanding = False
        self.timeout_run = 0
        self.have_seq = True
        self.last_seq = seq
        self.repeats = 0
        if self._accept(value):
            self.sample.stamp_ns = self.req_sent_ns  # converted after the poll reached it

    def _accept(self, value: float) -> bool:
        """A new value: NE43 check, then the position. False if the signal is a fault."""
        self.frames += 1
        cal = self.cal
        signal = value * cal.sig_gain + cal.sig_offset
        if cal.ne43 and (signal <= cal.ne43_low or signal >= cal.ne43_high):
            kind = "broken wire" if signal <= cal.ne43_low else "short circuit"
            self.signal_fault = f"NE43: {signal:.2f} mA out of range ({kind})"
            return False
        self.signal_fault = None
        self.sample.position_m = signal * cal.pos_gain + cal.pos_offset
        return True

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

    def _poll_cycle(self, link: serial_link.SerialLink) -> None:
        now = time.monotonic_ns()
        if self.outstanding and now - self.req_sent_ns > self.reply_timeout_ns:
            self.timeouts += 1
            self.timeout_run += 1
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

    def read(self) -> PositionSample:
        sample = self.sample
        try:
            link = self.link
            if link is None:
                sample.status = FAULT
                sample.reason = self._r_not_open
                return sample
            now = time.monotonic_ns()
            if now - self.last_read_ns > self.restart_after_ns:
                # read() was not called for a while (start-up, between open and the loop):
                # polling, nobody asked, so the newest reply is old through no fault of the
                # device; streaming, the sequence window lapsed, so the newest frame can only
                # be dated from the last drain, long ago. STALE, not FAULT, until a value
                # taken after this restart arrives.
                self.restart_ns = now - self.restart_slack_ns
            self.last_read_ns = now
            link.service()
            if self.poll and link.error is None:
                self._poll_cycle(link)
            now = time.monotonic_ns()
            stamp = sample.stamp_ns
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
            elif self.clock.too_fast:
                sample.status = FAULT
                sample.reason = self._r_too_fast
            elif self.bad_run >= self.bad_fault:
                sample.status = FAULT
                sample.reason = f"{self.bad_run} bad frames in a row (last: {self.last_bad})"
            elif 0 < stamp < self.restart_ns and now - self.restart_ns <= self.fault_ns:
                sample.age_ns = now - stamp
                sample.status = STALE
                sample.reason = self._r_restart
            elif self.timeout_run:
                self.ages.classify(sample, now, self.opened_ns, self._r_poll_fault,
                                   self._r_poll_stale)
            else:
                self.ages.classify(sample, now, self.opened_ns)
            if stamp:
                sample.age_ns = now - stamp
        except Exception as exc:  # the cycle must go on; the supervisor trips on FAULT
            sample.status = FAULT
            sample.reason = f"serial ADC driver error: {type(exc).__name__}: {exc}"
        return sample
