"""The DHZO valve driver's monitor and enable checks against a Modbus TCP coupler written from
the spec (tests/drivers/peers/), whose valve misbehaves: a spool stuck at centre, a noisy but
healthy spool, a fault input the coupler cannot read (exception 4)."""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from ehss_rt.drivers.atos_dhzo import AtosDhzoValve
from peers import modbus_peers as mp
from peers.modbus_spec import Device

from ehss_rt.config import load_config

REPO = Path(__file__).resolve().parents[2]
OUT = 20  # holding register of the analog output
MONITOR = 21  # input register of the spool monitor
FAULT_IN = 22  # input register of the valve's fault output (bit 0)
ENABLE = 3  # coil of the valve's enable input
FULL_SCALE = 27648  # counts for 10 V, both channels (the peer's own scale)

SETS = ("valve.monitor_every=1", "valve.monitor_samples=20", "valve.monitor_tolerance_v=1.0",
        "valve.monitor_gain=1.0", "valve.fault_every=0", "valve.estop_every=0",
        f"valve.modbus.address={OUT}", "valve.modbus.raw_lo=-27648", "valve.modbus.raw_hi=27648",
        'valve.modbus.format="int16"', "valve.modbus.watchdog.address=-1",
        'valve.modbus.enable.kind="coil"', f"valve.modbus.enable.address={ENABLE}",
        'valve.modbus.monitor.table="input"', f"valve.modbus.monitor.address={MONITOR}",
        'valve.modbus.monitor.format="int16"', "valve.modbus.monitor.raw_lo=-27648",
        "valve.modbus.monitor.raw_hi=27648", 'valve.modbus.fault.kind="input"',
        f"valve.modbus.fault.address={FAULT_IN}", "valve.modbus.fault.mask=1",
        "valve.modbus.timeout_ms=100.0")


def _signed(word: int) -> int:
    return word - 0x10000 if word & 0x8000 else word


class Coupler:
    """The peer's register bank: the monitor reads what ``spool`` makes of the last
    written output (volts in, volts out), the fault input reads 0."""

    def __init__(self, spool: Any) -> None:
        self.spool = spool
        self.device = Device(self.value)

    def value(self, table: str, address: int) -> int:
        if table == "input" and address == MONITOR:
            command_v = _signed(self.device.written.get(("holding", OUT), 0)) * 10.0 / FULL_SCALE
            counts = round(self.spool(command_v) * FULL_SCALE / 10.0)
            return struct.unpack(">H", struct.pack(">h", max(-32768, min(32767, counts))))[0]
        return 0


def _valve(peer: mp.TcpPeer, *sets: str) -> AtosDhzoValve:
    cfg = load_config(REPO / "config" / "hil-modbus-tcp.toml", [*SETS, *sets])
    cfg["valve"]["modbus"]["endpoint"] = peer.endpoint
    return AtosDhzoValve(cfg["valve"], cfg)


def _peer(coupler: Coupler, mischief: mp.Mischief = mp.honest) -> Iterator[mp.TcpPeer]:
    peer = mp.TcpPeer(mischief, coupler.device)
    peer.start()
    try:
        yield peer
    finally:
        peer.stop()


def _sine(readings: int) -> Iterator[float]:
    """+-5 V at 2 Hz read 20 times a second (monitor_every = 10 at 200 Hz): ten readings a
    period, one of them 0.94 V from a zero crossing in each half period (phase 0.3 sample)."""
    for k in range(readings):
        yield 5.0 * math.sin(2.0 * math.pi * 2.0 * (k + 0.3) / 20.0)


def _drive(valve: AtosDhzoValve, readings: int) -> int:
    """Commands until the valve trips; the number of writes that went through."""
    valve.enable()
    assert valve.enabled and valve.fault is None, valve.fault
    for k, volts in enumerate(_sine(readings)):
        if not valve.write(volts):
            return k
    return readings


def test_a_spool_stuck_at_centre_under_a_sine_trips() -> None:
    """80 % of the readings are off by more than 1 V, but never 20 in a row (one agrees
    near every zero crossing): a consecutive count restarts there and never trips."""
    mismatching = sum(abs(v) > 1.0 for v in _sine(100))
    assert mismatching == 80  # by hand: 4 of every 5 samples are >= 2.9 V from 0
    for peer in _peer(Coupler(lambda command_v: 0.0)):
        valve = _valve(peer)
        with valve:
            writes = _drive(valve, 100)
            assert valve.fault is not None and "monitor mismatch" in valve.fault, valve.fault
        # +4 -1 per half period of 5 readings: 20 ahead after 6 half periods and 4 more
        assert writes < 40, writes
        assert not valve.enabled


def test_a_healthy_noisy_spool_does_not_trip() -> None:
    """Monitor = command + Gaussian noise of 0.5 V: |noise| > 1 V in 4.6 % of the readings
    (2 sigma), about 46 in 1000 -- more than monitor_samples, so a count that only grew
    would trip; the leaky one drains each between them (reaching 20 ahead at p = 0.046 per
    reading has a probability of about (0.046 / 0.954) ** 20, 1e-26)."""
    rng = random.Random(16)
    off: list[bool] = []

    def spool(command_v: float) -> float:
        noise = rng.gauss(0.0, 0.5)
        off.append(abs(noise) > 1.0)
        return command_v + noise

    for peer in _peer(Coupler(spool)):
        valve = _valve(peer)
        with valve:
            writes = _drive(valve, 1000)
            assert writes == 1000 and valve.fault is None, valve.fault
            assert valve.enabled
    assert sum(off) > 20  # the noise did exceed the tolerance more often than the limit


@pytest.mark.parametrize("code", [4, 6])
def test_enable_is_refused_when_the_fault_input_cannot_be_read(code: int) -> None:
    """The coupler answers the fault input's read with an exception (4: server device
    failure, 6: busy): whether the valve is in fault is unknown, so it is not enabled."""
    armed = {"on": False}

    def fault_read(ex: mp.Exchange) -> bool:
        return armed["on"] and ex.pdu[0] == 4 and ex.pdu[1:3] == FAULT_IN.to_bytes(2, "big")

    coupler = Coupler(lambda command_v: command_v)
    for peer in _peer(coupler, mp.only(fault_read, mp.exception(code))):
        valve = _valve(peer, "valve.fault_every=1")
        with valve:
            armed["on"] = True
            valve.enable()
            assert not valve.enabled
            assert valve.fault is not None and "fault input unreadable" in valve.fault
            assert f"modbus exception {code}" in valve.fault
            assert valve.write(3.0) is False  # latched: nothing more goes out live
        on_writes = [w for w in coupler.device.writes if w[:2] == (5, ENABLE) and w[2] == [0xFF00]]
        assert on_writes == []  # the enable coil was never switched on
        assert _signed(coupler.device.written[("holding", OUT)]) == 0  # left at centre
