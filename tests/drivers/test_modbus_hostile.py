"""The Modbus drivers against hostile peers written from the spec (tests/drivers/peers/),
over a real TCP socket on 127.0.0.1 and a real pty: every reply that does not answer the
request is a FAULT with a reason, never OK with foreign data; no call raises; no call blocks
past its timeout plus a margin. And property-based fuzzing of the reply scanners.

The peer's registers carry the number of the request they answer (1001 for the first), so
a test can tell which request an accepted reply belonged to.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import Any

import pytest
from ehss_rt.drivers.base import FAULT, OK
from ehss_rt.drivers.modbus_io import ModbusAnalogOutput, ModbusPositionSensor
from ehss_rt.drivers.modbus_wire import (
    OK as REPLY_OK,
)
from ehss_rt.drivers.modbus_wire import (
    PENDING,
    READ_HOLDING,
    READ_WRITE_REGISTERS,
    WRITE_REGISTER,
    Request,
    parse_rtu,
    parse_tcp,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from peers import modbus_peers as mp
from peers.modbus_spec import Device, crc16, mbap_adu, rtu_adu
from stall_meter import StallMeter

from ehss_rt.config import load_config

REPO = Path(__file__).resolve().parents[2]
CONFIGS = {"tcp": REPO / "config" / "hil-modbus-tcp.toml",
           "rtu": REPO / "config" / "hil-modbus-rtu.toml"}
TIMEOUT_MS = 100.0
# The documented bound: timeout + a margin for a loaded 2-core machine (scheduling only).
BOUND_S = TIMEOUT_MS * 1e-3 * 1.5 + 0.05


FIRST = 1001  # the value the peer puts into its answer to request 0

SENSOR = ('sensor.table="holding"', "sensor.address=0", 'sensor.format="uint16"',
          'sensor.scaling="linear"', "sensor.gain_m=1e-6", "sensor.offset_m=0.0",
          "sensor.burnout_codes=[]", "sensor.raw_valid_min=-1e9", "sensor.raw_valid_max=1e9",
          'sensor.status.table="none"', f"sensor.timeout_ms={TIMEOUT_MS}")
VALVE = ('valve.modbus.enable.kind="none"', "valve.modbus.watchdog.address=-1",
         'valve.modbus.fault.kind="none"', 'valve.modbus.monitor.table="none"',
         "valve.modbus.address=20", "valve.modbus.unit=1", f"valve.modbus.timeout_ms={TIMEOUT_MS}",
         "valve.modbus.raw_lo=-27648", "valve.modbus.raw_hi=27648")


def numbered(peer: mp.Peer) -> Device:
    """Every register of the answer to request k reads FIRST + k."""
    return Device(lambda table, address: FIRST - 1 + len(peer.requests))


def make_peer(mode: str, mischief: mp.Mischief) -> mp.Peer:
    peer: mp.Peer = mp.TcpPeer(mischief) if mode == "tcp" else mp.RtuPeer(mischief)
    peer.device = numbered(peer)
    peer.start()
    return peer


def config(mode: str, endpoint: str, *sets: str) -> dict[str, Any]:
    cfg = load_config(CONFIGS[mode], [*SENSOR, *VALVE, *sets])
    for section in (cfg["sensor"], cfg["valve"]["modbus"]):
        section["endpoint"] = endpoint
    return cfg


@pytest.fixture(params=["tcp", "rtu"])
def mode(request: pytest.FixtureRequest) -> str:
    return str(request.param)


class Rig:
    def __init__(self, mode: str, mischief: mp.Mischief, *sets: str, valve: bool = False
                 ) -> None:
        self.peer = make_peer(mode, mischief)
        self.cfg = config(mode, self.peer.endpoint, *sets)
        self.sensor = ModbusPositionSensor(self.cfg["sensor"], self.cfg)
        self.ao = ModbusAnalogOutput(self.cfg["valve"]["modbus"], self.cfg) if valve else None

    def __enter__(self) -> Rig:
        # A stall of the whole machine (not the driver's doing) is added to the bound; it is
        # measured by a separate process, so a driver holding the GIL or spinning excuses
        # nothing.
        self.meter = StallMeter().__enter__()
        self.sensor.open()
        if self.ao is not None:
            self.ao.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.sensor.close()
        if self.ao is not None:
            self.ao.close()
        self.peer.stop()
        self.meter.__exit__()

    def read(self) -> tuple[int, str, int, float]:
        """(status, reason, raw, seconds the call blocked)."""
        t0 = time.monotonic()
        s = self.sensor.read()
        dt = time.monotonic() - t0
        stall_s = self.meter.longest_between(t0, t0 + dt)
        assert dt <= BOUND_S + stall_s, (
            f"read() blocked {dt * 1e3:.1f} ms (timeout {TIMEOUT_MS} ms, "
            f"machine stalled {stall_s * 1e3:.1f} ms)")
        raw = round(s.position_m * 1e6) if s.position_m == s.position_m else -1
        return s.status, s.reason, raw, dt

    def write(self, volts: float) -> tuple[bool, str | None]:
        assert self.ao is not None
        t0 = time.monotonic()
        ok = self.ao.write_volts(volts)
        dt = time.monotonic() - t0
        stall_s = self.meter.longest_between(t0, t0 + dt)
        assert dt <= BOUND_S + stall_s, (
            f"write_volts() blocked {dt * 1e3:.1f} ms (machine stalled "
            f"{stall_s * 1e3:.1f} ms)")
        return ok, self.ao.fault


# -- every bad reply is a fault with a reason --------------------------------------------------

GAP_S = TIMEOUT_MS * 1e-3 * 2.0 / 7  # a 7+ byte reply trickled over twice the timeout
BAD_READS: dict[str, tuple[mp.Mischief, dict[str, str]]] = {
    "wrong_fc": (mp.wrong_fc, {"tcp": "function code 6 answering 3",
                               "rtu": "function code 6 answering 3"}),
    "wrong_unit": (mp.wrong_unit, {"tcp": "unit 2 answering unit 1",
                                   "rtu": "unit 2 answering unit 1"}),
    "empty": (mp.empty, {"tcp": "byte count 0", "rtu": "byte count 0"}),
    "short": (mp.short, {"tcp": "byte count", "rtu": "byte count"}),
    "lying_count": (mp.lying_count, {"tcp": "byte count 4 for 2", "rtu": "timeout"}),
    "exception": (mp.exception(2), {"tcp": "modbus exception 2 (illegal data address)",
                                    "rtu": "modbus exception 2 (illegal data address)"}),
    "corrupt": (mp.corrupt, {"tcp": "malformed frame", "rtu": "CRC error"}),
    "silent": (mp.silent, {"tcp": "timeout: no response", "rtu": "timeout: no response"}),
    "half_frame": (mp.half_then_silence, {"tcp": "timeout", "rtu": "timeout"}),
    "trickle": (mp.trickle(GAP_S), {"tcp": "timeout", "rtu": "timeout"}),
    "late": (mp.late(1.5 * TIMEOUT_MS * 1e-3), {"tcp": "timeout", "rtu": "timeout"}),
}


@pytest.mark.parametrize("case", list(BAD_READS))
def test_a_reply_that_does_not_answer_the_read_is_a_fault(mode: str, case: str) -> None:
    mischief, reasons = BAD_READS[case]
    with Rig(mode, mischief) as rig:
        for _ in range(2):
            status, reason, raw, _dt = rig.read()
            assert status == FAULT, (case, raw, reason)
            assert reasons[mode] in reason, reason


def test_an_honest_peer_gives_its_values(mode: str) -> None:
    with Rig(mode, mp.honest) as rig:
        for k in range(5):
            status, reason, raw, _ = rig.read()
            assert status == OK, reason
            assert raw == FIRST + k


def test_a_reply_split_within_the_deadline_is_fine(mode: str) -> None:
    with Rig(mode, mp.split(3, TIMEOUT_MS * 1e-3 * 0.1)) as rig:
        status, reason, raw, _ = rig.read()
        assert (status, raw) == (OK, FIRST), reason


@pytest.mark.parametrize("case", ["late_first", "duplicate", "replay_previous"])
def test_an_old_reply_never_passes_as_the_current_one(mode: str, case: str) -> None:
    """A late answer to request k, a repeated one, or an old one ahead of the right one,
    arriving while request k+1 waits: read k+1 is OK only with k+1's data (TCP: transaction
    id; RTU: the rotating read length)."""
    mischief = {"late_first": mp.only(lambda ex: ex.k == 0, mp.late(1.5 * TIMEOUT_MS * 1e-3)),
                "duplicate": mp.duplicate(TIMEOUT_MS * 1e-3 * 0.3),
                "replay_previous": mp.replay_previous}[case]
    with Rig(mode, mischief) as rig:
        oks = 0
        for k in range(6):
            status, reason, raw, _ = rig.read()
            if status == OK:
                oks += 1
                assert raw == FIRST + k, (k, raw, reason)
        assert oks >= 4  # the honest answers did get through


def test_no_hidden_retries(mode: str) -> None:
    with Rig(mode, mp.silent) as rig:
        for n in range(1, 4):
            assert rig.read()[0] == FAULT
            time.sleep(0.02)  # let the peer log it
            assert len(rig.peer.requests) == n  # one request per read, timed out, not resent


def test_a_peer_that_hangs_up_is_a_disconnect_not_an_exception() -> None:
    with Rig("tcp", mp.honest) as rig:
        assert rig.read()[0] == OK
        assert isinstance(rig.peer, mp.TcpPeer) and rig.peer.conn is not None
        rig.peer.conn.close()
        time.sleep(0.05)
        status, reason, _, _ = rig.read()
        assert status == FAULT and "disconnected" in reason
        assert rig.read()[1].startswith("disconnected")  # and stays so, without blocking


# -- writes -------------------------------------------------------------------------------------


BAD_WRITES = {
    "wrong_echo": (mp.wrong_echo, "echo"),
    "wrong_fc": (mp.wrong_fc, "function code 4 answering 6"),
    "exception": (mp.exception(4), "modbus exception 4"),
    "late": (mp.late(1.5 * TIMEOUT_MS * 1e-3), "timeout"),
    "trickle": (mp.trickle(GAP_S), "timeout"),
}


@pytest.mark.parametrize("case", list(BAD_WRITES))
def test_a_write_is_acknowledged_only_by_its_echo(mode: str, case: str) -> None:
    mischief, reason = BAD_WRITES[case]
    with Rig(mode, mischief, valve=True) as rig:
        ok, fault = rig.write(2.5)
        assert ok is False and fault is not None and reason in fault, fault


def test_sensor_and_valve_on_one_unit_never_take_each_others_replies(mode: str) -> None:
    """The valve's echo arrives late, while the sensor's read waits (and the other way
    round): neither is taken as the other's answer."""
    late_s = 1.5 * TIMEOUT_MS * 1e-3
    is_write = lambda ex: ex.pdu[0] == WRITE_REGISTER  # noqa: E731
    with Rig(mode, mp.only(lambda ex: ex.k == 0 and is_write(ex), mp.late(late_s)),
             valve=True) as rig:
        assert rig.write(2.5)[0] is False  # timed out
        status, reason, raw, _ = rig.read()  # the late echo arrives in this read's window
        assert status == FAULT or raw == FIRST + 1, (raw, reason)
        assert rig.read()[2] == FIRST + 2
    with Rig(mode, mp.only(lambda ex: ex.k == 0, mp.late(late_s)), valve=True) as rig:
        assert rig.read()[0] == FAULT
        ok, fault = rig.write(2.5)  # the late read reply arrives in this write's window
        assert ok or fault is not None
        assert rig.peer.device.writes[-1][0] == WRITE_REGISTER


