"""Super-twisting (Eq. 38): discretisation invariants on s' = u + d(t)."""

from __future__ import annotations

import sys
from math import cos, isfinite, sin, sqrt

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from ehss_rt.control.sta import SuperTwisting

D_AMP = 0.5  # d = 0.5 sin t: |d| <= 0.5, |d'| <= 0.5
K2 = 1.1 * D_AMP  # k2 > sup |d'|
K1 = 3.0 * sqrt(D_AMP)  # k1 well above 1.5 sqrt(L) for a clean h^2 regime
STEPS = (1e-2, 3e-3, 1e-3)
EPS = sys.float_info.epsilon


def run_integrator_plant(h: float, disc: str, t_end: float = 20.0) -> dict[str, np.ndarray]:
    """s' = u + 0.5 sin t, u held over each sample, d integrated exactly."""
    c = SuperTwisting(K1, K2, h, u_max_v=1e9, discretization=disc)
    n = int(round(t_end / h))
    s = 1.0
    ss = np.empty(n)
    us = np.empty(n)
    ds = np.empty(n)
    for k in range(n):
        t = k * h
        u = c.step(0.0, s)
        us[k] = u
        ds[k] = D_AMP * sin(t)
        s += h * u + D_AMP * (cos(t) - cos(t + h))
        ss[k] = s
    return {"s": ss, "u": us, "d": ds}


def tail(a: np.ndarray) -> np.ndarray:
    return a[a.size // 2 :]  # after the transient (t >= 10 s)


def test_euler_accuracy_scales_like_h_squared() -> None:
    m = [np.max(np.abs(tail(run_integrator_plant(h, "euler")["s"]))) for h in STEPS]
    slope = np.polyfit(np.log(STEPS), np.log(m), 1)[0]
    assert 1.7 <= slope <= 2.3, (m, slope)


def test_implicit_does_not_chatter() -> None:
    run = run_integrator_plant(1e-3, "implicit")
    tv_u = np.sum(np.abs(np.diff(tail(run["u"]))))
    tv_d = np.sum(np.abs(np.diff(tail(run["d"]))))
    assert tv_u <= 1.2 * tv_d, (tv_u, tv_d)
    # the same check fails for explicit Euler, which chatters
    run_e = run_integrator_plant(1e-3, "euler")
    tv_e = np.sum(np.abs(np.diff(tail(run_e["u"]))))
    assert tv_e > 1.2 * tv_d


def test_implicit_converges() -> None:
    run = run_integrator_plant(1e-3, "implicit")
    # |s| after the transient is O(h): the nominal prediction lands on s = 0, d moves it by ~h|d|
    assert np.max(np.abs(tail(run["s"]))) <= 2.0 * 1e-3 * D_AMP


finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)
gains = st.floats(min_value=1e-3, max_value=20.0)
steps = st.sampled_from([1e-4, 1e-3, 1e-2])


