"""The serial ADC against a hostile board (tests/drivers/peers/serial_peer.py) on a real pty.

The peer is written from the frame spec alone. Each value it sends carries its conversion
index, and the peer records when each was taken, so every test can hold the driver to the
contract: a value reported OK is never older than its reported age (up to the documented
slack), and is a value of a valid frame that answers the current request.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from ehss_rt.drivers.base import FAULT, OK
from ehss_rt.drivers.serial_adc import SerialAdcSensor
from peers.serial_peer import (
    COUNTS_BASE,
    Poller,
    PtyPeer,
    Streamer,
    ascii_line,
    sample_frame,
)

from ehss_rt.config import _validate

# The driver's documented slack on a streamed value's age: it assumes a board sends a
# conversion within one of its periods (1 ms at 1 kHz) and dates the value back by the
# frame's wire time; half a millisecond more for the pty's own hand-over.
STREAM_SLACK_NS = 1_000_000 + 500_000


@pytest.fixture
def peer() -> Iterator[PtyPeer]:
    p = PtyPeer()
    try:
        yield p
    finally:
        p.close()


def options(path: str, **over: Any) -> dict[str, Any]:
    base = {"port": path, "open_timeout_s": 0.0, "stream_rate_hz": 1000.0}
    return _validate(SerialAdcSensor.OPTIONS, {**base, **over}, "sensor")


def counts_of(position_m: float) -> int:
    """The counts behind a position, from the default calibration as documented (0..2e6
    counts = 0..20 mA; 4..20 mA = 0..0.3 m), not from the driver's own calibration code."""
    ma = position_m / 0.3 * 16.0 + 4.0
    return round(ma * 100_000)


def index_of(position_m: float) -> int:
    return counts_of(position_m) - COUNTS_BASE


def check_honest_age(sample: Any, taken: list[int], now_ns: int, slack_ns: int) -> int:
    """An OK sample's value is one the peer sent, and is not older than reported (+ slack):
    its stamp is no later than when the value was truly taken."""
    k = index_of(sample.position_m)
    assert 0 <= k < len(taken), (k, len(taken))
    true_age = now_ns - taken[k]
    reported = now_ns - sample.stamp_ns
    assert sample.stamp_ns - slack_ns <= taken[k], (
        f"value {k} reported {reported / 1e6:.2f} ms old, truly {true_age / 1e6:.2f} ms")
    return k


def run_reads(sensor: SerialAdcSensor, taken: list[int], seconds: float,
              slack_ns: int) -> dict[int, int]:
    counts = {OK: 0, 1: 0, FAULT: 0}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sample = sensor.read()
        now = time.monotonic_ns()
        counts[sample.status] += 1
        if sample.status == OK:
            check_honest_age(sample, taken, now, slack_ns)
        time.sleep(0.001)
    return counts


# -- streaming: newest wins, honestly dated ---------------------------------------------------


@pytest.mark.parametrize("stall_s", [0.6, 2.0], ids=["600ms-all-kept", "2s-pty-overflows"])
def test_backlog_after_a_reader_stall_is_never_reported_fresh(peer: PtyPeer,
                                                              stall_s: float) -> None:
    """The issue's case: the reader stalls while a 1 kHz stream goes on. 600 ms fits in the
    pty (16 KiB here): the newest frame is fresh, but its 8-bit counter cannot say so. Two
    seconds overflow it: the board's newest frames are lost and the kernel holds only old
    ones, the case where one 4 KiB read returned a value 193 ms old as 0.3 ms old."""
    stream = Streamer(peer, 1000.0).start()
    try:
        with SerialAdcSensor(options(peer.path), {}) as sensor:
            before = run_reads(sensor, stream.taken, 0.15, STREAM_SLACK_NS)
            assert before[OK] > 0
            time.sleep(stall_s)
            sample = sensor.read()
            now = time.monotonic_ns()
            if sample.status == OK:
                check_honest_age(sample, stream.taken, now, STREAM_SLACK_NS)
            assert sensor.link is not None and sensor.link.backlog_dropped > 0
            after = run_reads(sensor, stream.taken, 0.15, STREAM_SLACK_NS)
            assert after[OK] > 0  # it recovers once frames flow again
    finally:
        stream.stop()


def test_held_transmitter_burst_is_dated_by_the_drain(peer: PtyPeer) -> None:
    """The board's transmitter holds 300 ms of frames and releases them at once."""
    stream = Streamer(peer, 1000.0).start()
    try:
        with SerialAdcSensor(options(peer.path, fault_after_ms=50.0), {}) as sensor:
            run_reads(sensor, stream.taken, 0.1, STREAM_SLACK_NS)
            stream.hold()
            counts = run_reads(sensor, stream.taken, 0.3, STREAM_SLACK_NS)
            assert counts[FAULT] > 0  # nothing fresh for 300 ms
            stream.release()
            run_reads(sensor, stream.taken, 0.1, STREAM_SLACK_NS)
    finally:
        stream.stop()


def _write_and_read(peer: PtyPeer, sensor: SerialAdcSensor, data: bytes) -> Any:
    sensor.read()  # the drain before: whatever comes next was sent after it
    peer.write(data)
    time.sleep(0.002)
    return sensor.read()


