"""A backlog is never dated fresh: the CAN position sensor polling an SLCAN adapter (stamps
taken at parse time) after a reader stall, and a serial ADC board streaming faster than the
configured rate after a stall. Peers on real ptys, written from the protocols
(tests/drivers/peers/slcan_peer.py, serial_peer.py); each value carries its index, and the
peer records when it was taken, so every OK value is held to its true age.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from ehss_rt.drivers.base import FAULT, OK
from ehss_rt.drivers.can_position import CanPositionSensor
from ehss_rt.drivers.serial_adc import SerialAdcSensor
from hypothesis import given, settings
from hypothesis import strategies as st
from peers.serial_peer import COUNTS_BASE, PtyPeer, Streamer
from peers.slcan_peer import SlcanNode

from ehss_rt.config import _validate

NODE = 5
STALE_MS = 3.0
# The drivers' documented slack: a device sends a value within one of its periods (1 ms at
# 1 kHz, send_slack_ns), plus half a millisecond for the pty's hand-over.
SLACK_NS = 1_000_000 + 500_000


def _can_options(path: str) -> dict[str, Any]:
    return _validate(CanPositionSensor.OPTIONS, {
        "interface": "slcan", "channel": path, "bitrate": 500000, "rx": "poll",
        "node_id": NODE, "event_timer_ms": 1, "heartbeat_timeout_ms": 1000.0,
        "stale_after_ms": STALE_MS, "fault_after_ms": 20.0, "open_timeout_s": 2.0,
        # at most 8 frames a cycle, inside a budget slcan's byte-by-byte parsing meets even
        # on a loaded machine: the backlog drains over many cycles, and does drain
        "rx_max_frames": 8, "rx_budget_us": 3000.0,
        "slcan": {"tty_baudrate": 1_000_000, "sleep_after_open_s": 0.0},
    }, "sensor")


@pytest.fixture
def slcan_node() -> Iterator[SlcanNode]:
    node = SlcanNode(NODE, 1000.0).start()
    try:
        yield node
    finally:
        node.close()


def _held_to_true_age(sample: Any, index: int, taken: list[int]) -> None:
    """An OK value's stamp is no later than when the peer truly took it (+ the slack)."""
    assert 0 <= index < len(taken), (index, len(taken))
    late_ns = sample.stamp_ns - taken[index]
    assert late_ns <= SLACK_NS, (
        f"value {index} dated {late_ns / 1e6:.1f} ms after it was taken "
        f"(reported age {sample.age_ns / 1e6:.2f} ms)")


def test_can_poll_backlog_after_a_500ms_stall_is_never_dated_fresh(
        slcan_node: SlcanNode) -> None:
    """The issue's case: 500 ms without a read while the node streams at 1 kHz; the cycle
    takes at most 8 frames (rx_max_frames), so the backlog drains over many cycles. Before:
    values 330-370 ms old came out OK with ages under 1 ms."""
    with CanPositionSensor(_can_options(slcan_node.path), {}) as sensor:
        oks_before = 0
        for _ in range(100):
            s = sensor.read()
            if s.status == OK:
                oks_before += 1
                _held_to_true_age(s, round(s.position_m * 1e6), slcan_node.taken)
            time.sleep(0.001)
        assert oks_before > 0
        time.sleep(0.5)  # the reader stalls
        statuses = []
        end = time.monotonic() + 5.0  # the drain takes 0.7 s here; a bound, not a duration
        while time.monotonic() < end and statuses.count(OK) < 50:
            s = sensor.read()
            statuses.append(s.status)
            if s.status == OK:
                _held_to_true_age(s, round(s.position_m * 1e6), slcan_node.taken)
            time.sleep(0.001)
        # the first reads after the stall see only the backlog (500 frames, 8 a cycle)
        assert OK not in statuses[:10], statuses[:10]
        assert OK in statuses  # and it recovers once the backlog is drained
        assert slcan_node.dropped == 0  # the whole backlog reached the driver


