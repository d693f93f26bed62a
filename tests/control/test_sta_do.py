"""STA + disturbance observer (Eq. 39, 41, 42): both forms, on simple plants."""

from __future__ import annotations

from math import exp, isfinite, sin

import numpy as np
import pytest

from ehss_rt.control.differentiator import MAX_SUBSTEPS, LevantDifferentiator
from ehss_rt.control.sta import SuperTwisting
from ehss_rt.control.sta_do import B0_DEFAULT, W_Q_DEFAULT_RAD_S, StaDo


def test_paper_form_is_eq_42_with_previous_command() -> None:
    c = StaDo(4.7, 0.01, 1e-3, form="paper")
    u_prev = c.step(0.15, 0.05)
    u = c.step(0.15, 0.0501)
    xdot = c.velocity_est_mps
    # rho_d = xdot - x - u_prev (Eq. 41); u = u_sta - (x + rho_d) (Eq. 42)
    assert c.rho_hat == pytest.approx(xdot - 0.0501 - u_prev)
    # s = x - x_ref < 0: u_sta = +k1 |s|^(1/2) + v_k, and v grew by h k2 in this step
    u_sta = 4.7 * (0.1 - 0.0001) ** 0.5 + c.sta.v - 1e-3 * 0.01
    assert u == pytest.approx(max(-10.0, min(10.0, u_sta + u_prev - xdot)), rel=1e-9)


def test_practical_observer_recursion() -> None:
    """rho_hat = xdot_hat - b0 u_prev, low-passed exactly: a = 1 - exp(-w_q dt)."""
    dt, w_q, b0 = 1e-3, 2.0, 0.05
    c = StaDo(4.7, 0.01, dt, form="practical", b0=b0, w_q_rad_s=w_q)
    a = 1.0 - exp(-w_q * dt)
    shadow = SuperTwisting(4.7, 0.01, dt)
    x = 0.05
    for k in range(2000):
        rho_f_prev, u_prev = c.rho_hat, c.u_applied_v
        u = c.step(0.15, x)
        assert c.rho_raw == pytest.approx(c.velocity_est_mps - b0 * u_prev, rel=1e-12, abs=1e-15)
        assert c.rho_hat == pytest.approx(
            rho_f_prev + a * (c.rho_raw - rho_f_prev), rel=1e-12, abs=1e-15
        )
        # u = u_sta - rho_f / b0 (Eq. 42 with b0), limited; the STA integrates on the total
        assert u == pytest.approx(shadow.update(x - 0.15, -c.rho_hat / b0), rel=1e-12, abs=1e-15)
        x += dt * (0.02 * u + 0.001 * sin(10.0 * k * dt))


def test_practical_form_rejects_input_disturbance() -> None:
    """x' = b u + d(t) with unknown constant plus slow sine d: the DO lowers the error."""
    dt, b = 1e-3, 0.02

    def run(form: str) -> float:
        if form == "sta":
            c = StaDo(4.7, 0.01, dt, form="practical", b0=b, w_q_rad_s=1e-9)
        else:
            c = StaDo(4.7, 0.01, dt, form="practical", b0=b, w_q_rad_s=2.0)
        x = 0.0
        err = 0.0
        for k in range(20_000):
            t = k * dt
            u = c.step(0.0, x)
            x += dt * (b * u + 0.01 + 0.005 * sin(0.5 * t))
            if k >= 10_000:
                err += abs(x)
        return err

    assert run("do") < 0.5 * run("sta")


def test_paper_form_stays_finite_and_clamped() -> None:
    """On a plant with input gain 0.02 (not 1) the paper's DO runs to the limit, no exception."""
    dt = 1e-3
    c = StaDo(4.7, 0.01, dt, form="paper")
    x = 0.05
    us = []
    for _ in range(5000):
        u = c.step(0.15, x)
        assert isfinite(u) and -10.0 <= u <= 10.0
        us.append(u)
        x += dt * 0.02 * u
    assert max(abs(u) for u in us) == pytest.approx(10.0)


