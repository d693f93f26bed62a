"""Serial ADC: frame codec (CRC vectors, round trips), scanner, and the driver over a real pty."""

from __future__ import annotations

import os
import pty
import threading
import time
import tty
from collections.abc import Iterator
from typing import Any

import pytest
from ehss_rt.drivers import serial_codec as codec
from ehss_rt.drivers import serial_link
from ehss_rt.drivers.base import FAULT, OK, STALE
from ehss_rt.drivers.serial_adc import SerialAdcSensor
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehss_rt.config import _validate

# -- CRC-16/MODBUS ---------------------------------------------------------------------------


def test_crc_check_value() -> None:
    assert codec.crc16_modbus(b"123456789") == 0x4B37  # the catalogue check value


def test_crc_modbus_request_vector() -> None:
    # read holding registers 0..9 of unit 1: the CRC on the wire is C5 CD (low byte first)
    assert codec.crc16_modbus(bytes.fromhex("01030000000A")) == 0xCDC5


def test_crc_empty_and_slice() -> None:
    assert codec.crc16_modbus(b"") == 0xFFFF
    data = b"xx123456789yy"
    assert codec.crc16_modbus(data, 2, 11) == 0x4B37


# -- binary frames ---------------------------------------------------------------------------

syncs = st.lists(st.integers(0, 255), min_size=0, max_size=3).flatmap(
    lambda rest: st.integers(0x80, 0xFF).map(lambda first: bytes([first, *rest])))
seqs = st.integers(0, 255)
i32 = st.integers(-(2**31), 2**31 - 1)
i16 = st.integers(-32768, 32767)


@given(sync=syncs, seq=seqs, counts=i32)
def test_sample_round_trip(sync: bytes, seq: int, counts: int) -> None:
    frame = codec.encode_sample(seq, counts, sync)
    assert len(frame) == codec.frame_len(codec.SAMPLE, len(sync))
    assert codec.decode_frame(frame, sync) == (codec.SAMPLE, seq, (counts,))


@given(sync=syncs, seq=seqs)
def test_request_round_trip(sync: bytes, seq: int) -> None:
    frame = codec.encode_request(seq, sync)
    assert codec.decode_frame(frame, sync) == (codec.REQUEST, seq, ())


@given(sync=syncs, seq=seqs, counts=i16, enable=st.booleans())
def test_dac_round_trip(sync: bytes, seq: int, counts: int, enable: bool) -> None:
    frame = codec.encode_dac(seq, counts, enable, sync)
    flags = codec.DAC_ENABLE if enable else 0
    assert codec.decode_frame(frame, sync) == (codec.DAC, seq, (flags, counts))


@given(sync=syncs, seq=seqs, flags=st.integers(0, 7), counts=i16)
def test_status_round_trip(sync: bytes, seq: int, flags: int, counts: int) -> None:
    frame = codec.encode_status(seq, flags, counts, sync)
    assert codec.decode_frame(frame, sync) == (codec.STATUS, seq, (flags, counts))


@given(sync=syncs, watchdog=st.integers(0, 65535), safe=i16)
def test_config_round_trip(sync: bytes, watchdog: int, safe: int) -> None:
    frame = codec.encode_config(watchdog, safe, sync=sync)
    assert codec.decode_frame(frame, sync) == (codec.CONFIG, 0, (watchdog, safe))