@settings(max_examples=400, deadline=None)
@given(s=finite, v=finite, k1=gains, k2=gains, h=steps)
# Drawn in CI: s+ = 1e-18 from s + h u = 1e-9 - (1e-9 - 1e-18). The law's u is right to
# 8e-17 relative (against the closed form in 60-digit decimal) and s + h u = r^2 holds there
# exactly; the residual of 2e-11 x the largest term was the test's: s + h u cancels to ~1e-7
# relative, and sqrt magnifies that by 1 / (2 sqrt|s+|) (see the tolerance below).
@example(s=1e-9, v=1e-9, k1=1.0, k2=1e-3, h=1e-3)
# Drawn later: w = h^2 k2 to rounding, s+ = -1e-23 from v - h k2 = 1e-3 - 1e-3 (a few ulp of
# 1e-3, times h): inside delta, whose terms are the inputs', not the cancelled results'.
@example(s=0.0, v=1e-3, k1=1.0, k2=10.0, h=1e-4)
def test_implicit_solves_implicit_equations(
    s: float, v: float, k1: float, k2: float, h: float
) -> None:
    """s+ = s + h u solves s+ = s + h(-k1 |s+|^(1/2) sgn(s+) + v+), v+ = v - h k2 sgn(s+)."""
    c = SuperTwisting(k1, k2, h, u_max_v=1e9, discretization="implicit")
    c.v = v
    u = c.update(s)
    v_next = c.v
    s_next = s + h * u
    scale = abs(s) + h * abs(v) + h * h * k2 + 1e-12
    w = s + h * v
    # s_next is off its exact value by the rounding of s + h u and of the law's u, which
    # cancels terms of the inputs' size (w = s + h v, v+ = v - h k2 sigma): a few ulp of
    # each input term, delta. Near s+ = 0 that is most of s+ itself, and the identity's sqrt
    # turns it into |sqrt(s_next) - sqrt(s+)| <= 2 delta / (sqrt|s_next| + sqrt(delta)).
    delta = 8.0 * EPS * (abs(s) + h * abs(v) + h * h * k2 + h * k1 * sqrt(abs(s_next)))
    if abs(w) <= h * h * k2:
        # inner branch: lands on the surface, sgn(0) = sigma in [-1, 1]
        assert abs(s_next) <= 1e-9 * scale
        assert u == pytest.approx(-s / h, rel=1e-12, abs=1e-12)
        sigma = (v - v_next) / (h * k2)
        assert -1.0 - 1e-9 <= sigma <= 1.0 + 1e-9
    else:
        sigma = 1.0 if w > 0.0 else -1.0
        assert s_next * sigma >= -delta  # s+ is on w's side (or within rounding of 0)
        assert v_next == pytest.approx(v - h * k2 * sigma, rel=1e-12, abs=1e-15)
        rhs = s + h * (-k1 * sqrt(abs(s_next)) * sigma + v_next)
        # rounding is relative to the largest term of the identity, h k1 |s+|^(1/2) included,
        # plus the sqrt's magnification of delta
        largest = scale + h * k1 * sqrt(abs(s_next))
        sqrt_rounding = h * k1 * 2.0 * delta / (sqrt(abs(s_next)) + sqrt(delta))
        assert s_next == pytest.approx(rhs, rel=1e-9, abs=1e-12 * largest + sqrt_rounding)
    assert abs(v_next - v) <= h * k2 * (1.0 + 1e-9) + 1e-15 * abs(v)


@settings(max_examples=200, deadline=None)
@given(s=finite, v=finite)
def test_euler_update(s: float, v: float) -> None:
    h, k1, k2 = 1e-3, 4.7, 0.01
    c = SuperTwisting(k1, k2, h, u_max_v=1e9)
    c.v = v
    u = c.update(s)
    assert u == pytest.approx(-k1 * sqrt(abs(s)) * np.sign(s) + v, rel=1e-12, abs=1e-15)
    assert c.v == pytest.approx(v - h * k2 * np.sign(s), rel=1e-12, abs=1e-15)


@given(s=st.floats(min_value=-1e6, max_value=1e6), off=finite)
def test_output_limited_and_finite(s: float, off: float) -> None:
    for disc in ("euler", "implicit"):
        c = SuperTwisting(4.7, 0.01, 1e-3, u_max_v=10.0, discretization=disc)
        u = c.update(s, off)
        assert isfinite(u) and -10.0 <= u <= 10.0
        assert c.saturated == (abs(c.u_unlimited_v) > 10.0)


def saturated_plant_run(anti_windup: bool, disc: str = "euler") -> dict[str, np.ndarray]:
    """x' = 0.1 sat(u), 1 V limit: a large step keeps u saturated for ~10 s."""
    h = 1e-3
    c = SuperTwisting(2.0, 0.5, h, u_max_v=1.0, discretization=disc, anti_windup=anti_windup)
    x = 0.0
    n = 30_000
    xs = np.empty(n)
    vs = np.empty(n)
    for k in range(n):
        u = c.step(1.0, x)
        x += h * 0.1 * u
        xs[k] = x
        vs[k] = c.v
    return {"x": xs, "v": vs}