def position_of(counts: int) -> float:
    return (counts / 100_000 - 4.0) / 16.0 * 0.3


def test_out_of_order_and_duplicates_are_rejected_and_counted(peer: PtyPeer) -> None:
    opts = options(peer.path, stale_after_ms=100.0, fault_after_ms=500.0)
    with SerialAdcSensor(opts, {}) as sensor:
        sample = _write_and_read(peer, sensor, b"".join(
            sample_frame(s, COUNTS_BASE + s) for s in (20, 21, 22)))
        assert sample.status == OK
        assert sample.position_m == pytest.approx(position_of(COUNTS_BASE + 22), abs=1e-9)
        sample = _write_and_read(peer, sensor, sample_frame(15, COUNTS_BASE + 15))
        # seq 15 after 22 is old, not a 248-frame gap: rejected, the value stays
        assert sample.position_m == pytest.approx(position_of(COUNTS_BASE + 22), abs=1e-9)
        assert sensor.out_of_order == 1 and sensor.seq_gaps == 0
        sample = _write_and_read(peer, sensor, sample_frame(22, COUNTS_BASE + 99))
        assert sample.position_m == pytest.approx(position_of(COUNTS_BASE + 22), abs=1e-9)
        assert sensor.repeated == 1
        # the window: forward distance 128 is behind, 127 is ahead (126 frames lost)
        sample = _write_and_read(peer, sensor, sample_frame(22 + 128, COUNTS_BASE + 1))
        assert sensor.out_of_order == 2
        sample = _write_and_read(peer, sensor, sample_frame(22 + 127, COUNTS_BASE + 149))
        assert sample.position_m == pytest.approx(position_of(COUNTS_BASE + 149), abs=1e-9)
        assert sensor.seq_gaps == 126
        # and across the wrap: 255 -> 3 is ahead
        _write_and_read(peer, sensor, sample_frame(255, COUNTS_BASE + 255))
        sample = _write_and_read(peer, sensor, sample_frame(3, COUNTS_BASE + 3))
        assert sample.position_m == pytest.approx(position_of(COUNTS_BASE + 3), abs=1e-9)


def test_reordered_stream_never_goes_back_in_time(peer: PtyPeer) -> None:
    """A board that swaps neighbouring frames and repeats some: the value only moves forward."""
    opts = options(peer.path, stale_after_ms=100.0, fault_after_ms=500.0)
    order = [1, 3, 2, 4, 4, 6, 5, 7, 9, 8, 8, 10]
    with SerialAdcSensor(opts, {}) as sensor:
        newest = 0
        for seq in order:
            sample = _write_and_read(peer, sensor, sample_frame(seq, COUNTS_BASE + seq))
            newest = max(newest, seq)
            assert sample.position_m == pytest.approx(position_of(COUNTS_BASE + newest),
                                                      abs=1e-9)
        # 2 after 3, 5 after 6, 8 after 9 (twice: a repeat of an old frame is still old)
        assert sensor.out_of_order == 4 and sensor.repeated == 1


def test_split_and_trickled_frames_are_whole_or_nothing(peer: PtyPeer) -> None:
    opts = options(peer.path, stale_after_ms=100.0, fault_after_ms=500.0)
    with SerialAdcSensor(opts, {}) as sensor:
        _write_and_read(peer, sensor, sample_frame(1, COUNTS_BASE + 1))
        frame = sample_frame(2, COUNTS_BASE + 2)
        for i in range(len(frame)):
            peer.write(frame[i:i + 1])
            time.sleep(0.0005)
            sample = sensor.read()
            expect = 2 if i == len(frame) - 1 else 1
            assert sample.position_m == pytest.approx(position_of(COUNTS_BASE + expect),
                                                      abs=1e-9)


# -- polling: a reply belongs to its poll -----------------------------------------------------


@pytest.mark.parametrize("framing", ["binary", "ascii"])
def test_late_poll_replies_are_discarded_and_counted(peer: PtyPeer, framing: str) -> None:
    """Replies 12 ms late against a 5 ms reply timeout: none is taken, the sensor faults."""
    board = Poller(peer, ascii=framing == "ascii", delay_s=0.012).start()
    try:
        opts = options(peer.path, framing=framing, mode="poll", reply_timeout_ms=5.0,
                       stale_after_ms=3.0, fault_after_ms=20.0)
        with SerialAdcSensor(opts, {}) as sensor:
            counts = run_reads(sensor, board.asked, 0.3, 0)
            assert counts[OK] == 0
            assert sensor.late_replies > 0 and sensor.timeouts > 0
            assert sensor.read().status == FAULT
    finally:
        board.stop()