def test_two_reads_of_one_shape_on_one_unit_never_take_each_others_replies(mode: str) -> None:
    """The valve's monitor and the sensor: one register each, holding table, one unit --
    the same reply shape. The monitor's answer comes late, during the sensor's read."""
    monitor = ('valve.modbus.monitor.table="holding"', "valve.modbus.monitor.address=1",
               'valve.modbus.monitor.format="uint16"')
    is_monitor = lambda ex: ex.pdu[0] == READ_HOLDING and ex.pdu[1:3] == b"\x00\x01"  # noqa: E731
    with Rig(mode, mp.only(is_monitor, mp.late(1.5 * TIMEOUT_MS * 1e-3)), *monitor,
             valve=True) as rig:
        assert rig.ao is not None
        for k in range(0, 6, 2):
            assert rig.ao.read_monitor_volts() is None  # late: a timeout
            status, reason, raw, _ = rig.read()
            assert status == FAULT or raw == FIRST + k + 1, (k, raw, reason)


# -- FC 23: one transaction per cycle -----------------------------------------------------------

FC23 = ("valve.modbus.read_write=true",)


def test_fc23_writes_the_reference_and_reads_the_position_in_one_request(mode: str) -> None:
    with Rig(mode, mp.honest, *FC23, valve=True) as rig:
        for k in range(3):
            ok, fault = rig.write(2.5)
            assert ok, fault
            _, unit, pdu = rig.peer.requests[-1]
            assert pdu[0] == READ_WRITE_REGISTERS and unit == 1
            r_addr, r_count, w_addr, w_count, nbytes, value = struct.unpack(">HHHHBh",
                                                                            pdu[1:12])
            assert (r_addr, w_addr, w_count, nbytes) == (0, 20, 1, 2)
            # -10..+10 V on -27648..27648: 2.5 V is 6912 counts (by hand)
            assert value == 6912
            sent = len(rig.peer.requests)
            status, reason, raw, _ = rig.read()
            assert status == OK and raw == FIRST + k, reason
            assert len(rig.peer.requests) == sent  # the read sent nothing
        # no FC 23 write since the last read: the sensor asks itself
        status, _, raw, _ = rig.read()
        assert status == OK and rig.peer.requests[-1][2][0] == READ_HOLDING


