"""The Levant differentiator (Eq. 40) at the plant's own |x_l''|, measured independently.

The closed loop of the paper's scenario (0.1 m step from rest at 0.05 m, 0.1 sin(4 pi t) V on
the valve input, the start-up gate and ramp, 1 kHz zero-order hold) is simulated by
tests/ivp_reference.py: scipy's solve_ivp on the plant's ODE, with laws that do not use the
differentiator: STA (Eq. 38) and NTSM-STA (Eq. 44) fed the true velocity.  |x_l''| is the
ODE's right-hand side at every solver node, so the figures come neither from the plant's
RK4 nor from the differentiator.

Gains: lambda = 1.5 sqrt(L), alpha = 1.1 L are the customary values (Levant 2003), not
Levant's 1998 sufficient condition alpha > C, lambda^2 >= 4 C (alpha + C) / (alpha - C) for
|f''| <= C, which at C = L needs lambda >= 9.2 sqrt(L).  They are tested here instead: on
the measured trajectories, with L_DEFAULT and with L only 1.5x the measured peak.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from ivp_reference import closed_loop

from ehss_rt.control import NtsmSta, SuperTwisting
from ehss_rt.control.differentiator import L_DEFAULT, LevantDifferentiator

DT_S = 1e-3
SECONDS = 5.0  # the peak is at the step (t ~ 0.1 s); the 2 Hz disturbance repeats 10x


def _closed_loop(law: SuperTwisting | NtsmSta) -> tuple[np.ndarray, np.ndarray, float]:
    ref = closed_loop({"model": "full"}, law, SECONDS, peak_acceleration=True)
    return ref["position_m"], ref["velocity_mps"], ref["peak_acceleration_mps2"]


@pytest.fixture(scope="module")
def trajectories() -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    return {
        "sta": _closed_loop(SuperTwisting(4.7, 0.01, DT_S)),
        "ntsm": _closed_loop(NtsmSta(10.0, 0.008, 1.0, DT_S, velocity="true")),
    }


def levant_1998_sufficient(lam: float, alpha: float, c: float) -> bool:
    """Levant (1998), Automatica 34(3), Theorem 1 for |f''| <= C."""
    return alpha > c and lam * lam >= 4.0 * c * (alpha + c) / (alpha - c)


def test_customary_gains_are_not_levants_sufficient_condition_at_c_equal_l() -> None:
    d = LevantDifferentiator(L_DEFAULT, DT_S)
    assert (d.lam, d.alpha) == pytest.approx((1.5, 1.1))
    assert not levant_1998_sufficient(d.lam, d.alpha, L_DEFAULT)
    assert levant_1998_sufficient(math.sqrt(84.0) * 1.0001, 1.1, 1.0)  # the bound it needs


@pytest.mark.parametrize("law", ["sta", "ntsm"])
def test_default_bound_covers_the_plants_acceleration_with_margin(
        trajectories: dict[str, tuple[np.ndarray, np.ndarray, float]], law: str) -> None:
    _, _, peak = trajectories[law]
    assert peak > 0.05  # the step does accelerate the load
    assert L_DEFAULT >= 1.5 * peak, (law, peak)


def test_with_stas_acceleration_the_defaults_meet_levants_condition(
        trajectories: dict[str, tuple[np.ndarray, np.ndarray, float]]) -> None:
    # STA's peak (about 0.12 m/s^2) is far enough below L for the 1998 condition to hold;
    # NTSM's (about 0.53) is not: there the convergence below is the evidence.
    d = LevantDifferentiator(L_DEFAULT, DT_S)
    assert levant_1998_sufficient(d.lam, d.alpha, trajectories["sta"][2])


@pytest.mark.parametrize("law", ["sta", "ntsm"])
@pytest.mark.parametrize("margin", [None, 1.5])
def test_differentiator_converges_on_the_plants_trajectory(
        trajectories: dict[str, tuple[np.ndarray, np.ndarray, float]], law: str,
        margin: float | None) -> None:
    """From the first sample (z = f, at rest) the estimate stays within 3 alpha h of the true
    velocity: alpha h is the step of the integral term per sample, about which the explicit
    Euler scheme chatters (Levant 1998: the sampled differentiator's accuracy is O(h))."""
    xs, vs, peak = trajectories[law]
    L = L_DEFAULT if margin is None else margin * peak
    d = LevantDifferentiator(L, DT_S)
    err = np.abs(np.array([d.step(float(x)) for x in xs]) - vs)
    bound = 3.0 * d.alpha * DT_S
    assert np.max(err) <= bound, (law, L, float(np.max(err)), bound)
    assert np.max(np.abs(vs)) > 3.0 * bound  # the bound is small against the motion
