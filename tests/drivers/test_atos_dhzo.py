"""ehss_rt.drivers.atos_dhzo: the DHZO-AE valve driver over its Modbus transport, against the HIL
plant server (a real pymodbus server in a child process). Every safety property is asserted
on what the server received, the way the valve would have seen it."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest
from ehss_rt.drivers.atos_dhzo import (
    TRANSPORTS,
    AnalogOutputTransport,
    AtosDhzoValve,
    load_transport,
)
from ehss_rt.drivers.modbus_io import ModbusAnalogOutput
from modbus_plant import PlantServer

from ehss_rt import drivers
from ehss_rt.config import ConfigError, load_config


def _valve(cfg: dict[str, Any]) -> AtosDhzoValve:
    return AtosDhzoValve(cfg["valve"], cfg)


def _lsb(valve: AtosDhzoValve) -> float:
    transport = valve.transport
    assert isinstance(transport, ModbusAnalogOutput)
    return transport.scale.lsb_v * 1.01


def _assert_safe_sequence(rows: list[tuple[float, float, bool]], lsb: float) -> None:
    """Nothing but centre until the first enable; the last word is centre with enable off."""
    assert rows, "the server received nothing"
    first_enable = next((i for i, r in enumerate(rows) if r[2]), len(rows))
    assert all(abs(v) <= lsb for _, v, _ in rows[:first_enable + 1])
    assert abs(rows[-1][1]) <= lsb and rows[-1][2] is False


def test_registered() -> None:
    assert drivers.load("valve", "atos_dhzo") is AtosDhzoValve
    assert set(TRANSPORTS) == {"modbus", "serial", "can"}
    assert load_transport("modbus") is ModbusAnalogOutput
    cfg = load_config(PlantServer("tcp", Path(".")).config)
    assert isinstance(AtosDhzoValve(cfg["valve"], cfg).transport, AnalogOutputTransport)


@pytest.mark.parametrize("mode", ["tcp", "rtu"])
def test_centre_before_enable_and_on_close(mode: str, tmp_path: Path) -> None:
    with PlantServer(mode, tmp_path) as srv:
        valve = _valve(srv.client_cfg())
        with valve:
            assert valve.write(5.0)  # not enabled yet: must still be centre on the wire
            valve.enable()
            assert valve.write(3.0) and valve.write(-2.0)
        rows = srv.rows()
    _assert_safe_sequence(rows, _lsb(valve))
    volts = [round(v, 2) for _, v, en in rows if en]
    assert 3.0 in volts and -2.0 in volts and 5.0 not in volts


def test_exception_in_the_block_ends_safe(tmp_path: Path) -> None:
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg())
        with pytest.raises(RuntimeError, match="boom"), valve:
            valve.enable()
            valve.write(4.0)
            raise RuntimeError("boom")
        rows = srv.rows()
    assert any(round(v, 2) == 4.0 and en for _, v, en in rows)
    _assert_safe_sequence(rows, _lsb(valve))


def test_disable_then_writes_are_centre(tmp_path: Path) -> None:
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg())
        with valve:
            valve.enable()
            valve.write(6.0)
            valve.disable()
            valve.write(6.0)
        rows = srv.rows()
    after = rows[next(i for i, r in enumerate(rows) if round(r[1], 2) == 6.0) + 1:]
    assert after and all(abs(v) <= _lsb(valve) for _, v, _ in after[1:])
    assert after[0][2] is False  # the disable


def test_clamp_and_slew(tmp_path: Path) -> None:
    # 200 Hz and 400 V/s: at most 2 V per cycle; the clamp at 5 V comes first
    sets = ("valve.limit_v=5.0", "valve.slew_v_per_s=400.0")
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg(*sets))
        with valve:
            valve.enable()
            for _ in range(4):
                assert valve.write(10.0)
            assert valve.write(-10.0)
        rows = srv.rows()
    sent = [round(v, 2) for _, v, en in rows if en]  # [enable (centre), writes..., safe]
    assert sent[1:6] == [2.0, 4.0, 5.0, 5.0, 3.0]


def test_unipolar_centre_is_5_v(tmp_path: Path) -> None:
    sets = ('valve.reference="unipolar"', "valve.modbus.volts_lo=0.0",
            "valve.modbus.volts_hi=10.0", "valve.modbus.monitor.volts_lo=0.0",
            "valve.modbus.monitor.volts_hi=10.0")
    with PlantServer("tcp", tmp_path, sets=sets) as srv:
        valve = _valve(srv.client_cfg(*sets))
        transport = valve.transport
        assert isinstance(transport, ModbusAnalogOutput)
        with valve:
            assert transport.scale.raw_to_volts(transport.last_raw) == pytest.approx(5.0,
                                                                                     abs=1e-3)
            valve.enable()
            assert valve.write(4.0)  # +4 V of command -> 7 V at the terminal
            assert transport.scale.raw_to_volts(transport.last_raw) == pytest.approx(7.0,
                                                                                     abs=1e-3)
            assert valve.write(4.0) and valve.fault is None  # the monitor agrees
        rows = srv.rows()
    assert any(round(v, 2) == 4.0 for _, v, _ in rows)  # the plant got +4 V about centre
    _assert_safe_sequence(rows, 2 * _lsb(valve))


def test_monitor_mismatch_trips(tmp_path: Path) -> None:
    # The server's valve reports a monitor of 1 V per V; the driver is told to expect 0.5.
    sets = ("valve.monitor_every=1", "valve.monitor_samples=3", "valve.monitor_gain=0.5",
            "valve.monitor_tolerance_v=0.5")
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg(*sets))
        with valve:
            valve.enable()
            results = [valve.write(4.0) for _ in range(5)]
            assert results == [True, True, False, False, False]
            assert valve.fault is not None and "monitor mismatch" in valve.fault
            assert not valve.enabled
        rows = srv.rows()
    _assert_safe_sequence(rows, _lsb(valve))


def test_monitor_agreeing_does_not_trip(tmp_path: Path) -> None:
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg("valve.monitor_every=1", "valve.monitor_samples=2"))
        with valve:
            valve.enable()
            assert all(valve.write(v) for v in (1.0, 3.0, -3.0, 8.0, 0.0))
            assert valve.monitor_v == pytest.approx(0.0, abs=0.01)


def test_valve_fault_output_refuses_open(tmp_path: Path) -> None:
    # the server's fault input sits at 0; read as active-low that is "fault"
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg("valve.modbus.fault.active_low=true"))
        with pytest.raises(RuntimeError, match="fault output is active"):
            valve.open()
        assert valve.write(1.0) is False  # closed again: nothing goes out
        rows = srv.rows()
    assert rows and all(abs(v) <= _lsb(valve) and not en for _, v, en in rows)


def test_estop_input(tmp_path: Path) -> None:
    # an open e-stop chain (discrete input 1 reads 0, active low) refuses open
    sets = ("valve.estop_every=1", 'valve.modbus.estop.kind="discrete_input"')
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg(*sets))
        with pytest.raises(RuntimeError, match="e-stop"):
            valve.open()


def test_write_failure_latches_and_never_raises(tmp_path: Path) -> None:
    with PlantServer("tcp", tmp_path, fault="exception@1.5") as srv:
        valve = _valve(srv.client_cfg())
        with valve:
            valve.enable()
            assert valve.write(2.0)
            time.sleep(max(0.0, 1.7 - (time.monotonic() - srv.started)))
            assert valve.write(2.0) is False
            assert valve.fault is not None and "modbus exception 4" in valve.fault
            assert valve.write(0.0) is False  # latched until opened again
        assert srv.proc is not None and srv.proc.poll() is None


@pytest.mark.parametrize("mode", ["tcp", "rtu"])
def test_disconnect_is_a_fault(mode: str, tmp_path: Path) -> None:
    with PlantServer(mode, tmp_path, fault="exit@0.8") as srv:
        valve = _valve(srv.client_cfg())
        valve.open()
        valve.enable()
        assert valve.write(1.0)
        assert srv.proc is not None
        srv.proc.wait(timeout=10)
        assert valve.write(1.0) is False
        assert valve.fault is not None and "disconnected" in valve.fault
        valve.close()  # does not raise with the line gone


def test_config_errors() -> None:
    base = PlantServer("tcp", Path(".")).config
    with pytest.raises(ConfigError, match="monitor_gain"):
        cfg = load_config(base, ["valve.monitor_gain=0.0"])
        AtosDhzoValve(cfg["valve"], cfg)
    with pytest.raises(ConfigError, match="limit_v"):
        load_config(base, ["valve.limit_v=12.0"])


def test_non_finite_command_trips(tmp_path: Path) -> None:
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg())
        with valve:
            valve.enable()
            assert valve.write(2.0)
            assert valve.write(math.nan) is False
            assert valve.fault is not None and "non-finite" in valve.fault
        rows = srv.rows()
    _assert_safe_sequence(rows, _lsb(valve))


def test_module_watchdog_centres_when_the_pc_goes_quiet(tmp_path: Path) -> None:
    # The config arms the coupler's watchdog (200 ms); then the "PC" stops talking.
    with PlantServer("tcp", tmp_path) as srv:
        valve = _valve(srv.client_cfg())
        with valve:
            valve.enable()
            assert valve.write(3.0)
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                rows = srv.rows()
                if rows and not rows[-1][2] and abs(rows[-1][1]) < 1e-9:
                    break
                time.sleep(0.05)
            rows = srv.rows()
            assert round(rows[-2][1], 2) == 3.0 and rows[-2][2]  # the last command ...
            assert rows[-1][1] == 0.0 and rows[-1][2] is False  # ... then the module's own
            assert valve.fault is None  # the driver itself saw nothing wrong