@pytest.mark.parametrize("case", ["short", "wrong_fc", "exception", "late"])
def test_fc23_reply_is_checked_like_every_other(mode: str, case: str) -> None:
    mischief = {"short": mp.short, "wrong_fc": mp.wrong_fc, "exception": mp.exception(4),
                "late": mp.late(1.5 * TIMEOUT_MS * 1e-3)}[case]
    with Rig(mode, mp.only(lambda ex: ex.pdu[0] == READ_WRITE_REGISTERS, mischief), *FC23,
             valve=True) as rig:
        ok, fault = rig.write(1.0)
        assert ok is False and fault
        status, reason, raw, _ = rig.read()  # nothing shared: the sensor's own request
        assert status == OK and rig.peer.requests[-1][2][0] == READ_HOLDING, reason


def test_fc23_needs_a_sensor_it_can_read(tmp_path: Path) -> None:
    from ehss_rt.config import ConfigError

    for bad in ('sensor.table="input"', "sensor.unit=3", 'sensor.status.table="input"',
                "valve.modbus.address=0"):
        cfg = config("tcp", "127.0.0.1:1", *FC23, bad)
        with pytest.raises(ConfigError, match="read_write"):
            ModbusAnalogOutput(cfg["valve"]["modbus"], cfg)


# -- fuzzing the scanners -------------------------------------------------------------------------


