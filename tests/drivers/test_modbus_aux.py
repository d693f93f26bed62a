"""Auxiliary channels over Modbus TCP against an independent peer.

The peer is written from the Modbus Application Protocol spec (v1.1b3) and the Modbus TCP
messaging guide alone: raw sockets, MBAP header by hand, function codes 3 and 4, exception
replies; it imports nothing from ehss_rt. The expected engineering values are computed here
from the channel's two-point scaling, not by the driver's code.
"""

from __future__ import annotations

import socket
import struct
import threading

import pytest
from ehss_rt.drivers.base import FAULT, OK
from ehss_rt.drivers.modbus_io import ModbusPositionSensor

from ehss_rt.config import ConfigError, load_config


class RawModbusPeer:
    """A Modbus TCP server holding input and holding registers; logs every request
    (function, address, quantity) and can answer a function with an exception code."""

    def __init__(self) -> None:
        self.input: dict[int, int] = {}
        self.holding: dict[int, int] = {}
        self.requests: list[tuple[int, int, int]] = []
        self.exception_for: dict[int, int] = {}  # function code -> exception code
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.port = self.sock.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        with conn:
            buf = b""
            while True:
                try:
                    chunk = conn.recv(256)
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                while len(buf) >= 7:
                    tid, proto, length, unit = struct.unpack(">HHHB", buf[:7])
                    if len(buf) < 6 + length:
                        break
                    pdu, buf = buf[7:6 + length], buf[6 + length:]
                    conn.sendall(self._answer(tid, unit, pdu))

    def _answer(self, tid: int, unit: int, pdu: bytes) -> bytes:
        fc = pdu[0]
        address, quantity = struct.unpack(">HH", pdu[1:5])
        self.requests.append((fc, address, quantity))
        table = {3: self.holding, 4: self.input}.get(fc)
        if fc in self.exception_for or table is None:
            reply = bytes((fc | 0x80, self.exception_for.get(fc, 1)))
        else:
            words = [table.get(address + i, 0) & 0xFFFF for i in range(quantity)]
            reply = bytes((fc, 2 * quantity)) + b"".join(w.to_bytes(2, "big") for w in words)
        return struct.pack(">HHHB", tid, 0, len(reply) + 1, unit) + reply

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def peer():
    p = RawModbusPeer()
    yield p
    p.close()


# A Siemens-style analog input: 4..20 mA = 0..27648 counts (int16); 0..250 bar transmitters.
SPAN = 27648
P_MAX_PA = 250e5
CHANNELS = (
    '[{name="p1_pa", address=2, input="current", raw_lo=0, raw_hi=27648, value_lo=0.0, '
    'value_hi=250e5}, '
    '{name="p2_pa", address=3, input="current", raw_lo=0, raw_hi=27648, value_lo=0.0, '
    'value_hi=250e5}, '
    '{name="ps_pa", table="holding", address=10, format="float32"}]')


def _sensor(port: int, channels: str = CHANNELS) -> ModbusPositionSensor:
    cfg = load_config("hil-modbus-tcp.toml", [f'sensor.endpoint="127.0.0.1:{port}"',
                                              f"sensor.aux={channels}"])
    return ModbusPositionSensor(cfg["sensor"], cfg)


def _float_words(value: float) -> tuple[int, int]:
    hi, lo = struct.unpack(">HH", struct.pack(">f", value))
    return hi, lo


def _int16(x: int) -> int:
    return x & 0xFFFF


def test_pressures_ride_on_the_position_request_and_scale_as_the_transmitter_says(peer):
    peer.input.update({0: 13824, 2: 11059, 3: 5530})  # 0.15 m; ~100 bar; ~50 bar
    peer.holding[10], peer.holding[11] = _float_words(3.0e6)
    sensor = _sensor(peer.port)
    with sensor:
        sample = sensor.read()
        assert sample.status == OK and sample.position_m == pytest.approx(0.15, abs=1e-12)
        p1, p2, ps = sensor.aux.channels
        assert (p1.status, p2.status, ps.status) == (OK, OK, OK)
        assert p1.value == pytest.approx(11059 / SPAN * P_MAX_PA, rel=1e-12)
        assert p2.value == pytest.approx(5530 / SPAN * P_MAX_PA, rel=1e-12)
        assert ps.value == 3.0e6
        # one FC 4 for the position and both pressures, one FC 3 for the float
        assert peer.requests == [(4, 0, 4), (3, 10, 2)]
        values = sensor.aux.values
        assert values[:3] == [p1.value, p2.value, 3.0e6] and values[-1] == 0.0
        assert p1.age_ns >= 0 and p1.stamp_ns == sample.stamp_ns  # the same reading


