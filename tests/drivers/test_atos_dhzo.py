"""ehss_rt.drivers.atos_dhzo: the DHZO-AE valve driver over its Modbus transport, against the HIL
plant server (a real pymodbus server in a child process). Every safety property is asserted
on what the server received, the way the valve would have seen it."""

from __future__ import annotations

import json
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
from refusing_modbus import RefusingCoupler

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


# -- safe() reports, and a transport that raises: against an independent raw-socket coupler ----

# The HIL TCP map: the position is int16 0..27648 for 0..0.3 m, so 0.05 m is code 4608.
REST_CODE = round(0.05 / 0.3 * 27648)


def _coupler_cfg(coupler: RefusingCoupler, *sets: str) -> dict[str, Any]:
    cfg = load_config(PlantServer("tcp", Path(".")).config, ["hil.server=''", *sets])
    cfg["sensor"]["endpoint"] = coupler.endpoint
    cfg["valve"]["modbus"]["endpoint"] = coupler.endpoint
    return cfg


def test_a_module_that_refuses_the_centring_and_the_disable_is_reported_not_safe() -> None:
    with RefusingCoupler(REST_CODE) as coupler:
        valve = _valve(_coupler_cfg(coupler))
        with valve:
            valve.enable()
            assert valve.write(2.0)
            assert valve.safe() is True and valve.safe_confirmed  # the module still answers
            valve.enable()
            assert valve.write(2.0)
            coupler.refuse = True
            assert valve.write(2.0) is False
            assert valve.safe() is False
            assert valve.safe_confirmed is False
            reason = valve.safe_reason or ""
            assert "centre write refused" in reason and "disable refused" in reason, reason
            assert "modbus exception 4" in reason, reason
            assert valve.fault is not None and "safe() not confirmed" in valve.fault
        assert valve.safe() is False  # closed: the last attempt's answer stands
    # On the wire: after the refusals began, nothing was taken (the module kept 2 V, enabled).
    taken = [w for w in coupler.writes if w[4]]
    assert taken[-1][1:4] in ((6, 0, round(2.0 / 10.0 * 32767)), (5, 0, 0xFF00))
    assert any(not ok for *_, ok in coupler.writes)


def test_a_refusal_after_a_confirmed_safe_does_not_unconfirm_it() -> None:
    # Centred and disabled, confirmed; then the link fails: nothing live was sent since, so
    # the valve is still as confirmed (a trip's safe() followed by the end-of-run one).
    with RefusingCoupler(REST_CODE) as coupler:
        valve = _valve(_coupler_cfg(coupler))
        with valve:
            valve.enable()
            assert valve.write(1.0) and valve.safe() is True
            coupler.refuse = True
            assert valve.write(1.0) is False  # refused, but it would only have sent centre
            assert valve.safe() is True
            valve.enable()  # the latched fault refuses it: nothing is asked of the module
            assert not valve.enabled and valve.safe() is True


def test_an_empty_reply_to_the_fault_input_read_is_a_valve_fault_not_an_exception() -> None:
    # The case: a well-formed reply with no data to the valve's fault-input read.
    # Whatever the transport makes of it, nothing leaves write() and the valve ends safe.
    with RefusingCoupler(REST_CODE) as coupler:
        valve = _valve(_coupler_cfg(coupler, "valve.fault_every=1"))
        valve.open()
        valve.enable()
        assert valve.enabled and valve.write(1.0)
        coupler.empty_bit_replies = True
        assert valve.write(1.0) is False  # its fault-input read met the empty reply
        assert valve.fault is not None and not valve.enabled, valve.fault
        valve.close()
    last = {}
    for _, fc, address, value, taken in coupler.writes:
        if taken:
            last[(fc, address)] = value
    assert last[(6, 0)] == 0 and last[(5, 0)] == 0  # centre, then enable off, on the wire


def test_a_run_whose_valve_refuses_safe_exits_8_and_says_so_everywhere(capfd,
                                                                       tmp_path: Path) -> None:
    from ehss_rt import cli
    from ehss_rt.core.recorder import read_recording

    # Live for 100 requests after the enable (about 0.25 s at 200 Hz, two requests a cycle),
    # then every request refused: the trip's safe() and the end's are both refused.
    with RefusingCoupler(REST_CODE, refuse_after_enable=100) as coupler:
        rec = tmp_path / "r.ehrec"
        rc = cli.main(["run", str(PlantServer("tcp", Path(".")).config), "--json",
                       "--no-plot", "--duration", "3", "--record", str(rec),
                       "--set", "hil.server=''", "--set", f"sensor.endpoint={coupler.endpoint!r}",
                       "--set", f"valve.modbus.endpoint={coupler.endpoint!r}",
                       "--set", "loop.overrun_max_consecutive=1000000",
                       "--set", "loop.overrun_max_total=1000000", "--set", "loop.priority=0",
                       # hardware drivers without a HIL server: b0 is never taken from the model
                       "--set", "controller.do.b0=0.0078"])
    out, err = capfd.readouterr()
    assert rc == 8, err[-3000:]
    summary = json.loads(out)
    trip = summary["trip"]
    assert trip["kind"] in ("sensor_fault", "valve_fault") and trip["exit_code"] in (4, 5)
    assert trip["valve_safe_confirmed"] is False and "refused" in trip["valve_safe_reason"]
    assert summary["valve_safe_confirmed"] is False
    assert "modbus exception 4" in summary["valve_safe_reason"]
    assert "event='valve.not_confirmed_safe'" in err  # the structured log's warning
    assert "NOT confirmed safe" in err and "hardware e-stop" in err  # the operator's line
    header, data = read_recording(rec)
    assert summary["rows_recorded"] == summary["cycles"] == len(data)  # nothing lost
    assert coupler.refused > 0