def _regs(frame_pdu: bytes) -> list[int]:
    n = frame_pdu[1] // 2
    return list(struct.unpack(f">{n}H", frame_pdu[2:2 + 2 * n]))


def _valid_rtu_answers(req: Request, buf: bytes) -> list[list[int]]:
    """Independently: the register lists of every CRC-valid frame in ``buf`` that answers
    ``req`` (unit, function code, byte count of what it asked)."""
    out = []
    want = 2 * req.read_quantity()
    for i in range(len(buf)):
        end = i + 5 + want
        if end <= len(buf) and buf[i] == req.unit and buf[i + 1] == req.fc and \
                buf[i + 2] == want and crc16(buf[i:end - 2]) == buf[end - 2] | buf[end - 1] << 8:
            out.append(_regs(buf[i + 1:end - 2])[:req.quantity])
    return out


def _fresh() -> Request:
    req = Request(1, READ_HOLDING, 0, 2, rotate=1)
    req.set_extra(1)  # the line's previous request asked for 2: this send asks for 3
    return req


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_rtu_scanner_never_raises_nor_invents(data: bytes) -> None:
    req = _fresh()
    verdict = parse_rtu(req, data, len(data))
    assert verdict in (PENDING, REPLY_OK, 2)
    if verdict == REPLY_OK:
        assert req.registers in _valid_rtu_answers(req, data)


def _rtu_reply(req: Request, regs: list[int], unit: int | None = None) -> bytes:
    pdu = bytes([req.fc, 2 * len(regs)]) + struct.pack(f">{len(regs)}H", *regs)
    return rtu_adu(req.unit if unit is None else unit, pdu)


@settings(max_examples=300, deadline=None)
@given(noise=st.binary(max_size=40), regs=st.lists(st.integers(0, 0xFFFF), min_size=3,
                                                   max_size=3),
       old=st.lists(st.integers(0, 0xFFFF), min_size=2, max_size=2),
       foreign=st.booleans(), cut=st.integers(0, 20))
def test_fuzz_rtu_scanner_finds_the_answer_among_noise_and_stale_frames(
        noise: bytes, regs: list[int], old: list[int], foreign: bool, cut: int) -> None:
    req = _fresh()  # asks for 3 registers this time (2 + the rotating one)
    assert req.read_quantity() == 3
    stale = _rtu_reply(req, old)  # the previous read's answer: 2 registers
    other = _rtu_reply(req, regs, unit=7) if foreign else b""
    stream = noise + stale + other + _rtu_reply(req, regs)
    verdict = parse_rtu(req, stream, len(stream))
    if verdict == REPLY_OK:
        assert req.registers in _valid_rtu_answers(req, stream)
    if 1 not in noise and verdict == REPLY_OK:
        assert req.registers == regs[:2]
    if 1 not in noise:  # nothing in the noise can start a frame of unit 1
        assert verdict == REPLY_OK and req.registers == regs[:2]
    # a reply cut short is never OK with its data
    part = stream[:len(stream) - 1 - cut]
    if 1 not in noise:
        assert parse_rtu(_fresh(), part, len(part)) != REPLY_OK or \
            _valid_rtu_answers(_fresh(), part)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.integers(0, 0xFFFF))
