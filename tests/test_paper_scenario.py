"""The paper's Section 6 scenario through the real loop on the virtual clock.

Load at rest at 0.05 m, a 0.1 m step at enable (reference 0.15 m), 0.1 sin(4 pi t) V added to
the valve command, 1 kHz, 30 s. Runs on both plant models: the interval model (Eq. 23 at
mid-box, as in docs/model.md's figures) and the full 7-state model (the bench default).
Invariants only; the figures themselves are in docs/fidelity.md.

Where each bound comes from:

- the paper's objective (Section 5): "move 10 kg mass through 0.1 m in 17 s", i.e. settle
  within 17 s (``PAPER_SETTLING_S``); the paper reports about 17 s for STA+DO and NTSM-STA;
- the paper's Table 2: the disturbance observer lowers ||e||_1 against STA alone;
- an independent reference (tests/ivp_reference.py: the plant's ODE by solve_ivp, no loop)
  for the full model's STA, which misses the paper's 17 s (about 20.3 s);
- physics: the valve's +-10 V input range; the bare coil's integrating current.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from ivp_reference import closed_loop, settling_time_s

from ehss_rt.config import load_config
from ehss_rt.control import SuperTwisting
from ehss_rt.control.sta_do import B0_DEFAULT
from ehss_rt.core.recorder import read_recording
from ehss_rt.plant import make_plant
from ehss_rt.report import control_metrics
from ehss_rt.runner import run

PAPER_SETTLING_S = 17.0  # Section 5's objective: 0.1 m in 17 s

# The supervisor stays in the loop; for the laws that run away, the characterisation
# needs the speed limit off and the soft limits at the stroke ends (the plant's stops hold).
WIDE_OPEN = ["safety.velocity_max_mps=0", "safety.position_min_m=0.0",
             "safety.position_max_m=0.3"]

CASES: dict[str, list[str]] = {
    "sta": ["controller.kind=sta"],
    "sta_implicit": ["controller.kind=sta", "controller.sta.discretization=implicit"],
    "sta_do": ["controller.kind=sta_do"],
    "sta_do_paper": ["controller.kind=sta_do", "controller.do.form=paper", *WIDE_OPEN],
    "ntsm": ["controller.kind=ntsm"],
    # PID's default is tuned on the full model; on the interval model's higher flow gain it
    # reaches the 0.5 m/s speed limit, so the characterisation runs with it off.
    "pid": ["controller.kind=pid", *WIDE_OPEN],
    "sta_coil": ["controller.kind=sta", "plant.front_end=coil", *WIDE_OPEN],
}


@pytest.fixture(scope="module", params=["interval", "full"])
def runs(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
         ) -> dict[str, Any]:
    model = request.param
    tmp = tmp_path_factory.mktemp(model)
    out: dict[str, Any] = {"model": model}
    for name, sets in CASES.items():
        cfg = load_config(None, ["loop.clock=virtual", f"plant.model={model}", *sets])
        result = run(cfg, record_path=tmp / f"{name}.ehrec")
        header, data = read_recording(result.recording)
        cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
        out[name] = (result, control_metrics(result.recording), cols)
    return out


def test_scenario_is_the_papers(runs: dict[str, Any]) -> None:
    result, m, cols = runs["sta"]
    live = np.isfinite(cols["reference_m"])
    assert cols["position_m"][live][0] == pytest.approx(0.05, abs=1e-6)
    assert cols["reference_m"][live][0] == pytest.approx(0.15, abs=1e-6)
    assert result.stats.cycles == 30000


@pytest.mark.parametrize("name", list(CASES))
def test_finite_limited_and_no_trip(runs: dict[str, Any], name: str) -> None:
    result, m, cols = runs[name]
    assert result.trip is None, result.trip
    assert np.all(np.isfinite(cols["u_applied_v"])) and np.all(np.isfinite(cols["position_m"]))
    assert np.max(np.abs(cols["u_applied_v"])) <= 10.0


@pytest.fixture(scope="module")
def full_sta_reference() -> dict[str, Any]:
    """STA (Eq. 38) on the full model, 30 s, by solve_ivp (tests/ivp_reference.py)."""
    ref = closed_loop({"model": "full"}, SuperTwisting(4.7, 0.01, 1e-3), 30.0, rtol=1e-8)
    ref["settling_time_s"] = settling_time_s(ref["t_s"], ref["position_m"], ref["reference_m"],
                                             0.02 * 0.1)
    ref["e_l1_sum"] = float(np.sum(np.abs(ref["position_m"] - ref["reference_m"])))
    return ref


def test_sta_settles(runs: dict[str, Any], full_sta_reference: dict[str, Any]) -> None:
    m = runs["sta"][1]
    assert m["settled"], m
    if runs["model"] == "interval":  # the paper's objective
        assert m["settling_time_s"] <= PAPER_SETTLING_S, m
    else:  # misses 17 s: the loop must match the independent solve_ivp reference
        ref = full_sta_reference
        assert ref["settling_time_s"] is not None
        # Measured 2026-12-18: the same settling sample (20.256 s) and ||e||_1 within 2.0e-12
        # relative; 1e-9 is 500x that and still below the reference's own rtol (1e-8). The
        # settling time on the same 1 kHz cycle (half a period).
        assert m["settling_time_s"] == pytest.approx(ref["settling_time_s"], abs=0.5e-3)
        assert m["e_l1_sum"] == pytest.approx(ref["e_l1_sum"], rel=1e-9)


def test_implicit_sta_settles(runs: dict[str, Any], full_sta_reference: dict[str, Any]
                              ) -> None:
    # Outside a 22 um boundary layer the implicit form's command differs from Euler's by
    # O(h k1^2) = 0.022 V, 1.5 % of the step's 1.49 V (ehss_rt/control/sta.py): its settling
    # stays within 5 % of Euler's, the independent reference on the full model.
    m = runs["sta_implicit"][1]
    assert m["settled"], m
    if runs["model"] == "interval":
        assert m["settling_time_s"] <= PAPER_SETTLING_S, m
    else:
        assert m["settling_time_s"] <= 1.05 * full_sta_reference["settling_time_s"], m


def test_ntsm_settles(runs: dict[str, Any]) -> None:
    m = runs["ntsm"][1]  # the paper: NTSM-STA reaches the target in about 17 s
    assert m["settled"] and m["settling_time_s"] <= PAPER_SETTLING_S, m


def test_practical_sta_do_settles_with_less_error_than_sta(runs: dict[str, Any]) -> None:
    m_do, m_sta = runs["sta_do"][1], runs["sta"][1]
    assert m_do["settled"] and m_do["settling_time_s"] <= PAPER_SETTLING_S, m_do
    assert m_do["e_l1_sum"] < m_sta["e_l1_sum"], (m_do, m_sta)  # the paper's Table 2


def test_paper_sta_do_does_not_settle_and_stays_finite(runs: dict[str, Any]) -> None:
    _, m, _ = runs["sta_do_paper"]
    assert not m["settled"] and m["settling_time_s"] is None
    assert m["u_inf"] == pytest.approx(10.0)  # driven into the clamp, no exception
    assert all(v is None or isinstance(v, bool) or np.isfinite(v) for v in m.values())


def test_pid_settles(runs: dict[str, Any]) -> None:
    m = runs["pid"][1]  # the baseline held to the paper's objective
    assert m["settled"] and m["settling_time_s"] <= PAPER_SETTLING_S, m


def test_coil_front_end_sta_overshoots_and_does_not_settle(runs: dict[str, Any]) -> None:
    """The bare coil's L/R is about 44 s: the current integrates u (Eq. 8), so the spool
    keeps opening while e < 0 and the load must pass the target before the current can be
    driven back: s = e is not relative degree one. The law acts as Eq. 38 says (its first
    command is k1 sqrt(0.1 m) = 1.486 V), the load moves past the step, and it does not
    settle; a law that did nothing would not overshoot."""
    _, m, cols = runs["sta_coil"]
    live = np.isfinite(cols["reference_m"])
    assert cols["u_cmd_v"][live][0] == pytest.approx(4.7 * 0.1 ** 0.5, rel=1e-3)
    assert m["overshoot_pct"] > 2.0, m  # beyond the 2 % band
    assert not m["settled"], m


def test_paper_sta_do_on_the_default_limits_trips_the_supervisor(tmp_path: Path) -> None:
    cfg = load_config(None, ["loop.clock=virtual", "controller.do.form=paper"])
    result = run(cfg, record_path=tmp_path / "r.ehrec")
    assert result.trip is not None and result.trip["kind"] in ("velocity_limit",
                                                               "position_limit")


def test_default_b0_matches_open_loop_identification() -> None:
    """b0 = steady load velocity / u at +-1 V, open loop (the paper's Section 3 kind of test)."""
    plant = make_plant({"model": "full", "front_end": "amplifier"})
    gains = []
    for u in (1.0, -1.0):
        plant.reset()
        vel = []
        for _ in range(2000):
            plant.step(u, 1e-3)
            vel.append(plant.velocity_mps)
        v_ss = float(np.mean(vel[-500:]))
        assert abs(vel[-1] - vel[-500]) < 0.01 * abs(v_ss)  # steady
        gains.append(v_ss / u)
    b0_id = float(np.mean(gains))
    assert 0.5 <= B0_DEFAULT / b0_id <= 2.0, (B0_DEFAULT, gains)
