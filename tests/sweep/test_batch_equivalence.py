"""The batch engine against the scalar loop (``ehss-rt run --clock virtual``), point by point.

The batch engine is a vectorised twin of the plant, the laws and the supervisor; this test is
what keeps the two honest. Random points of each controller, on both plant models, with
sensor noise, quantisation and delay drawn too: every metric must agree to 0.5 %, trips by
kind and cycle. A change to a law, the loop or the supervisor that the twin does not follow
fails here.
"""

from __future__ import annotations

import math
import random
import zlib

import numpy as np
import pytest

from ehss_rt.config import load_config
from ehss_rt.runner import run
from ehss_rt.sweep.batch import TRIP_NAMES, simulate
from ehss_rt.sweep.engine import point_config

BASE = str(load_config(None, [])["_source"])
DURATION_S = 6.0
REL_TOL = 0.005
METRICS = ("settling_time_s", "overshoot_pct", "steady_state_error_m", "u_l2_sum", "u_l2_int",
           "u_inf", "e_l1_sum", "e_l1_int", "u_total_variation", "final_error_m")


def _points(model: str, kind: str, n: int, seed: int) -> list[dict]:
    rng = random.Random(seed)
    out = []
    for _ in range(n):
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
        out.append(p)
    return out


def _close(a: float | None, b: float, what: str) -> None:
    if a is None or (isinstance(a, float) and math.isnan(a)):
        assert math.isnan(b), f"{what}: scalar None, batch {b}"
        return
    assert b == pytest.approx(a, rel=REL_TOL, abs=1e-9), f"{what}: scalar {a}, batch {b}"


@pytest.mark.parametrize(("model", "kind"), [
    ("full", "sta"), ("full", "sta_do"), ("full", "ntsm"), ("full", "pid"),
    ("interval", "sta_do"), ("interval", "ntsm"),
])
def test_batch_matches_scalar_loop(model: str, kind: str) -> None:
    points = _points(model, kind, 3, seed=zlib.crc32(f"{model}-{kind}".encode()))
    cfgs = [point_config(BASE, p) for p in points]
    batch = simulate(cfgs)
    for j, cfg in enumerate(cfgs):
        scalar = run(cfg)
        m = scalar.metrics
        trip = scalar.trip["kind"] if scalar.trip else ""
        assert TRIP_NAMES[int(batch["trip"][j])] == trip, f"point {j}: trip"
        if trip:
            assert batch["trip_t_s"][j] == pytest.approx(scalar.trip["t_s"])
        assert bool(batch["settled"][j]) == m["settled"], f"point {j}: settled"
        assert int(batch["cycles_live"][j]) == m["cycles_live"]
        for name in METRICS:
            _close(m.get(name), float(batch[name][j]), f"point {j} {name}")


def test_batch_matches_scalar_with_friction_and_dead_band() -> None:
    """The plant file's optional Coulomb friction and valve dead band (not the paper's), on
    both sides of the twin; one point without them shares the batch (its substep then is the
    stiffest point's)."""
    points = _points("full", "sta_do", 3, seed=7)
    # 900 N is stiff enough at rest to shorten the plant's substep (tests/plant)
    for p, f_c, u_db in zip(points, (900.0, 60.0, 0.0), (0.3, 0.0, 0.0), strict=True):
        p["plant.params.f_c"] = f_c
        p["plant.params.u_db"] = u_db
    cfgs = [point_config(BASE, p) for p in points]
    batch = simulate(cfgs)
    for j, cfg in enumerate(cfgs):
        m = run(cfg).metrics
        for name in METRICS:
            _close(m.get(name), float(batch[name][j]), f"point {j} {name}")


def test_trip_semantics_match() -> None:
    """A tight speed limit trips the fast laws: kind, time and the metrics before it."""
    points = []
    for kind, vmax in (("pid", 0.05), ("ntsm", 0.02), ("sta", 0.5)):
        points.append({"loop.clock": "virtual", "record.enabled": False, "loop.duration_s": 2.0,
                       "controller.kind": kind, "plant.model": "interval",
                       "safety.velocity_max_mps": vmax})
    for p in points:
        cfg = point_config(BASE, p)
        batch = simulate([cfg])
        scalar = run(cfg)
        assert TRIP_NAMES[int(batch["trip"][0])] == (scalar.trip["kind"] if scalar.trip else "")
        if scalar.trip:
            assert batch["trip_t_s"][0] == pytest.approx(scalar.trip["t_s"])
        _close(scalar.metrics.get("e_l1_sum"), float(batch["e_l1_sum"][0]), "e_l1_sum")
    assert any(TRIP_NAMES[int(simulate([point_config(BASE, p)])["trip"][0])] ==
               "velocity_limit" for p in points[:1])


def test_noise_stream_is_chunk_independent() -> None:
    """SimPlant draws its noise in one go, the batch engine in chunks: the same stream."""
    whole = np.random.default_rng(7).standard_normal(3000)
    gen = np.random.default_rng(7)
    chunks = np.concatenate([gen.standard_normal(1024) for _ in range(3)])[:3000]
    assert np.array_equal(whole, chunks)