def test_fuzz_tcp_scanner_never_raises_nor_invents(data: bytes, tid: int) -> None:
    req = Request(1, READ_HOLDING, 0, 2)
    verdict = parse_tcp(req, tid, data, len(data))
    assert verdict in (PENDING, REPLY_OK, 2)
    if verdict == REPLY_OK:  # walk the MBAP chain independently: the frame with tid
        pos = 0
        while True:
            t, pid, length, unit = struct.unpack(">HHHB", data[pos:pos + 7])
            if t == tid:
                break
            pos += 6 + length
        pdu = data[pos + 7:pos + 6 + length]
        assert pid == 0 and unit == 1 and pdu[0] == 3 and pdu[1] == 4 and len(pdu) == 6
        assert req.registers == _regs(pdu)


@settings(max_examples=300, deadline=None)
@given(stale=st.lists(st.tuples(st.integers(0, 0xFFFF), st.binary(min_size=1, max_size=20)),
                      max_size=4),
       regs=st.lists(st.integers(0, 0xFFFF), min_size=2, max_size=2), tid=st.integers(0, 0xFFFF))
def test_fuzz_tcp_scanner_skips_earlier_transactions(
        stale: list[tuple[int, bytes]], regs: list[int], tid: int) -> None:
    req = Request(1, READ_HOLDING, 0, 2)
    stream = b"".join(mbap_adu(t, 1, pdu) for t, pdu in stale if t != tid)
    stream += mbap_adu(tid, 1, b"\x03\x04" + struct.pack(">2H", *regs))
    assert parse_tcp(req, tid, stream, len(stream)) == REPLY_OK
    assert req.registers == regs
    for cut in range(1, 8):  # incomplete: no verdict, never OK
        assert parse_tcp(req, tid, stream[:-cut], len(stream) - cut) != REPLY_OK


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=30), st.sampled_from([3, 4, 6, 16, 23, 1, 5]))
def test_fuzz_reply_check_never_raises(pdu: bytes, fc: int) -> None:
    kw: dict[str, Any] = {"write_address": 5} if fc == 23 else {}
    req = Request(1, fc, 10, 2 if fc in (3, 4, 16, 23, 1) else 1, **kw)
    verdict = req.check(pdu, 0, len(pdu))
    if verdict == REPLY_OK:
        assert pdu[0] == fc
        if fc in (3, 4, 23):
            assert pdu[1] == 4 and len(pdu) == 6 and req.registers == _regs(pdu)
        elif fc in (6, 16, 5):
            assert pdu[1:5] == req.pdu[1:5] and len(pdu) == 5
    else:
        assert req.reason


def test_scanners_on_memoryviews_and_overlong_n() -> None:
    buf = bytearray(16)
    assert parse_rtu(_fresh(), memoryview(buf), 1000) == PENDING
    assert parse_tcp(Request(1, 3, 0, 1), 0, memoryview(buf), 1000) != REPLY_OK


def test_a_flooding_peer_cannot_hold_a_call(mode: str) -> None:
    """A peer that sends noise without end: the drain and the wait are both bounded."""
    noise = bytes(range(256)) * 4

    def flood(ex: mp.Exchange) -> mp.Plan:
        return [(0.0, noise)] * 40

    with Rig(mode, flood) as rig:
        for _ in range(3):
            status, reason, _, _ = rig.read()
            assert status == FAULT, reason


def test_a_bug_inside_a_call_is_a_fault_not_an_exception(mode: str) -> None:
    class Boom:
        def __getattr__(self, name: str) -> Any:
            raise ZeroDivisionError(f"injected in {name}")

    with Rig(mode, mp.honest, valve=True) as rig:
        assert rig.ao is not None
        rig.sensor.codec = Boom()  # type: ignore[assignment]
        status, reason, _, _ = rig.read()
        assert status == FAULT and "ZeroDivisionError" in reason
        rig.ao.scale = Boom()  # type: ignore[assignment]
        ok, fault = rig.write(1.0)
        assert ok is False and fault is not None and "ZeroDivisionError" in fault
        rig.ao.enable_kind = "coil"
        rig.ao.enable_req = Boom()  # type: ignore[assignment]
        assert rig.ao.set_enable(True) is False and "ZeroDivisionError" in str(rig.ao.fault)
