"""Auxiliary analog channels (ehss_rt.core.daq): config, scaling and NE43, the simulated
plant's pressures recorded and checked, the supervisor's new trips and policies."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from ehss_rt.drivers.base import FAULT, OK, STALE, PositionSample
from hypothesis import given
from hypothesis import strategies as st

from ehss_rt.config import ConfigError, load_config
from ehss_rt.core.daq import AuxBank, parse_entries
from ehss_rt.core.recorder import encode_header, read_recording
from ehss_rt.core.safety import STARTING, TRIP_EXIT_CODES, Supervisor
from ehss_rt.core.signals import COLUMNS
from ehss_rt.runner import run

PLANT_FILE = Path(__file__).parents[2] / "config" / "plant-paper.toml"
SIX = ('sensor.aux=[{name="p1_pa"}, {name="p2_pa"}, {name="ps_pa"}, {name="oil_temp_c"}, '
       '{name="spool_v"}, {name="bearing_temp_c", sim_value=35.0}]')
VIRTUAL = ['loop.clock="virtual"', "record.plot=false"]


def _cfg(*sets: str):
    return load_config(None, [*VIRTUAL, *sets])


# -- config ---------------------------------------------------------------------------------

@pytest.mark.parametrize(("aux", "words"), [
    ('[{name="pressure"}]', "unknown name"),
    ('[{name="p1_psi"}]', "unknown name"),
    ('[{name="P1_pa"}]', "unknown name"),
    ('[{name="p1_pa"}, {name="p1_pa", address=3}]', "duplicate"),
    ('[{name="position_m"}]', "taken by a signal"),
    ('[{name="p1_pa", value_lo=5.0, value_hi=5.0}]', "maps the whole range to one value"),
    ('[{name="p1_pa", raw_lo=7.0, raw_hi=7.0}]', "two raw values"),
    ('[{name="p1_pa", input="voltage", ne43=true}]', "ne43 applies to 4-20 mA"),
    ('[{name="p1_pa", on_fault="ignore"}]', "needs a reason"),
    ('[{name="spool_v", pressure_max_pa=1e6}]', "not a pressure"),
    ('[{name="p1_pa", scale=3}]', "unknown key"),
])
def test_bad_channel_configs_are_one_line_config_errors(aux, words):
    with pytest.raises(ConfigError) as err:
        _cfg(f"sensor.aux={aux}")
    assert words in str(err.value) and "\n" not in str(err.value)


def test_bad_channel_config_exits_2_with_one_line_before_anything_moves(cli):
    proc = cli("run", "--clock", "virtual", "--set", 'sensor.aux=[{name="p1_pa"}, '
               '{name="p1_pa"}]')
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "duplicate" in proc.stderr
    assert proc.stdout == ""  # no summary: nothing ran


def test_channels_on_a_driver_that_does_not_carry_them_yet_are_refused():
    with pytest.raises(ConfigError, match="not carried by sensor.driver = 'serial'"):
        load_config("hil-serial.toml", ['sensor.aux=[{name="p1_pa"}]'])


def test_fault_policy_defaults_trip_for_a_watched_pressure_else_warn():
    cfg = _cfg(SIX, "safety.pressure_max_pa=40e5")
    policies = {e["name"]: e["on_fault"] for e in cfg["sensor"]["aux"]}
    assert policies == {"p1_pa": "trip", "p2_pa": "trip", "ps_pa": "trip",
                        "oil_temp_c": "warn", "spool_v": "warn", "bearing_temp_c": "warn"}
    cfg = _cfg(SIX)  # no pressure limit: no pressure is used by a trip
    assert {e["on_fault"] for e in cfg["sensor"]["aux"]} == {"warn"}
    # validated entries validate again unchanged (a HIL server re-reads the same config)
    assert parse_entries(cfg) == cfg["sensor"]["aux"]


# -- scaling and NE43 -------------------------------------------------------------------------

def _channel(**entry):
    cfg = _cfg('sensor.aux=[{name="p1_pa", ' + ", ".join(f"{k}={v}" for k, v in entry.items())
               + "}]")
    return AuxBank(cfg["sensor"]["aux"]).channels[0]


def test_current_input_scales_and_applies_ne43():
    # a Siemens-style AI: 4 mA = 0, 20 mA = 27648 counts; 0..250 bar
    ch = _channel(input='"current"', raw_lo=0, raw_hi=27648, value_lo=0.0, value_hi=250e5)
    per_ma = 27648 / 16.0
    ch.take_raw(8 * per_ma, 10, 0)  # 12 mA: half the span
    assert ch.status == OK and ch.value == pytest.approx(125e5, rel=1e-12)
    ch.take_raw(-0.2 * per_ma, 10, 0)  # 3.8 mA: NE43's saturation, still a measurement
    assert ch.status == OK and ch.value == pytest.approx(-3.125e5, rel=1e-12)
    ch.take_raw(-0.45 * per_ma, 10, 0)  # 3.55 mA: a failure signal
    assert ch.status == FAULT and "NE43" in ch.reason and math.isnan(ch.value)
    ch.take_raw(16.5 * per_ma, 10, 0)  # 20.5 mA: saturation, valid
    assert ch.status == OK
    ch.take_raw(17.0 * per_ma, 10, 0)  # 21 mA: failure (short circuit)
    assert ch.status == FAULT and "21.0 mA" in ch.reason
    ch.take_raw(float("nan"), 10, 0)
    assert ch.status == FAULT


def test_voltage_and_counts_inputs_have_no_ne43():
    ch = _channel(input='"voltage"', raw_lo=0, raw_hi=27648, value_lo=0.0, value_hi=100e5)
    ch.take_raw(-500.0, 1, 0)  # below 0 V is a reading, not an NE43 failure
    assert ch.status == OK and ch.value == pytest.approx(-500.0 / 27648 * 100e5)
    ch = _channel(burnout_codes=[32767])
    ch.take_raw(32767, 1, 0)
    assert ch.status == FAULT and "burnout" in ch.reason


# -- the simulated plant ----------------------------------------------------------------------

def test_sim_records_the_plants_pressures_force_and_spool(tmp_path):
    cfg = _cfg(SIX, "loop.duration_s=1.0", "safety.pressure_max_pa=40e5")
    result = run(cfg, record_path=tmp_path / "r.ehrec")
    assert result.trip is None
    header, data = read_recording(tmp_path / "r.ehrec")
    extra = ["p1_pa", "p2_pa", "ps_pa", "oil_temp_c", "spool_v", "bearing_temp_c", "force_n",
             "load_pressure_pa", "aux_status"]
    assert header["columns"] == [*COLUMNS, *extra]
    assert [header["units"][n] for n in extra] == ["Pa", "Pa", "Pa", "degC", "V", "degC", "N",
                                                   "Pa", ""]
    col = {n: data[:, i] for i, n in enumerate(header["columns"])}
    plant = tomllib.loads(PLANT_FILE.read_text())
    a1 = math.pi / 4 * plant["bore"] ** 2
    a2 = math.pi / 4 * (plant["bore"] ** 2 - plant["rod"] ** 2)
    # first read, before the plant moved: p2 = 0.5 p_s and the forces balanced (A1 p1 = A2 p2)
    assert col["p2_pa"][0] == pytest.approx(0.5 * plant["p_s"], rel=1e-12)
    assert col["p1_pa"][0] == pytest.approx(a2 / a1 * 0.5 * plant["p_s"], rel=1e-12)
    assert np.all(col["ps_pa"] == plant["p_s"])
    assert np.all(col["oil_temp_c"] == 40.0) and np.all(col["bearing_temp_c"] == 35.0)
    # the computed signals, from the recorded pressures and the plant file's areas
    np.testing.assert_allclose(col["force_n"], col["p1_pa"] * a1 - col["p2_pa"] * a2,
                               rtol=1e-9, atol=1e-9 * plant["p_s"] * a1)
    np.testing.assert_array_equal(col["load_pressure_pa"], col["p1_pa"] - col["p2_pa"])
    # physics: the chambers stay within [0, p_s] (no cavitation below, nothing above supply)
    assert np.all((col["p1_pa"] >= 0) & (col["p1_pa"] <= plant["p_s"]))
    assert np.all((col["p2_pa"] >= 0) & (col["p2_pa"] <= plant["p_s"]))
    # the step moves the spool: the monitor leaves 0 V, within the DHZO's +-10 V
    assert np.max(np.abs(col["spool_v"])) > 0.1 and np.all(np.abs(col["spool_v"]) <= 10.0)
    assert np.all(col["aux_status"] == 0.0)
    # the report's .mat carries them with their units
    from ehss_rt.report import export_mat

    export_mat(tmp_path / "r.ehrec", tmp_path / "r.mat")
    mat = scipy.io.loadmat(tmp_path / "r.mat")
    assert mat["p1_pa"].shape == (len(data), 1)
    assert str(mat["units"]["force_n"][0, 0][0]) == "N"


def test_no_aux_channels_no_extra_columns(tmp_path):
    run(_cfg("loop.duration_s=0.1"), record_path=tmp_path / "r.ehrec")
    header, _ = read_recording(tmp_path / "r.ehrec")
    assert header["columns"] == list(COLUMNS)


def test_over_pressure_in_a_dry_run_is_noted_with_its_own_reason(tmp_path):
    from ehss_rt.faults import parse_faults, wrapper_for

    cfg = _cfg('sensor.aux=[{name="p1_pa"}, {name="p2_pa"}]', "safety.pressure_max_pa=40e5",
               "loop.duration_s=1.0")
    result = run(cfg, record_path=tmp_path / "d.ehrec", dry_run=True,
                 wrap_drivers=wrapper_for(parse_faults(["over_pressure@0.5"]), cfg))
    (trip,) = [t for t in result.would_trip if t["kind"] == "over_pressure"]
    assert trip["cycle"] == 500 and trip["count"] == 500
    assert "p1_pa 10000.00 bar above 40.00 bar" in trip["detail"]
    assert trip["exit_code"] == TRIP_EXIT_CODES["over_pressure"] == 3
    header, data = read_recording(tmp_path / "d.ehrec")
    col = {n: data[:, i] for i, n in enumerate(header["columns"])}
    assert np.all(col["u_applied_v"] == 0.0)
    assert np.all(col["p1_pa"][500:] == 1e9) and np.all(col["p1_pa"][:500] < 40e5)
    # the position is the plant's, untouched by the channel's value
    assert np.all(np.isfinite(col["position_m"])) and np.all(col["sensor_status"] == 0)


def test_the_dry_run_command_lists_the_injected_over_pressure(cli):
    import json

    proc = cli("dry-run", "--clock", "virtual", "--duration", "2", "--json", "--no-plot",
               "--record", "d.ehrec", "--set", 'sensor.aux=[{name="p1_pa"}, {name="p2_pa"}]',
               "--set", "safety.pressure_max_pa=40e5", "--fault", "over_pressure@1")
    assert proc.returncode == 0, proc.stderr  # a dry run notes, it does not trip
    summary = json.loads(proc.stdout)
    assert summary["trip"] is None
    (noted,) = summary["would_trip"]
    assert noted["kind"] == "over_pressure" and noted["exit_code"] == 3
    assert noted["detail"] == "p1_pa 10000.00 bar above 40.00 bar" and noted["cycle"] == 1000


def test_over_pressure_trips_a_run_and_the_valve_goes_safe(tmp_path):
    from ehss_rt.faults import parse_faults, wrapper_for

    cfg = _cfg('sensor.aux=[{name="p1_pa"}]', "loop.duration_s=1.0",
               'sensor.aux=[{name="p1_pa", pressure_max_pa=35e5}]')
    result = run(cfg, record_path=tmp_path / "r.ehrec",
                 wrap_drivers=wrapper_for(parse_faults(["over_pressure@0.5"]), cfg))
    assert result.trip["kind"] == "over_pressure" and result.trip["cycle"] == 500
    assert "35.00 bar" in result.trip["detail"]
    header, data = read_recording(tmp_path / "r.ehrec")
    col = {n: data[:, i] for i, n in enumerate(header["columns"])}
    assert np.all(col["u_applied_v"][col["cycle"] >= 500] == 0.0)


def test_oil_temperature_warns_then_trips():
    cfg = _cfg('sensor.aux=[{name="oil_temp_c", sim_value=50.0, sim_drift_per_s=10.0}]',
               "safety.oil_temp_warn_c=55", "safety.oil_temp_max_c=60",
               "loop.duration_s=2.0", "record.enabled=false")
    result = run(cfg)
    (warning,) = result.warnings
    assert warning["kind"] == "oil_temp_high"
    assert warning["t_s"] == pytest.approx(0.5, abs=2e-3)  # 50 + 10 t > 55
    assert result.trip["kind"] == "oil_temp_limit"
    assert result.trip["t_s"] == pytest.approx(1.0, abs=2e-3)  # 50 + 10 t > 60


# -- the supervisor's policies on a channel's health -----------------------------------------

class _Valve:
    fault = None

    def __init__(self):
        self.safe_calls = 0

    def enable(self):
        pass

    def safe(self):
        self.safe_calls += 1
        return True


def _supervisor(policy: str, dry: bool = False):
    entry = f'{{name="p1_pa", on_fault="{policy}", reason="gauge removed"}}'
    cfg = _cfg(f"sensor.aux=[{entry}]")
    bank = AuxBank(cfg["sensor"]["aux"])
    valve = _Valve()
    sup = Supervisor(cfg["safety"] | {"u_max_v": 10.0, "slew_v_per_s": 0.0}, 1e-3, valve,
                     hold_valve=dry, aux=bank)
    sample = PositionSample()
    sample.set(0.05, 1, OK, "")
    return sup, bank.channels[0], sample, valve


def test_a_faulty_channel_with_policy_trip_trips_aux_fault_with_reason_and_age():
    sup, ch, sample, valve = _supervisor("trip")
    ch.take_value(1e6, 1)
    sup.check(0, 0.0, sample, 0.0)
    assert sup.trip is None
    ch.fail("timeout after 20 ms")
    ch.age_ns = 3_000_000
    sup.check(1, 0.001, sample, 0.0)
    assert sup.trip.kind == "aux_fault" and sup.trip.exit_code == 4
    assert sup.trip.detail == "p1_pa: timeout after 20 ms (FAULT, age 3.0 ms)"
    assert valve.safe_calls == 1
    assert sample.status == OK and sample.position_m == 0.05  # the position is untouched


def test_a_stale_channel_trips_after_stale_cycles_as_the_position_would():
    sup, ch, sample, _ = _supervisor("trip")
    ch.status, ch.reason = STALE, "newest value older than 5 ms"
    for k in range(sup.stale_cycles - 1):
        sup.check(k, k * 1e-3, sample, 0.0)
        assert sup.trip is None
    sup.check(9, 0.009, sample, 0.0)
    assert sup.trip.kind == "aux_fault" and "STALE" in sup.trip.detail


def test_warn_notes_and_ignore_passes_a_faulty_channel():
    sup, ch, sample, valve = _supervisor("warn")
    ch.fail("burnout code")
    for k in range(3):
        sup.check(k, k * 1e-3, sample, 0.0)
    assert sup.trip is None and sup.state == STARTING and valve.safe_calls == 0
    assert sup.warnings["aux_fault"].detail.startswith("p1_pa: burnout code")
    assert sup.warning_count["aux_fault"] == 3
    sup, ch, sample, valve = _supervisor("ignore")
    ch.fail("burnout code")
    sup.check(0, 0.0, sample, 0.0)
    assert sup.trip is None and not sup.warnings


def test_an_over_pressure_limit_ignores_a_faulty_reading_and_trusts_a_healthy_one():
    cfg = _cfg('sensor.aux=[{name="p1_pa", pressure_max_pa=1e6, on_fault="ignore", '
               'reason="test"}]')
    bank = AuxBank(cfg["sensor"]["aux"])
    sup = Supervisor(cfg["safety"] | {"u_max_v": 10.0, "slew_v_per_s": 0.0}, 1e-3, _Valve(),
                     aux=bank)
    sample = PositionSample()
    sample.set(0.05, 1, OK, "")
    ch = bank.channels[0]
    ch.fail("x")  # NaN value, FAULT: not an over-pressure
    sup.check(0, 0.0, sample, 0.0)
    assert sup.trip is None
    ch.take_value(1e6, 1)  # at the limit: not above it
    sup.check(1, 0.001, sample, 0.0)
    assert sup.trip is None
    ch.take_value(1.0000001e6, 1)
    sup.check(2, 0.002, sample, 0.0)
    assert sup.trip.kind == "over_pressure"


# -- recordings of the previous release -------------------------------------------------------

def test_a_recording_of_the_previous_release_still_loads(tmp_path):
    """24 columns and a header without units or channels, as the release before the signal
    table wrote (hand-built here): report's CSV and .mat, and identify's loader, read it."""
    from ehss_rt.identify.data import load_test
    from ehss_rt.report import control_metrics, export_csv, export_mat

    names = ["t_s", "cycle", "reference_m", "position_m", "error_m", "u_cmd_v", "u_out_v",
             "u_applied_v", "s", "velocity_est_mps", "rho_hat", "read_us", "control_us",
             "safety_us", "write_us", "record_us", "tet_us", "wake_latency_us",
             "sample_age_us", "sensor_status", "state", "flags", "overruns", "skipped"]
    rows = np.zeros((50, len(names)))
    rows[:, 0] = np.arange(50) * 1e-3
    rows[:, 2] = 0.1  # a step to 0.1 m ...
    rows[:, 3] = np.linspace(0.0, 0.1, 50)  # ... the load follows
    rows[:, 20] = 1.0  # running
    path = tmp_path / "old.ehrec"
    path.write_bytes(encode_header(names, {"rate_hz": 1000.0,
                                           "controller_resolved": {"kind": "sta_do"}})
                     + rows.astype("<f8").tobytes())
    assert control_metrics(path)["cycles_live"] == 50
    export_csv(path, tmp_path / "old.csv")
    assert (tmp_path / "old.csv").read_text().splitlines()[0] == ",".join(names)
    export_mat(path, tmp_path / "old.mat")
    assert str(scipy.io.loadmat(tmp_path / "old.mat")["units"]["position_m"][0, 0][0]) == "m"
    with pytest.raises(ConfigError, match="not an open-loop identification recording"):
        load_test(path)  # read, and judged on its content, not refused for its columns


# -- the record step ----------------------------------------------------------------------------

# The appender of the release before auxiliary channels, verbatim (ehss_rt/core/recorder.py).
_PREVIOUS_TEMPLATE = """\
def factory(rec, pack_into, ring, ctrl, nslots, row_bytes):
    def append({names}):
        head = rec.rows_appended
        if head - rec._tail >= nslots and rec._ring_full(head):
            return
        pack_into(ring, (head % nslots) * row_bytes, {names})
        head += 1
        ctrl[{head_index}] = head
        rec.rows_appended = head
    return append
