"""PID baseline: derivative on measurement, filter, anti-windup, limits."""

from __future__ import annotations

import math
from math import exp

import pytest

from ehss_rt.control.pid import Pid


def test_no_derivative_kick_on_reference_step() -> None:
    c = Pid(kp=0.0, ki=0.0, kd=5.0, tf_s=0.01, dt_s=1e-3)
    assert c.step(0.0, 0.05) == 0.0
    assert c.step(0.15, 0.05) == 0.0  # reference jump: derivative acts on x only


def test_filtered_derivative_of_ramp() -> None:
    dt, tf = 1e-3, 0.02
    c = Pid(kp=0.0, ki=0.0, kd=1.0, tf_s=tf, dt_s=dt)
    n = 500
    for k in range(n):
        u = c.step(0.0, 0.1 * k * dt)
    # first-order filtered derivative of a 0.1 m/s ramp -> 0.1 (1 - exp(-t/tf)) (to O(dt))
    assert -u == pytest.approx(0.1 * (1.0 - exp(-(n - 1) * dt / tf)), rel=0.03)
    assert c.velocity_est_mps == pytest.approx(0.1, rel=0.06)


def saturated_run(anti_windup: bool, target: float = 1.0) -> tuple[float, float]:
    """x' = 0.1 sat(u), |u| <= 1, kp = 2, ki = 0.1 (critically damped when unsaturated);
    the largest excursion past the target and the largest integral, both signed toward it."""
    dt, kp, ki = 1e-3, 2.0, 0.1
    c = Pid(kp=kp, ki=ki, kd=0.0, tf_s=0.01, dt_s=dt, u_max_v=1.0)
    x, x_max, i_max, integral = 0.0, 0.0, 0.0, 0.0
    sign = 1.0 if target > 0.0 else -1.0
    for _ in range(60_000):
        if anti_windup:
            u = c.step(target, x)
            integral = c.integral
        else:  # reference: the same PID with a free integrator
            e = target - x
            u = max(-1.0, min(1.0, kp * e + ki * integral))
            integral += e * dt
        x += dt * 0.1 * u
        x_max = max(x_max, sign * x)
        i_max = max(i_max, sign * integral)
    return x_max, i_max


@pytest.mark.parametrize("target", [1.0, -1.0])  # -1: recovery from negative saturation
def test_anti_windup_limits_integral_and_overshoot(target: float) -> None:
    x_aw, i_aw = saturated_run(True, target)
    x_free, i_free = saturated_run(False, target)
    # saturated for ~5 s with e ~ 1: a free integrator reaches several m s
    assert i_free > 3.0 and x_free > 1.1
    # clamping: no integration while saturated (e > 0.5 here), only in the linear phase
    assert i_aw < 0.5 * i_free
    assert x_aw - 1.0 < 0.5 * (x_free - 1.0)


def test_output_limited() -> None:
    c = Pid(kp=1e6, ki=0.0, kd=0.0, dt_s=1e-3, u_max_v=7.0)
    assert c.step(1.0, 0.0) == 7.0
    assert c.step(-1.0, 0.0) == -7.0


