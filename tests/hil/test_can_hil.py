"""CAN HIL: python-can's own slcan interface on the pty of the CAN plant server (an emulated
SLCAN adapter with a CANopen transmitter and AO module behind it), across processes; every
server fault; SYNC mode; both reception strategies; the closed loop through ``ehss-rt run``."""

from __future__ import annotations

import time
from pathlib import Path

import can
import pytest
from ehss_rt.drivers import can_bus as cb
from ehss_rt.drivers.base import FAULT, OK
from pty_hil import (
    CONFIG,
    REASONS,
    bench_final_error,
    closed_loop_run,
    plant_server,
    read_until,
    received_rows,
    sensor_of,
    transport_of,
)

from ehss_rt.config import load_config
from ehss_rt.hil.can_server import CanRig
from ehss_rt.hil.core import RealTimePlant
from ehss_rt.hil.pty_server import CAN_FAULTS, Fault, ReceivedLog

FAULT_AT_S = 0.8  # after the ready line: the drivers are open and reading by then


@pytest.mark.parametrize("sets", [(), ('sensor.rx="poll"', 'valve.can.rx="poll"'),
                                  ('sensor.transmission="sync"', "sensor.sync_period_us=1000")],
                         ids=["event-notifier", "event-poll", "sync"])
def test_drivers_against_the_server(sets: tuple[str, ...], tmp_path: Path) -> None:
    rx = tmp_path / "rx.csv"
    with plant_server("hil-can.toml", sets, received=rx) as (_, live):
        sensor = sensor_of(live)
        ao = transport_of(live)
        with sensor:
            ao.open()
            try:
                shared = sensor.shared
                assert isinstance(shared.bus, can.interfaces.slcan.slcanBus)
                assert ao.shared is shared  # one adapter, one python-can bus
                sent = []

                def write() -> None:
                    v = 0.25 * (len(sent) % 8)
                    if ao.write_volts(v):
                        sent.append(v)

                assert ao.set_enable(True), ao.fault
                sample, counts = read_until(sensor, lambda s: False, 0.5, each=write)
                assert counts[FAULT] == 0, REASONS[-5:]
                assert counts[OK] > 0.9 * sum(counts.values())
                assert sample.position_m == pytest.approx(0.05, abs=0.02)
                assert ao.read_fault() is False, ao.fault
                assert ao.read_monitor_volts() is not None, ao.fault
                if sensor.sync_ns:
                    assert sensor.syncs > 100 and sensor.pdos > 100
                assert ao.set_enable(False)
                time.sleep(0.05)
            finally:
                ao.close()
        rows = received_rows(rx)
    # every RPDO arrived: the centre + disable of the transport's first frames, the enable,
    # the writes and the final disable, in order
    assert rows[-1][2] == 0
    volts = [r[1] for r in rows if r[2] == 1]
    assert volts[-len(sent):] == pytest.approx(sent, abs=1e-3)


@pytest.mark.parametrize("kind,reason", [
    ("exit", "CAN receive failed"),
    ("stop", ("no PDO", "heartbeat lost")),  # silent: whichever deadline comes first
    ("heartbeat_lost", "heartbeat lost"),
    ("node_reset", "reset"),
])
def test_server_faults(kind: str, reason: str | tuple[str, ...]) -> None:
    assert kind in CAN_FAULTS
    with plant_server("hil-can.toml", fault=f"{kind}@{FAULT_AT_S}") as (_, live):
        with sensor_of(live) as sensor:
            sample, counts = read_until(sensor, lambda s: s.status == FAULT, 5.0)
            assert counts[OK] > 0  # healthy first
            assert sample.status == FAULT
            reasons = (reason,) if isinstance(reason, str) else reason
            assert any(r in sample.reason for r in reasons), sample.reason
            for _ in range(5):  # it stays a fault (a reset latches), read() never raises
                assert sensor.read().status == FAULT


