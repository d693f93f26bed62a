"""The CAN drivers against python-canopen's LocalNode: an implementation of the CANopen slave
that owes nothing to this project (nor to tests/drivers/peers), on a python-can virtual bus.

It answers the drivers' SDO downloads from its object dictionary, follows NMT, and produces
its heartbeat; what the drivers wrote is read back from that dictionary.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import canopen
import pytest
from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable
from canopen.objectdictionary import datatypes as dt
from ehss_rt.drivers.base import FAULT, OK
from ehss_rt.drivers.can_aout import CanAnalogOutput
from ehss_rt.drivers.can_position import CanPositionSensor
from peers.can_peer import channel_name, position_payload

from ehss_rt.config import _validate


def _var(index: int, sub: int, name: str, dtype: int, default: int = 0) -> Any:
    v = ODVariable(name, index, sub)
    v.data_type = dtype
    v.access_type = "rw"
    v.default = default
    return v


def _record(index: int, name: str, members: list[tuple[int, str, int, int]]) -> Any:
    rec = ODRecord(name, index)
    for sub, sub_name, dtype, default in members:
        rec.add_member(_var(index, sub, sub_name, dtype, default))
    return rec


def dictionary() -> Any:
    """The objects the drivers write (CiA 301 communication, CiA 401 analog output)."""
    od = ObjectDictionary()
    od.add_object(_record(0x1400, "RPDO1 communication", [
        (0, "highest sub-index", dt.UNSIGNED8, 5), (1, "COB-ID", dt.UNSIGNED32, 0x202),
        (2, "transmission type", dt.UNSIGNED8, 254), (5, "event timer", dt.UNSIGNED16, 0)]))
    od.add_object(_record(0x1600, "RPDO1 mapping", [(0, "count", dt.UNSIGNED8, 0),
                                                    (1, "entry 1", dt.UNSIGNED32, 0)]))
    od.add_object(_record(0x1800, "TPDO1 communication", [
        (0, "highest sub-index", dt.UNSIGNED8, 5), (1, "COB-ID", dt.UNSIGNED32, 0x181),
        (2, "transmission type", dt.UNSIGNED8, 0), (5, "event timer", dt.UNSIGNED16, 0)]))
    od.add_object(_record(0x1A00, "TPDO1 mapping", [(0, "count", dt.UNSIGNED8, 0),
                                                    (1, "entry 1", dt.UNSIGNED32, 0)]))
    od.add_object(_var(0x1017, 0, "producer heartbeat time", dt.UNSIGNED16, 0))
    od.add_object(_record(0x6443, "AO error mode", [(0, "count", dt.UNSIGNED8, 1),
                                                    (1, "channel 1", dt.UNSIGNED8, 0)]))
    od.add_object(_record(0x6444, "AO error value", [(0, "count", dt.UNSIGNED8, 1),
                                                     (1, "channel 1", dt.INTEGER32, 0)]))
    return od


@pytest.fixture
def network() -> Iterator[tuple[Any, str]]:
    channel = channel_name()
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    try:
        yield net, channel
    finally:
        net.disconnect()


def test_sensor_setup_nmt_and_heartbeat_against_canopen(network: tuple[Any, str]) -> None:
    net, channel = network
    node = canopen.LocalNode(1, dictionary())
    net.add_node(node)
    opts = _validate(CanPositionSensor.OPTIONS,
                     {"interface": "virtual", "channel": channel, "bitrate": 0, "node_id": 1,
                      "rx": "poll", "open_timeout_s": 0.3, "sdo_setup": True,
                      "event_timer_ms": 3, "heartbeat_period_ms": 20,
                      "heartbeat_timeout_ms": 200.0, "stale_after_ms": 100.0,
                      "fault_after_ms": 500.0}, "sensor")
    node.nmt.start_heartbeat(20)
    with CanPositionSensor(opts, {}) as sensor:
        # what the driver wrote, read back from the node's own dictionary
        assert node.sdo[0x1800][2].raw == 254  # event-driven TPDO
        assert node.sdo[0x1800][5].raw == 3
        assert node.sdo[0x1017].raw == 20
        assert node.nmt.state == "OPERATIONAL"
        net.send_message(0x181, position_payload(123_456))
        deadline = time.monotonic() + 1.0
        sample = sensor.read()
        while sample.status != OK and time.monotonic() < deadline:
            time.sleep(0.002)
            net.send_message(0x181, position_payload(123_456))
            sample = sensor.read()
        assert sample.status == OK, sample.reason
        assert sample.position_m == pytest.approx(0.123456)
        node.nmt.stop_heartbeat()
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and sample.status != FAULT:
            net.send_message(0x181, position_payload(123_456))  # PDOs go on
            time.sleep(0.01)
            sample = sensor.read()
        assert sample.status == FAULT and "heartbeat lost" in sample.reason


def test_valve_watchdog_setup_and_reference_against_canopen(network: tuple[Any, str]) -> None:
    net, channel = network
    node = canopen.LocalNode(2, dictionary())
    net.add_node(node)
    node.nmt.state = "PRE-OPERATIONAL"  # where a node is after its boot-up
    received: list[bytes] = []
    net.subscribe(0x202, lambda can_id, data, ts: received.append(bytes(data)))
    opts = _validate(CanAnalogOutput.OPTIONS,
                     {"interface": "virtual", "channel": channel, "bitrate": 0, "node_id": 2,
                      "rx": "poll", "sdo_setup": True, "watchdog_ms": 40,
                      "watchdog_volts": -0.5}, "valve.can")
    ao = CanAnalogOutput(opts, {})
    ao.open()
    try:
        assert node.sdo[0x6443][1].raw == 1  # apply the error value
        assert node.sdo[0x6444][1].raw == round(-0.5 * 32767 / 10.0)
        assert node.sdo[0x1400][5].raw == 40  # the RPDO deadline
        deadline = time.monotonic() + 1.0  # the NMT start is handled in canopen's thread
        while node.nmt.state != "OPERATIONAL" and time.monotonic() < deadline:
            time.sleep(0.002)
        assert node.nmt.state == "OPERATIONAL"
        assert ao.write_volts(5.0)
        deadline = time.monotonic() + 1.0
        while not received and time.monotonic() < deadline:
            time.sleep(0.002)
        assert received and int.from_bytes(received[-1][:2], "little", signed=True) == \
            round(5.0 * 32767 / 10.0)
    finally:
        ao.close()
