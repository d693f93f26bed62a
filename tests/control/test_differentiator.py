"""Levant first-order differentiator (Eq. 40): accuracy and implicit-scheme identities."""

from __future__ import annotations

from math import cos, isfinite, sin, sqrt

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehss_rt.control.differentiator import (
    L_DEFAULT,
    MAX_SUBSTEPS,
    LevantDifferentiator,
    differentiator_for,
)

STEPS = (1e-2, 3e-3, 1e-3)
L_SIN = 1.0  # |d^2/dt^2 sin t| <= 1


def max_derivative_error(h: float, disc: str, eta: float = 0.0, seed: int = 1) -> float:
    rng = np.random.default_rng(seed)
    d = LevantDifferentiator(L_SIN, h, discretization=disc)
    n = int(round(20.0 / h))
    noise = rng.uniform(-eta, eta, n) if eta > 0.0 else np.zeros(n)
    err = np.empty(n)
    for k in range(n):
        t = k * h
        err[k] = d.step(sin(t) + float(noise[k])) - cos(t)
    return float(np.max(np.abs(err[n // 2 :])))


@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_noise_free_error_is_first_order_in_h(disc: str) -> None:
    m = [max_derivative_error(h, disc) for h in STEPS]
    slope = np.polyfit(np.log(STEPS), np.log(m), 1)[0]
    assert 0.8 <= slope <= 1.2, (m, slope)
    assert m[-1] < 5e-3


@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_noisy_error_bounded_by_sqrt_noise(disc: str) -> None:
    h = 1e-3
    for eta in (1e-4, 1e-3, 1e-2):
        err = max_derivative_error(h, disc, eta)
        # Levant: |error| <= C sqrt(L eta) (a finite difference would give ~2 eta / h = 20 at
        # eta = 1e-2)
        assert err <= 4.0 * sqrt(L_SIN * eta), (eta, err)


def test_gains_from_L_and_overrides() -> None:
    d = LevantDifferentiator(4.0, 1e-3)
    assert d.lam == pytest.approx(3.0) and d.alpha == pytest.approx(4.4)
    d = LevantDifferentiator(4.0, 1e-3, lambda_=2.0, alpha=7.0)
    assert d.lam == 2.0 and d.alpha == 7.0


def test_starts_at_first_sample() -> None:
    d = LevantDifferentiator(1.0, 1e-3)
    assert d.step(0.05) == 0.0  # no start-up kick from z = 0 to f = 0.05
    assert d.z == 0.05
    d.reset()
    assert d.step(-0.3) == 0.0


finite = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)


@settings(max_examples=500, deadline=None)
@given(
    f=finite,
    z=finite,
    v=st.floats(min_value=-10.0, max_value=10.0),
    L=st.floats(min_value=1e-3, max_value=1e3),
    h=st.sampled_from([1e-4, 1e-3, 1e-2]),
)
def test_implicit_solves_implicit_equations(
    f: float, z: float, v: float, L: float, h: float
) -> None:
    """z+ = z + h(lambda |f - z+|^(1/2) sgn(f - z+) + v+), v+ = v + h alpha sgn(f - z+)."""
    d = LevantDifferentiator(L, h, discretization="implicit")
    d.step(z)  # first sample initialises z
    d.z = z
    d.v = v
    u = d.step(f)
    z_next, v_next = d.z, d.v
    lam, alpha = d.lam, d.alpha
    tol = 1e-9 * (abs(f) + abs(z) + h * abs(v) + h * h * alpha) + 1e-15
    assert abs(v_next - v) <= h * alpha * (1.0 + 1e-9) + 1e-15 * abs(v)
    assert z_next == pytest.approx(z + h * u, abs=tol)
    e_next = f - z_next
    if abs(e_next) <= tol:
        # on the set-valued branch: sgn(0) = sigma in [-1, 1]
        sigma = (v_next - v) / (h * alpha)
        assert -1.0 - 1e-9 <= sigma <= 1.0 + 1e-9
        assert abs(z + h * v_next - z_next) <= tol + 1e-9 * h * h * alpha
    else:
        sgn = 1.0 if e_next > 0.0 else -1.0
        assert v_next == pytest.approx(v + h * alpha * sgn, rel=1e-12, abs=1e-15)
        rhs = z + h * (lam * sqrt(abs(e_next)) * sgn + v_next)
        assert z_next == pytest.approx(rhs, abs=tol)
    assert isfinite(u)


@settings(max_examples=200, deadline=None)
@given(f=finite, z=finite, v=st.floats(min_value=-10.0, max_value=10.0))
def test_euler_update(f: float, z: float, v: float) -> None:
    h = 1e-3
    d = LevantDifferentiator(2.0, h)
    d.step(z)
    d.z, d.v = z, v
    u = d.step(f)
    e = f - z
    assert u == pytest.approx(v + d.lam * sqrt(abs(e)) * np.sign(e), rel=1e-12, abs=1e-15)
    assert d.v == pytest.approx(v + h * d.alpha * np.sign(e), rel=1e-12, abs=1e-15)
    assert d.z == pytest.approx(z + h * u, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize(("kwargs", "words"), [
    ({"L": 0.0}, "L must be finite and > 0"),
    ({"L": float("inf")}, "L must be finite and > 0"),
    ({"dt_s": -1.0}, "dt_s must be > 0"),
    ({"dt_s": float("nan")}, "dt_s must be > 0"),
    ({"discretization": "x"}, "discretization must be one of"),
    ({"lambda_": 0.0}, "lambda and alpha must be > 0"),
    ({"alpha": -1.0}, "lambda and alpha must be > 0"),
])
def test_rejects_bad_parameters(kwargs: dict[str, object], words: str) -> None:
    args: dict[str, object] = {"L": 1.0, "dt_s": 1e-3}
    args.update(kwargs)
    with pytest.raises(ValueError, match=words):
        LevantDifferentiator(**args)  # type: ignore[arg-type]


def test_set_bound_retunes_from_L_and_keeps_the_state() -> None:
    d = LevantDifferentiator(1.0, 1e-3)
    for k in range(100):
        d.step(0.01 * k * 1e-3)
    z, v = d.z, d.v
    d.set_bound(4.0)
    assert (d.L, d.lam, d.alpha) == pytest.approx((4.0, 3.0, 4.4))
    assert (d.z, d.v) == (z, v)
    e = 0.01 * 100 * 1e-3 - z
    u = d.step(0.01 * 100 * 1e-3)  # the new gains from this step on (Euler, Eq. 40)
    assert u == pytest.approx(v + 3.0 * sqrt(abs(e)) * np.sign(e), rel=1e-12)
    assert d.v == pytest.approx(v + 1e-3 * 4.4 * np.sign(e), rel=1e-12)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="L must be finite and > 0"):
            d.set_bound(bad)
    assert d.L == 4.0


def test_differentiator_for_checks_the_sample_time() -> None:
    assert differentiator_for(1e-3).L == L_DEFAULT
    d = LevantDifferentiator(2.0, 1e-3)
    assert differentiator_for(1e-3, d) is d
    with pytest.raises(ValueError, match="dt_s differs"):
        differentiator_for(2e-3, d)


# -- a gap: step(f, periods) after skipped periods ------------------------------------------

@pytest.mark.parametrize("disc", ["euler", "implicit"])
@pytest.mark.parametrize("periods", [150, MAX_SUBSTEPS + 1])  # the most it substeps
def test_a_gap_on_a_ramp_loses_nothing(disc: str, periods: int) -> None:
    """On a ramp the gap's missing samples are on the line between the samples around it, so
    the differentiator told the gap ends where the one that saw every sample does."""
    h, slope = 1e-3, 0.02
    every, gap = (LevantDifferentiator(1.0, h, discretization=disc) for _ in range(2))
    last = 29 + periods  # the samples after 29 up to it missed
    for k in range(last + 1):
        every.step(0.05 + slope * k * h)
        if k < 30 or k == last:
            gap.step(0.05 + slope * k * h, periods if k == last else 1)
    assert gap.u == pytest.approx(every.u, rel=1e-9)
    assert (gap.z, gap.v) == pytest.approx((every.z, every.v), rel=1e-9)


@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_a_gap_keeps_the_estimate_within_the_gaps_slope(disc: str) -> None:
    """sin t, a 0.15 s gap: after it the estimate is the slope over the gap, within
    L T / 2 = 0.075 of cos t (mean value theorem, |sin''| <= 1), plus the 5e-3 the
    differentiator has without a gap (test_noise_free_error_is_first_order_in_h).  Told
    one period, it takes the gap's travel for one period's (0.2 off here)."""
    h, periods = 1e-3, 150
    d = LevantDifferentiator(L_SIN, h, discretization=disc)
    for k in range(5000):
        d.step(sin(k * h))
    t = (5000 - 1 + periods) * h
    assert abs(d.step(sin(t), periods) - cos(t)) <= 0.075 + 5e-3
    old = LevantDifferentiator(L_SIN, h, discretization=disc)
    for k in range(5000):
        old.step(sin(k * h))
    assert abs(old.step(sin(t)) - cos(t)) > 0.1


@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_a_gap_beyond_the_substeps_restarts_on_its_slope(disc: str) -> None:
    h, slope = 1e-3, -0.03
    d = LevantDifferentiator(1.0, h, discretization=disc)
    d.step(0.1)
    d.step(0.1 + 0.5 * slope * h)  # an estimate far from the slope before the gap
    periods = MAX_SUBSTEPS + 2  # one more period than the substeps cover
    f = 0.1 + 0.5 * slope * h + slope * periods * h
    assert d.step(f, periods) == pytest.approx(slope, rel=1e-9)
    assert d.v == pytest.approx(slope, rel=1e-9)
    # and the ramp goes on from there without a transient
    assert d.step(f + slope * h) == pytest.approx(slope, rel=1e-6)


def test_a_gap_right_after_reset_is_a_first_sample() -> None:
    d = LevantDifferentiator(1.0, 1e-3)
    assert d.step(0.05, 40) == 0.0 and d.z == 0.05
