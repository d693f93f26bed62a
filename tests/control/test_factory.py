"""make_controller, CONTROLLER_DEFAULTS, PRESETS."""

from __future__ import annotations

import json
from math import isfinite

import pytest

from ehss_rt.control import (
    CONTROLLER_DEFAULTS,
    PRESETS,
    NtsmSta,
    Pid,
    StaDo,
    SuperTwisting,
    make_controller,
)


def test_defaults_are_json_and_complete() -> None:
    json.dumps(CONTROLLER_DEFAULTS)
    assert set(CONTROLLER_DEFAULTS) == {
        "kind",
        "preset",
        "sta",
        "do",
        "differentiator",
        "ntsm",
        "pid",
    }
    assert CONTROLLER_DEFAULTS["sta"]["k1"] is None  # preset-derived
    assert set(PRESETS) == {"simulation", "experiment"}


def test_default_is_practical_sta_do_with_simulation_gains() -> None:
    c = make_controller({}, 1e-3)
    assert isinstance(c, StaDo) and c.form == "practical"
    assert (c.sta.k1, c.sta.k2) == (4.7, 0.01)


@pytest.mark.parametrize(
    ("cfg", "cls"),
    [
        ({"kind": "sta"}, SuperTwisting),
        ({"kind": "sta_do", "do": {"form": "paper"}}, StaDo),
        ({"kind": "ntsm"}, NtsmSta),
        ({"kind": "pid"}, Pid),
    ],
)
def test_kinds(cfg: dict[str, object], cls: type) -> None:
    c = make_controller(cfg, 1e-3, u_max_v=5.0)
    assert isinstance(c, cls)
    assert c.u_max_v == 5.0 and c.dt_s == 1e-3
    c.reset()
    u = c.step(0.15, 0.05, 0.0)
    assert isfinite(u) and abs(u) <= 5.0


def test_presets_and_overrides() -> None:
    c = make_controller({"kind": "ntsm", "preset": "experiment"}, 1e-3)
    assert isinstance(c, NtsmSta)
    assert (c.sta.k1, c.sta.k2, c.beta1) == (4.7, 0.056, 1.0)
    c = make_controller(
        {"kind": "sta", "preset": "experiment", "sta": {"k2": 0.5, "discretization": "implicit"}},
        1e-3,
    )
    assert isinstance(c, SuperTwisting)
    assert (c.k1, c.k2, c.discretization) == (2.5, 0.5, "implicit")
    c = make_controller({"kind": "sta", "sta": {"k1": None}}, 1e-3)  # None -> preset
    assert isinstance(c, SuperTwisting) and c.k1 == 4.7


def test_differentiator_and_do_settings() -> None:
    c = make_controller(
        {
            "do": {"b0": 0.05, "w_q_rad_s": 2.0},
            "differentiator": {"L": 4.0, "alpha": 9.0, "discretization": "implicit"},
        },
        1e-3,
    )
    assert isinstance(c, StaDo)
    assert c.b0 == 0.05 and c.w_q_rad_s == 2.0
    assert c.diff.lam == pytest.approx(3.0) and c.diff.alpha == 9.0
    assert c.diff.discretization == "implicit"
    n = make_controller({"kind": "ntsm", "ntsm": {"velocity": "true", "beta1": 0.5}}, 1e-3)
    assert isinstance(n, NtsmSta) and n.velocity == "true" and n.beta1 == 0.5


@pytest.mark.parametrize(
    ("cfg", "words"),
    [
        ({"kind": "lqr"}, "controller.kind must be one of"),
        ({"preset": "lab"}, "controller.preset must be one of"),
        ({"gains": {}}, "unknown key controller.gains"),
        ({"sta": {"k3": 1.0}}, "unknown key controller.sta.k3"),
        ({"do": {"form": "nominal"}}, "form must be one of"),
        ({"sta": {"discretization": "rk4"}}, "discretization must be one of"),
        ({"sta": 3}, "controller.sta must be a table, got int"),
    ],
)
def test_rejects_bad_config(cfg: dict[str, object], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        make_controller(cfg, 1e-3)


def test_defaults_not_mutated() -> None:
    before = json.dumps(CONTROLLER_DEFAULTS, sort_keys=True)
    make_controller({"sta": {"k1": 1.0}, "pid": {"kp": 3.0}}, 1e-3)
    assert json.dumps(CONTROLLER_DEFAULTS, sort_keys=True) == before


@pytest.mark.parametrize(
    "cfg",
    [
        {"kind": "sta"},
        {"kind": "sta", "sta": {"discretization": "implicit"}},
        {"kind": "sta_do"},
        {"kind": "sta_do", "do": {"form": "paper"}},
        {"kind": "ntsm", "differentiator": {"discretization": "implicit"}},
        {"kind": "pid"},
    ],
)
def test_step_keeps_no_memory(cfg: dict[str, object]) -> None:
    """No per-step growth (nothing appended, cached or logged in step)."""
    import tracemalloc

    c = make_controller(cfg, 1e-3)
    xs = [0.05 + 1e-3 * (k % 97) / 97.0 for k in range(10_000)]
    for x in xs[:1000]:
        c.step(0.15, x, 0.01)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for x in xs:
            c.step(0.15, x, 0.01)
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 512
    assert peak - before < 4096
