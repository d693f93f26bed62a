"""plant.params.* and plant.a.*: one point of a sweep set without a parameter file."""

from __future__ import annotations

import math

import pytest

from ehss_rt.config import ConfigError, load_config
from ehss_rt.plant import make_plant, model_report


def _plant(sets: list[str]):
    cfg = load_config(None, sets)
    return make_plant({**cfg["plant"], "_base_dir": cfg["_base_dir"]})


def test_params_override_reaches_the_model() -> None:
    a_a = math.pi / 4 * 0.040 ** 2  # the 40 mm bore (paper, Sect. 7)
    cfg = load_config(None, ["plant.params.m_l=20.0"])
    report = model_report({**cfg["plant"], "_base_dir": cfg["_base_dir"]})
    a9 = next(r for r in report["coefficients"] if r["name"] == "a9")["ours"][0]
    assert a9 == pytest.approx(a_a / 20.0)
    assert _plant(["plant.params.beta=2.0e7"]).params.beta == 2.0e7
    assert _plant([]).params.beta == 1.82e7  # the file's value otherwise


def test_params_override_is_checked_like_the_file() -> None:
    with pytest.raises(ConfigError, match="plant.params.beta"):
        load_config(None, ["plant.params.beta=-1.0"])
    with pytest.raises(ValueError, match="rod"):
        _plant(["plant.params.rod=0.05"])  # wider than the 40 mm bore


def test_interval_coefficient_override() -> None:
    plant = _plant(["plant.model=interval", "plant.a.a7=1.2e9", "plant.coefficients=corner:hhhhlh"])
    assert plant.coefficients["a7"] == 1.2e9  # replaces the corner's pick
    assert plant.coefficients["a1"] == 7.159e-3  # the others stay the corner's
    with pytest.raises(ConfigError, match="plant.a.a11"):
        load_config(None, ["plant.a.a11=1.0"])
