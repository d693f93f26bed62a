"""Reference generators: the value at a time, relative to where the load rests."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ehss_rt.config import ConfigError, load_config
from ehss_rt.reference import Profile, Pulse, Ramp, Sine, Step, make_reference


def test_no_reference_before_enable():
    ref = Step(0.1, 0.0, 0.0)
    assert math.isnan(ref.at(1.0))
    ref.base_m = 0.05
    assert ref.at(1.0) == pytest.approx(0.15)


@given(t=st.floats(0, 100), start=st.floats(0, 10))
def test_step(t: float, start: float):
    ref = Step(0.1, 0.01, start)
    ref.base_m = 0.05
    assert ref.at(t) == pytest.approx(0.16 if t >= start else 0.06)


@given(t=st.floats(0, 100))
def test_pulse_has_the_papers_period_and_width(t: float):
    ref = Pulse(0.1, 10.0, 20.0, 0.0, 0.0)
    ref.base_m = 0.0
    on = (t % 10.0) < 2.0
    assert ref.at(t) == (0.1 if on else 0.0)


def test_ramp_stops_after_its_travel():
    ref = Ramp(0.02, 0.1, 0.0, 1.0)
    ref.base_m = 0.05
    assert ref.at(0.5) == 0.05
    assert ref.at(2.0) == pytest.approx(0.07)
    assert ref.at(100.0) == pytest.approx(0.15)


def test_sine():
    ref = Sine(0.01, 4.0, 0.0, 0.0)
    ref.base_m = 0.1
    assert ref.at(1.0) == pytest.approx(0.11)
    assert ref.at(3.0) == pytest.approx(0.09)


def test_csv_profile_interpolates_and_holds_its_ends(tmp_path: Path):
    path = tmp_path / "p.csv"
    path.write_text("t_s,position_m\n0,0\n1,0.02\n3,0.02\n4,0\n")
    cfg = load_config(None, ["reference.kind=csv", f"reference.file={str(path)!r}"])
    ref = make_reference(cfg["reference"])
    assert isinstance(ref, Profile)
    ref.base_m = 0.1
    assert ref.at(0.5) == pytest.approx(0.11)
    assert ref.at(2.0) == pytest.approx(0.12)
    assert ref.at(3.5) == pytest.approx(0.11)
    assert ref.at(0.25) == pytest.approx(0.105)  # going back in time still works
    assert ref.at(10.0) == pytest.approx(0.1)


@pytest.mark.parametrize("text", ["t_s,position_m\n0,0\n", "0,0\n0,1\n", "0,0\n1,x\n"])
def test_bad_csv_profiles_are_config_errors(tmp_path: Path, text: str):
    path = tmp_path / "p.csv"
    path.write_text(text)
    cfg = load_config(None, ["reference.kind=csv", f"reference.file={str(path)!r}"])
    with pytest.raises(ConfigError):
        make_reference(cfg["reference"])


def _numeric_rate(ref, t: float, h: float = 1e-6) -> float:
    """Central difference of at(): an independent check of the generator's own rate."""
    return (ref.at(t + h) - ref.at(t - h)) / (2.0 * h)


@given(t=st.floats(0.01, 100))
def test_rates_of_step_and_pulse_are_zero_away_from_the_jump(t: float):
    for ref in (Step(0.1, 0.0, 0.0), Pulse(0.1, 10.0, 20.0, 0.0, 0.0)):
        ref.base_m = 0.05
        ref.at(t)
        assert ref.rate_mps == 0.0


def test_ramp_rate_is_its_slope_while_it_travels():
    ref = Ramp(0.02, 0.1, 0.0, 1.0)
    ref.base_m = 0.05
    for t, rate in ((0.5, 0.0), (2.0, 0.02), (5.9, 0.02), (6.1, 0.0), (100.0, 0.0)):
        ref.at(t)
        assert ref.rate_mps == pytest.approx(rate), t
        assert ref.rate_mps == pytest.approx(_numeric_rate(ref, t), abs=1e-7), t
    down = Ramp(-0.01, 0.05, 0.0, 0.0)
    down.base_m = 0.1
    down.at(1.0)
    assert down.rate_mps == pytest.approx(-0.01)


@given(t=st.floats(0.001, 50))
def test_sine_rate_is_the_analytic_derivative(t: float):
    ref = Sine(0.01, 4.0, 0.0, 0.0)
    ref.base_m = 0.1
    ref.at(t)
    rate = ref.rate_mps
    assert rate == pytest.approx(0.01 * (2 * math.pi / 4.0) * math.cos(2 * math.pi * t / 4.0),
                                 abs=1e-12)
    assert rate == pytest.approx(_numeric_rate(ref, t), abs=1e-8)


def test_csv_rate_is_the_segment_slope_or_the_velocity_column(tmp_path: Path):
    path = tmp_path / "p.csv"
    path.write_text("t_s,position_m\n0,0\n1,0.02\n3,0.02\n4,0\n")
    ref = make_reference(load_config(None, ["reference.kind=csv",
                                            f"reference.file={str(path)!r}"])["reference"])
    ref.base_m = 0.1
    for t, rate in ((0.5, 0.02), (2.0, 0.0), (3.5, -0.02), (10.0, 0.0)):
        ref.at(t)
        assert ref.rate_mps == pytest.approx(rate), t
    path.write_text("t_s,position_m,velocity_m_per_s\n0,0,0\n1,0.01,0.02\n2,0.02,0\n")
    ref = make_reference(load_config(None, ["reference.kind=csv",
                                            f"reference.file={str(path)!r}"])["reference"])
    ref.base_m = 0.0
    ref.at(0.5)
    assert ref.rate_mps == pytest.approx(0.01)  # the column, interpolated
    ref.at(1.5)
    assert ref.rate_mps == pytest.approx(0.01)


def test_csv_velocity_column_on_some_rows_only_is_a_config_error(tmp_path: Path):
    path = tmp_path / "p.csv"
    path.write_text("0,0,0\n1,0.01\n")
    cfg = load_config(None, ["reference.kind=csv", f"reference.file={str(path)!r}"])
    with pytest.raises(ConfigError, match="every row"):
        make_reference(cfg["reference"])
