"""Serial DAC transport over a real pty: frames, enable bit, watchdog config, status replies."""

from __future__ import annotations

import os
import pty
import time
import tty
from collections.abc import Iterator
from typing import Any

import pytest
from ehss_rt.drivers import serial_codec as codec
from ehss_rt.drivers.atos_dhzo import AnalogOutputTransport
from ehss_rt.drivers.serial_adc import SerialAdcSensor
from ehss_rt.drivers.serial_dac import SerialDacOutput
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehss_rt.config import _validate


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
    return _validate(SerialDacOutput.OPTIONS, {"port": path, **over}, "valve.serial")


def frames(master: int) -> list[tuple[int, int, tuple[int, ...]]]:
    time.sleep(0.005)
    try:
        data = os.read(master, 65536)
    except (BlockingIOError, OSError):
        return []
    scanner = codec.FrameScanner()
    scanner.feed(data)
    out = []
    while kind := scanner.next():
        assert kind == codec.BINARY, kind
        out.append((scanner.ftype, scanner.seq, scanner.fields))
    return out


def test_satisfies_the_transport_protocol(port: tuple[int, str]) -> None:
    assert isinstance(SerialDacOutput(options(port[1]), {}), AnalogOutputTransport)


def test_open_sends_the_watchdog_config(port: tuple[int, str]) -> None:
    master, path = port
    with_close = SerialDacOutput(options(path, watchdog_ms=75, watchdog_volts=0.0), {})
    with_close.open()
    try:
        got = frames(master)
        assert got == [(codec.CONFIG, 0, (75, 0))]
    finally:
        with_close.close()


def test_write_and_enable_share_one_frame(port: tuple[int, str]) -> None:
    master, path = port
    dac = SerialDacOutput(options(path), {})
    dac.open()
    try:
        frames(master)
        assert dac.write_volts(5.0)
        assert dac.set_enable(True)
        assert dac.write_volts(-10.0)
        assert dac.set_enable(False)
        got = frames(master)
        assert [f[0] for f in got] == [codec.DAC] * 4
        assert [f[2] for f in got] == [(0, 16384), (1, 16384), (1, -32767), (0, -32767)]
        assert [f[1] for f in got] == [1, 2, 3, 4]  # sequence counter per command
        assert dac.fault is None
    finally:
        dac.close()


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(volts=st.floats(-12.0, 12.0), enable=st.booleans())
def test_round_trip_scaling(port: tuple[int, str], volts: float, enable: bool) -> None:
    master, path = port
    dac = SerialDacOutput(options(path), {})
    dac.open()
    try:
        frames(master)
        dac.set_enable(enable)
        assert dac.write_volts(volts)
        ftype, _, (flags, counts) = frames(master)[-1]
        assert ftype == codec.DAC
        assert bool(flags & codec.DAC_ENABLE) == enable
        clipped = max(-10.0, min(10.0, volts))
        assert counts * 10.0 / 32767 == pytest.approx(clipped, abs=10.0 / 32767)
    finally:
        dac.close()


def test_status_reply_gives_fault_and_monitor(port: tuple[int, str]) -> None:
    master, path = port
    dac = SerialDacOutput(options(path, status_timeout_ms=1000.0), {})
    dac.open()
    try:
        assert dac.read_fault() is None and dac.fault is not None  # no status yet
        # each STATUS answers the DAC frame just sent: it carries that frame's seq
        assert dac.write_volts(0.0)
        os.write(master, codec.encode_status(dac.seq, codec.STATUS_ENABLED, 16384))
        time.sleep(0.005)
        assert dac.read_fault() is False
        assert dac.read_monitor_volts() == pytest.approx(5.0, abs=1e-3)
        assert dac.write_volts(0.0)
        os.write(master, codec.encode_status(dac.seq, codec.STATUS_FAULT, 0))
        time.sleep(0.005)
        assert dac.read_fault() is True
        assert dac.write_volts(0.0)
        os.write(master, codec.encode_status(dac.seq, codec.STATUS_WATCHDOG, 0))
        time.sleep(0.005)
        assert dac.read_fault() is True and "watchdog" in (dac.fault or "")
    finally:
        dac.close()


