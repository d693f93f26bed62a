"""compute_metrics on synthetic signals with known answers."""

from __future__ import annotations

import json
from math import sqrt

import numpy as np
import pytest

from ehss_rt.metrics import compute_metrics

DT = 0.01


def first_order(tau: float = 1.0, t_end: float = 10.0) -> tuple[np.ndarray, ...]:
    t = np.arange(0.0, t_end, DT)
    x = 0.05 + 0.1 * (1.0 - np.exp(-t / tau))
    r = np.full_like(t, 0.15)
    u = np.exp(-t / tau)
    return t, r, x, u


def test_first_order_step() -> None:
    t, r, x, u = first_order()
    m = compute_metrics(t, r, x, u, DT)
    assert m["settled"] is True
    # 2 % band: exp(-t) <= 0.02 -> t = ln 50 = 3.912; first sample at or after it
    expected = np.ceil(np.log(50.0) / DT - 1e-9) * DT
    assert m["settling_time_s"] == pytest.approx(expected, abs=1e-12)
    assert m["overshoot_pct"] == 0.0
    # mean |e| over the last 10 % (t in [9, 10))
    assert m["steady_state_error_m"] == pytest.approx(np.mean(0.1 * np.exp(-t[-100:])), rel=1e-12)
    assert m["u_inf"] == 1.0
    assert m["u_l2_sum"] == pytest.approx(sqrt(np.sum(u**2)))
    # The "int" norms are sums times dt over the samples t_k = k DT, k < N: geometric series,
    # in closed form (the integrals int_0^inf they approximate, 1/2 and 0.1, are 0.5 % off
    # at DT = 0.01, which a 1 % tolerance could not tell from a wrong dt)
    n = t.size
    assert m["u_l2_int"] == pytest.approx(
        sqrt(DT * (1.0 - np.exp(-2.0 * DT * n)) / (1.0 - np.exp(-2.0 * DT))), rel=1e-12)
    assert m["e_l1_int"] == pytest.approx(
        0.1 * DT * (1.0 - np.exp(-DT * n)) / (1.0 - np.exp(-DT)), rel=1e-12)
    assert m["e_l1_sum"] == pytest.approx(m["e_l1_int"] / DT)
    assert m["u_total_variation"] == pytest.approx(1.0 - u[-1], rel=1e-9)  # monotone
    json.dumps(m)
    for key, val in m.items():
        assert val is None or type(val) in (bool, float), key


def test_overshoot_and_settling_of_damped_oscillation() -> None:
    t = np.arange(0.0, 20.0, DT)
    zeta, wn = 0.2, 2.0
    wd = wn * sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / sqrt(1 - zeta**2) * np.sin(wd * t))
    m = compute_metrics(t, np.ones_like(t), y, np.zeros_like(t), DT, 0.0, 1.0)
    assert m["overshoot_pct"] == pytest.approx(
        100 * np.exp(-zeta * np.pi / sqrt(1 - zeta**2)), rel=1e-3
    )
    outside = np.flatnonzero(np.abs(y - 1.0) > 0.02)
    assert m["settling_time_s"] == pytest.approx(t[outside[-1] + 1])
    assert m["u_total_variation"] == 0.0


def test_not_settled() -> None:
    t = np.arange(0.0, 10.0, DT)
    x = 0.05 + 0.1 * t / 10.0 * 0.5  # reaches only half way
    m = compute_metrics(t, np.full_like(t, 0.15), x, np.ones_like(t), DT)
    assert m["settled"] is False and m["settling_time_s"] is None


def test_downward_step_and_chattering_index() -> None:
    t = np.arange(0.0, 1.0, DT)
    x = np.full_like(t, -0.01)  # always in band, 10 % overshoot below the target 0.0
    x[0] = 0.1
    u = np.where(np.arange(t.size) % 2 == 0, 1.0, -1.0)
    m = compute_metrics(t, np.zeros_like(t), x, u, DT)
    assert m["overshoot_pct"] == pytest.approx(10.0)
    assert m["settled"] is False  # 0.01 off a 0.1 step: outside the 2 % band
    assert m["u_total_variation"] == pytest.approx(2.0 * (t.size - 1))
    assert m["u_l2_sum"] == pytest.approx(sqrt(t.size))


def test_always_in_band_is_zero_settling_time() -> None:
    t = np.arange(0.0, 1.0, DT)
    m = compute_metrics(t, np.ones_like(t), np.ones_like(t), np.zeros_like(t), DT, 0.0, 1.0)
    assert m["settling_time_s"] == 0.0 and m["settled"] is True


def test_accepts_lists_and_rejects_bad_input() -> None:
    m = compute_metrics([0.0, 0.1], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0], 0.1)
    assert m["settled"] is True and m["settling_time_s"] == pytest.approx(0.1)
    with pytest.raises(ValueError):
        compute_metrics([0.0], [1.0, 1.0], [0.0], [0.0], 0.1)
    with pytest.raises(ValueError):
        compute_metrics([0.0, 0.1], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], 0.1)  # zero step
