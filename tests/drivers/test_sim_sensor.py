"""The simulated plant's sensor options: delay, noise and quantisation (a sweep's dimensions)."""

from __future__ import annotations

import math

import numpy as np
from ehss_rt.drivers.sim import SimPlant

from ehss_rt.config import load_config

BASE = ["loop.clock=virtual", "loop.duration_s=1.0"]


def _reads(sets: list[str], n: int = 200, volts: float = 2.0) -> list[float]:
    cfg = load_config(None, BASE + sets)
    sim = SimPlant(cfg["sensor"], cfg)
    out = []
    with sim:
        sim.enable()
        sim.write(volts)  # the load moves: consecutive samples differ
        for _ in range(n):
            out.append(sim.read().position_m)
    return out


def test_defaults_change_nothing() -> None:
    assert _reads([]) == _reads(["sensor.noise_m=0.0", "sensor.quantum_m=0.0",
                                 "sensor.delay_cycles=0"])


def test_delay_is_whole_cycles() -> None:
    true = _reads([])
    for d in (1, 3):
        late = _reads([f"sensor.delay_cycles={d}"])
        assert late[:d] == [true[0]] * d  # the rest position until the history fills
        assert late[d:] == true[:-d]


def test_noise_is_the_seeded_gaussian_stream() -> None:
    true = np.array(_reads([]))
    noisy = np.array(_reads(["sensor.noise_m=1e-4", "sensor.noise_seed=5"]))
    expected = np.random.default_rng(5).standard_normal(1001)[:200] * 1e-4  # n = 1 s x 1 kHz + 1
    np.testing.assert_allclose(noisy - true, expected, rtol=0, atol=1e-15)
    assert 0.7e-4 < float(np.std(noisy - true)) < 1.3e-4


def test_quantisation_rounds_to_the_nearest_step() -> None:
    q = 1e-4
    true = _reads([])
    coarse = _reads([f"sensor.quantum_m={q}"])
    for x, y in zip(true, coarse, strict=True):
        assert abs(y / q - round(y / q)) < 1e-6  # a multiple of q
        assert abs(x - y) <= q / 2 + 1e-12
    assert len(set(coarse)) < len(set(true))
    assert math.isclose(coarse[0], round(0.05 / q) * q)
