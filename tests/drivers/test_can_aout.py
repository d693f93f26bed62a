"""CANopen analog-output transport on python-can's virtual bus: RPDO scaling, enable byte or
enable PDO, fault / monitor inputs, heartbeat watch, watchdog SDO setup, bus sharing."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from ehss_rt.drivers import can_bus as cb
from ehss_rt.drivers.atos_dhzo import AnalogOutputTransport
from ehss_rt.drivers.can_aout import CanAnalogOutput, volts_to_counts
from ehss_rt.drivers.can_position import CanPositionSensor
from hypothesis import given, settings
from hypothesis import strategies as st
from peers import can_peer as co
from peers.can_peer import CanPeer, channel_name

from ehss_rt.config import _validate

NODE = 9


def options(channel: str, **over: Any) -> dict[str, Any]:
    base = {"interface": "virtual", "channel": channel, "bitrate": 0, "node_id": NODE,
            "rx": "poll"}
    return _validate(CanAnalogOutput.OPTIONS, {**base, **over}, "valve.can")


@pytest.fixture
def node() -> Iterator[CanPeer]:
    n = CanPeer(channel_name(), NODE)
    try:
        yield n
    finally:
        n.close()


def wait_frames(n: CanPeer, can_id: int, count: int) -> list[bytes]:
    deadline = time.monotonic() + 2.0
    while len(n.frames(can_id)) < count and time.monotonic() < deadline:
        time.sleep(0.001)
    return n.frames(can_id)


def test_satisfies_the_transport_protocol(node: CanPeer) -> None:
    assert isinstance(CanAnalogOutput(options(node.channel), {}), AnalogOutputTransport)


@given(volts=st.floats(-20.0, 20.0))
def test_scaling_saturates_at_int16(volts: float) -> None:
    counts = volts_to_counts(volts, 10.0, 32767)
    assert -32768 <= counts <= 32767
    if -10.0 <= volts <= 10.0:
        assert counts * 10.0 / 32767 == pytest.approx(volts, abs=10.0 / 32767)


def test_rpdo_with_enable_byte(node: CanPeer) -> None:
    ao = CanAnalogOutput(options(node.channel), {})
    ao.open()
    try:
        assert node.state == co.OPERATIONAL or wait_frames(node, co.NMT, 1)
        assert ao.write_volts(5.0)
        assert ao.set_enable(True)
        assert ao.write_volts(-10.0)
        assert ao.set_enable(False)
        got = wait_frames(node, co.RPDO1 + NODE, 4)
        assert got == [bytes([0x00, 0x40, 0]), bytes([0x00, 0x40, 1]),
                       (-32767).to_bytes(2, "little", signed=True) + b"\x01",
                       (-32767).to_bytes(2, "little", signed=True) + b"\x00"]
        assert ao.fault is None
        assert ao.read_fault() is None and ao.read_monitor_volts() is None  # not wired
        assert ao.fault is None
    finally:
        ao.close()
    assert node.frames(co.NMT) == [bytes([co.NMT_START, NODE])]


@settings(max_examples=30, deadline=None)
@given(volts=st.floats(-10.0, 10.0), enable=st.booleans(), offset=st.integers(0, 2))
def test_round_trip_through_the_bus(volts: float, enable: bool, offset: int) -> None:
    n = CanPeer(channel_name(), NODE)
    try:
        ao = CanAnalogOutput(options(n.channel, ao_byte_offset=offset, enable_byte=offset + 2,
                                     nmt_start=False), {})
        ao.open()
        try:
            ao.set_enable(enable)
            ao.write_volts(volts)
            frame = wait_frames(n, co.RPDO1 + NODE, 2)[-1]
        finally:
            ao.close()
        counts = int.from_bytes(frame[offset:offset + 2], "little", signed=True)
        assert counts * 10.0 / 32767 == pytest.approx(volts, abs=10.0 / 32767)
        assert frame[offset + 2] == int(enable)
    finally:
        n.close()


def test_enable_in_a_digital_output_pdo(node: CanPeer) -> None:
    ao = CanAnalogOutput(options(node.channel, enable="pdo", enable_bit=3), {})
    ao.open()
    try:
        assert ao.write_volts(1.0)
        assert ao.set_enable(True)
        assert ao.set_enable(False)
        assert wait_frames(node, co.RPDO2 + NODE, 2) == [b"\x08", b"\x00"]
        assert wait_frames(node, co.RPDO1 + NODE, 1) == [(3277).to_bytes(2, "little")]
    finally:
        ao.close()


def test_enable_not_wired(node: CanPeer) -> None:
    ao = CanAnalogOutput(options(node.channel, enable="none"), {})
    ao.open()
    try:
        assert ao.set_enable(True)
        time.sleep(0.01)
        assert node.frames(co.RPDO1 + NODE) == [] and node.frames(co.RPDO2 + NODE) == []
    finally:
        ao.close()


def test_enable_byte_must_not_overlap() -> None:
    with pytest.raises(ValueError, match="overlaps"):
        CanAnalogOutput(options("x", enable_byte=1), {})


def test_fault_and_monitor_inputs(node: CanPeer) -> None:
    opts = options(node.channel, fault_cob_id=0x189, fault_bit=1, monitor_cob_id=0x289,
                   inputs_timeout_ms=1000.0)
    ao = CanAnalogOutput(opts, {})
    ao.open()
    try:
        assert ao.read_fault() is None and "older than" in (ao.fault or "")  # not yet
        node.send(0x189, b"\x02")  # bit 1 high: healthy (active low)
        node.send(0x289, (16384).to_bytes(2, "little", signed=True))
        time.sleep(0.005)
        assert ao.read_fault() is False
        assert ao.read_monitor_volts() == pytest.approx(5.0, abs=1e-3)
        node.send(0x189, b"\x00")  # bit 1 low: the valve's fault output is active
        time.sleep(0.005)
        assert ao.read_fault() is True
    finally:
        ao.close()


def test_inputs_go_stale(node: CanPeer) -> None:
    # a margin for a loaded machine: read 2 ms after the frame, then well past the timeout
    ao = CanAnalogOutput(options(node.channel, fault_cob_id=0x189, inputs_timeout_ms=50.0), {})
    ao.open()
    try:
        node.send(0x189, b"\x01")
        time.sleep(0.002)
        assert ao.read_fault() is False
        time.sleep(0.1)
        assert ao.read_fault() is None and ao.fault is not None
    finally:
        ao.close()


def test_heartbeat_watch_refuses_writes(node: CanPeer) -> None:
    ao = CanAnalogOutput(options(node.channel, heartbeat_timeout_ms=30.0, open_timeout_s=2.0),
                         {})
    # open() waits for an operational heartbeat: send one once it has started the node
    beat = threading.Timer(0.02, node.heartbeat, args=(co.OPERATIONAL,))
    beat.start()
    ao.open()
    beat.join()
    try:
        assert ao.write_volts(1.0), ao.fault
        time.sleep(0.06)
        assert ao.write_volts(1.0) is False and "heartbeat lost" in (ao.fault or "")
        node.heartbeat(co.OPERATIONAL)
        time.sleep(0.005)
        assert ao.write_volts(1.0), ao.fault
        node.heartbeat(co.BOOTUP)
        time.sleep(0.005)
        assert ao.write_volts(1.0) is False and "reset" in (ao.fault or "")
    finally:
        ao.close()


def test_watchdog_sdo_setup(node: CanPeer) -> None:
    ao = CanAnalogOutput(options(node.channel, sdo_setup=True, watchdog_ms=40,
                                 watchdog_volts=-1.0), {})
    ao.open()
    ao.close()
    assert node.od[(0x1400, 5)] == 40
    assert node.od[(0x6443, 1)] == 1
    assert node.od[(0x6444, 1)] == (-3277) & 0xFFFFFFFF


def test_bus_gone_write_fails_without_raising(node: CanPeer) -> None:
    ao = CanAnalogOutput(options(node.channel), {})
    ao.open()
    shared = ao.shared
    assert shared is not None and shared.bus is not None
    shared.bus.shutdown()
    try:
        assert ao.write_volts(1.0) is False and ao.fault is not None
        assert ao.set_enable(False) is False
        assert ao.write_volts(float("inf")) is False
    finally:
        ao.close()
    assert ao.write_volts(0.0) is False and ao.fault == "bus not open"


def test_shares_one_bus_with_the_position_sensor(node: CanPeer) -> None:
    """One adapter, two drivers: one python-can bus, one reader, frames to both."""
    sensor_opts = _validate(CanPositionSensor.OPTIONS,
                            {"interface": "virtual", "channel": node.channel, "bitrate": 0,
                             "node_id": 4, "rx": "poll", "open_timeout_s": 0.0,
                             "heartbeat_timeout_ms": 0.0}, "sensor")
    with CanPositionSensor(sensor_opts, {}) as sensor:
        ao = CanAnalogOutput(options(node.channel, monitor_cob_id=0x289), {})
        ao.open()
        try:
            assert ao.shared is sensor.shared and cb._BUSES[("virtual", node.channel)].users == 2
            node.send(co.TPDO1 + 4, co.position_payload(50_000, 4, False, "little"))
            node.send(0x289, (3277).to_bytes(2, "little", signed=True))
            time.sleep(0.005)
            assert sensor.read().position_m == pytest.approx(0.05)
            assert ao.read_monitor_volts() == pytest.approx(1.0, abs=1e-3)  # serviced by read
        finally:
            ao.close()
    assert not cb._BUSES