def test_defaults_and_validation() -> None:
    assert 0.0 < B0_DEFAULT and 0.0 < W_Q_DEFAULT_RAD_S < 21.0 / 5.0
    with pytest.raises(ValueError, match="form must be one of"):
        StaDo(4.7, 0.01, 1e-3, form="nominal")
    for b0 in (0.0, -0.008, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="b0 must be finite and > 0"):
            StaDo(4.7, 0.01, 1e-3, b0=b0)
    for w_q in (0.0, float("inf")):
        with pytest.raises(ValueError, match="w_q_rad_s must be finite and > 0"):
            StaDo(4.7, 0.01, 1e-3, w_q_rad_s=w_q)
    with pytest.raises(ValueError, match="differentiator dt_s differs"):
        StaDo(4.7, 0.01, 1e-3, differentiator=LevantDifferentiator(1.0, 2e-3))


def test_reset_and_attributes() -> None:
    c = StaDo(4.7, 0.01, 1e-3)
    for k in range(100):
        c.step(0.15, 0.05 + 1e-5 * k)
    assert isfinite(c.velocity_est_mps) and isfinite(c.rho_hat)
    assert type(c.s) is float and type(c.rho_hat) is float
    c.reset()
    assert c.u_applied_v == 0.0 and c.rho_hat == 0.0 and c.sta.v == 0.0
    assert np.isnan(c.velocity_est_mps)


@pytest.mark.parametrize("form", ["practical", "paper"])
def test_known_input_is_the_reported_applied_command(form: str) -> None:
    """Eq. 41's u_(k-1) is what the loop reports in u_applied_v, not the law's own command."""
    b0 = 0.008
    c = StaDo(4.7, 0.01, 1e-3, form=form, b0=b0)
    u_own = c.step(0.15, 0.05)
    assert u_own > 1.0
    c.u_applied_v = 0.25  # e.g. the start-up ramp let a sixth of it through
    c.step(0.15, 0.05)
    gain = 1.0 if form == "paper" else b0
    pos = 0.05 if form == "paper" else 0.0
    assert c.rho_raw == pytest.approx(c.velocity_est_mps - pos - gain * 0.25, rel=1e-12)


# -- a gap: step(..., periods) after skipped periods ---------------------------------------

@pytest.mark.parametrize("periods", [150, MAX_SUBSTEPS + 1])  # the most it substeps
def test_a_gap_on_a_ramp_with_the_command_held_is_as_if_every_sample_came(periods: int
                                                                           ) -> None:
    """The valve held its command through the gap and the load moved on a line: the law told
    the gap ends where the law that saw every sample (with that command held) does."""
    h = 1e-3
    every, gap = StaDo(4.7, 0.01, h), StaDo(4.7, 0.01, h)
    last = 250 + periods - 1
    for k in range(last + 1):
        x = 0.05 + 0.01 * k * h
        u = every.step(0.15, x)
        if k < 250 or k == last:
            u_gap = gap.step(0.15, x, 0.0, periods if k == last else 1)
            gap.u_applied_v = u_gap
        if k < 250:
            every.u_applied_v = u
        else:
            every.u_applied_v = gap.u_applied_v  # the valve holds the stalled law's command
    assert u_gap == pytest.approx(u, rel=1e-9)
    assert gap.rho_hat == pytest.approx(every.rho_hat, rel=1e-9)
    assert gap.sta.v == pytest.approx(every.sta.v, rel=1e-12)


