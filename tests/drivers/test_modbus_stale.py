"""An old value is never a fresh OK sample, on the Modbus wire: a reply replayed any number of
requests late on an RTU line (no transaction id), and the FC 23 reading after a loop stall.

Peers are the hand-written ones of tests/drivers/peers/ (a raw RTU slave on a pty, a raw TCP
server); their registers carry the number of the request they answer (1001 for the first),
so each accepted value names the request it belonged to.
"""

from __future__ import annotations

import struct
import time

import pytest
from ehss_rt.drivers.base import OK
from ehss_rt.drivers.modbus_io import ModbusPositionSensor
from ehss_rt.drivers.modbus_wire import OK as WIRE_OK
from ehss_rt.drivers.modbus_wire import (
    READ_COILS,
    READ_HOLDING,
    READ_INPUT,
    READ_WRITE_REGISTERS,
    WRITE_REGISTER,
    Link,
    Request,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from peers import modbus_peers as mp
from test_modbus_hostile import FC23, FIRST, Rig, config

from ehss_rt.config import ConfigError

ROTATION = 3  # rotation_registers, the default: each read has 4 reply lengths


def replay(late: int, then_honest: bool) -> mp.Mischief:
    """The reply this peer sent ``late`` requests ago, byte for byte (CRC-valid: a line
    echo, a gateway's stale buffer), ahead of the right one -- or instead of it."""
    sent: list[bytes] = []

    def plan(ex: mp.Exchange) -> mp.Plan:
        sent.append(ex.reply)
        if len(sent) <= late:
            return [(0.0, ex.reply)]
        old = sent[-1 - late]
        return [(0.0, old), (0.0, ex.reply)] if then_honest else [(0.0, old)]

    return plan


def _rig_map_cycles(rig: Rig, cycles: int) -> list[tuple[int, int]]:
    """The rig map on one unit: each cycle reads the position, then writes the valve (the
    read's previous request is always the write). (request number, value) of each OK read."""
    got = []
    for _ in range(cycles):
        status, _reason, raw, _ = rig.read()
        if status == OK:
            got.append((len(rig.peer.requests) - 1, raw - FIRST))
        rig.write(1.0)
    return got


# A read and a write per cycle; a read's 4 lengths come round every 4th read: 8 requests.
CAUGHT = list(range(1, 2 * (ROTATION + 1)))


@pytest.mark.parametrize("late", CAUGHT)
def test_rtu_a_reply_replayed_up_to_seven_requests_late_is_never_taken(late: int) -> None:
    """Old replies 1..7 requests late ahead of the right one: every OK read carries its own
    request's number (a replay 2 late -- one cycle on this map -- was taken before)."""
    with Rig("rtu", replay(late, then_honest=True), valve=True) as rig:
        got = _rig_map_cycles(rig, 12)
    assert [k for k, v in got if k != v] == [], got
    assert len(got) >= 10  # the right replies did get through


@pytest.mark.parametrize("late", [2, 4, 6])
def test_rtu_a_replayed_reply_alone_is_a_fault_not_a_value(late: int) -> None:
    with Rig("rtu", replay(late, then_honest=False), valve=True) as rig:
        got = _rig_map_cycles(rig, 8)
    # only the first few reads, before the peer has anything that old, are answered
    assert all(k == v for k, v in got) and len(got) <= late // 2 + 1, got


def test_rtu_what_remains_a_replay_one_full_rotation_late() -> None:
    """The documented limit (docs/drivers-contract.md): a reply exactly one rotation of the
    same read back -- 8 requests on this map -- has that read's shape and is taken."""
    late = 2 * (ROTATION + 1)
    with Rig("rtu", replay(late, then_honest=True), valve=True) as rig:
        got = _rig_map_cycles(rig, 12)
    wrong = [(k, v) for k, v in got if k != v]
    assert wrong and all(k - v == late for k, v in wrong), got


@pytest.mark.parametrize("late", [1, 2, 3])
def test_rtu_fc23_a_replayed_reply_is_never_taken(late: int) -> None:
    """FC 23 alone on the line (one request per cycle): its 4 read lengths rotate, so a
    reply 1..3 requests late has another length (2 late was taken before)."""
    with Rig("rtu", replay(late, then_honest=True), *FC23, valve=True) as rig:
        for _ in range(10):
            ok, fault = rig.write(1.0)
            assert ok, fault
            k = len(rig.peer.requests) - 1
            status, reason, raw, _ = rig.read()
            assert status == OK and raw == FIRST + k, (k, raw - FIRST, reason)


# -- FC 23 after a loop stall ------------------------------------------------------------------

FAST = ("loop.rate_hz=1000.0", "valve.modbus.timeout_ms=20.0", "sensor.timeout_ms=20.0")
BOUND_S = 1e-3 + 20e-3  # one period plus the write's timeout


@pytest.mark.parametrize("mode", ["tcp", "rtu"])
@pytest.mark.parametrize("stall_s", [0.05, 0.3])
def test_fc23_reading_older_than_its_bound_is_not_taken(mode: str, stall_s: float) -> None:
    """The valve's FC 23 write read the position; then the loop stalls 50 / 300 ms. The next
    read must not return that old reading as OK: it asks for a fresh one (one request more)."""
    with Rig(mode, mp.honest, *FC23, *FAST, valve=True) as rig:
        assert rig.write(1.0)[0]
        k_write = len(rig.peer.requests) - 1
        time.sleep(stall_s)
        status, reason, raw, _ = rig.read()
        assert len(rig.peer.requests) - 1 == k_write + 1  # a request of its own
        assert status == OK and raw == FIRST + k_write + 1, (raw - FIRST, reason)
        assert rig.sensor.sample.age_ns < stall_s * 1e9 / 2


@pytest.mark.parametrize("mode", ["tcp", "rtu"])
def test_fc23_reading_within_its_bound_is_taken_with_its_age(mode: str) -> None:
    """A read 5 ms after the write (within one period plus the timeout): the shared reading,
    no request, and an age that says it is 5 ms old."""
    with Rig(mode, mp.honest, *FC23, *FAST, valve=True) as rig:
        assert rig.write(1.0)[0]
        k_write = len(rig.peer.requests) - 1
        time.sleep(0.005)
        status, reason, raw, _ = rig.read()
        assert len(rig.peer.requests) - 1 == k_write  # nothing sent
        assert status == OK and raw == FIRST + k_write, reason
        assert rig.sensor.sample.age_ns >= 5e6


# -- the rotation rule, on any mix of requests ------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(order=st.lists(st.integers(0, 3), min_size=1, max_size=120),
       rotate=st.integers(1, 6), quantity=st.integers(1, 4))