@pytest.mark.parametrize("framing", ["binary", "ascii"])
def test_poll_replies_in_time_are_dated_from_the_poll(peer: PtyPeer, framing: str) -> None:
    """A board answering after 1 ms: OK values, each no older than reported -- counted from
    when the board saw the poll, which is after the driver sent it (no slack needed)."""
    board = Poller(peer, ascii=framing == "ascii", delay_s=0.001).start()
    try:
        opts = options(peer.path, framing=framing, mode="poll", reply_timeout_ms=20.0,
                       stale_after_ms=30.0, fault_after_ms=100.0)
        with SerialAdcSensor(opts, {}) as sensor:
            counts = run_reads(sensor, board.asked, 0.3, 0)
            assert counts[OK] > 0.5 * sum(counts.values())
            # a reply is late only if its poll timed out (the board's thread may be
            # descheduled on a loaded machine): never more late replies than timeouts
            assert sensor.late_replies <= sensor.timeouts
    finally:
        board.stop()


def test_poll_reply_with_another_polls_seq_is_not_taken(peer: PtyPeer) -> None:
    board = Poller(peer, seq_offset=1, delay_s=0.0005).start()
    try:
        opts = options(peer.path, mode="poll", reply_timeout_ms=5.0, fault_after_ms=20.0)
        with SerialAdcSensor(opts, {}) as sensor:
            counts = run_reads(sensor, board.asked, 0.15, 0)
            assert counts[OK] == 0 and sensor.late_replies > 0
    finally:
        board.stop()


@pytest.mark.parametrize("framing", ["binary", "ascii"])
def test_duplicated_poll_replies_are_counted_not_taken_twice(peer: PtyPeer,
                                                             framing: str) -> None:
    board = Poller(peer, ascii=framing == "ascii", delay_s=0.0005, duplicate=True).start()
    try:
        opts = options(peer.path, framing=framing, mode="poll", reply_timeout_ms=20.0,
                       stale_after_ms=30.0, fault_after_ms=100.0)
        with SerialAdcSensor(opts, {}) as sensor:
            counts = run_reads(sensor, board.asked, 0.2, 0)
            assert counts[OK] > 0
            assert sensor.late_replies > 0
            assert sensor.frames <= sensor.polls
    finally:
        board.stop()


# -- total deadlines ---------------------------------------------------------------------------


def _silent(peer: PtyPeer, stop_at: float) -> None:
    while time.monotonic() < stop_at:
        peer.read()
        time.sleep(0.001)


def _trickle(peer: PtyPeer, stop_at: float) -> None:
    k = 0
    while time.monotonic() < stop_at:
        peer.read()
        frame = sample_frame(k, COUNTS_BASE + k)
        peer.write(frame[k % len(frame):k % len(frame) + 1])  # one byte at a time
        k += 1
        time.sleep(0.0003)


def _half_frames(peer: PtyPeer, stop_at: float) -> None:
    k = 0
    while time.monotonic() < stop_at:
        peer.read()
        peer.write(sample_frame(k, COUNTS_BASE + k)[:5])
        k += 1
        time.sleep(0.0005)


def _flood(peer: PtyPeer, stop_at: float) -> None:
    block = b"".join(sample_frame(k, COUNTS_BASE + k) for k in range(400))
    while time.monotonic() < stop_at:
        peer.read()
        peer.write(block)
        time.sleep(0.0002)


@pytest.mark.parametrize("behaviour", [_silent, _trickle, _half_frames, _flood],
                         ids=["silence", "trickle", "half-frames", "flood"])
@pytest.mark.parametrize("mode", ["stream", "poll"])
def test_read_returns_within_its_budget_whatever_the_board_does(
        peer: PtyPeer, behaviour: Any, mode: str) -> None:
    import threading

    wait_us = 2000.0 if mode == "poll" else 0.0
    stop_at = time.monotonic() + 0.3
    t = threading.Thread(target=behaviour, args=(peer, stop_at), daemon=True)
    t.start()
    try:
        opts = options(peer.path, mode=mode, poll_wait_us=wait_us, reply_timeout_ms=1.0)
        with SerialAdcSensor(opts, {}) as sensor:
            worst = worst_cpu = 0
            while time.monotonic() < stop_at:
                c0 = time.thread_time_ns()
                t0 = time.perf_counter_ns()
                sensor.read()
                worst = max(worst, time.perf_counter_ns() - t0)
                worst_cpu = max(worst_cpu, time.thread_time_ns() - c0)
    finally:
        t.join()
    # the call's own work, which preemption does not inflate: bounded (measured ~0.3 ms)
    assert worst_cpu < 20_000_000, worst_cpu
    # "does it finish": the budget plus a generous allowance for a loaded 2-core machine
    # (tools/bench_serial_can.py measures the call's own CPU time: about 0.3 ms)
    assert worst < wait_us * 1000 + 500_000_000, worst


# -- ASCII stream ------------------------------------------------------------------------------


def test_ascii_stream_window_rule(peer: PtyPeer) -> None:
    opts = options(peer.path, framing="ascii", stale_after_ms=100.0, fault_after_ms=500.0)
    with SerialAdcSensor(opts, {}) as sensor:
        _write_and_read(peer, sensor, ascii_line(22, COUNTS_BASE + 22))
        sample = _write_and_read(peer, sensor, ascii_line(15, COUNTS_BASE + 15))
        assert sample.position_m == pytest.approx(position_of(COUNTS_BASE + 22), abs=1e-9)
        assert sensor.out_of_order == 1