def test_a_broken_pressure_wire_faults_its_channel_only(peer):
    peer.input.update({0: 13824, 2: _int16(-SPAN // 8), 3: 5530})  # p1 at 2 mA
    peer.holding[10], peer.holding[11] = _float_words(3.0e6)
    with _sensor(peer.port) as sensor:
        sample = sensor.read()
        p1, p2, ps = sensor.aux.channels
        assert p1.status == FAULT and "NE43" in p1.reason
        assert p2.status == OK and ps.status == OK
        assert sample.status == OK and sample.position_m == pytest.approx(0.15, abs=1e-12)
        assert sensor.aux.values[-1] == 2.0  # channel 0's two bits: FAULT
        peer.input[2] = 11059  # the wire mended: the next read is fresh and OK
        sensor.read()
        assert p1.status == OK


def test_an_exception_on_the_other_tables_request_faults_those_channels_only(peer):
    peer.input.update({0: 13824, 2: 11059, 3: 5530})
    peer.exception_for[3] = 2  # illegal data address
    with _sensor(peer.port) as sensor:
        sample = sensor.read()
        p1, p2, ps = sensor.aux.channels
        assert ps.status == FAULT and ps.reason
        assert p1.status == OK and p2.status == OK and sample.status == OK


def test_a_failed_position_request_faults_the_channels_it_carried(peer):
    peer.exception_for[4] = 4  # the module fails its inputs
    peer.holding[10], peer.holding[11] = _float_words(3.0e6)
    with _sensor(peer.port) as sensor:
        sample = sensor.read()
        p1, p2, ps = sensor.aux.channels
        assert sample.status == FAULT
        assert p1.status == FAULT and p1.reason == sample.reason and p2.status == FAULT
        assert ps.status == OK  # its own request succeeded


@pytest.mark.parametrize(("channels", "words"), [
    ('[{name="p1_pa", address=0}]', "overlap at input register 0"),
    ('[{name="p1_pa", address=1}]', "overlap"),  # the valve monitor's input on this unit
    ('[{name="p1_pa", address=5, format="float32"}, {name="p2_pa", address=6}]', "overlap"),
    ('[{name="p1_pa", address=200}]', "span"),
])
def test_overlapping_or_unreachable_registers_are_config_errors(channels, words):
    cfg = load_config("hil-modbus-tcp.toml", ['sensor.endpoint="127.0.0.1:1502"',
                                              'valve.modbus.endpoint="127.0.0.1:1502"',
                                              f"sensor.aux={channels}"])
    with pytest.raises(ConfigError, match=words):
        ModbusPositionSensor(cfg["sensor"], cfg)


def test_the_rig_templates_commented_channels_map_onto_one_request(tmp_path):
    """config/rig-modbus.toml's [[sensor.aux]] block, uncommented, is a valid map: five
    channels next to the position, read in the position's one FC 4 request."""
    import re
    import shutil
    from pathlib import Path

    config = Path(__file__).resolve().parents[2] / "config"
    text = (config / "rig-modbus.toml").read_text()
    keys = ("name", "address", "format", "input", "raw_lo", "raw_hi", "value_lo", "value_hi",
            "burnout_codes", "on_fault", "reason", "pressure_max_pa", "oil_temp_warn_c",
            "oil_temp_max_c")
    text = re.sub(r"^# (\[\[sensor\.aux\]\]|(?:" + "|".join(keys) + r") = )", r"\1", text,
                  flags=re.M)
    (tmp_path / "rig.toml").write_text(text)
    shutil.copy(config / "plant-paper.toml", tmp_path)
    cfg = load_config(tmp_path / "rig.toml")
    names = [e["name"] for e in cfg["sensor"]["aux"]]
    assert names == ["p1_pa", "p2_pa", "ps_pa", "oil_temp_c", "spool_v"]
    assert cfg["safety"]["pressure_max_pa"] == 180e5
    sensor = ModbusPositionSensor(cfg["sensor"], cfg)
    assert (sensor.req.address, sensor.req.quantity) == (0, 7) and sensor.aux_req is None


def test_fc23_reads_channels_in_holding_registers_in_its_one_request():
    from ehss_rt.drivers.modbus_io import ModbusAnalogOutput

    cfg = load_config("hil-modbus-tcp-fc23.toml", [
        'sensor.endpoint="127.0.0.1:1502"', 'valve.modbus.endpoint="127.0.0.1:1502"',
        'sensor.aux=[{name="p1_pa", table="holding", address=12}, '
        '{name="p2_pa", table="holding", address=13}]'])
    sensor = ModbusPositionSensor(cfg["sensor"], cfg)
    module = ModbusAnalogOutput(cfg["valve"]["modbus"], cfg)
    # the position at holding 10, the pressures at 12 and 13: one FC 23 reads 10..13
    assert (module.write_req.address, module.write_req.quantity) == (10, 4)
    assert sensor.layout.aux_offsets == [(0, 2), (1, 3)] and sensor.aux_req is None
