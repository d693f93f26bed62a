"""Serial HIL: the serial ADC and DAC drivers against the serial plant server over a pty,
across processes; every server fault; the closed loop through ``ehss-rt run``."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from ehss_rt.drivers import serial_codec as codec
from ehss_rt.drivers.base import FAULT, OK
from pty_hil import (
    CONFIG,
    follows_the_bench,
    plant_server,
    read_until,
    sensor_of,
    transport_of,
)
from received_csv import read_received

from ehss_rt.config import load_config
from ehss_rt.hil.core import RealTimePlant
from ehss_rt.hil.pty_server import SERIAL_FAULTS, Fault, ReceivedLog
from ehss_rt.hil.serial_server import SerialBoard

FAULT_AT_S = 0.6  # after the ready line: the drivers are open and reading by then


@pytest.mark.parametrize("sets", [(), ('sensor.framing="ascii"',),
                                  ('sensor.mode="poll"', "sensor.poll_wait_us=3000")],
                         ids=["binary-stream", "ascii-stream", "binary-poll"])
def test_drivers_against_the_server(sets: tuple[str, ...], tmp_path: Path) -> None:
    rx = tmp_path / "rx.csv"
    with plant_server("hil-serial.toml", sets, received=rx) as (_, live):
        assert live["sensor"]["port"].startswith("/dev/")
        sensor = sensor_of(live)
        dac = transport_of(live)
        with sensor:
            dac.open()
            try:
                volts = [0.5 * (i % 5) for i in range(200)]
                i = [0]

                def write() -> None:
                    dac.write_volts(volts[i[0] % len(volts)])
                    i[0] += 1

                dac.set_enable(True)
                sample, counts = read_until(sensor, lambda s: False, 0.4, each=write)
                assert counts[FAULT] == 0
                assert counts[OK] > 0.9 * sum(counts.values())
                assert sample.position_m == pytest.approx(0.05, abs=0.02)
                assert dac.read_fault() is False, dac.fault
                assert dac.read_monitor_volts() is not None
                dac.set_enable(False)
                time.sleep(0.05)
            finally:
                dac.close()
        rows = read_received(rx)
        # every DAC frame the transport sent arrived: the enable, the writes, the disable --
        # then, the frames having stopped, the board's watchdog may have logged its 0 V / off
        if len(rows) == i[0] + 3:
            assert rows[-1].volts == 0.0 and not rows[-1].enabled
            rows = rows[:-1]
        assert len(rows) == i[0] + 2
        assert rows[0].enabled and not rows[-1].enabled
        assert [r.volts for r in rows[1:-1]] == pytest.approx(
            [volts[k % len(volts)] for k in range(i[0])], abs=1e-3)


@pytest.mark.parametrize("kind,reason", [
    ("exit", "disconnected"),
    ("stop", "no valid frame"),
    ("garbage", "bad frames in a row"),
    ("ne43", "broken wire"),
    ("freeze_seq", "frozen"),
])
def test_server_faults(kind: str, reason: str) -> None:
    assert kind in SERIAL_FAULTS
    with plant_server("hil-serial.toml", fault=f"{kind}@{FAULT_AT_S}") as (_, live):
        with sensor_of(live) as sensor:
            sample, counts = read_until(sensor, lambda s: s.status == FAULT, 5.0)
            assert counts[OK] > 0  # healthy first
            assert sample.status == FAULT
            assert reason in sample.reason
            for _ in range(5):  # and it stays a fault, read() never raises
                assert sensor.read().status == FAULT or kind == "garbage"


def test_closed_loop_follows_the_bench(tmp_path: Path) -> None:
    summary, rx = follows_the_bench("hil-serial.toml", tmp_path)
    rows = read_received(rx)
    # one DAC frame per cycle: half the 10 000 cycles of 10 s at 1 kHz leaves room for a
    # stalled machine's skipped periods
    assert len(rows) > 5000
    assert any(abs(r.volts) > 0.1 for r in rows if r.enabled)  # it did drive the valve
    assert rows[-1].volts == 0.0 and not rows[-1].enabled  # the run ended with the valve safe


# -- the board's own comm watchdog (server logic, in-process) ---------------------------------


def test_board_watchdog_centres_and_disables() -> None:
    cfg = load_config(CONFIG / "hil-serial.toml")
    plant = RealTimePlant(cfg)  # not started: only its command / enable are looked at
    board = SerialBoard(cfg, plant, Fault(None, SERIAL_FAULTS), ReceivedLog(None), 0.0)
    board.feed(codec.encode_config(50, 0), 1.0)
    board.feed(codec.encode_dac(1, 16384, True), 1.0)
    assert plant.sim.enabled and plant.sim.command_v == pytest.approx(5.0, abs=1e-3)
    assert board.out.startswith(codec.DEFAULT_SYNC)  # the status reply
    board.tick(1.04)
    assert plant.sim.enabled  # within 50 ms
    board.tick(1.06)
    assert not plant.sim.enabled and plant.sim.command_v == 0.0
    board.feed(codec.encode_dac(2, 3277, True), 1.07)  # the host is back
    assert plant.sim.enabled and plant.sim.command_v == pytest.approx(1.0, abs=1e-3)
