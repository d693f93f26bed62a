"""The CAN drivers against hand-built frames on a python-can virtual bus.

Frames come from tests/drivers/peers/can_peer.py, written from CiA 301 and SocketCAN's error
frame encoding: only standard-id data frames of the configured COB-IDs are data; error
frames drive the bus health; extended, remote and FD frames are never data, whatever their id.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import can
import pytest
from ehss_rt.drivers.base import FAULT, OK
from ehss_rt.drivers.can_aout import CanAnalogOutput
from ehss_rt.drivers.can_position import CanPositionSensor
from hypothesis import given, settings
from hypothesis import strategies as st
from peers import can_peer as co
from peers.can_peer import CanPeer, channel_name

from ehss_rt.config import _validate

NODE = 5  # its TPDO1 is 0x185: the id the odd frames below carry
SCALE = 1e-6


def options(channel: str, rx: str, **over: Any) -> dict[str, Any]:
    base = {"interface": "virtual", "channel": channel, "bitrate": 0, "node_id": NODE,
            "open_timeout_s": 0.0, "heartbeat_timeout_ms": 0.0, "rx": rx,
            "stale_after_ms": 200.0, "fault_after_ms": 1000.0}
    return _validate(CanPositionSensor.OPTIONS, {**base, **over}, "sensor")


@pytest.fixture
def node() -> Iterator[CanPeer]:
    n = CanPeer(channel_name(), NODE)
    try:
        yield n
    finally:
        n.close()


def settle(sensor: CanPositionSensor, until: Any, tries: int = 300) -> Any:
    sample = sensor.read()
    for _ in range(tries):
        if until(sample):
            return sample
        time.sleep(0.001)
        sample = sensor.read()
    return sample


def drain(sensor: CanPositionSensor, n: int = 30) -> Any:
    sample = sensor.read()
    for _ in range(n):
        time.sleep(0.001)
        sample = sensor.read()
    return sample


RX = pytest.mark.parametrize("rx", ["notifier", "poll"])
ODD = {
    "error": lambda n: n.error_frame(co.TPDO1 + NODE, bytes(8)),
    "extended": lambda n: n.extended(co.TPDO1 + NODE, b"\xff\xff\xff\x7f"),
    "remote": lambda n: n.remote(co.TPDO1 + NODE, 4),
    "fd": lambda n: n.fd(co.TPDO1 + NODE, b"\xff\xff\xff\x7f" + bytes(4)),
}


@RX
@pytest.mark.parametrize("kind", list(ODD))
def test_frames_that_are_not_standard_data_never_become_the_position(
        node: CanPeer, rx: str, kind: str) -> None:
    with CanPositionSensor(options(node.channel, rx), {}) as sensor:
        node.pdo(1000)
        sample = settle(sensor, lambda s: s.status == OK)
        assert sample.position_m == pytest.approx(1000 * SCALE)
        before = sensor.pdos
        for _ in range(5):
            ODD[kind](node)
        sample = drain(sensor)
        assert sensor.pdos == before
        assert sample.position_m == pytest.approx(1000 * SCALE)
        shared = sensor.shared
        assert shared is not None
        if kind == "error":
            # an error frame of classes 0x185 (TX timeout, controller, bus error, restarted)
            # with no passive/off detail: counted, not a fault, and no position
            assert shared.health.error_frames == 5
            assert sample.status == OK
        else:
            assert shared.rx_ignored == 5


@RX
def test_bus_off_is_a_latched_sensor_fault_and_fails_the_valve(node: CanPeer, rx: str) -> None:
    ao_opts = _validate(CanAnalogOutput.OPTIONS,
                        {"interface": "virtual", "channel": node.channel, "bitrate": 0,
                         "node_id": 2, "rx": rx, "nmt_start": False}, "valve.can")
    with CanPositionSensor(options(node.channel, rx), {}) as sensor:
        ao = CanAnalogOutput(ao_opts, {})
        ao.open()
        try:
            node.pdo(1000)
            assert settle(sensor, lambda s: s.status == OK).status == OK
            assert ao.write_volts(1.0)
            node.error_frame(co.ERR_BUSOFF)
            sample = settle(sensor, lambda s: s.status == FAULT)
            assert sample.status == FAULT and "bus off" in sample.reason
            assert ao.write_volts(0.0) is False and "bus off" in (ao.fault or "")
            node.error_frame(co.ERR_RESTARTED)
            node.pdo(1001)
            sample = drain(sensor)
            assert sample.status == FAULT and "bus off" in sample.reason  # latched
        finally:
            ao.close()
    with CanPositionSensor(options(node.channel, rx), {}) as sensor:  # reopened: clear
        node.pdo(1002)
        assert settle(sensor, lambda s: s.status == OK).status == OK


@RX
def test_error_passive_is_a_fault_until_error_active(node: CanPeer, rx: str) -> None:
    with CanPositionSensor(options(node.channel, rx), {}) as sensor:
        node.pdo(1000)
        assert settle(sensor, lambda s: s.status == OK).status == OK
        node.error_frame(co.ERR_CRTL, bytes([0, co.CRTL_RX_WARNING, 0, 0, 0, 0, 0, 0]))
        node.pdo(1000)
        sample = settle(sensor, lambda s: sensor.shared is not None
                        and sensor.shared.health.warnings == 1 and s.status == OK)
        assert sample.status == OK, sample.reason  # a warning: counted only
        node.error_frame(co.ERR_CRTL, bytes([0, co.CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0]))
        sample = settle(sensor, lambda s: s.status == FAULT)
        assert "error passive" in sample.reason
        node.pdo(1001)
        assert drain(sensor).status == FAULT
        node.error_frame(co.ERR_CRTL, bytes([0, co.CRTL_ACTIVE, 0, 0, 0, 0, 0, 0]))
        node.pdo(1002)
        sample = settle(sensor, lambda s: s.status == OK)
        assert sample.status == OK and sample.position_m == pytest.approx(1002 * SCALE)
        # the error counters alone: TX error counter 130 is error passive (CAN 2.0)
        node.error_frame(co.ERR_CNT, bytes([0, 0, 0, 0, 0, 0, 130, 0]))
        assert "error passive" in settle(sensor, lambda s: s.status == FAULT).reason


@RX
def test_read_is_bounded_under_a_frame_flood(node: CanPeer, rx: str) -> None:
    with CanPositionSensor(options(node.channel, rx, rx_buffer=256), {}) as sensor:
        for k in range(3000):
            node.pdo(k)
        worst = 0
        for _ in range(50):
            t0 = time.perf_counter_ns()
            sensor.read()
            worst = max(worst, time.perf_counter_ns() - t0)
        # poll: rx_max_frames / rx_budget_us per read; notifier: the deque's length.
        # "Does it finish": generous for a loaded 2-core machine.
        assert worst < 500_000_000, worst


# -- fuzz: any frame at all, straight into the reception path --------------------------------

frames = st.builds(
    lambda can_id, ext, rtr, err, fd, data: can.Message(
        arbitration_id=can_id if ext else can_id & 0x7FF, is_extended_id=ext,
        is_remote_frame=rtr and not err, is_error_frame=err, is_fd=fd, data=data,
        dlc=len(data)),
    st.one_of(st.just(co.TPDO1 + NODE), st.integers(0, 0x1FFFFFFF)), st.booleans(),
    st.booleans(), st.booleans(), st.booleans(), st.binary(max_size=8))


@settings(max_examples=200, deadline=None)
@given(msgs=st.lists(frames, min_size=1, max_size=20), rx=st.sampled_from(["notifier", "poll"]))
def test_pdo_decoder_takes_only_standard_data_frames_of_its_cob_id(
        msgs: list[can.Message], rx: str) -> None:
    channel = channel_name()
    with CanPositionSensor(options(channel, rx), {}) as sensor:
        shared = sensor.shared
        assert shared is not None
        expected = sensor.sample.position_m
        for msg in msgs:
            shared.enqueue(msg)  # where the notifier puts a received frame
            if (not msg.is_error_frame and not msg.is_extended_id and not msg.is_remote_frame
                    and not msg.is_fd and msg.arbitration_id == co.TPDO1 + NODE
                    and len(msg.data) >= 4):
                expected = int.from_bytes(bytes(msg.data[:4]), "little") * SCALE
        sample = sensor.read()
        if expected == expected:
            assert sample.position_m == pytest.approx(expected)
        else:
            assert sample.position_m != sample.position_m  # no value yet: still NaN
            assert sample.status != OK
