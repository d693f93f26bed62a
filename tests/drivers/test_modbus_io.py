"""ehss_rt.drivers.modbus_io: the pure codecs (hypothesis round trips, known vectors, pymodbus's own
converters as an independent reference) and the sensor / AO module against the HIL plant
server -- a real pymodbus server in a child process -- over TCP and over a pty (RTU)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest
from ehss_rt.drivers.atos_dhzo import AnalogOutputTransport
from ehss_rt.drivers.base import FAULT, OK
from ehss_rt.drivers.crc16 import crc16_modbus
from ehss_rt.drivers.modbus_io import (
    FORMATS,
    ORDERS,
    AnalogScale,
    LinearScale,
    ModbusAnalogOutput,
    ModbusPositionSensor,
    RegisterCodec,
    decode_registers,
    encode_value,
    parse_endpoint,
)
from hypothesis import given
from hypothesis import strategies as st
from modbus_plant import PlantServer
from pymodbus.client import ModbusTcpClient

from ehss_rt import drivers
from ehss_rt.config import ConfigError

INT_RANGES = {"int16": (-(1 << 15), (1 << 15) - 1), "uint16": (0, (1 << 16) - 1),
              "int32": (-(1 << 31), (1 << 31) - 1), "uint32": (0, (1 << 32) - 1)}
CODECS = [(f, w, b) for f in FORMATS for w in ORDERS for b in ORDERS]
regs16 = st.integers(0, 0xFFFF)


# -- codecs ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("fmt", "word", "byte"), CODECS)
@given(data=st.data())
def test_value_round_trip(fmt: str, word: str, byte: str, data: st.DataObject) -> None:
    codec = RegisterCodec(fmt, word, byte)
    if fmt == "float32":
        value: float = data.draw(st.floats(width=32, allow_nan=False))
        assert codec.decode(codec.encode(value)) == value
    else:
        lo, hi = INT_RANGES[fmt]
        value = data.draw(st.integers(lo, hi))
        regs = codec.encode(value)
        assert len(regs) == codec.count and all(0 <= r <= 0xFFFF for r in regs)
        assert codec.decode(regs) == value
        assert decode_registers(encode_value(value, fmt, word, byte), fmt, word, byte) == value


@pytest.mark.parametrize(("fmt", "word", "byte"), CODECS)
@given(data=st.data())
def test_register_round_trip(fmt: str, word: str, byte: str, data: st.DataObject) -> None:
    codec = RegisterCodec(fmt, word, byte)
    regs = data.draw(st.lists(regs16, min_size=codec.count, max_size=codec.count))
    value = codec.decode(regs)
    if isinstance(value, float) and math.isnan(value):
        return  # NaN payloads need not survive a trip through a Python float
    assert codec.encode(value) == regs


@pytest.mark.parametrize("fmt", ["int16", "uint16", "int32", "uint32", "float32"])
@pytest.mark.parametrize("word", ORDERS)
@given(data=st.data())
def test_matches_pymodbus_converters(fmt: str, word: str, data: st.DataObject) -> None:
    # pymodbus's own converters are an independent implementation of the same standard
    dt = getattr(ModbusTcpClient.DATATYPE, fmt.upper())
    if fmt == "float32":
        value: Any = data.draw(st.floats(width=32, allow_nan=False))
    else:
        value = data.draw(st.integers(*INT_RANGES[fmt]))
    ours = RegisterCodec(fmt, word).encode(value)
    assert ours == ModbusTcpClient.convert_to_registers(value, dt, word_order=word)  # type: ignore[arg-type]
    assert ModbusTcpClient.convert_from_registers(ours, dt, word_order=word) == value  # type: ignore[arg-type]


def test_known_vectors() -> None:
    assert RegisterCodec("int32").encode(0x12345678) == [0x1234, 0x5678]
    assert RegisterCodec("int32", "little").encode(0x12345678) == [0x5678, 0x1234]
    assert RegisterCodec("int32", "big", "little").encode(0x12345678) == [0x3412, 0x7856]
    assert RegisterCodec("int32", "little", "little").encode(0x12345678) == [0x7856, 0x3412]
    assert RegisterCodec("float32").encode(1.0) == [0x3F80, 0x0000]
    assert RegisterCodec("float32", "little").decode([0x0000, 0x3F80]) == 1.0
    assert RegisterCodec("int16").decode([0xFFFF]) == -1
    assert RegisterCodec("uint16", byte_order="little").decode([0x3412]) == 0x1234
    assert RegisterCodec("uint32").decode([0xFFFF, 0xFFFF]) == 0xFFFF_FFFF
    assert RegisterCodec("int16").decode([0x0000, 0x7FFF], 1) == 0x7FFF  # at an offset


def test_encode_rejects_what_the_format_cannot_hold() -> None:
    with pytest.raises(ValueError):
        RegisterCodec("int16").encode(40000)
    with pytest.raises(ValueError):
        RegisterCodec("uint32").encode(-1)
    with pytest.raises(ValueError):
        RegisterCodec("int32").encode(1.5)
    with pytest.raises(ValueError):
        RegisterCodec("float32").encode(1e39)
    with pytest.raises(ValueError):
        RegisterCodec("int64")
    assert RegisterCodec("int16").clamp(1e9) == 0x7FFF
    assert RegisterCodec("uint16").clamp(-3.7) == 0


@given(raw_1=st.floats(-1e6, 1e6), raw_2=st.floats(-1e6, 1e6), v1=st.floats(-1.0, 1.0),
       v2=st.floats(-1.0, 1.0), raw=st.floats(-1e6, 1e6))
def test_two_point_scale(raw_1: float, raw_2: float, v1: float, v2: float, raw: float) -> None:
    if abs(raw_1 - raw_2) < 1.0 or abs(v1 - v2) < 1e-9:  # no calibration to speak of
        with pytest.raises(ValueError):
            LinearScale.two_point(raw_1, v1, raw_1, v2)
        return
    s = LinearScale.two_point(raw_1, v1, raw_2, v2)
    assert s.to_value(raw_1) == pytest.approx(v1, abs=1e-9)
    assert s.to_value(raw_2) == pytest.approx(v2, abs=1e-9)
    assert s.to_raw(s.to_value(raw)) == pytest.approx(raw, rel=1e-6, abs=1e-3)


ANALOG = [(-10.0, 10.0, 0, 65535, False), (-10.0, 10.0, -27648, 27648, False),
          (0.0, 10.0, 0, 32767, False), (-10.0, 10.0, 0, 65535, True),
          (10.0, -10.0, 0, 4095, False)]


@pytest.mark.parametrize("spec", ANALOG)
@given(data=st.data())
def test_analog_scale_round_trip(spec: tuple[Any, ...], data: st.DataObject) -> None:
    scale = AnalogScale(*spec)
    lo, hi = sorted(spec[2:4])
    raw = data.draw(st.integers(lo, hi))
    assert scale.volts_to_raw(scale.raw_to_volts(raw)) == raw
    vlo, vhi = sorted(spec[:2])
    volts = data.draw(st.floats(vlo, vhi))
    assert abs(scale.raw_to_volts(scale.volts_to_raw(volts)) - volts) <= scale.lsb_v / 2 + 1e-9
    # beyond the range the DAC saturates, it never wraps
    assert scale.volts_to_raw(vhi + 5.0) == scale.volts_to_raw(vhi)
    assert scale.volts_to_raw(vlo - 5.0) == scale.volts_to_raw(vlo)


def test_analog_polarity() -> None:
    straight, inverted = AnalogScale(-10, 10, 0, 65535), AnalogScale(-10, 10, 0, 65535, True)
    assert straight.volts_to_raw(10.0) == 65535 and inverted.volts_to_raw(10.0) == 0
    assert inverted.raw_to_volts(0) == pytest.approx(10.0)
    assert AnalogScale(-10, 10, -27648, 27648).volts_to_raw(0.0) == 0


def test_crc16() -> None:
    frame = bytes.fromhex("01030000000305cb")  # read 3 holding registers from unit 1
    assert crc16_modbus(frame[:-2]) == 0xCB05
    assert crc16_modbus(frame, 0, 6) == int.from_bytes(frame[6:], "little")


def test_parse_endpoint() -> None:
    assert parse_endpoint("tcp", "10.0.0.2:1502") == ("10.0.0.2", 1502)
    assert parse_endpoint("tcp", "coupler") == ("coupler", 502)
    assert parse_endpoint("tcp", "[::1]:5020") == ("::1", 5020)
    assert parse_endpoint("rtu", "/dev/ttyUSB0") == ("/dev/ttyUSB0", 0)


def test_config_errors(tmp_path: Path) -> None:
    from ehss_rt.config import load_config

    base = PlantServer("tcp", tmp_path).config
    with pytest.raises(ConfigError, match="scaling"):
        cfg = load_config(base, ["sensor.raw_2=0.0"])
        ModbusPositionSensor(cfg["sensor"], cfg)
    with pytest.raises(ConfigError, match="burnout_codes"):
        cfg = load_config(base, ['sensor.burnout_codes=["x"]'])
        ModbusPositionSensor(cfg["sensor"], cfg)
    with pytest.raises(ConfigError, match="not one of"):
        load_config(base, ['sensor.format="int64"'])


def test_transport_satisfies_the_protocol(tmp_path: Path) -> None:
    from ehss_rt.config import load_config

    cfg = load_config(PlantServer("tcp", tmp_path).config)
    ao = ModbusAnalogOutput(cfg["valve"]["modbus"], cfg)
    assert isinstance(ao, AnalogOutputTransport)
    assert drivers.load("sensor", "modbus") is ModbusPositionSensor


# -- over the wire ---------------------------------------------------------------------------


def _sensor(cfg: dict[str, Any]) -> ModbusPositionSensor:
    return ModbusPositionSensor(cfg["sensor"], cfg)


def _ao(cfg: dict[str, Any]) -> ModbusAnalogOutput:
    return ModbusAnalogOutput(cfg["valve"]["modbus"], cfg)


@pytest.mark.parametrize("mode", ["tcp", "rtu"])
def test_reads_position(mode: str, tmp_path: Path) -> None:
    with PlantServer(mode, tmp_path) as srv:
        cfg = srv.client_cfg()
        with _sensor(cfg) as sensor, _ao(cfg) as ao:
            assert sensor.bus is ao.bus  # one connection / one serial port for the module(s)
            for _ in range(20):
                sample = sensor.read()
                assert sample.status == OK, sample.reason
            # the valve is disabled: the load rests where the plant starts
            assert sample.position_m == pytest.approx(cfg["plant"]["initial_position_m"],
                                                      abs=2e-4)
            assert sample.stamp_ns > 0


@pytest.mark.parametrize(("fmt", "word", "byte", "gain"), [
    ("float32", "little", "little", 1e-3),  # millimetres, word- and byte-swapped
    ("uint32", "big", "big", 1e-7),
    ("uint16", "big", "little", 1e-5),
])
def test_reads_every_format_over_tcp(fmt: str, word: str, byte: str, gain: float,
                                     tmp_path: Path) -> None:
    sets = (f'sensor.format="{fmt}"', f'sensor.word_order="{word}"',
            f'sensor.byte_order="{byte}"', 'sensor.scaling="linear"', f"sensor.gain_m={gain}",
            "sensor.burnout_codes=[]", "sensor.raw_valid_min=0.0",
            "sensor.raw_valid_max=4e9", "valve.modbus.monitor.address=2")
    with PlantServer("tcp", tmp_path, sets=sets) as srv:
        cfg = srv.client_cfg(*sets)
        with _sensor(cfg) as sensor:
            sample = sensor.read()
            assert sample.status == OK, sample.reason
            assert sample.position_m == pytest.approx(0.05, abs=gain)


@pytest.mark.parametrize(("table", "address"), [("input", 1), ("holding", 0)])
def test_status_register_fault(table: str, address: int, tmp_path: Path) -> None:
    # Pointed at the valve's monitor (input 1, next to the position: read in the same
    # request) or at the AO register itself (a separate request) as the sensor's status
    # word: 0 while the valve is centred, 0x4000 at +5 V -- and any set bit fails the sample.
    sets = (f'sensor.status.table="{table}"', f"sensor.status.address={address}")
    with PlantServer("tcp", tmp_path, sets=sets) as srv:
        cfg = srv.client_cfg(*sets)
        with _sensor(cfg) as sensor, _ao(cfg) as ao:
            assert (sensor.status_offset == 1) == (table == "input")
            assert sensor.read().status == OK
            assert ao.set_enable(True) and ao.write_volts(5.0)
            sample = sensor.read()
            assert sample.status == FAULT and sample.reason == "module status 0x4000"
            sensor.status_mask = 0x0001  # a mask that ignores the set bit
            assert sensor.read().status == OK


# kind -> (the sensor's reason, the output module's write's reason; None: the write is fine)
FAULT_REASONS: dict[str, tuple[dict[str, str], dict[str, str] | None]] = {
    "stop": ({"tcp": "timeout: no response within", "rtu": "timeout: no response within"},
             {"tcp": "timeout", "rtu": "timeout"}),
    "exception": ({"tcp": "modbus exception 4 (server device failure)",
                   "rtu": "modbus exception 4 (server device failure)"},
                  {"tcp": "modbus exception 4", "rtu": "modbus exception 4"}),
    "garbage": ({"tcp": "bad response: malformed frame", "rtu": "bad response: CRC error"},
                {"tcp": "bad response: malformed frame", "rtu": "bad response: CRC error"}),
    "exit": ({"tcp": "disconnected", "rtu": "disconnected"},
             {"tcp": "disconnected", "rtu": "disconnected"}),
    "burnout": ({"tcp": "burnout code", "rtu": "burnout code"}, None),
    "late": ({"tcp": "timeout", "rtu": "timeout"}, {"tcp": "timeout", "rtu": "timeout"}),
    "trickle": ({"tcp": "timeout", "rtu": "timeout"}, {"tcp": "timeout", "rtu": "timeout"}),
    # the TCP map has the position in input registers (FC 4), the RTU map in holding (FC 3)
    "wrong_fc": ({"tcp": "function code 6 answering 4", "rtu": "function code 6 answering 3"},
                 {"tcp": "function code 4 answering 6", "rtu": "function code 4 answering 6"}),
    "empty": ({"tcp": "byte count 0", "rtu": "byte count 0"}, None),
}


@pytest.mark.parametrize("mode", ["tcp", "rtu"])
@pytest.mark.parametrize("kind", list(FAULT_REASONS))
def test_fault_gives_fault_sample(mode: str, kind: str, tmp_path: Path) -> None:
    at = 0.5 if kind == "exit" else 0.0
    with PlantServer(mode, tmp_path, fault=f"{kind}@{at}") as srv:
        # (the watchdog is armed in open(), which a fault from t = 0 would already refuse)
        # Generous: on a loaded shared host the pty server stalls up to ~160 ms, and a
        # garbled answer must arrive within the timeout to be named as such.
        timeout_ms = 300.0 if mode == "rtu" else 100.0
        cfg = srv.client_cfg(f"sensor.timeout_ms={timeout_ms}",
                             f"valve.modbus.timeout_ms={timeout_ms}",
                             "valve.modbus.watchdog.address=-1")
        sensor, ao = _sensor(cfg), _ao(cfg)
        sensor.open()
        ao.open()
        bound_s = 1.5 * timeout_ms * 1e-3 + 0.05  # the contract's bound, on a loaded machine
        try:
            if kind == "exit":
                assert sensor.read().status == OK
                srv.proc.wait(timeout=10)  # type: ignore[union-attr]
            t0 = time.monotonic()
            sample = sensor.read()
            assert time.monotonic() - t0 <= bound_s
            assert sample.status == FAULT
            read_reason, write_reason = FAULT_REASONS[kind]
            assert read_reason[mode] in sample.reason, sample.reason
            if write_reason is not None:  # the same failure reaches the output module
                t0 = time.monotonic()
                assert ao.write_volts(1.0) is False
                assert time.monotonic() - t0 <= bound_s
                assert ao.fault is not None and write_reason[mode] in ao.fault, ao.fault
            if kind != "burnout":
                assert ao.read_monitor_volts() is None
        finally:
            sensor.close()
            ao.close()  # and closing after any failure does not raise either


FC23_SETS = ('sensor.table="holding"', "sensor.address=10", "valve.modbus.read_write=true")


def test_fc23_against_the_plant_server(tmp_path: Path) -> None:
    with PlantServer("tcp", tmp_path, sets=FC23_SETS) as srv:
        cfg = srv.client_cfg(*FC23_SETS)
        with _sensor(cfg) as sensor, _ao(cfg) as ao:
            assert sensor.read().status == OK  # its own FC 3 read first
            assert ao.set_enable(True)
            sends = []
            send = ao.bus.link._send  # type: ignore[union-attr]

            def counting(data: memoryview) -> int:
                sends.append(bytes(data))
                return send(data)

            ao.bus.link._send = counting  # type: ignore[union-attr,method-assign]
            for _ in range(20):
                assert ao.write_volts(3.0), ao.fault
                sample = sensor.read()
                assert sample.status == OK, sample.reason
            assert len(sends) == 20 and all(s[7] == 23 for s in sends)  # one FC 23 per cycle
            assert sample.position_m == pytest.approx(cfg["plant"]["initial_position_m"],
                                                      abs=0.01)
            assert ao.read_monitor_volts() == pytest.approx(3.0, abs=2 * ao.scale.lsb_v)
            assert ao.set_enable(False)
        got = [(round(v, 3), en) for _, v, en in srv.rows()]
        assert (3.0, True) in got


def test_output_module_round_trip(tmp_path: Path) -> None:
    with PlantServer("tcp", tmp_path) as srv:
        cfg = srv.client_cfg()
        with _ao(cfg) as ao:
            assert ao.set_enable(True)
            for volts in (3.0, -7.5, 0.0):
                assert ao.write_volts(volts), ao.fault
                monitor = ao.read_monitor_volts()
                assert monitor == pytest.approx(volts, abs=2 * ao.scale.lsb_v)
            assert ao.read_fault() is False
            assert ao.read_estop() is None  # not wired in this config
            assert ao.set_enable(False)
        got = [(round(v, 3), en) for _, v, en in srv.rows()]
        assert (3.0, True) in got and (-7.5, True) in got and got[-1] == (0.0, False)


def test_connect_failure_raises_in_open_not_in_read(tmp_path: Path) -> None:
    from ehss_rt.config import load_config

    cfg = load_config(PlantServer("tcp", tmp_path).config,
                      ['sensor.endpoint="127.0.0.1:1"'])
    sensor = _sensor(cfg)
    with pytest.raises(ConnectionError):
        sensor.open()
    sample = sensor.read()  # never opened: a fault, not an exception
    assert sample.status == FAULT


def test_timestamps_are_monotonic(tmp_path: Path) -> None:
    with PlantServer("tcp", tmp_path) as srv, _sensor(srv.client_cfg()) as sensor:
        stamps = []
        for _ in range(10):
            stamps.append(sensor.read().stamp_ns)
            time.sleep(0.001)
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)



@pytest.mark.parametrize("kind", ["late_reply", "wrong_fc_reply", "empty_reply",
                                  "trickled_reply"])
def test_fault_matrix_protocol_rows_over_rtu(kind: str, tmp_path: Path) -> None:
    """The matrix's Modbus RTU rows (the TCP rows run with the whole matrix in tests/hil):
    the server misbehaves on the wire at 1 s, the loop trips on the driver's fault and the
    valve -- the module itself, as the server saw it -- ends at 0 V, disabled."""
    from ehss_rt.faults import matrix_cases, run_case

    assert ("modbus-rtu", kind) in matrix_cases(["modbus-rtu"])
    row = run_case("modbus-rtu", kind, tmp_path)
    assert "error" not in row, row
    assert row["pass"], row
    assert row["server_final_volts"] == 0.0