def test_fuzz_a_read_reuses_a_reply_length_only_after_all_its_others(
        order: list[int], rotate: int, quantity: int) -> None:
    """Any interleaving of a rotating read with other requests on the unit (a write, a read
    of the other table, a coil read): the read's sends of one reply length are at least
    rotate + 1 of its sends apart, and every send asks for quantity..quantity + rotate."""
    line = Link("fuzz")
    read = Request(1, READ_HOLDING, 0, quantity, rotate=rotate)
    others = [Request(1, WRITE_REGISTER, 20), Request(1, READ_INPUT, 5, 1, rotate=rotate),
              Request(1, READ_COILS, 0, 3, rotate=rotate)]
    asked: list[int] = []  # the read's quantity at each of its sends
    for pick in order:
        req = read if pick == 0 else others[pick - 1]
        line.choose_shape(req)
        if req is read:
            q = int.from_bytes(read.pdu[3:5], "big")
            assert q == read.read_quantity() and quantity <= q <= quantity + rotate
            asked.append(q)
    for i, q in enumerate(asked):
        if q in asked[:i]:
            last = max(j for j in range(i) if asked[j] == q)
            assert i - last >= rotate + 1, asked


# -- a sequence register: no replay at all -----------------------------------------------------

SEQUENCE = ("sensor.sequence_register=5",)


@pytest.mark.parametrize("late", [1, 2, 3, 8, 16])
def test_rtu_with_a_sequence_register_no_replay_is_taken_however_late(late: int) -> None:
    """With a spare holding register next to the position, each read is FC 23 writing a new
    number into it and reading it back (the spec: the write is done before the read), so a
    reply from any earlier request carries another number -- even one a full rotation old
    (8 requests on this map), which the length alone lets through."""
    with Rig("rtu", replay(late, then_honest=True), *SEQUENCE, valve=True) as rig:
        got = _rig_map_cycles(rig, 12)
        reads = [pdu for _, _, pdu in rig.peer.requests if pdu[0] != 6]
    assert [k for k, v in got if k != v] == [], got
    assert len(got) >= 10
    assert all(pdu[0] == 23 for pdu in reads)  # every position read carried a number
    numbers = [int.from_bytes(pdu[10:12], "big") for pdu in reads]
    assert len(set(numbers)) == len(numbers)  # never the same twice


def test_a_sequence_register_must_sit_by_the_position_in_holding_registers() -> None:
    for bad in (('sensor.table="input"', "sensor.sequence_register=1"),
                ("sensor.sequence_register=40",)):
        cfg = config("rtu", "/dev/null", *bad)
        with pytest.raises(ConfigError, match="sequence_register"):
            ModbusPositionSensor(cfg["sensor"], cfg)


@settings(max_examples=300, deadline=None)
@given(regs=st.lists(st.integers(0, 0xFFFF), min_size=4, max_size=4),
       number=st.integers(1, 0xFFFF), at=st.integers(0, 3))
def test_fuzz_a_reply_is_taken_only_with_the_number_it_was_sent(
        regs: list[int], number: int, at: int) -> None:
    """FC 23 with a sequence register: any well-formed reply is OK exactly when the register
    at the sequence's place holds the number this send wrote; its values are then the
    reply's, else nothing is taken."""
    req = Request(1, READ_WRITE_REGISTERS, 0, 4, write_address=at)
    req.echo_at = at
    req.echo_value = number
    req.set_word(number)
    before = list(req.registers)
    pdu = bytes([23, 8]) + struct.pack(">4H", *regs)
    verdict = req.check(pdu, 0, len(pdu))
    assert (verdict == WIRE_OK) == (regs[at] == number)
    assert req.registers == (regs if verdict == WIRE_OK else before)