@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_anti_windup_keeps_integrator_bounded(disc: str) -> None:
    with_aw = saturated_plant_run(True, disc)
    without = saturated_plant_run(False, disc)
    # without anti-windup v winds up to ~k2 * t_saturated = 0.5 * 10 s = 5 V >> u_max
    assert np.max(np.abs(without["v"])) > 3.0
    # with it, v never goes (much) beyond the saturation level
    assert np.max(np.abs(with_aw["v"])) <= 1.0 + 0.5 * 1e-3 + 1e-9
    # and the overshoot caused by unwinding is much smaller
    over_aw = np.max(with_aw["x"]) - 1.0
    over_no = np.max(without["x"]) - 1.0
    assert over_no > 0.3
    assert over_aw < 0.25 * over_no


def test_reset_clears_state() -> None:
    c = SuperTwisting(4.7, 0.01, 1e-3)
    for _ in range(100):
        c.step(0.15, 0.05)
    assert c.v != 0.0
    c.reset()
    assert c.v == 0.0 and c.s == 0.0 and not c.saturated


def test_attributes_are_plain_floats_and_slots() -> None:
    c = SuperTwisting(4.7, 0.01, 1e-3)
    c.step(0.15, 0.05)
    assert type(c.s) is float and type(c.v) is float
    assert c.velocity_est_mps != c.velocity_est_mps  # NaN: STA has no differentiator
    assert c.rho_hat != c.rho_hat
    with pytest.raises(AttributeError):
        c.foo = 1.0  # type: ignore[attr-defined]


@pytest.mark.parametrize(("kwargs", "words"), [
    ({"k1": -1.0}, "STA gains must be finite and >= 0"),
    ({"k2": -1e-9}, "STA gains must be finite and >= 0"),
    ({"k1": float("inf")}, "STA gains must be finite and >= 0"),
    ({"k2": float("nan")}, "STA gains must be finite and >= 0"),
    ({"dt_s": 0.0}, "dt_s must be > 0"),
    ({"dt_s": float("inf")}, "dt_s must be > 0"),
    ({"u_max_v": 0.0}, "u_max_v must be > 0"),
    ({"u_max_v": float("nan")}, "u_max_v must be > 0"),
    ({"discretization": "rk4"}, "discretization must be one of"),
])
def test_rejects_bad_parameters(kwargs: dict[str, object], words: str) -> None:
    args: dict[str, object] = {"k1": 4.7, "k2": 0.01, "dt_s": 1e-3}
    args.update(kwargs)
    with pytest.raises(ValueError, match=words):
        SuperTwisting(**args)  # type: ignore[arg-type]


# -- a gap: update(s, offset, periods) after skipped periods --------------------------------

@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_a_gap_integrates_the_held_rate(disc: str) -> None:
    """v' = -k2 sgn(s) (Eq. 38): with s < 0 all along (far outside the implicit form's
    boundary layer), v grows by h k2 for every period that passed, skipped ones too."""
    h, k2 = 1e-3, 0.01
    c = SuperTwisting(4.7, k2, h, discretization=disc)
    c.update(-0.05)
    c.update(-0.05, 0.0, 40)
    assert c.v == pytest.approx(41 * h * k2, rel=1e-12)
    c.update(0.05, 0.0, 11)  # the sign changed in the gap: held until this sample showed it
    assert c.v == pytest.approx(51 * h * k2 - h * k2, rel=1e-12)


@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_a_gap_in_the_boundary_layer_moves_v_by_at_most_h_k2_per_period(disc: str) -> None:
    h, k2 = 1e-3, 0.5
    c = SuperTwisting(4.7, k2, h, discretization=disc)
    c.v = 0.2
    c.update(1e-9)  # implicit: the inner branch, v+ = -s / h
    dv = c.v - 0.2
    v = c.v
    c.update(1e-9, 0.0, 30)
    assert abs(dv) <= h * k2 * (1.0 + 1e-12)
    assert abs(c.v - v) <= 30 * h * k2 * (1.0 + 1e-12)


@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_a_gap_in_saturation_does_not_wind_up(disc: str) -> None:
    """Saturated high with the integrator pushing further: frozen, over the gap too."""
    c = SuperTwisting(4.7, 0.01, 1e-3, u_max_v=10.0, discretization=disc)
    assert c.update(-0.05, 20.0) == 10.0 and c.v == 0.0
    assert c.update(-0.05, 20.0, 500) == 10.0 and c.v == 0.0
    assert c.update(-0.05, -20.0, 1) == -10.0 and c.v > 0.0  # low: integrates back up