def test_status_stale_is_unreadable(port: tuple[int, str]) -> None:
    master, path = port
    # a STATUS's age counts from the DAC frame it answers
    dac = SerialDacOutput(options(path, status_timeout_ms=50.0), {})
    dac.open()
    try:
        assert dac.write_volts(0.0)
        os.write(master, codec.encode_status(dac.seq, 0, 0))
        time.sleep(0.002)
        assert dac.read_fault() is False
        time.sleep(0.1)
        assert dac.read_fault() is None and "no DAC status" in (dac.fault or "")
    finally:
        dac.close()


def test_status_must_answer_a_frame_sent_and_be_newer(port: tuple[int, str]) -> None:
    """Hand-built STATUS frames (independent encoding: sync, type 4, seq, flags, int16, CRC)."""
    from peers.serial_peer import crc16_modbus

    def status(seq: int, flags: int) -> bytes:
        body = bytes((0x04, seq, flags)) + (0).to_bytes(2, "little", signed=True)
        return b"\xa5\x5a" + body + crc16_modbus(body).to_bytes(2, "little")

    master, path = port
    dac = SerialDacOutput(options(path, status_timeout_ms=1000.0), {})
    dac.open()
    try:
        os.write(master, status(7, 0))  # answers nothing this driver sent
        time.sleep(0.003)
        assert dac.read_fault() is None and dac.foreign_statuses == 1
        for _ in range(3):
            assert dac.write_volts(0.0)
        newest = dac.seq
        os.write(master, status(newest, 0))
        time.sleep(0.003)
        assert dac.read_fault() is False
        os.write(master, status(newest - 1, 0x02))  # an older reply, late: not taken
        time.sleep(0.003)
        assert dac.read_fault() is False and dac.foreign_statuses == 2
        os.write(master, status(newest, 0x02))  # a duplicate of the one held: not taken
        time.sleep(0.003)
        assert dac.read_fault() is False and dac.foreign_statuses == 3
    finally:
        dac.close()


def test_not_wired_without_status_reply(port: tuple[int, str]) -> None:
    dac = SerialDacOutput(options(port[1], status_reply=False), {})
    dac.open()
    try:
        assert dac.read_fault() is None and dac.read_monitor_volts() is None
        assert dac.fault is None
    finally:
        dac.close()


def test_disconnect_fails_writes_without_raising() -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    dac = SerialDacOutput(options(os.ttyname(slave)), {})
    dac.open()
    try:
        assert dac.write_volts(1.0)
        os.close(master)
        os.close(slave)
        time.sleep(0.01)
        dac.read_fault()  # services the link: sees the hangup
        assert dac.write_volts(1.0) is False
        assert dac.fault is not None
        assert dac.set_enable(False) is False
        assert dac.write_volts(float("nan")) is False
    finally:
        dac.close()
    assert dac.write_volts(0.0) is False  # closed: False, no exception


def test_shares_the_port_with_the_adc(port: tuple[int, str]) -> None:
    """One board: ADC samples and DAC status frames interleaved on one link."""
    master, path = port
    # the frames below are read 5 ms after they were written: honestly that old
    adc_opts = _validate(SerialAdcSensor.OPTIONS, {"port": path, "open_timeout_s": 0.0,
                                                   "stale_after_ms": 200.0,
                                                   "fault_after_ms": 1000.0}, "sensor")
    with SerialAdcSensor(adc_opts, {}) as adc:
        dac = SerialDacOutput(options(path, status_timeout_ms=1000.0), {})
        dac.open()
        try:
            assert adc.link is dac.link and adc.link is not None and adc.link.users == 2
            assert dac.write_volts(0.0)
            frames(master)  # the board read it
            os.write(master, codec.encode_sample(1, 1_200_000)
                     + codec.encode_status(dac.seq, codec.STATUS_ENABLED, 3277)
                     + codec.encode_sample(2, 1_200_000))
            time.sleep(0.005)
            assert adc.read().status == 0
            assert adc.frames == 2
            assert dac.read_monitor_volts() == pytest.approx(1.0, abs=1e-3)
            assert dac.write_volts(2.0)
            assert frames(master)[-1][2] == (0, 6553)
        finally:
            dac.close()
        assert adc.link is not None and adc.link.users == 1
