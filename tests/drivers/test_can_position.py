"""CANopen position sensor on python-can's virtual bus: decoding, NMT, SYNC, SDO, heartbeat,
node reset, staleness, and bounded reception in both rx modes."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import can
import pytest
from ehss_rt.drivers import can_bus as cb
from ehss_rt.drivers.base import FAULT, OK, STALE
from ehss_rt.drivers.can_position import CanPositionSensor, encode_position, position_struct
from hypothesis import given, settings
from hypothesis import strategies as st
from peers import can_peer as co
from peers.can_peer import CanPeer, channel_name

from ehss_rt.config import _validate

NODE = 5


def options(channel: str, **over: Any) -> dict[str, Any]:
    # Wide age limits unless a test is about age: a PDO is stamped when it was sent, and a
    # notifier thread on a loaded machine may hand it over tens of milliseconds later.
    base = {"interface": "virtual", "channel": channel, "bitrate": 0, "node_id": NODE,
            "open_timeout_s": 0.0, "heartbeat_timeout_ms": 0.0, "rx": "poll",
            "stale_after_ms": 200.0, "fault_after_ms": 1000.0}
    return _validate(CanPositionSensor.OPTIONS, {**base, **over}, "sensor")


@pytest.fixture
def node() -> Iterator[CanPeer]:
    n = CanPeer(channel_name(), NODE)
    try:
        yield n
    finally:
        n.close()


def settle(sensor: CanPositionSensor, until: Any = None, tries: int = 200) -> Any:
    """Read until ``until(sample)`` (the notifier thread needs a moment), bounded."""
    sample = sensor.read()
    for _ in range(tries):
        if until is None or until(sample):
            return sample
        time.sleep(0.001)
        sample = sensor.read()
    return sample


# -- the payload, pure ----------------------------------------------------------------------

formats = st.tuples(st.sampled_from([2, 4]), st.booleans(), st.sampled_from(["little", "big"]),
                    st.integers(0, 4))


@given(fmt=formats, data=st.data())
def test_position_payload_round_trip(fmt: tuple[int, bool, str, int], data: Any) -> None:
    size, signed, order, offset = fmt
    lo, hi = (-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1) if signed else \
        (0, (1 << (8 * size)) - 1)
    counts = data.draw(st.integers(lo, hi))
    payload = encode_position(counts, size, signed, order, offset)
    assert position_struct(size, signed, order).unpack_from(payload, offset)[0] == counts


def test_known_payload() -> None:
    assert encode_position(0x01020304, 4, False, "little") == bytearray(b"\x04\x03\x02\x01")
    assert encode_position(-2, 2, True, "big", 1, 4) == bytearray(b"\x00\xff\xfe\x00")


# -- through the bus ------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(fmt=formats, counts=st.integers(0, 30000), scale=st.sampled_from([1e-6, 5e-6, 1e-5]),
       offset_m=st.floats(-0.01, 0.01))
def test_decoding_through_the_bus(fmt: tuple[int, bool, str, int], counts: int, scale: float,
                                  offset_m: float) -> None:
    size, signed, order, offset = fmt
    n = CanPeer(channel_name(), NODE)
    try:
        opts = options(n.channel, size=size, signed=signed,
                       byte_order=order, byte_offset=offset, scale_m_per_count=scale,
                       offset_m=offset_m, nmt_start=False)
        with CanPositionSensor(opts, {}) as sensor:
            n.send(co.TPDO1 + NODE, co.position_payload(counts, size, signed, order, offset, 8))
            sample = settle(sensor, lambda s: s.status == OK)
            assert sample.status == OK, sample.reason
            assert sample.position_m == pytest.approx(counts * scale + offset_m)
    finally:
        n.close()


@pytest.mark.parametrize("rx", ["poll", "notifier"])
def test_open_sends_nmt_start_and_reads(node: CanPeer, rx: str) -> None:
    opts = options(node.channel, rx=rx, heartbeat_timeout_ms=500.0)
    with CanPositionSensor(opts, {}) as sensor:
        deadline = time.monotonic() + 2.0
        while node.state != co.OPERATIONAL and time.monotonic() < deadline:
            time.sleep(0.001)
        assert node.frames(co.NMT) == [bytes([co.NMT_START, NODE])]
        node.heartbeat()
        node.send(co.TPDO1 + NODE, co.position_payload(123_456, 4, False, "little"))
        sample = settle(sensor, lambda s: s.status == OK)
        assert sample.status == OK, sample.reason
        assert sample.position_m == pytest.approx(0.123456)
        assert 0 <= sample.age_ns < 10**9


def test_custom_cob_id_and_short_pdo(node: CanPeer) -> None:
    opts = options(node.channel, pdo_cob_id=0x1A5, fault_after_ms=20.0)
    with CanPositionSensor(opts, {}) as sensor:
        node.send(co.TPDO1 + NODE, co.position_payload(1, 4, False, "little"))  # not ours
        node.send(0x1A5, b"\x01\x02")  # too short for 4 bytes
        time.sleep(0.03)
        sample = settle(sensor)
        assert sample.status == FAULT and "shorter" in sample.reason
        assert sensor.short_pdos == 1 and sensor.pdos == 0


def test_sdo_setup_writes_the_pdo_and_heartbeat_objects(node: CanPeer) -> None:
    opts = options(node.channel, rx="notifier", sdo_setup=True,
                   transmission="sync", event_timer_ms=2, heartbeat_period_ms=50)
    with CanPositionSensor(opts, {}):
        pass
    assert node.od == {(0x1800, 2): 1, (0x1800, 5): 2, (0x1017, 0): 50}


def test_sdo_setup_without_answer_fails_open() -> None:
    n = CanPeer(channel_name(), NODE, answer_sdo=False)
    try:
        opts = options(n.channel, sdo_setup=True, sdo_timeout_ms=20.0)
        sensor = CanPositionSensor(opts, {})
        with pytest.raises(ConnectionError, match="no reply"):
            sensor.open()
        assert sensor.shared is None  # released
    finally:
        n.close()


def test_sync_producer_and_synchronous_pdo(node: CanPeer) -> None:
    counter = [0]

    def on_sync() -> None:
        counter[0] += 1
        node.send(co.TPDO1 + NODE, co.position_payload(counter[0], 4, False, "little"))

    node.on_sync = on_sync
    opts = options(node.channel, transmission="sync", sync_period_us=1000.0,
                   scale_m_per_count=1.0)
    with CanPositionSensor(opts, {}) as sensor:
        for _ in range(30):
            sensor.read()
            time.sleep(0.0015)
        sample = settle(sensor, lambda s: s.status == OK)
        assert sensor.syncs >= 20
        assert sensor.syncs - 2 <= len(node.frames(co.SYNC)) <= sensor.syncs  # in flight
        assert all(f == b"" for f in node.frames(co.SYNC))
        assert sample.position_m >= 15  # the newest reply to a SYNC


def test_stale_then_fault_by_pdo_age(node: CanPeer) -> None:
    opts = options(node.channel, stale_after_ms=5.0, fault_after_ms=30.0)
    with CanPositionSensor(opts, {}) as sensor:
        assert sensor.read().status == STALE  # none yet
        node.send(co.TPDO1 + NODE, co.position_payload(1000, 4, False, "little"))
        assert settle(sensor, lambda s: s.status == OK).status == OK
        time.sleep(0.012)
        sample = sensor.read()
        assert sample.status == STALE and "older than" in sample.reason
        time.sleep(0.03)
        sample = sensor.read()
        assert sample.status == FAULT and "no PDO" in sample.reason


@pytest.mark.parametrize("rx", ["poll", "notifier"])
def test_heartbeat_lost(node: CanPeer, rx: str) -> None:
    opts = options(node.channel, rx=rx, heartbeat_timeout_ms=30.0,
                   stale_after_ms=1000.0, fault_after_ms=5000.0)
    with CanPositionSensor(opts, {}) as sensor:
        node.heartbeat(co.OPERATIONAL)
        node.send(co.TPDO1 + NODE, co.position_payload(1000, 4, False, "little"))
        assert settle(sensor, lambda s: s.status == OK).status == OK
        time.sleep(0.06)
        node.send(co.TPDO1 + NODE, co.position_payload(1001, 4, False, "little"))  # PDOs go on
        sample = settle(sensor, lambda s: sensor.pdos == 2)
        assert sample.status == FAULT and "heartbeat lost" in sample.reason


def test_not_operational_is_a_fault(node: CanPeer) -> None:
    opts = options(node.channel, heartbeat_timeout_ms=1000.0)
    with CanPositionSensor(opts, {}) as sensor:
        node.send(co.TPDO1 + NODE, co.position_payload(1000, 4, False, "little"))
        node.heartbeat(co.PRE_OPERATIONAL)
        sample = settle(sensor, lambda s: s.status == FAULT)
        assert sample.status == FAULT and "pre-operational" in sample.reason
        node.heartbeat(co.OPERATIONAL)
        assert settle(sensor, lambda s: s.status == OK).status == OK


@pytest.mark.parametrize("rx", ["poll", "notifier"])
def test_node_reset_mid_run_latches(node: CanPeer, rx: str) -> None:
    opts = options(node.channel, rx=rx, heartbeat_timeout_ms=1000.0)
    with CanPositionSensor(opts, {}) as sensor:
        node.heartbeat(co.OPERATIONAL)
        node.send(co.TPDO1 + NODE, co.position_payload(1000, 4, False, "little"))
        assert settle(sensor, lambda s: s.status == OK).status == OK
        node.heartbeat(co.BOOTUP)  # the node rebooted
        sample = settle(sensor, lambda s: s.status == FAULT)
        assert sample.status == FAULT and "reset" in sample.reason
        node.heartbeat(co.OPERATIONAL)  # even operational again: its PDO setup is gone
        node.send(co.TPDO1 + NODE, co.position_payload(1001, 4, False, "little"))
        sample = settle(sensor, lambda s: sensor.pdos == 2)
        assert sample.status == FAULT and "reset" in sample.reason
    with CanPositionSensor(opts, {}) as sensor:  # reopening clears it
        node.heartbeat(co.OPERATIONAL)
        node.send(co.TPDO1 + NODE, co.position_payload(1002, 4, False, "little"))
        assert settle(sensor, lambda s: s.status == OK).status == OK


def test_poll_reception_is_bounded_per_cycle(node: CanPeer) -> None:
    """A burst of 100 frames: each read() takes at most rx_max_frames of them."""
    opts = options(node.channel, rx_max_frames=8, rx_budget_us=1e5)
    with CanPositionSensor(opts, {}) as sensor:
        for i in range(100):
            node.send(co.TPDO1 + NODE, co.position_payload(i, 4, False, "little"))
        time.sleep(0.01)
        per_read = []
        shared = sensor.shared
        assert shared is not None
        while sensor.pdos < 100 and len(per_read) < 50:
            before = shared.rx_frames
            sensor.read()
            per_read.append(shared.rx_frames - before)
        assert max(per_read) <= 8
        assert sensor.pdos == 100
        assert sensor.read().position_m == pytest.approx(99e-6)


def test_notifier_buffer_is_bounded(node: CanPeer) -> None:
    """The notifier deque keeps only the newest rx_buffer frames; newest value wins."""
    opts = options(node.channel, rx="notifier", rx_buffer=16)
    with CanPositionSensor(opts, {}) as sensor:
        shared = sensor.shared
        assert shared is not None
        for i in range(200):
            node.send(co.TPDO1 + NODE, co.position_payload(i, 4, False, "little"))
        deadline = time.monotonic() + 2.0
        while shared.rx_overflows + len(shared.rx_queue) < 200 - sensor.pdos and \
                time.monotonic() < deadline:
            time.sleep(0.002)
        assert len(shared.rx_queue) <= 16
        sample = settle(sensor, lambda s: s.position_m == pytest.approx(199e-6))
        assert sample.position_m == pytest.approx(199e-6)
        assert shared.rx_overflows > 0


def test_read_does_not_wait_for_frames(node: CanPeer) -> None:
    """Structural: many reads between slow PDOs see few distinct PDOs."""
    opts = options(node.channel, rx="notifier", stale_after_ms=1000.0,
                   fault_after_ms=5000.0)
    with CanPositionSensor(opts, {}) as sensor:
        reads = 0
        for i in range(5):
            node.send(co.TPDO1 + NODE, co.position_payload(i, 4, False, "little"))
            end = time.monotonic() + 0.02
            while time.monotonic() < end:
                sensor.read()
                reads += 1
        settle(sensor, lambda s: sensor.pdos == 5)
        assert sensor.pdos == 5
        assert reads > 20 * sensor.pdos


@pytest.mark.parametrize("rx", ["poll", "notifier"])
def test_bus_gone_read_never_raises(node: CanPeer, rx: str) -> None:
    opts = options(node.channel, rx=rx)
    sensor = CanPositionSensor(opts, {})
    sensor.open()
    shared = sensor.shared
    assert shared is not None and shared.bus is not None
    shared.bus.shutdown()  # the interface goes away under the driver
    try:
        for _ in range(5):
            sample = sensor.read()
            assert sample.status in (STALE, FAULT)
            time.sleep(0.01)
        if rx == "poll":
            assert sample.status == FAULT and "receive failed" in sample.reason
    finally:
        sensor.close()
    assert sensor.read().status == FAULT


def test_shared_bus_settings_must_agree(node: CanPeer) -> None:
    ch = node.channel
    with CanPositionSensor(options(ch), {}):
        other = CanPositionSensor(options(ch, rx="notifier", node_id=6), {})
        with pytest.raises(ValueError, match="rx"):
            other.open()
        same = CanPositionSensor(options(ch, node_id=NODE), {})
        with pytest.raises(ValueError, match="already read"):
            same.open()
    assert not cb._BUSES


def test_virtual_bus_is_python_can() -> None:
    # the tests' bus is python-can's own virtual interface, nothing substituted
    bus = can.Bus(interface="virtual", channel=channel_name())
    try:
        assert type(bus).__module__ == "can.interfaces.virtual"
    finally:
        bus.shutdown()


def test_sync_after_a_pause_is_stale_not_fault(node: CanPeer) -> None:
    """No read() for a while means no SYNC went out: STALE until the next PDO, not FAULT."""
    node.on_sync = lambda: node.send(co.TPDO1 + NODE, co.position_payload(7, 4, False, "little"))
    opts = options(node.channel, transmission="sync", sync_period_us=1000.0,
                   stale_after_ms=3.0, fault_after_ms=20.0)
    with CanPositionSensor(opts, {}) as sensor:
        assert settle(sensor, lambda s: s.status == OK).status == OK
        time.sleep(0.05)  # longer than fault_after_ms
        sample = sensor.read()
        assert sample.status == STALE and "SYNC restarted" in sample.reason
        assert settle(sensor, lambda s: s.status == OK).status == OK


# -- device-clock stamps (drivers/device_clock.py) ------------------------------------------

from ehss_rt.drivers.device_clock import DeviceClock  # noqa: E402


@given(steps=st.lists(st.tuples(st.integers(0, 5_000_000), st.integers(1, 300)),
                      min_size=1, max_size=60))
def test_device_clock_never_later_than_seen_and_monotonic(steps: list[tuple[int, int]]) -> None:
    clock = DeviceClock(1_000_000, 50_000_000, 3_000_000)
    seen = 10**9
    last = 0
    for dt, periods in steps:
        seen += dt
        stamp = clock.stamp(seen, periods, 256)
        assert stamp <= seen
        assert stamp >= last
        last = stamp


def test_device_clock_spaces_a_late_burst_by_periods() -> None:
    clock = DeviceClock(1_000_000, 50_000_000, 3_000_000)
    t0 = clock.stamp(10**9, 1)
    # 20 values taken 1 ms apart, all seen together 25 ms later
    stamps = [clock.stamp(10**9 + 25_000_000, 1) for _ in range(20)]
    steps = [b - a for a, b in zip([t0, *stamps], stamps, strict=False)]
    # about one device period each (pulled a little toward the late sighting), never the
    # microseconds that the sighting times alone would give
    assert all(1_000_000 <= d <= 1_400_000 for d in steps)
    assert stamps[-1] <= 10**9 + 25_000_000
    # far later than predicted: lost track, start over at the sighting
    assert clock.stamp(10**9 + 200_000_000, 1) == 10**9 + 200_000_000


def test_device_clock_counter_wrap() -> None:
    clock = DeviceClock(1_000_000, 10**9, 3_000_000)
    clock.stamp(0 + 10**9, 1, 256)
    # 300 periods later the 8-bit counter says 44: the elapsed time says one more turn
    stamp = clock.stamp(10**9 + 300_200_000, 44, 256)
    assert stamp == pytest.approx(10**9 + 300_000_000 + 200_000 / 64, abs=2)


@given(steps=st.lists(st.tuples(st.integers(0, 5_000_000), st.integers(1, 300),
                                st.integers(0, 3_000_000)), min_size=1, max_size=60),
       wrap=st.sampled_from([0, 256]))
def test_device_clock_with_a_drain_bound_stays_within_it_and_monotonic(
        steps: list[tuple[int, int, int]], wrap: int) -> None:
    """With the earliest time a value can have been taken (the previous drain), a stamp is
    never before it, never after the sighting, and never before the previous stamp."""
    clock = DeviceClock(1_000_000, 50_000_000, 3_000_000)
    seen = 10**9
    last = 0
    for dt, periods, before in steps:
        seen += dt + 1
        earliest = seen - before
        stamp = clock.stamp(seen, periods, wrap, earliest)
        assert earliest <= stamp <= seen
        assert stamp > last
        last = stamp


def test_frames_lost_unseen_do_not_compress_the_stamps() -> None:
    """A notifier-fed PDO has no sequence number. After 30 frames lost unseen, the next value
    was taken about when it was seen; dated by counting one period on from the last (as if
    nothing was lost) it would look 1 ms after its predecessor, and the supervisor's speed
    over the stamps would read the 31 ms of travel as 31 times the real speed. Physics: a load
    moving at v covers v x 31 ms between the two values; the speed over their stamps must be
    near v."""
    sensor = CanPositionSensor(options("unused", rx="notifier", event_timer_ms=1), {})
    period_ns, speed_mps = 1_000_000, 0.05
    t_ns, stamps, positions = 10**12, [], []
    for k in [*range(10), *range(41, 50)]:  # frames 10..40 never arrive
        seen_ns = t_ns + k * period_ns
        counts = round(speed_mps * k * period_ns * 1e-9 / 1e-6)  # 1 um per count
        sensor._on_pdo(encode_position(counts, 4, False, "little"), seen_ns)
        stamps.append(sensor.sample.stamp_ns)
        positions.append(sensor.sample.position_m)
    gap = 10  # the first value after the loss
    speed = (positions[gap] - positions[gap - 1]) / ((stamps[gap] - stamps[gap - 1]) * 1e-9)
    assert speed == pytest.approx(speed_mps, rel=0.1)
