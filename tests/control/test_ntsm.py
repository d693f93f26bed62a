"""NTSM-STA (Eq. 43, 44)."""

from __future__ import annotations

from math import isfinite, nan

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ehss_rt.control.ntsm import NtsmSta


@given(
    e=st.floats(min_value=-1.0, max_value=1.0),
    xdot=st.floats(min_value=-10.0, max_value=-1e-300),
)
def test_negative_velocity_gives_finite_numbers(e: float, xdot: float) -> None:
    c = NtsmSta(10.0, 0.008, 1.0, 1e-3, velocity="true")
    u = c.step(0.0, e, xdot)
    assert isfinite(u) and isfinite(c.s) and -10.0 <= u <= 10.0
    # odd power: sgn(e') |e'|^(5/3), so a negative velocity lowers s2
    assert c.s == pytest.approx(e - abs(xdot) ** (5.0 / 3.0), rel=1e-12, abs=1e-300)
    assert type(c.s) is float


def test_surface_is_odd_in_velocity() -> None:
    a = NtsmSta(10.0, 0.008, 2.0, 1e-3, velocity="true")
    b = NtsmSta(10.0, 0.008, 2.0, 1e-3, velocity="true")
    a.step(0.0, 0.0, 0.3)
    b.step(0.0, 0.0, -0.3)
    assert a.s == pytest.approx(-b.s) and a.s == pytest.approx(2.0 * 0.3 ** (5.0 / 3.0))


def test_differentiator_mode_with_falling_position_is_finite() -> None:
    c = NtsmSta(10.0, 0.008, 1.0, 1e-3)
    x = 0.2
    for _ in range(2000):
        x -= 1e-4  # -0.1 m/s
        u = c.step(0.15, x)
        assert isfinite(u)
    assert c.velocity_est_mps == pytest.approx(-0.1, abs=1e-3)
    assert c.s < c.e_m  # e' < 0 pulls s2 below e


def test_true_mode_nan_velocity_falls_back_to_error() -> None:
    c = NtsmSta(10.0, 0.008, 1.0, 1e-3, velocity="true")
    u = c.step(0.15, 0.05, nan)
    assert isfinite(u) and c.s == pytest.approx(0.05 - 0.15)


def test_rejects_bad_velocity_source() -> None:
    with pytest.raises(ValueError, match="velocity must be one of"):
        NtsmSta(10.0, 0.008, 1.0, 1e-3, velocity="estimated")
    for beta1 in (-0.1, nan):
        with pytest.raises(ValueError, match="beta1 must be finite and >= 0"):
            NtsmSta(10.0, 0.008, beta1, 1e-3)


def test_perfect_ramp_tracking_is_on_the_surface():
    """e = 0 and e' = x' - x_ref' = 0 on a ramp tracked exactly: s2 = 0 (Eq. 43).

    With e' = x' (the step-only form) s2 would be beta1 * 0.01^(5/3) = 4.6e-4."""
    c = NtsmSta(10.0, 0.008, 1.0, 1e-3, velocity="true")
    c.reference_rate_mps = 0.01
    for k in range(100):
        x = 0.05 + 0.01 * k * 1e-3
        c.step(x, x, 0.01)
        assert c.s == 0.0


def test_perfect_ramp_tracking_with_the_differentiator_converges_to_the_surface():
    c = NtsmSta(10.0, 0.008, 1.0, 1e-3)
    c.reference_rate_mps = 0.01
    for k in range(3000):
        x = 0.05 + 0.01 * k * 1e-3
        c.step(x, x)
    # The differentiator is exact on a ramp (f'' = 0) after its transient: |s2| far below
    # the 4.6e-4 of the step-only surface.
    assert abs(c.s) < 1e-8


def test_set_gains_moves_the_surface_and_keeps_the_state() -> None:
    c = NtsmSta(10.0, 0.008, 1.0, 1e-3, velocity="true")
    for _ in range(20):
        c.step(0.15, 0.05, 0.02)
    v = c.sta.v
    c.set_gains(k3=5.0, k4=0.1, beta1=2.0)
    assert (c.sta.k1, c.sta.k2, c.beta1, c.sta.v) == (5.0, 0.1, 2.0, v)
    u = c.step(0.15, 0.05, 0.02)
    s2 = -0.1 + 2.0 * 0.02 ** (5.0 / 3.0)  # Eq. 43 with the new beta1
    assert c.s == pytest.approx(s2, rel=1e-12)
    assert u == pytest.approx(v + 5.0 * abs(s2) ** 0.5, rel=1e-12)  # Eq. 44, s2 < 0
    for bad, words in (({"beta1": -1.0}, "beta1 must be"), ({"k3": nan}, "STA gains must be")):
        with pytest.raises(ValueError, match=words):
            c.set_gains(**bad)
    assert (c.beta1, c.sta.k1) == (2.0, 5.0)


def test_a_gap_is_integrated_by_the_sta_core() -> None:
    """Eq. 44's integral term over a gap: s2 < 0 all along, so v grows by h k4 for every
    period that passed, the skipped ones too."""
    h, k4 = 1e-3, 0.008
    c = NtsmSta(10.0, k4, 1.0, h, velocity="true")
    c.step(0.15, 0.05, 0.0)
    c.step(0.15, 0.05, 0.0, 40)
    assert c.sta.v == pytest.approx(41 * h * k4, rel=1e-12)
