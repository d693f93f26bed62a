"""The batch engine against the scalar loop (``ehss-rt run --clock virtual``), point by point.

The batch engine is a vectorised twin of the plant, the laws and the supervisor; this test is
what keeps the two honest. For each controller on both plant models, three points: one drawn
at random (plant, disturbance, sensor noise, quantisation and delay), one with gains that
settle within the run, one with a soft limit that trips it. Every metric must agree to
REL_TOL, the settled flag exactly, and a trip by kind and by cycle exactly. A change to a
law, the loop or the supervisor that the twin does not follow fails here.
"""

from __future__ import annotations

import math
import random
import zlib

import pytest

from ehss_rt.config import load_config
from ehss_rt.runner import run
from ehss_rt.sweep.batch import TRIP_NAMES, simulate
from ehss_rt.sweep.engine import point_config

BASE = str(load_config(None, [])["_source"])
DURATION_S = 6.0
RATE_HZ = 1000.0  # the bench's rate (config/bench-sim.toml), not overridden here
# Both sides compute the same IEEE doubles in a different order (numpy's pairwise sums and
# ufuncs against Python's running sums and math): each metric is a sum over at most
# N = 6000 cycles, and a sum of N terms computed in two orders differs by at most about
# N * eps relative (the linear bound on accumulated rounding; eps = 1.1e-16): 6.7e-13.
# Measured over these points (2026-12-18): 5.2e-15 worst (u_total_variation, e_l1_int).
REL_TOL = 1e-12
# A metric that is itself near zero (a final error of a few um): the same bound on the scale
# it is a difference of, the 0.1 m step.
ABS_TOL = REL_TOL * 0.1
METRICS = ("settling_time_s", "overshoot_pct", "steady_state_error_m", "u_l2_sum", "u_l2_int",
           "u_inf", "e_l1_sum", "e_l1_int", "u_total_variation", "final_error_m")

# Gains that settle within DURATION_S on each model (found with the batch engine, asserted on
# the scalar loop below): the full model's STA is slow (20 s on the paper's 0.1 m step), so
# its point takes a 20 mm step, which the super-twisting law closes sooner (its reaching time
# grows with the square root of the initial error).
SETTLES = {
    ("full", "sta"): {"controller.sta.k1": 8.0, "controller.sta.k2": 0.05,
                      "reference.amplitude_m": 0.02},
    ("full", "sta_do"): {"controller.sta.k1": 8.0, "controller.sta.k2": 0.01,
                         "reference.amplitude_m": 0.02},
    ("full", "ntsm"): {"controller.ntsm.k3": 14.0},
    ("full", "pid"): {"controller.pid.kp": 100.0},
    ("interval", "sta_do"): {"controller.sta.k1": 8.0, "controller.sta.k2": 0.05},
    ("interval", "ntsm"): {"controller.ntsm.k3": 14.0},
}


def _draw(rng: random.Random, model: str, kind: str) -> dict:
    """One point at random: plant, disturbance, sensor and gains."""
    p = {"loop.clock": "virtual", "record.enabled": False, "loop.duration_s": DURATION_S,
         "controller.kind": kind, "plant.model": model,
         "disturbance.amplitude_v": rng.uniform(0.0, 0.3),
         "disturbance.frequency_hz": rng.uniform(0.5, 4.0),
         "sensor.delay_cycles": rng.choice([0, 1]),
         "sensor.noise_m": rng.choice([0.0, 2e-6]), "sensor.noise_seed": rng.randrange(99),
         "sensor.quantum_m": rng.choice([0.0, 1e-6])}
    if model == "interval":  # Remark II's box, a7 from 10 % of its upper end
        p["plant.a.a7"] = rng.uniform(3.1555e8, 3.1555e9)
        p["plant.a.a8"] = rng.uniform(2.296e6, 4.756e6)
        p["plant.a.a4"] = rng.uniform(137.268, 138.628)
    else:
        p["plant.params.beta"] = rng.uniform(1.2e7, 2.4e7)
        p["plant.params.m_l"] = rng.uniform(8.0, 12.0)
        p["plant.params.b_l"] = rng.uniform(300.0, 500.0)
        p["plant.params.omega"] = rng.uniform(0.8e-2, 1.2e-2)
        p["plant.i_fs_a"] = rng.uniform(0.18, 0.22)
    if kind in ("sta", "sta_do"):
        p["controller.sta.k1"] = rng.uniform(3.0, 8.0)
        p["controller.sta.k2"] = rng.uniform(0.005, 0.05)
    if kind == "sta_do":
        p["controller.do.w_q_rad_s"] = rng.uniform(0.5, 3.0)
    if kind == "ntsm":
        p["controller.ntsm.k3"] = rng.uniform(6.0, 14.0)
    if kind == "pid":
        p["controller.pid.kp"] = rng.uniform(20.0, 60.0)  # the default 100 trips here
    return p