@given(seq=seqs, counts=i32, bit=st.integers(0, 8 * 8 - 1))
def test_any_single_bit_error_is_caught(seq: int, counts: int, bit: int) -> None:
    frame = bytearray(codec.encode_sample(seq, counts))
    frame[2 + bit // 8] ^= 1 << (bit % 8)  # a bit of type..CRC
    with pytest.raises(ValueError):
        codec.decode_frame(bytes(frame))


# -- ASCII lines -----------------------------------------------------------------------------


@given(seq=seqs, value=st.one_of(i32, st.floats(-1e9, 1e9, allow_nan=False)),
       checksum=st.booleans())
def test_ascii_round_trip(seq: int, value: float, checksum: bool) -> None:
    line = codec.encode_ascii(seq, value, checksum)
    assert line.endswith(b"\r\n")
    got_seq, got_value = codec.decode_ascii(line[:-2], checksum)
    assert got_seq == seq
    assert got_value == float(value)


def test_ascii_known_line() -> None:
    line = codec.encode_ascii(17, -123456)
    text = b"17,-123456"
    assert line == b"$" + text + f"*{codec.crc16_modbus(text):04X}\r\n".encode()


@pytest.mark.parametrize("bad", [b"", b"17,5*0000", b"$17,5*0000", b"$17;5", b"$300,5",
                                 b"$17,nan", b"$x,5", b"$17,5*12"])
def test_ascii_rejects(bad: bytes) -> None:
    with pytest.raises(ValueError):
        codec.decode_ascii(bad, checksum=b"*" in bad or bad == b"$17,5")


# -- the scanner -----------------------------------------------------------------------------


def _events(scanner: codec.FrameScanner) -> list[tuple[int, int, Any]]:
    out = []
    while kind := scanner.next():
        if kind == codec.BINARY:
            out.append((kind, scanner.seq, scanner.fields))
        elif kind == codec.ASCII:
            out.append((kind, scanner.seq, scanner.value))
        else:
            out.append((kind, 0, scanner.skipped if kind == codec.GARBAGE else None))
    return out


@given(frames=st.lists(st.tuples(seqs, i32), min_size=1, max_size=20),
       cuts=st.lists(st.integers(1, 40), min_size=1, max_size=30), ascii_lines=st.booleans())
def test_scanner_finds_every_frame_whatever_the_chunking(
        frames: list[tuple[int, int]], cuts: list[int], ascii_lines: bool) -> None:
    if ascii_lines:
        stream = b"".join(codec.encode_ascii(s, c) for s, c in frames)
    else:
        stream = b"".join(codec.encode_sample(s, c) for s, c in frames)
    scanner = codec.FrameScanner(ascii_lines=ascii_lines)
    got: list[tuple[int, float]] = []
    pos = 0
    i = 0
    while pos < len(stream):
        step = cuts[i % len(cuts)]
        scanner.feed(stream[pos:pos + step])
        pos += step
        i += 1
        for kind, seq, val in _events(scanner):
            assert kind in (codec.BINARY, codec.ASCII)
            got.append((seq, val if ascii_lines else val[0]))
    assert got == [(s, float(c) if ascii_lines else c) for s, c in frames]


@given(junk=st.binary(min_size=1, max_size=50), seq=seqs, counts=i32)
def test_scanner_resyncs_after_garbage(junk: bytes, seq: int, counts: int) -> None:
    scanner = codec.FrameScanner()
    scanner.feed(junk + codec.encode_sample(seq, counts))
    events = _events(scanner)
    good = [e for e in events if e[0] == codec.BINARY]
    # the real frame is always found; junk may itself hold a valid-looking frame only if it
    # carries a correct CRC, which random junk essentially never does -- allow it anyway
    assert good and good[-1][1:] == (seq, (counts,))


def test_scanner_bad_crc_then_good_frame() -> None:
    bad = bytearray(codec.encode_sample(1, 100))
    bad[-1] ^= 0xFF
    scanner = codec.FrameScanner()
    scanner.feed(bytes(bad) + codec.encode_sample(2, 200))
    kinds = [e[0] for e in _events(scanner)]
    assert kinds[0] == codec.BAD_CRC
    assert kinds[-1] == codec.BINARY


@given(data=st.binary(max_size=300))
def test_scanner_never_raises_on_noise(data: bytes) -> None:
    scanner = codec.FrameScanner(ascii_lines=True)
    scanner.feed(data)
    _events(scanner)
    assert len(scanner.buf) <= codec.FrameScanner.MAX_BUFFER


def test_sync_must_not_be_ascii() -> None:
    with pytest.raises(ValueError):
        codec.FrameScanner(sync=b"$A")


# -- the driver over a real pty --------------------------------------------------------------


@pytest.fixture
def port() -> Iterator[tuple[int, str]]:
    master, slave = pty.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


def options(path: str, **over: Any) -> dict[str, Any]:
    # These tests write frames by hand, far apart, and read them milliseconds later: their
    # values are honestly that old (the driver dates a frame from the drain before it, not
    # from when it saw it), so the age limits are wide unless a test is about age. A slow
    # nominal stream rate keeps the device-clock stamps out of their way.
    base = {"port": path, "open_timeout_s": 0.0, "stream_rate_hz": 1.0,
            "stale_after_ms": 200.0, "fault_after_ms": 1000.0}
    return _validate(SerialAdcSensor.OPTIONS, {**base, **over}, "sensor")


def counts_for(sensor: SerialAdcSensor, position_m: float) -> int:
    cal = sensor.cal
    return cal.counts_for_signal(cal.signal_for_position(position_m))


def drain(master: int) -> bytes:
    try:
        return os.read(master, 4096)
    except (BlockingIOError, OSError):
        return b""


def test_calibration_two_point() -> None:
    sensor = SerialAdcSensor(options("/dev/null"), {})
    cal = sensor.cal
    assert cal.signal_of(400_000) == pytest.approx(4.0)  # 10 nA per count
    assert cal.position_of(4.0) == pytest.approx(0.0)
    assert cal.position_of(20.0) == pytest.approx(0.3)
    assert cal.position_of(12.0) == pytest.approx(0.15)


def test_stream_newest_frame_wins(port: tuple[int, str]) -> None:
    master, path = port
    with SerialAdcSensor(options(path), {}) as sensor:
        assert sensor.read().status == STALE  # nothing yet
        positions = [0.10, 0.11, 0.12]
        os.write(master, b"".join(codec.encode_sample(i + 1, counts_for(sensor, p))
                                  for i, p in enumerate(positions)))
        time.sleep(0.01)
        sample = sensor.read()
        assert sample.status == OK, sample.reason
        assert sample.position_m == pytest.approx(0.12, abs=1e-6)
        assert sample.age_ns > 0
        assert sensor.frames == 3 and sensor.seq_gaps == 0
        assert sensor.link is not None and sensor.link.low_latency is False  # a pty: caught


def test_ascii_stream_and_sequence_gaps(port: tuple[int, str]) -> None:
    master, path = port
    # seq 10 then 13 at once: three conversions in the time since the open's drain, which
    # a 1 Hz board cannot have made (too fast: a fault), a 1 kHz one can
    with SerialAdcSensor(options(path, framing="ascii", stream_rate_hz=1000.0), {}) as sensor:
        c = counts_for(sensor, 0.2)
        time.sleep(0.005)
        os.write(master, codec.encode_ascii(10, c) + codec.encode_ascii(13, c))
        time.sleep(0.01)
        sample = sensor.read()
        assert sample.status == OK, sample.reason
        assert sample.position_m == pytest.approx(0.2, abs=1e-6)
        assert sensor.seq_gaps == 2  # 11 and 12 lost


def test_volts_transmitter(port: tuple[int, str]) -> None:
    master, path = port
    opts = options(path, adc={"signal": "volts", "counts_hi": 1_000_000.0, "signal_hi": 10.0},
                   transmitter={"signal_lo": 0.0, "signal_hi": 10.0})
    with SerialAdcSensor(opts, {}) as sensor:
        os.write(master, codec.encode_sample(1, 500_000))  # 5 V: mid stroke
        time.sleep(0.01)
        sample = sensor.read()
        assert sample.status == OK
        assert sample.position_m == pytest.approx(0.15)


def test_read_does_not_wait_for_frames(port: tuple[int, str]) -> None:
    """Structural: many reads between slow frames see few distinct frames."""
    master, path = port
    stop = threading.Event()

    def device() -> None:
        seq = 0
        while not stop.is_set():
            seq += 1
            os.write(master, codec.encode_sample(seq, 1_200_000))
            stop.wait(0.02)

    with SerialAdcSensor(options(path, stale_after_ms=1000.0, fault_after_ms=5000.0),
                         {}) as sensor:
        t = threading.Thread(target=device, daemon=True)
        t.start()
        try:
            reads = 0
            while sensor.frames < 5:
                sensor.read()
                reads += 1
        finally:
            stop.set()
            t.join()
    # had read() waited for the next frame, reads would equal frames
    assert reads > 20 * sensor.frames


def test_poll_pipelined_never_waits(port: tuple[int, str]) -> None:
    master, path = port
    # the peer below answers ~5 ms after the poll: within this reply timeout
    with SerialAdcSensor(options(path, mode="poll", poll_wait_us=0.0, reply_timeout_ms=100.0),
                         {}) as sensor:
        sample = sensor.read()  # sends request 1; no reply yet and it does not wait
        assert sample.status == STALE
        time.sleep(0.005)
        request = drain(master)
        ftype, seq, _ = codec.decode_frame(request)
        assert ftype == codec.REQUEST
        os.write(master, codec.encode_sample(seq, counts_for(sensor, 0.05)))
        time.sleep(0.005)
        sample = sensor.read()  # collects the reply, sends the next request
        assert sample.status == OK, sample.reason
        assert sample.position_m == pytest.approx(0.05, abs=1e-6)
        assert sensor.polls == 2


def test_poll_waits_for_the_reply_within_budget(port: tuple[int, str]) -> None:
    master, path = port
    stop = threading.Event()

    def device() -> None:  # answers every request at once, echoing its sequence number
        scanner = codec.FrameScanner()
        while not stop.is_set():
            data = drain(master)
            if not data:
                time.sleep(0.0001)
                continue
            scanner.feed(data)
            while kind := scanner.next():
                if kind == codec.BINARY and scanner.ftype == codec.REQUEST:
                    os.write(master, codec.encode_sample(scanner.seq, 1_200_000))

    t = threading.Thread(target=device, daemon=True)
    t.start()
    try:
        opts = options(path, mode="poll", poll_wait_us=5000.0, stale_after_ms=1000.0)
        with SerialAdcSensor(opts, {}) as sensor:
            same_call = 0
            for _ in range(20):
                sample = sensor.read()
                assert sample.status == OK, sample.reason
                same_call += sensor.last_seq == sensor.req_seq and not sensor.outstanding
            # the reply to this read's own request came back inside the read (pipelined
            # polling would always be one request behind); a noisy VM may miss a few
            assert same_call >= 15
    finally:
        stop.set()
        t.join()


def test_poll_budget_bounds_the_wait(port: tuple[int, str]) -> None:
    """A device that never answers: each read() gives up after its budget (by count)."""
    master, path = port
    opts = options(path, mode="poll", poll_wait_us=1000.0, reply_timeout_ms=1.0,
                   fault_after_ms=5.0)
    with SerialAdcSensor(opts, {}) as sensor:
        statuses = [sensor.read().status for _ in range(30)]
        time.sleep(0.01)
        statuses.append(sensor.read().status)
        requests = drain(master)
    assert statuses[-1] == FAULT and sensor.frames == 0
    # each read re-sent a timed-out request: it returned instead of waiting for a reply
    assert requests.count(bytes(codec.DEFAULT_SYNC)) >= 20


def test_ne43_broken_wire_and_short(port: tuple[int, str]) -> None:
    master, path = port
    with SerialAdcSensor(options(path), {}) as sensor:
        os.write(master, codec.encode_sample(1, 360_000))  # 3.6 mA: at the limit
        time.sleep(0.01)
        sample = sensor.read()
        assert sample.status == FAULT and "broken wire" in sample.reason
        os.write(master, codec.encode_sample(2, 2_100_000))  # 21 mA
        time.sleep(0.01)
        sample = sensor.read()
        assert sample.status == FAULT and "short circuit" in sample.reason
        os.write(master, codec.encode_sample(3, 1_200_000))  # back in range
        time.sleep(0.01)
        assert sensor.read().status == OK


def test_frozen_sequence_counter(port: tuple[int, str]) -> None:
    master, path = port
    with SerialAdcSensor(options(path, seq_freeze_frames=4), {}) as sensor:
        frame = codec.encode_sample(7, 1_200_000)
        os.write(master, frame * 3)
        time.sleep(0.01)
        assert sensor.read().status == OK  # 3 frames, one new value
        os.write(master, frame)
        time.sleep(0.01)
        sample = sensor.read()
        assert sample.status == FAULT and "frozen" in sample.reason
        assert sensor.repeated == 3
        os.write(master, codec.encode_sample(8, 1_200_000))
        time.sleep(0.01)
        assert sensor.read().status == OK


def test_bad_crc_and_garbage_fault(port: tuple[int, str]) -> None:
    master, path = port
    with SerialAdcSensor(options(path, bad_frames_fault=5), {}) as sensor:
        os.write(master, codec.encode_sample(1, 1_200_000))
        time.sleep(0.01)
        assert sensor.read().status == OK
        bad = bytearray(codec.encode_sample(2, 1_200_000))
        bad[5] ^= 0x01
        os.write(master, (bytes(bad) + b"\x01\x02noise\x03") * 3)
        time.sleep(0.01)
        sample = sensor.read()
        assert sample.status == FAULT and "bad frames in a row" in sample.reason
        assert sensor.crc_errors == 3 and sensor.garbage_bytes > 0
        assert sample.position_m == pytest.approx(0.15)  # the last good value is kept


def test_stale_then_fault_by_age(port: tuple[int, str]) -> None:
    master, path = port
    with SerialAdcSensor(options(path, stream_rate_hz=1000.0, stale_after_ms=20.0,
                                 fault_after_ms=80.0), {}) as sensor:
        sensor.read()  # the port drained: a frame seen next was sent after this
        os.write(master, codec.encode_sample(1, 1_200_000))
        time.sleep(0.001)
        sample = sensor.read()
        assert sample.status == OK, sample.reason
        time.sleep(0.03)
        sample = sensor.read()
        assert sample.status == STALE and "older than" in sample.reason
        time.sleep(0.06)
        sample = sensor.read()
        assert sample.status == FAULT and "no valid frame" in sample.reason


def test_disconnect_is_a_fault_and_read_never_raises() -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    sensor = SerialAdcSensor(options(path), {})
    sensor.open()
    try:
        os.write(master, codec.encode_sample(1, 1_200_000))
        time.sleep(0.01)
        assert sensor.read().status == OK
        os.close(master)
        os.close(slave)
        time.sleep(0.01)
        for _ in range(3):
            sample = sensor.read()
            assert sample.status == FAULT
            assert "disconnect" in sample.reason or "failed" in sample.reason
    finally:
        sensor.close()
    assert sensor.read().status == FAULT  # closed: still no exception


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(noise=st.binary(max_size=200))
def test_read_never_raises_on_any_input(port: tuple[int, str], noise: bytes) -> None:
    master, path = port
    sensor = SerialAdcSensor(options(path, framing="ascii"), {})
    sensor.open()
    try:
        os.write(master, noise)
        time.sleep(0.001)
        sample = sensor.read()
        assert sample.status in (OK, STALE, FAULT)
    finally:
        sensor.close()
        drain(master)


def test_shared_port_settings_must_agree(port: tuple[int, str]) -> None:
    _, path = port
    with SerialAdcSensor(options(path), {}):
        from ehss_rt.drivers.serial_dac import SerialDacOutput

        dac_opts = _validate(SerialDacOutput.OPTIONS, {"port": path, "baudrate": 115200},
                             "valve.serial")
        with pytest.raises(ValueError, match="baudrate"):
            SerialDacOutput(dac_opts, {}).open()
    assert path not in serial_link._LINKS  # released on close


def test_poll_after_a_pause_is_stale_not_fault(port: tuple[int, str]) -> None:
    """Nobody polled during a pause (start-up between open and the loop): the old reply is
    STALE until the next one, not a device fault."""
    master, path = port
    # the value is dated when its poll went out: some 5 ms old when read here (more on a
    # loaded machine), so the limits leave room for that; the pause is longer than all
    with SerialAdcSensor(options(path, mode="poll", stale_after_ms=40.0, fault_after_ms=80.0,
                                 reply_timeout_ms=30.0), {}) as sensor:
        sensor.read()
        time.sleep(0.003)
        _, seq, _ = codec.decode_frame(drain(master))
        os.write(master, codec.encode_sample(seq, 1_200_000))
        time.sleep(0.002)
        assert sensor.read().status == OK
        time.sleep(0.15)  # the pause: longer than fault_after_ms
        sample = sensor.read()
        assert sample.status == STALE and "restarted" in sample.reason
        time.sleep(0.003)
        _, seq, _ = codec.decode_frame(drain(master)[-6:])
        os.write(master, codec.encode_sample(seq, 1_200_000))
        time.sleep(0.002)
        assert sensor.read().status == OK


def test_stamps_follow_the_device_clock(port: tuple[int, str]) -> None:
    """Frames delivered late and in a burst keep their device-clock spacing: an old value
    and a fresh one are one device period apart per sequence step, not microseconds; and none
    is dated later than it was seen or earlier than the drain before it allows."""
    master, path = port
    with SerialAdcSensor(options(path, stream_rate_hz=1000.0, fault_after_ms=500.0,
                                 stale_after_ms=400.0), {}) as sensor:
        before = time.monotonic_ns()
        sensor.read()  # the drain: it starts after `before`
        os.write(master, codec.encode_sample(1, 1_200_000))
        while sensor.frames == 0:  # seen as soon as it can be: the device's clock anchors here
            sensor.read()
        first = sensor.sample.stamp_ns
        # no earlier than the drain less the frame's wire time (10 bytes at 460800 Bd) and one
        # board period of slack
        assert before - 217_000 - 1_000_000 <= first <= time.monotonic_ns()
        time.sleep(0.03)  # frames 2..28 lost; 29..31 converted since, delivered in a burst
        stamps: list[int] = []

        def spy(seq: int, value: float, seen_ns: int) -> None:
            SerialAdcSensor._on_sample(sensor, seq, value, seen_ns)
            stamps.append(sensor.sample.stamp_ns)

        assert sensor.link is not None
        sensor.link.on_sample = spy
        os.write(master, b"".join(codec.encode_sample(s, 1_200_000 + s) for s in (29, 30, 31)))
        time.sleep(0.002)
        sample = sensor.read()
        seen_bound = time.monotonic_ns()
        assert sample.status == OK, sample.reason
        assert sensor.seq_gaps == 27
        # 30 periods by the counter, each of the three stamps pulled toward its sighting by
        # 1/64 of the way at most (drivers/device_clock.py)
        assert 30e6 <= sample.stamp_ns - first <= 30e6 + 3 * (seen_bound - first) / 64
        # one period apart, pulled toward the sighting by 1/64 of the way at most
        assert 1_000_000 <= stamps[1] - stamps[0] <= 1_000_000 + (seen_bound - first) / 64
        # a device that ran early (a frame seen before its predicted time) is stamped when seen
        time.sleep(0.002)
        os.write(master, codec.encode_sample(40, 1_200_000))
        time.sleep(0.002)
        seen_bound = time.monotonic_ns()
        assert sensor.read().stamp_ns <= seen_bound