# -- the clamp and the anti-windup, both ways -----------------------------------------------

@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_the_clamp_keeps_the_commands_sign(disc: str) -> None:
    """|u| <= u_max cannot tell -u_max from +u_max: the sign is checked each way."""
    c = SuperTwisting(4.7, 0.01, 1e-3, u_max_v=2.0, discretization=disc)
    assert c.update(1.0) == -2.0 and c.saturated and c.u_unlimited_v < -2.0
    c.reset()
    assert c.update(-1.0) == 2.0 and c.saturated and c.u_unlimited_v > 2.0
    c.reset()
    u = c.update(0.01)  # inside the limits: passed through
    assert -2.0 < u < 0.0 and u == c.u_unlimited_v and not c.saturated
    c.reset()
    assert c.update(0.0, -2.0) == -2.0 and not c.saturated  # at the limit is not beyond it
    assert c.update(0.0, 2.0) == 2.0 and not c.saturated


def test_at_the_limit_the_integrator_still_integrates() -> None:
    """Conditioned integration freezes v only beyond the limit: at u = u_max exactly
    (k1 sqrt(1e-300) vanishes against 2 V) it integrates on."""
    c = SuperTwisting(4.7, 0.01, 1e-3, u_max_v=2.0)
    assert c.update(-1e-300, 2.0) == 2.0 and c.v == pytest.approx(1e-5, rel=1e-12)
    c.reset()
    assert c.update(1e-300, -2.0) == -2.0 and c.v == pytest.approx(-1e-5, rel=1e-12)


@pytest.mark.parametrize("disc", ["euler", "implicit"])
def test_anti_windup_recovers_from_negative_saturation(disc: str) -> None:
    """The mirror of test_anti_windup_keeps_integrator_bounded: a step to -1, u saturated
    at -u_max for ~10 s."""
    h = 1e-3
    runs = {}
    for aw in (True, False):
        c = SuperTwisting(2.0, 0.5, h, u_max_v=1.0, discretization=disc, anti_windup=aw)
        x, xs, vs = 0.0, [], []
        for _ in range(30_000):
            x += h * 0.1 * c.step(-1.0, x)
            xs.append(x)
            vs.append(c.v)
        runs[aw] = (np.array(xs), np.array(vs))
    (x_aw, v_aw), (x_no, v_no) = runs[True], runs[False]
    assert np.min(v_no) < -3.0
    assert np.min(v_aw) >= -1.0 - 0.5 * 1e-3 - 1e-9
    assert -1.0 - np.min(x_no) > 0.3
    assert -1.0 - np.min(x_aw) < 0.25 * (-1.0 - np.min(x_no))
    assert abs(x_aw[-1] + 1.0) < 0.01  # and it does come back to the reference


def test_set_gains_is_bumpless_and_checked() -> None:
    c = SuperTwisting(4.7, 0.01, 1e-3)
    for _ in range(50):
        c.update(-0.04)
    v = c.v
    c.set_gains(k1=2.0)
    assert (c.k1, c.k2, c.v) == (2.0, 0.01, v)
    assert c.update(-0.04) == pytest.approx(v + 2.0 * 0.2, rel=1e-12)
    c.set_gains(k2=0.5)
    assert c.v == pytest.approx(v + 1e-5, rel=1e-12)
    c.update(-0.04)
    assert c.v == pytest.approx(v + 1e-5 + 1e-3 * 0.5, rel=1e-12)
    i = SuperTwisting(4.7, 0.01, 1e-3, discretization="implicit")
    i.set_gains(k1=1.0, k2=1e-3)  # the implicit form's precomputed h k1, h^2 k2 follow
    i.v = 1e-9
    assert i.update(1e-9) == pytest.approx(-9.99999999000002e-07, rel=1e-12)
    for bad in ({"k1": -1.0}, {"k2": float("nan")}, {"k1": float("inf")}):
        with pytest.raises(ValueError, match="STA gains must be finite and >= 0"):
            c.set_gains(**bad)
    assert (c.k1, c.k2) == (2.0, 0.5)
