"""The paper's Section 6 scenario through the real loop on the virtual clock.

Load at rest at 0.05 m, a 0.1 m step at enable (reference 0.15 m), 0.1 sin(4 pi t) V added to
the valve command, 1 kHz, 30 s. Runs on both plant models: the interval model (Eq. 23 at
mid-box, as in docs/model.md's first figures) and the full 7-state model (the bench default).
Invariants only; the figures themselves are in the README.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ehss_rt.config import load_config
from ehss_rt.control.differentiator import L_DEFAULT
from ehss_rt.control.sta_do import B0_DEFAULT
from ehss_rt.plant import make_plant
from ehss_rt.recorder import read_recording
from ehss_rt.report import control_metrics
from ehss_rt.runner import run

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


def test_sta_settles(runs: dict[str, Any]) -> None:
    # The paper: 17 s. Interval model at mid-box: about 12 s (the notes' figure). The full
    # model's flow gain around the balanced start is lower: about 20.3 s, so 25 s there.
    bound = 20.0 if runs["model"] == "interval" else 25.0
    for name in ("sta", "sta_implicit"):
        m = runs[name][1]
        assert m["settled"] and m["settling_time_s"] < bound, (name, m)


def test_ntsm_settles(runs: dict[str, Any]) -> None:
    m = runs["ntsm"][1]
    assert m["settled"] and m["settling_time_s"] < 15.0, m


def test_practical_sta_do_settles_with_less_error_than_sta(runs: dict[str, Any]) -> None:
    m_do, m_sta = runs["sta_do"][1], runs["sta"][1]
    assert m_do["settled"], m_do
    assert m_do["e_l1_sum"] < m_sta["e_l1_sum"], (m_do, m_sta)


def test_paper_sta_do_does_not_settle_and_stays_finite(runs: dict[str, Any]) -> None:
    _, m, _ = runs["sta_do_paper"]
    assert not m["settled"] and m["settling_time_s"] is None
    assert m["u_inf"] == pytest.approx(10.0)  # driven into the clamp, no exception
    assert all(v is None or isinstance(v, bool) or np.isfinite(v) for v in m.values())


def test_pid_settles(runs: dict[str, Any]) -> None:
    m = runs["pid"][1]
    assert m["settled"] and m["settling_time_s"] < 15.0, m


def test_coil_front_end_sta_does_not_settle(runs: dict[str, Any]) -> None:
    # The bare coil's L/R is about 44 s: it integrates u, and s = e is not relative degree one.
    m = runs["sta_coil"][1]
    assert not m["settled"], m


def test_paper_sta_do_on_the_default_limits_trips_the_supervisor(tmp_path: Path) -> None:
    cfg = load_config(None, ["loop.clock=virtual", "controller.do.form=paper"])
    result = run(cfg, record_path=tmp_path / "r.ehrec")
    assert result.trip is not None and result.trip["kind"] in ("velocity_limit",
                                                               "position_limit")


def test_differentiator_bound_covers_load_acceleration(runs: dict[str, Any]) -> None:
    """L_DEFAULT bounds |x_l''| for the laws that use the differentiator."""
    for name in ("sta_do", "ntsm"):
        cols = runs[name][2]
        live = np.isfinite(cols["reference_m"])
        x = cols["position_m"][live]
        acc = np.diff(x, 2) / 1e-6
        assert np.max(np.abs(acc)) <= L_DEFAULT, name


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