def test_a_gap_beyond_the_substeps_filters_this_sample_over_it() -> None:
    """Past the differentiator's MAX_SUBSTEPS the filter takes this sample's estimate over
    the whole gap: the exact ZOH, a_p = 1 - exp(-w_q p dt)."""
    h, w_q, b0, periods = 1e-3, 2.0, 0.01, MAX_SUBSTEPS + 50
    c = StaDo(4.7, 0.01, h, b0=b0, w_q_rad_s=w_q)
    c.step(0.15, 0.05)
    c.u_applied_v = 0.5
    rho_before = c.rho_hat
    c.step(0.15, 0.05 + 0.01 * periods * h, 0.0, periods)
    assert c.velocity_est_mps == pytest.approx(0.01, rel=1e-9)  # the gap's slope
    raw = 0.01 - b0 * 0.5
    assert c.rho_raw == pytest.approx(raw, rel=1e-9)
    assert c.rho_hat == pytest.approx(rho_before + (1.0 - exp(-w_q * periods * h))
                                      * (raw - rho_before), rel=1e-9)


# -- at saturation: the anti-windup sees the total command ----------------------------------

@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_integrator_freezes_on_the_total_command(sign: float) -> None:
    """The STA's own part (k1 sqrt|s| ~ 1.5 V) is inside the limit; the compensation
    -rho_f / b0 (~ sign 50 V) takes the total past it. Pushing further in: v is frozen and
    the output is the limit of the total's sign; the other way: v integrates."""
    b0 = 0.01
    c = StaDo(4.7, 0.01, 1e-3, b0=b0, w_q_rad_s=1e-9)  # the filter holds rho_hat
    c.step(0.15, 0.15 - sign * 0.1)  # s = -sign 0.1: the STA asks for +sign 1.5 V
    c.sta.reset()
    c.rho_hat = -sign * 50.0 * b0
    c.u_applied_v = 0.0
    assert c.step(0.15, 0.15 - sign * 0.1) == sign * 10.0
    assert c.sta.saturated and c.sta.v == 0.0  # integrating would push further in: frozen
    c.rho_hat = sign * 50.0 * b0  # the compensation now takes the total past the other limit
    assert c.step(0.15, 0.15 - sign * 0.1) == -sign * 10.0
    assert c.sta.v == pytest.approx(sign * 1e-5, rel=1e-9)  # integrating pulls it back: on


def test_set_gains_keeps_the_compensation_and_is_checked() -> None:
    c = StaDo(4.7, 0.01, 1e-3, b0=0.01, w_q_rad_s=1.0)
    for k in range(200):
        c.step(0.15, 0.05 + 1e-5 * k)
        c.u_applied_v = 1.0
    compensation, v = -c.rho_hat / c.b0, c.sta.v
    c.set_gains(k1=2.0, b0=0.02, w_q_rad_s=5.0)
    assert -c.rho_hat / c.b0 == pytest.approx(compensation, rel=1e-12)  # rescaled by b0
    assert (c.sta.k1, c.sta.v, c.b0, c.w_q_rad_s) == (2.0, v, 0.02, 5.0)
    rho_f = c.rho_hat
    c.step(0.15, 0.05 + 1e-5 * 200)  # the new filter constant: a = 1 - exp(-w_q dt)
    assert c.rho_hat == pytest.approx(rho_f + (1.0 - exp(-5.0e-3)) * (c.rho_raw - rho_f),
                                      rel=1e-12)
    assert c.rho_raw == pytest.approx(c.velocity_est_mps - 0.02 * 1.0, rel=1e-12)
    paper = StaDo(4.7, 0.01, 1e-3, form="paper")
    paper.step(0.15, 0.05)
    rho = paper.rho_hat
    paper.set_gains(b0=0.5)  # the paper's form has no b0 in its observer: nothing rescaled
    assert paper.rho_hat == rho
    for bad, words in (({"b0": 0.0}, "b0 must be"), ({"w_q_rad_s": -1.0}, "w_q_rad_s must be"),
                       ({"k2": -1.0}, "STA gains must be")):
        with pytest.raises(ValueError, match=words):
            c.set_gains(**bad)
    assert (c.b0, c.w_q_rad_s, c.sta.k2) == (0.02, 5.0, 0.01)