@pytest.mark.parametrize(("kwargs", "words"), [
    ({"kp": -1.0}, "kp must be finite and >= 0"),
    ({"ki": math.inf}, "ki must be finite and >= 0"),
    ({"kd": -1e-9}, "kd must be finite and >= 0"),
    ({"tf_s": 0.0}, "tf_s must be > 0"),
    ({"tf_s": math.nan}, "tf_s must be > 0"),
    ({"dt_s": 0.0}, "dt_s must be > 0"),
    ({"u_max_v": 0.0}, "u_max_v must be > 0"),
])
def test_rejects_bad_parameters(kwargs: dict[str, float], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        Pid(**kwargs)


def test_zero_gains_are_allowed() -> None:
    assert Pid(kp=0.0, ki=0.0, kd=0.0).step(1.0, 0.0) == 0.0


# -- a gap: step(..., periods) after skipped periods ---------------------------------------

def test_a_gap_integrates_every_period_that_passed() -> None:
    dt = 1e-3
    c = Pid(kp=1.0, ki=1.0, kd=0.0, dt_s=dt)
    c.step(0.1, 0.04)
    c.step(0.1, 0.04, math.nan, 25)  # e = 0.06 m all along
    assert c.integral == pytest.approx(0.06 * dt * 26, rel=1e-12)


def test_a_gap_in_saturation_does_not_wind_up() -> None:
    c = Pid(kp=1e3, ki=1.0, kd=0.0, dt_s=1e-3, u_max_v=5.0)
    assert c.step(0.1, 0.0) == 5.0 and c.integral == 0.0
    assert c.step(0.1, 0.0, math.nan, 300) == 5.0 and c.integral == 0.0


def test_a_gap_on_a_ramp_leaves_the_filtered_derivative_as_every_sample_would() -> None:
    """The filter bridges the gap on the line between its samples: on a ramp those are the
    samples it missed, so it ends where the filter that saw them does (a held sample would
    instead read the whole gap's travel as one period's: a kick of ~p times the slope)."""
    dt = 1e-3
    every, gap = Pid(0.0, 0.0, 1.0, 0.02, dt), Pid(0.0, 0.0, 1.0, 0.02, dt)
    for k in range(200):
        every.step(0.0, 0.05 + 0.1 * k * dt)
        if k < 100 or k == 199:
            gap.step(0.0, 0.05 + 0.1 * k * dt, math.nan, 100 if k == 199 else 1)
    assert gap.velocity_est_mps == pytest.approx(every.velocity_est_mps, rel=1e-9)
    assert gap.x_f == pytest.approx(every.x_f, rel=1e-12)


def test_set_gains_keeps_the_integral_term_and_is_checked() -> None:
    c = Pid(kp=10.0, ki=2.0, kd=0.0, dt_s=1e-3)
    for _ in range(100):
        c.step(0.1, 0.05)
    term = c.ki * c.integral
    c.set_gains(ki=8.0)
    assert c.ki * c.integral == pytest.approx(term, rel=1e-12)  # bumpless
    c.set_gains(ki=0.0)
    assert c.integral == 0.0
    c.set_gains(kp=1.0, kd=2.0, tf_s=0.05)
    assert (c.kp, c.kd, c.tf_s) == (1.0, 2.0, 0.05)
    x_f = c.x_f
    c.step(0.1, 0.06)  # the new filter constant from this step on: a = 1 - exp(-dt / tf)
    assert c.x_f == pytest.approx(x_f + (1.0 - exp(-1e-3 / 0.05)) * (0.06 - x_f), rel=1e-12)
    assert c.velocity_est_mps == pytest.approx((0.06 - x_f) / 0.05, rel=1e-12)
    for bad, words in (({"kp": -1.0}, "kp must be"), ({"ki": math.nan}, "ki must be"),
                       ({"kd": math.inf}, "kd must be"), ({"tf_s": 0.0}, "tf_s must be > 0")):
        with pytest.raises(ValueError, match=words):
            c.set_gains(**bad)
    assert (c.kp, c.ki, c.kd, c.tf_s) == (1.0, 0.0, 2.0, 0.05)


@pytest.mark.parametrize("tiny_ki", [1e-320, 5e-324, 1e-305])
@pytest.mark.parametrize("ki_before", [2.0, 1e4])
def test_a_near_zero_ki_never_makes_the_integral_non_finite(ki_before: float,
                                                           tiny_ki: float) -> None:
    """The console's range for ki is [0, 1e4]: a subnormal ki (1e-320, the smallest 5e-324)
    or a normal one whose ratio to the old one overflows (1e4 / 1e-305 = 1e309) made
    ki_old / ki infinite, and the integral infinite (or NaN from 0 * inf on a fresh law). The
    integral term cannot be carried then; the integral restarts as with ki = 0, and every
    output stays finite, also after switching back."""
    for warm in (0, 100):  # a fresh law (integral 0) and one with an integral
        c = Pid(kp=10.0, ki=ki_before, kd=0.0, dt_s=1e-3)
        for _ in range(warm):
            c.step(0.1, 0.05)
        c.set_gains(ki=tiny_ki)
        assert math.isfinite(c.integral)
        for _ in range(10):
            assert math.isfinite(c.step(0.1, 0.05))
        c.set_gains(ki=ki_before)
        assert math.isfinite(c.integral)
        assert math.isfinite(c.step(0.1, 0.05))
