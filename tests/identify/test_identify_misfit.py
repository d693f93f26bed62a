"""Identification meets a plant it cannot be: data from an independent solve_ivp plant (the
plant's right-hand side, which tests/plant checks against the equations, integrated by
RK45 with the command held) with one element the fit does not model, a second-order spool
stage between the command and the valve (8 Hz, damping 0.7: a sluggish pilot stage; the fit
models the valve's current loop as its one first-order lag, tau). The report must flag the
held-out misfit instead of presenting a confident fit; the same data without that element
must not be flagged (else the flag says nothing)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ehss_rt.identify.fit import FitSpec, TestData, fit, nrmse, simulate
from ehss_rt.identify.report import MISFIT_RATIO, misfit
from ehss_rt.plant import load_params, make_plant
from ehss_rt.resources import config_path

DT_S = 1e-3
REST_S, PULSE_S, AFTER_S = 0.1, 0.4, 0.1
NOISE_M, QUANTUM_M = 2e-5, 1.085e-5  # the transmitter of tests/identify (identify_helpers)
SPOOL_HZ, SPOOL_ZETA = 8.0, 0.7
# (name, volts, use): pulses both ways at several levels; two held out
PULSES = (("p+3", 3.0, "fit"), ("p-4", -4.0, "fit"), ("p+6", 6.0, "fit"),
          ("h+4.5", 4.5, "holdout"), ("h-5", -5.0, "holdout"))
ATOL = 1e-12 * np.array([1.0, 1e-3, 1e-2, 1e9, 1e9, 1.0, 1.0, 1.0, 1.0])


def _independent_test(name: str, volts: float, use: str, spool: bool,
                      rng: np.random.Generator) -> TestData:
    """One open-loop pulse from rest at mid-stroke, sampled like the transmitter."""
    plant = make_plant({"initial_position_m": 0.15})
    w = 2.0 * math.pi * SPOOL_HZ

    def rhs(_t: float, s: np.ndarray, u: float) -> list[float]:
        z, zdot = s[7], s[8]  # the spool stage's output and its rate
        d = plant.derivatives(tuple(s[:7]), z if spool else u)
        return [*d, zdot, w * w * (u - z) - 2.0 * SPOOL_ZETA * w * zdot]

    n_rest, n_pulse, n_after = (round(x / DT_S) for x in (REST_S, PULSE_S, AFTER_S))
    u = np.concatenate([np.zeros(n_rest), np.full(n_pulse, volts), np.zeros(n_after)])
    y = np.array([*plant.state(), 0.0, 0.0])
    x = np.empty(u.size)
    k = 0
    for seg_u, length in ((0.0, n_rest), (volts, n_pulse), (0.0, n_after)):
        t_eval = (k + np.arange(length + 1)) * DT_S
        sol = solve_ivp(rhs, (t_eval[0], t_eval[-1]), y, method="RK45", t_eval=t_eval,
                        rtol=1e-9, atol=ATOL, args=(seg_u,))
        assert sol.success, sol.message
        x[k:k + length] = sol.y[5, :-1]  # x_l, sampled at the start of each period
        y = sol.y[:, -1]
        k += length
    measured = np.round((x + rng.normal(0.0, NOISE_M, x.size)) / QUANTUM_M) * QUANTUM_M
    rest = measured[:n_rest]
    return TestData(name=name, dt_s=DT_S, u_v=u[n_rest:], position_m=measured[n_rest:],
                    x0_m=float(np.mean(rest)), noise_m=max(float(np.std(rest)), QUANTUM_M),
                    use=use)


def _identify(spool: bool) -> dict:
    rng = np.random.default_rng(18)
    tests = [_independent_test(n, v, use, spool, rng) for n, v, use in PULSES]
    prior = load_params(str(config_path("plant-paper.toml")))
    result = fit(prior, tests, FitSpec(max_nfev=60))
    per_test = {}
    for t in tests:
        s = simulate(result.params, t, float(np.mean(result.p2_fractions)))
        per_test[t.name] = {"used": t.use, "noise_m": t.noise_m, "nrmse": nrmse(t, s),
                            "rms_m": float(np.sqrt(np.mean((s - t.position_m) ** 2)))}
    return misfit(per_test) | {"worst_nrmse": max(f["nrmse"] for f in per_test.values())}


@pytest.mark.parametrize("spool", [False, True], ids=["modelled", "second-order-spool"])
def test_held_out_misfit_is_flagged_only_when_the_plant_has_what_the_model_lacks(
        spool: bool) -> None:
    verdict = _identify(spool)
    assert verdict["misfit"] is spool, verdict
    if spool:
        # by a margin (measured 4.1x the noise; the modelled plant's 1.1x), and where the
        # NRMSE alone (under 5 % is what the simulated-plant tests accept) looks confident
        assert verdict["worst_residual_to_noise"] > 1.5 * MISFIT_RATIO, verdict
        assert verdict["worst_nrmse"] < 0.05, verdict
