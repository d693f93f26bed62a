"""The laws told the time that passed: a loop stall in the middle of a step response.

The closed loop is tests/ivp_reference.py (scipy's solve_ivp on the plant's ODE, the law held
over each period), in three versions of the same run, the paper's 0.1 m step:

- ``none``: no stall;
- ``ideal``: the valve stalls for M periods after row K (it holds its command), while the law
  is stepped on every sample and its commands dropped: the best any law can do through that
  stall, so ``ideal`` against ``none`` is what the stall itself costs;
- ``told``: the loop stalls (no sample, no step, the command held) and the next step is told
  the M + 1 periods since the previous one, as the loop tells it.

What the told law may differ from the ideal one by is bounded from the ideal run itself, not
from the law's own output:

- the integrators (STA's v, PID's integral) take the gap with the last sample's rate held:
  equal to the ideal's while the sign of s is the same all through the gap (the ideal run
  shows it is), to rounding; PID's differs by the error's change over the gap times its
  length at most (a held rectangle against the samples' sum);
- the estimators (differentiator, observer filter, PID's derivative filter) bridge the gap on
  the line between the samples around it: the estimate after the gap is the gap's slope,
  within a T / 2 of the velocity at its end (a = the largest |x''| over the gap, T its
  length), on top of the law's own error without a stall (the ideal run's, same window);
- the response: the told law moves the load off the ideal run by less than the stall's hold
  moves the ideal run off the unstalled one.

The last case runs the old contract (the step after the stall told one period) and shows the
bounds catch it.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from ivp_reference import closed_loop

from ehss_rt.control import NtsmSta, Pid, StaDo, SuperTwisting

DT_S = 1e-3
K = 200  # the stall starts after row K (0.2 s into the step response: still far from it)
M = 100  # periods missed: a 0.1 s stall
SECONDS = 0.5
ROW = K + M + 1  # the first step after the stall
T_S = (M + 1) * DT_S  # the gap between the samples around the stall
WINDOW = slice(ROW, ROW + 100)  # the 0.1 s after the stall
EPS = sys.float_info.epsilon

LAWS: dict[str, Callable[[], Any]] = {
    "sta": lambda: SuperTwisting(4.7, 0.01, DT_S),
    "sta_do": lambda: StaDo(4.7, 0.01, DT_S, b0=0.008),
    "ntsm": lambda: NtsmSta(10.0, 0.008, 1.0, DT_S),
    "pid": lambda: Pid(dt_s=DT_S),
}


def _integrator(law: Any) -> float:
    if isinstance(law, Pid):
        return law.integral
    return (law if isinstance(law, SuperTwisting) else law.sta).v


def _run(name: str, **stall: Any) -> dict[str, Any]:
    law = LAWS[name]()
    s: dict[int, float] = {}
    integral: dict[int, float] = {}

    def on_step(row: int) -> None:
        s[row] = law.s
        integral[row] = _integrator(law)

    ref = closed_loop({"model": "full"}, law, SECONDS, on_step=on_step, **stall)
    ref["s"], ref["integral"] = s, integral
    ref["error_m"] = ref["position_m"] - ref["reference_m"]
    return ref


@pytest.fixture(scope="module")
def runs() -> dict[str, dict[str, dict[str, Any]]]:
    return {name: {"none": _run(name),
                   "ideal": _run(name, stall=(K, M), stall_law=False),
                   "told": _run(name, stall=(K, M))} for name in LAWS}


def _estimate_bound(ideal: dict[str, Any]) -> float:
    """The ideal run's own estimate error after the stall, plus the gap slope's a T / 2."""
    own = float(np.max(np.abs(ideal["velocity_est_mps"][WINDOW] - ideal["velocity_mps"][WINDOW])))
    a_gap = float(np.max(np.abs(np.diff(ideal["velocity_mps"][K:ROW + 1])))) / DT_S
    return own + a_gap * T_S / 2.0


def _check(name: str, ideal: dict[str, Any], told: dict[str, Any],
           none: dict[str, Any]) -> list[str]:
    """The bounds of the module docstring; the ones broken, by name."""
    broken = []
    before, after = ideal["integral"][K], ideal["integral"][ROW]
    gap_s = [ideal["s"][r] for r in range(K, ROW + 1)]
    if name == "pid":
        e = ideal["error_m"][K:ROW + 1]
        bound = T_S * float(np.max(np.abs(e - e[0]))) + 4.0 * M * EPS * abs(after)
    else:
        assert max(gap_s) < 0.0 or min(gap_s) > 0.0, "s changed sign in the gap"
        bound = 4.0 * M * EPS * abs(after)  # rounding: ~M additions against one product
    assert after != before  # the gap does move the integrator
    if abs(told["integral"][ROW] - after) > bound:
        broken.append("integrator")
    if name != "sta" and (np.max(np.abs(told["velocity_est_mps"][WINDOW]
                                        - told["velocity_mps"][WINDOW])) > _estimate_bound(ideal)):
        broken.append("estimate")
    stall_cost = np.max(np.abs(ideal["position_m"][ROW:] - none["position_m"][ROW:]))
    assert stall_cost > 0.0
    if np.max(np.abs(told["position_m"][ROW:] - ideal["position_m"][ROW:])) > stall_cost:
        broken.append("response")
    return broken


@pytest.mark.parametrize("name", list(LAWS))
def test_a_law_told_the_stall_keeps_to_the_ideal_run(
        runs: dict[str, dict[str, dict[str, Any]]], name: str) -> None:
    r = runs[name]
    assert np.all(r["none"]["error_m"][:ROW + 100] < -0.002)  # mid-response, not settled
    assert _check(name, r["ideal"], r["told"], r["none"]) == []


def test_the_old_contract_breaks_the_bounds(runs: dict[str, dict[str, dict[str, Any]]]) -> None:
    """Told one period after the stall (the laws before they took the elapsed time): the
    integrator misses M periods, the differentiator takes the gap's travel for one period's."""
    r = runs["sta_do"]
    old = _run("sta_do", stall=(K, M), tell_periods=False)
    assert _check("sta_do", r["ideal"], old, r["none"]) == ["integrator", "estimate",
                                                             "response"]
