"""The paper's printed forms as plant options: the one-way force of Eq. 9 and Eq. 17 / 22d.

Each right-hand side is checked against the equation written out here from the parameters
(the paper's Eq. 9/12, 13, 14, 17), not against the plant's own constants.
"""

from __future__ import annotations

import math
import random
from dataclasses import replace

import pytest

from ehss_rt.config import load_config
from ehss_rt.plant import FullPlant, IntervalPlant, make_plant
from ehss_rt.plant.params import load_params
from ehss_rt.runner import run

P = load_params()


def _random_state(rng: random.Random) -> tuple[float, ...]:
    """x_s > 0 (the direction Eq. 17 is written for), pressures away from 0 and p_s."""
    return (rng.uniform(-0.2, 0.2), rng.uniform(1e-4, 2e-3), rng.uniform(-0.05, 0.05),
            rng.uniform(0.1, 0.9) * P.p_s, rng.uniform(0.1, 0.9) * P.p_s,
            rng.uniform(0.02, 0.28), rng.uniform(-0.2, 0.2))


def _volumes(xl: float) -> tuple[float, float]:
    return P.v_i + P.A_a * xl + P.v_p1, P.v_f - P.A_b * xl + P.v_p2  # Eq. 13, 14


@pytest.mark.parametrize("form", ["chambers", "paper"])
def test_d_dp_dt_is_eq_16_or_eq_17_as_printed(form: str) -> None:
    rng = random.Random(3)
    plant = FullPlant(P, pressure_dynamics=form)
    n, beta = P.n, P.beta
    kq = P.c_d * P.omega / math.sqrt(P.rho)
    for _ in range(200):
        y = _random_state(rng)
        _, xs, _, p1, p2, xl, vl = y
        d = plant.derivatives(y, 0.0)
        got = d[3] - n * d[4]  # d(p1 - n p2)/dt, Eq. 16
        w1, w2 = _volumes(xl)
        flow = beta * kq * xs
        sign = -1.0 if form == "paper" else 1.0  # Eq. 17 as printed: both terms subtracted
        q_terms = (flow * math.sqrt(P.p_s - p1) / w1, flow * n * math.sqrt(p2) / w2)
        v_terms = (beta * vl * P.A_a / w1, beta * vl * n * P.A_b / w2)
        want = q_terms[0] + sign * q_terms[1] - (v_terms[0] + sign * v_terms[1])
        # The plant's orifice law is regularised: g(dp)/sqrt(dp) = 1 - (1 kPa / dp)^2 / 4,
        # under 3e-6 for dp >= 0.1 p_s; the terms can cancel, so the bound is on their sum.
        tol = 1e-5 * (sum(abs(t) for t in q_terms) + sum(abs(t) for t in v_terms))
        assert got == pytest.approx(want, abs=tol), y
        # chamber 1 is Eq. 13 in both forms
        assert d[3] == pytest.approx(q_terms[0] - v_terms[0], abs=tol)


@pytest.mark.parametrize("force", ["two_solenoid", "paper"])
def test_spool_force_is_eq_12_with_i_squared_or_signed(force: str) -> None:
    plant = FullPlant(P, force=force)
    for i in (-1.5, -0.2, 0.3, 2.0):
        y = (i, 1e-3, 0.01, 0.4 * P.p_s, 0.5 * P.p_s, 0.1, 0.0)
        rl = P.R2 - P.R1 * 1e-3  # Eq. 2
        f_mag = i * i * P.N ** 2 * P.R1 / (2.0 * rl * rl)  # Eq. 9
        if force == "two_solenoid":
            f_mag = math.copysign(f_mag, i)
        want = (f_mag - P.b * 0.01 - P.k * 1e-3) / P.m_s  # Eq. 12
        assert plant.derivatives(y, 0.0)[2] == pytest.approx(want, rel=1e-12)


def test_interval_force_is_23c_with_x1_squared_or_signed() -> None:
    for force, sign in (("paper", 1.0), ("two_solenoid", -1.0)):
        plant = IntervalPlant(P, force=force)
        a4, a5, a6 = (plant.coefficients[k] for k in ("a4", "a5", "a6"))
        d = plant.derivatives((-0.5, 0.0, 0.0, 0.0, 0.1, 0.0), 0.0)
        assert d[2] == pytest.approx(sign * a4 * 0.25), force  # a4 x1^2 or a4 x1|x1|
        assert a5 > 0 and a6 > 0


@pytest.mark.parametrize(("force", "pressure", "extras"), [
    ("paper", "chambers", {}), ("two_solenoid", "paper", {}), ("paper", "paper", {}),
    # the plant file's optional Coulomb friction and valve dead band (not the paper's)
    ("two_solenoid", "chambers", {"f_c": 300.0, "u_db": 0.2}),
])
def test_inline_rk4_equals_rk4_on_derivatives_for_the_paper_forms(force: str, pressure: str,
                                                                   extras: dict) -> None:
    rng = random.Random(11)
    plant = FullPlant(replace(P, **extras), substeps=1, nominal_dt_s=1e-4, force=force,
                      pressure_dynamics=pressure)
    h = 1e-4
    f = plant.derivatives
    for _ in range(100):
        y = _random_state(rng)
        u = rng.uniform(-12.0, 12.0)
        k1 = f(y, u)
        k2 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k1, strict=True)), u)
        k3 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k2, strict=True)), u)
        k4 = f(tuple(a + h * b for a, b in zip(y, k3, strict=True)), u)
        want = [a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
                for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True)]
        plant.set_state(y)
        plant.step(u, h)
        for got, exp, a in zip(plant.state(), want, y, strict=True):
            assert got == pytest.approx(exp, rel=1e-12, abs=1e-12 * (abs(a) + 1e-9))


@pytest.mark.parametrize("model", ["full", "interval"])
def test_one_way_force_moves_the_load_out_whatever_the_sign(model: str) -> None:
    """Physics of i^2: -2 V pushes the spool the same way as +2 V (Eq. 9)."""
    for force, retracts in (("paper", False), ("two_solenoid", True)):
        plant = make_plant({"model": model, "force": force})
        x0 = plant.position_m
        for _ in range(1000):
            plant.step(-2.0, 1e-3)
        assert (plant.position_m < x0 - 1e-3) is retracts, (model, force, plant.position_m)
        assert plant.position_m > x0 + 1e-3 or retracts


def test_options_reach_the_plant_through_the_config() -> None:
    cfg = load_config(None, ["plant.force=paper", "plant.pressure_dynamics=paper"])
    plant = make_plant(cfg["plant"])
    assert isinstance(plant, FullPlant)
    assert (plant.force, plant.pressure_dynamics) == ("paper", "paper")
    assert make_plant(load_config(None)["plant"]).force == "two_solenoid"


def test_one_way_force_runs_away_in_closed_loop(tmp_path) -> None:
    """With i^2 a negative command cannot pull the load back: NTSM's overshoot runs it into
    the stroke end (the plant's stop at 0.3 m), where the default soft limit trips."""
    cfg = load_config(None, ["loop.clock=virtual", "loop.duration_s=30", "controller.kind=ntsm",
                             "plant.force=paper"])
    result = run(cfg, record_path=tmp_path / "r.ehrec")
    assert result.trip is not None and result.trip["kind"] in ("position_limit",
                                                               "velocity_limit")