def _points(model: str, kind: str, seed: int) -> list[dict]:
    """At random; settling (SETTLES' gains, a small disturbance, the paper's plant);
    tripping (a soft limit the step must cross: the position limit 20..50 mm above the rest
    position of 0.05 m for the smooth laws, a speed limit below PID's peak speed)."""
    rng = random.Random(seed)
    # the paper's plant, no noise: a drawn plant can take the slow laws past DURATION_S
    settles = {k: v for k, v in _draw(rng, model, kind).items()
               if not k.startswith(("plant.a.", "plant.params.", "plant.i_fs", "sensor.noise"))}
    settles |= SETTLES[(model, kind)]
    settles["disturbance.amplitude_v"] = rng.uniform(0.0, 0.1)
    trips = _draw(rng, model, kind)
    if kind == "pid":
        trips["safety.velocity_max_mps"] = rng.uniform(0.02, 0.05)
    else:
        trips["safety.position_max_m"] = rng.uniform(0.07, 0.10)
    drawn = _draw(rng, model, kind)
    # noisy: SimPlant draws a run's noise in one go, the batch in chunks of 1024 cycles, and
    # 6000 cycles cross five chunk boundaries (what a noise stream that depended on the
    # chunking would show here, metric by metric)
    drawn["sensor.noise_m"] = 2e-6
    return [drawn, settles, trips]


def _close(a: float | None, b: float, what: str) -> None:
    if a is None or (isinstance(a, float) and math.isnan(a)):
        assert math.isnan(b), f"{what}: scalar None, batch {b}"
        return
    assert b == pytest.approx(a, rel=REL_TOL, abs=ABS_TOL), f"{what}: scalar {a}, batch {b}"


def _compare_point(cfg: dict, batch: dict, j: int) -> tuple[bool, str]:
    """One point on the scalar loop against column j of a batch: trip kind and cycle,
    settled, live cycles and every metric; (settled, trip kind), for the caller to check
    what the point did."""
    scalar = run(cfg)
    m = scalar.metrics
    trip = scalar.trip["kind"] if scalar.trip else ""
    assert TRIP_NAMES[int(batch["trip"][j])] == trip, f"point {j}: trip"
    if trip:  # the same cycle, exactly (t_s = cycle / rate on both sides)
        assert round(float(batch["trip_t_s"][j]) * RATE_HZ) == scalar.trip["cycle"], (
            f"point {j}: trip at {batch['trip_t_s'][j]} s, scalar cycle {scalar.trip['cycle']}")
        assert float(batch["trip_t_s"][j]) == scalar.trip["t_s"], f"point {j}: trip time"
    # a point that never enabled has no metrics on the scalar side: nothing settled, no cycle
    assert bool(batch["settled"][j]) == m.get("settled", False), f"point {j}: settled"
    assert int(batch["cycles_live"][j]) == m.get("cycles_live", 0), f"point {j}: cycles_live"
    for name in METRICS:
        _close(m.get(name), float(batch[name][j]), f"point {j} {name}")
    return bool(m.get("settled", False)), trip


def _compare(cfgs: list[dict]) -> list[tuple[bool, str]]:
    """The points as one batch, each against its scalar run."""
    batch = simulate(cfgs)
    return [_compare_point(cfg, batch, j) for j, cfg in enumerate(cfgs)]


@pytest.mark.parametrize(("model", "kind"), sorted(SETTLES))
def test_batch_matches_scalar_loop(model: str, kind: str) -> None:
    points = _points(model, kind, seed=zlib.crc32(f"{model}-{kind}".encode()))
    seen = _compare([point_config(BASE, p) for p in points])
    # the points did what they were chosen for: otherwise settling or tripping went untested
    assert seen[1] == (True, ""), f"the settling point: {seen[1]}"
    assert seen[2][1] in ("position_limit", "velocity_limit"), f"the tripping point: {seen[2]}"


def test_batch_matches_scalar_with_friction_and_dead_band() -> None:
    """The plant file's optional Coulomb friction and valve dead band (not the paper's), on
    both sides of the twin. 0.5 s: the start from rest (stiction, where the 900 N point's
    substep is shortest) and the start of the rise; a longer run repeats that substep at
    the batch's cost of about 12 ms per cycle. A batch runs every point at its stiffest
    point's substep: the 900 N point is compared from the batch it shares with the 60 N
    point (that substep is its own), the 60 N point from a batch of its own (shared, its
    finer substep moves its chattering command's total variation by 1.6e-4 in 2 s: a
    different integration, not the twin's error)."""
    points = _points("full", "sta_do", seed=7)[:2]
    # 900 N is stiff enough at rest to shorten the plant's substep (tests/plant)
    for p, f_c, u_db in zip(points, (900.0, 60.0), (0.3, 0.0), strict=True):
        p["plant.params.f_c"] = f_c
        p["plant.params.u_db"] = u_db
        p["loop.duration_s"] = 0.5
    cfgs = [point_config(BASE, p) for p in points]
    _compare_point(cfgs[0], simulate(cfgs), 0)
    _compare_point(cfgs[1], simulate(cfgs[1:]), 0)


@pytest.mark.parametrize(("kind", "limit", "expected"), [
    ("pid", "safety.velocity_max_mps=0.05", "velocity_limit"),
    ("ntsm", "safety.velocity_max_mps=0.02", "velocity_limit"),
    ("sta", "safety.position_max_m=0.08", "position_limit"),
    ("sta_do", "safety.position_max_m=0.07", "position_limit"),
    ("sta_do", "safety.position_min_m=0.06", "position_limit"),  # at rest: never enabled
])
def test_trip_semantics_match(kind: str, limit: str, expected: str) -> None:
    """A tight limit trips each law: the same trip kind in the same cycle on both engines,
    the run ending there (live cycles) and the metrics up to it the same."""
    key, _, value = limit.partition("=")
    cfg = point_config(BASE, {"loop.clock": "virtual", "record.enabled": False,
                              "loop.duration_s": 2.0, "controller.kind": kind,
                              "plant.model": "interval", key: float(value)})
    assert _compare([cfg]) == [(False, expected)]