"""


def _inner_code(src: str):
    code = compile(src, "<x>", "exec")
    factory = next(c for c in code.co_consts if hasattr(c, "co_code"))
    return next(c for c in factory.co_consts if hasattr(c, "co_code"))


def test_the_record_call_without_channels_is_the_previous_releases():
    """Benchmark-free: with no auxiliary channel the compiled append is the same bytecode,
    with the same arguments, as before (the loop's call is untouched); with channels it only
    adds one list subscript per value."""
    from ehss_rt.core.recorder import HEAD_INDEX, appender_source

    n = len(COLUMNS)
    names = ", ".join(f"v{i}" for i in range(n))
    before = _inner_code(_PREVIOUS_TEMPLATE.format(names=names, head_index=HEAD_INDEX))
    now = _inner_code(appender_source(n, 0))
    assert now.co_code == before.co_code
    assert now.co_varnames == before.co_varnames and now.co_argcount == n
    assert now.co_freevars == before.co_freevars  # no list captured, nothing more looked up
    with_aux = _inner_code(appender_source(n, 3))
    assert with_aux.co_argcount == n and "x" in with_aux.co_freevars


def test_extra_values_are_read_from_the_list_at_append_time(tmp_path):
    from ehss_rt.core.recorder import Recorder

    extra = [0.0, 0.0]
    rec = Recorder(tmp_path / "r.ehrec", ["a", "b", "p1_pa", "aux_status"], {},
                   extra_values=extra).open()
    append = rec.appender()
    for k in range(3):
        extra[0] = 1e5 * k  # the sensor updates the list in place
        extra[1] = float(k % 2)
        append(float(k), -float(k))
    assert rec.close() == 3
    _, data = read_recording(tmp_path / "r.ehrec")
    np.testing.assert_array_equal(data, [[0, 0, 0, 0], [1, -1, 1e5, 1], [2, -2, 2e5, 0]])
    with Recorder(tmp_path / "s.ehrec", ["a", "p1_pa"], {}, extra_values=[0.0]) as rec:
        with pytest.raises(TypeError):  # the call still takes exactly the loop's arguments
            rec.appender()(1.0, 2.0)


# -- any raw reading ------------------------------------------------------------------------------


_CURRENT = _channel(input='"current"', raw_lo=0, raw_hi=27648, value_lo=0.0, value_hi=250e5)


@given(raw=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                     st.integers(-(1 << 40), 1 << 40)))
def test_any_raw_reading_is_a_value_inside_ne43_or_a_fault_never_an_exception(raw):
    ch = _CURRENT
    ch.take_raw(raw, 5, 0)
    if ch.status == OK:
        # inside 3.6..21 mA (exclusive): -0.4 mA .. +17 mA over the 16 mA span of 0..250 bar
        assert -0.4 / 16 * 250e5 < ch.value < 17.0 / 16 * 250e5
    else:
        assert ch.status == FAULT and ch.reason and math.isnan(ch.value)

