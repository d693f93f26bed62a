"""IntervalPlant coefficient selection, and the make_plant factory."""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from ehss_rt.plant import FullPlant, IntervalPlant, make_plant
from ehss_rt.plant.interval import UNCERTAIN, select_coefficients
from ehss_rt.plant.params import PAPER_INTERVALS, load_params

P = load_params()


def _inside(coeffs: dict[str, float]) -> None:
    assert set(coeffs) == set(PAPER_INTERVALS)
    for name, (lo, hi) in PAPER_INTERVALS.items():
        assert lo <= coeffs[name] <= hi, name


def test_mid_is_the_middle_of_the_box() -> None:
    c = IntervalPlant(P).coefficients
    _inside(c)
    for name, (lo, hi) in PAPER_INTERVALS.items():
        assert c[name] == pytest.approx(0.5 * (lo + hi))
    assert c["a7"] == pytest.approx(0.5 * 3.1555e9)


def test_corners() -> None:
    rng = random.Random(3)
    for _ in range(20):
        letters = "".join(rng.choice("lh") for _ in UNCERTAIN)
        c = IntervalPlant(P, coefficients=f"corner:{letters}").coefficients
        _inside(c)
        for name, letter in zip(UNCERTAIN, letters, strict=True):
            lo, hi = PAPER_INTERVALS[name]
            assert c[name] == (lo if letter == "l" else hi)
        for name in ("a5", "a6", "a9", "a10"):
            assert c[name] == PAPER_INTERVALS[name][0]


def test_random_is_inside_and_reproducible() -> None:
    draws = [IntervalPlant(P, coefficients="random", seed=s).coefficients for s in range(30)]
    for c in draws:
        _inside(c)
    again = IntervalPlant(P, coefficients="random", seed=5).coefficients
    assert again == draws[5]
    assert draws[5] != draws[6]
    # the draws spread over the box rather than sitting on one point
    a8s = [c["a8"] for c in draws]
    lo, hi = PAPER_INTERVALS["a8"]
    assert min(a8s) < lo + 0.3 * (hi - lo) and max(a8s) > hi - 0.3 * (hi - lo)


def test_reset_keeps_the_coefficients() -> None:
    plant = IntervalPlant(P, coefficients="random", seed=11)
    before = dict(plant.coefficients)
    plant.step(2.0, 1e-3)
    plant.reset()
    assert plant.coefficients == before
    assert plant.state() == (0.0, 0.0, 0.0, 0.0, 0.05, 0.0)


@pytest.mark.parametrize("spec", ("corner:lhl", "corner:lhlhlx", "middle", "corner:LHLHLH"))
def test_bad_selection_raises(spec: str) -> None:
    with pytest.raises(ValueError):
        IntervalPlant(P, coefficients=spec)


def test_custom_box() -> None:
    box = dict(PAPER_INTERVALS) | {"a7": (1e9, 2e9)}
    assert select_coefficients(box, "mid")["a7"] == 1.5e9
    with pytest.raises(ValueError, match="a3"):
        select_coefficients({k: v for k, v in box.items() if k != "a3"})


@pytest.mark.parametrize("front_end", ("amplifier", "coil"))
def test_interval_signed_force_moves_both_ways(front_end: str) -> None:
    plant = IntervalPlant(P, front_end=front_end)
    for _ in range(3000):
        plant.step(-2.0, 1e-3)
    assert plant.x_s < 0.0 and plant.dp < 0.0 and plant.position_m < 0.05


def test_a7_low_corner_is_a_valve_that_moves_no_oil() -> None:
    plant = IntervalPlant(P, coefficients="corner:hhhhlh")
    for _ in range(2000):
        plant.step(5.0, 1e-3)
    assert plant.x_s > 0.0 and plant.position_m == 0.05


def test_make_plant_defaults() -> None:
    plant = make_plant({})
    assert isinstance(plant, FullPlant)
    assert plant.front_end == "amplifier" and plant.substeps == 4
    assert plant.position_m == 0.05 and plant.p2 == 0.5 * P.p_s
    assert plant.i_fs_a == P.i_fs and plant.tau_s == P.tau
    assert isinstance(make_plant(None), FullPlant)


def test_make_plant_interval_from_config() -> None:
    cfg = {
        "model": "interval",
        "front_end": "coil",
        "parameters": "plant-paper.toml",
        "substeps": 2,
        "initial_position_m": 0.1,
        "initial_p2_fraction": 0.3,
        "i_fs_a": 0.25,
        "tau_s": 0.02,
        "coefficients": "random",
        "seed": 9,
    }
    plant = make_plant(cfg)
    assert isinstance(plant, IntervalPlant)
    assert plant.front_end == "coil" and plant.substeps == 2 and plant.position_m == 0.1
    assert plant.i_fs_a == 0.25 and plant.tau_s == 0.02
    assert plant.coefficients == IntervalPlant(P, coefficients="random", seed=9).coefficients


def test_make_plant_rejects_unknown_and_bad_values() -> None:
    with pytest.raises(ValueError, match="substep"):
        make_plant({"substep": 4})
    with pytest.raises(ValueError, match="model"):
        make_plant({"model": "linear"})
    with pytest.raises(ValueError, match="front_end"):
        make_plant({"front_end": "servo"})
    with pytest.raises(FileNotFoundError):
        make_plant({"parameters": "no-such-file.toml"})


def test_make_plant_finds_parameters_beside_the_config(tmp_path: Path) -> None:
    lines = [f"{k} = {v!r}" for k, v in (P.as_dict() | {"b_l": 500.0}).items()]
    (tmp_path / "rig.toml").write_text("\n".join(lines) + "\n")
    plant = make_plant({"parameters": "rig.toml", "_base_dir": str(tmp_path)})
    assert plant.params.b_l == 500.0
    plant = make_plant({"parameters": "rig.toml"}, base_dir=tmp_path)
    assert plant.params.b_l == 500.0


def test_b0_of_a_fast_plant_is_not_cut_by_the_end_stop():
    """At the box's upper a7 the -1.5 V leg from 0.05 m reaches the stroke end within its 2 s.
    The reference: the same two legs from mid-stroke (0.15 m), where neither leg meets an end
    (velocity x 2 s = 0.09 m < 0.14 m), so nothing cuts them."""
    from ehss_rt.plant import identify_input_gain

    fast = {"model": "interval", "a": {"a7": 3.16e9}}
    reference = identify_input_gain({**fast, "initial_position_m": 0.15})
    # Eq. 23 does not depend on the position between the stops: the two agree to 4.3e-6
    # relative (measured 2026-12-18); a leg cut at the stop loses several per cent
    assert identify_input_gain(fast) == pytest.approx(reference, rel=1e-4)