def _adc_options(path: str, **over: Any) -> dict[str, Any]:
    base = {"port": path, "open_timeout_s": 1.0, "stream_rate_hz": 1000.0,
            "stale_after_ms": STALE_MS, "fault_after_ms": 20.0}
    return _validate(SerialAdcSensor.OPTIONS, {**base, **over}, "sensor")


def _counts_index(position_m: float) -> int:
    # the default calibration as documented: 0..2e6 counts = 0..20 mA; 4..20 mA = 0..0.3 m
    return round((position_m / 0.3 * 16.0 + 4.0) * 100_000) - COUNTS_BASE


@pytest.mark.parametrize("stall_s", [0.0, 0.06])
def test_a_board_streaming_faster_than_configured_is_a_fault(stall_s: float) -> None:
    """A board streaming at 2 kHz, configured as 1 kHz: each frame counted as one 1 ms
    period runs the count ahead of the clock (before: after a 60 ms stall, 2-3 reads OK at
    0.5-2.9 ms for values 31-33 ms old). More frames than time passed is a FAULT, and no OK
    value is ever dated later than it was taken."""
    peer = PtyPeer()
    stream = Streamer(peer, 2000.0).start()
    try:
        with SerialAdcSensor(_adc_options(peer.path), {}) as sensor:
            statuses: list[int] = []
            reasons: set[str] = set()

            def reads(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    s = sensor.read()
                    statuses.append(s.status)
                    reasons.add(s.reason)
                    if s.status == OK:
                        _held_to_true_age(s, _counts_index(s.position_m), stream.taken)
                    time.sleep(0.001)

            first = len(stream.taken)
            t0 = time.monotonic()
            reads(0.1)
            time.sleep(stall_s)
            reads(0.1)
            # The peer's thread skips the slots it is late for (never a burst): on a loaded
            # machine it may send fewer than 2000 a second. 1.2x the configured rate is
            # still 17 % beyond the 3 % tolerance over these 200 ms (40 periods > 2 of jitter)
            sent_hz = (len(stream.taken) - first) / (time.monotonic() - t0)
            if sent_hz >= 1200.0:
                assert statuses[-1] == FAULT, sent_hz
                assert any("faster than stream_rate_hz = 1000 Hz" in r for r in reasons), \
                    reasons
    finally:
        stream.stop()
        peer.close()


def test_a_board_at_its_configured_rate_is_not_a_rate_fault() -> None:
    """The same board at the 1 kHz it is configured for, with the same stall: no rate fault
    (its thread, when late, skips slots: never more frames than time)."""
    peer = PtyPeer()
    stream = Streamer(peer, 1000.0).start()
    try:
        with SerialAdcSensor(_adc_options(peer.path), {}) as sensor:
            end = time.monotonic() + 0.3
            oks = 0
            while time.monotonic() < end:
                s = sensor.read()
                assert "faster than" not in s.reason
                if s.status == OK:
                    oks += 1
                    _held_to_true_age(s, _counts_index(s.position_m), stream.taken)
                time.sleep(0.001)
                if 0.1 < end - time.monotonic() < 0.16:
                    time.sleep(0.06)
            assert oks > 50
    finally:
        stream.stop()
        peer.close()


# -- the device clock's two rules, on any schedule ---------------------------------------------

P_NS = 1_000_000


def _simulate(true_period_ns: float, drain_steps: list[int], lost: list[bool],
              lag_ns: int) -> tuple[Any, list[tuple[int, int, int]]]:
    """A device converting every ``true_period_ns`` (value k at k * period), read by drains
    ``drain_steps`` apart; each value reaches the reader ``lag_ns`` after it was taken, or
    is lost. (clock, [(stamp, true take, seen)]) with the bounds the drivers give."""
    from ehss_rt.drivers.device_clock import DeviceClock

    clock = DeviceClock(P_NS, 2 * P_NS, 3_000_000)
    out = []
    t0 = 10**9
    drained = t0
    k = 0
    last_taken_k = -1
    for step, lose in zip(drain_steps, lost, strict=False):
        now = drained + step
        while t0 + k * true_period_ns + lag_ns <= now:
            take = int(t0 + k * true_period_ns)
            if not lose or k % 2:
                periods = k - last_taken_k if last_taken_k >= 0 else 1
                stamp = clock.stamp(now, periods, 0, drained - P_NS)
                out.append((stamp, take, now))
                last_taken_k = k
            k += 1
        drained = now
    return clock, out


steps = st.lists(st.integers(200_000, 5_000_000), min_size=50, max_size=150)


@settings(max_examples=60, deadline=None)
@given(factor=st.floats(0.98, 3.0), drain_steps=steps, lost=st.lists(st.booleans(),
       min_size=150, max_size=150), lag_ns=st.integers(0, 900_000))
def test_fuzz_an_honest_device_is_never_too_fast_nor_dated_later_than_taken(
        factor: float, drain_steps: list[int], lost: list[bool], lag_ns: int) -> None:
    """Any device no more than 2 % faster than nominal (3 % is tolerated), drained on any
    schedule (a drain up to 5 ms late: a backlog), some values lost: never 'too fast', never
    stamped after its sighting, and -- at its nominal rate or slower -- never dated later
    than it was taken by more than the drivers' documented slack."""
    clock, out = _simulate(P_NS * factor, drain_steps, lost, lag_ns)
    assert not clock.too_fast
    for stamp, take, seen in out:
        assert stamp <= seen
        if factor >= 1.0:
            assert stamp - take <= SLACK_NS, (stamp - take, seen - take)


@settings(max_examples=60, deadline=None)
@given(factor=st.floats(0.3, 0.9), drain_steps=steps, lag_ns=st.integers(0, 900_000))
def test_fuzz_a_device_10_percent_fast_or_more_is_found(
        factor: float, drain_steps: list[int], lag_ns: int) -> None:
    """A device converting at least 10 % faster than its configured period is found 'too
    fast' once enough of its values have been counted: by 40 nominal periods' worth of
    excess beyond the tolerance and the jitter (2 periods + 3 % of the elapsed time)."""
    clock, out = _simulate(P_NS * factor, drain_steps, [False] * 150, lag_ns)
    elapsed_ns = sum(drain_steps)
    excess_ns = elapsed_ns * (1.0 / factor - 1.0) - 0.03 * elapsed_ns / factor
    if excess_ns > 40 * P_NS:
        assert clock.too_fast


def _hold_the_gil(n: int) -> None:
    """One C call that keeps the GIL throughout (sum over a range never releases it): the
    receive thread cannot parse while the node keeps streaming into the pty."""
    sum(range(n))


def test_can_notifier_slcan_backlog_after_the_gil_was_held_is_never_dated_fresh(
        slcan_node: SlcanNode) -> None:
    """rx = "notifier" on slcan, which stamps a frame when python-can parses it: the receive
    thread is kept from the GIL (about a second here) while the node streams at 1 kHz, then
    parses the backlog in a burst. Before: the device clock started over at each late
    sighting, and values 3.7-7.2 ms old came out OK with ages of 0.05-2.3 ms (one 3.3 ms old
    value even without holding the GIL). Every OK value, before and after, is held to its
    true age."""
    opts = _can_options(slcan_node.path)
    opts["rx"] = "notifier"
    with CanPositionSensor(opts, {}) as sensor:
        statuses_before = []
        for _ in range(300):
            s = sensor.read()
            statuses_before.append(s.status)
            if s.status == OK:
                _held_to_true_age(s, round(s.position_m * 1e6), slcan_node.taken)
            time.sleep(0.001)
        assert OK in statuses_before
        _hold_the_gil(2 * 10**7)
        statuses = []
        for _ in range(1000):
            s = sensor.read()
            statuses.append(s.status)
            if s.status == OK:
                _held_to_true_age(s, round(s.position_m * 1e6), slcan_node.taken)
            time.sleep(0.001)
        assert OK in statuses[-100:]  # and it recovers once the backlog is parsed