def test_extended_and_remote_frames_with_the_pdo_id_are_not_the_position() -> None:
    """Over the real SLCAN pty: 29-bit frames (all bytes 0xFF) and remote frames carrying the
    position PDO's id arrive beside every PDO; the position never takes their value."""
    with plant_server("hil-can.toml", fault=f"foreign_frames@{FAULT_AT_S}") as (_, live):
        with sensor_of(live) as sensor:
            time.sleep(FAULT_AT_S)
            sample, counts = read_until(sensor, lambda s: False, 0.5)
            shared = sensor.shared
            assert shared is not None and shared.rx_ignored > 0
            assert counts[FAULT] == 0
            assert counts[OK] > 0.9 * sum(counts.values())
            # inside the 300 mm stroke: 0xFFFFFFFF counts at 1 um would be 4294 m
            assert 0.0 <= sample.position_m <= 0.3


def test_adapter_refuses_like_a_real_one() -> None:
    """The SLCAN side answers as a Lawicel adapter would (BEL for what it refuses)."""
    cfg = load_config(CONFIG / "hil-can.toml")
    rig = CanRig(cfg, RealTimePlant(cfg), Fault(None, CAN_FAULTS), ReceivedLog(None), 0.0)
    assert rig.command(b"t1230", 0.0) == b"\a"  # channel closed
    assert rig.command(b"S6", 0.0) == b"\r"
    assert rig.command(b"O", 0.0) == b"\r"
    assert rig.command(b"O", 0.0) == b"\a"  # already open
    assert rig.command(b"S4", 0.0) == b"\a"  # no bit rate change while open
    assert rig.command(b"V", 0.0).startswith(b"V")
    assert rig.command(b"F", 0.0) == b"F00\r"
    assert rig.command(b"t12321122", 0.0) == b"z\r"
    assert rig.command(b"T0000012311A", 0.0) == b"Z\r"
    assert rig.command(b"t12391", 0.0) == b"\a"  # dlc 9
    assert rig.command(b"C", 0.0) == b"\r"
    assert rig.command(b"?", 0.0) == b"\a"


def test_module_rpdo_deadline_centres_and_disables() -> None:
    cfg = load_config(CONFIG / "hil-can.toml")
    plant = RealTimePlant(cfg)  # not started: only its command / enable are looked at
    rig = CanRig(cfg, plant, Fault(None, CAN_FAULTS), ReceivedLog(None), 0.0)
    rig.command(b"O", 0.0)
    node = cfg["valve"]["can"]["node_id"]
    sdo = f"t{cb.SDO_RX + node:03X}82B{0x1400 & 0xFF:02X}{0x1400 >> 8:02X}053200" + "0000"
    assert rig.command(sdo.encode(), 1.0) == b"z\r"  # 0x1400:05 = 50 ms
    assert rig.command(f"t000201{node:02X}".encode(), 1.0) == b"z\r"  # NMT start
    assert rig.command(f"t{0x200 + node:03X}3004001".encode(), 1.0) == b"z\r"  # 5 V, enabled
    assert plant.sim.enabled and plant.sim.command_v == pytest.approx(5.0, abs=1e-3)
    rig.tick(1.04)
    assert plant.sim.enabled
    rig.tick(1.06)
    assert not plant.sim.enabled and plant.sim.command_v == 0.0


def test_closed_loop_settles_like_the_bench(tmp_path: Path) -> None:
    rx = tmp_path / "rx.csv"
    summary = closed_loop_run("hil-can.toml", rx, tmp_path)
    assert summary["trip"] is None, summary["trip"]
    assert summary["_returncode"] == 0
    assert abs(summary["final_error_m"]) <= 2.0 * bench_final_error(tmp_path)
    rows = received_rows(rx)
    assert len(rows) > 5000  # ~ one RPDO per cycle
    assert any(r[2] == 1 for r in rows)
    assert rows[-1][1] == 0.0 and rows[-1][2] == 0  # the run ended with the valve safe
