"""One source per law: the scalar law's step and the batch engine's numpy form are generated
from the same template (ehss_rt.control.equations). A change to a law's equation is one edit,
and both forms follow it; the float and array forms agree to the last bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ehss_rt.control import equations
from ehss_rt.control.sta import SuperTwisting
from ehss_rt.sweep.batch import StaBatch

STA_EULER = "u = v - k1 * copysign(sqrt(abs(s)), s)"


def _inputs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sliding variables over both signs and exact zeros, integrators and offsets that drive
    the command beyond the limit both ways (the anti-windup's cases)."""
    s = rng.uniform(-0.02, 0.02, n)
    s[::7] = 0.0
    v = rng.uniform(-12.0, 12.0, n)
    offset = rng.uniform(-3.0, 3.0, n)
    return s, v, offset


def _scalar_run(cls: type[SuperTwisting], gains: list[tuple[float, float]], s: np.ndarray,
                v: np.ndarray, offset: np.ndarray, anti_windup: bool
                ) -> tuple[list[float], list[float]]:
    us, vs = [], []
    for j, (k1, k2) in enumerate(gains):
        law = cls(k1, k2, 1e-3, u_max_v=10.0, anti_windup=anti_windup)
        law.v = float(v[j])
        us.append(law.update(float(s[j]), float(offset[j])))
        vs.append(law.v)
    return us, vs


@pytest.mark.parametrize("anti_windup", [True, False])
def test_sta_array_form_is_the_float_form_bit_for_bit(anti_windup):
    rng = np.random.default_rng(11)
    n = 400
    s, v, offset = _inputs(rng, n)
    gains = list(zip(rng.uniform(0.0, 10.0, n).tolist(), rng.uniform(0.0, 1.0, n).tolist(),
                     strict=True))
    want_u, want_v = _scalar_run(SuperTwisting, gains, s, v, offset, anti_windup)
    batch = StaBatch([SuperTwisting(k1, k2, 1e-3, 10.0, anti_windup=anti_windup)
                      for k1, k2 in gains])
    batch.v = v.copy()
    u = batch.update(s, offset)
    assert u.tolist() == want_u
    assert batch.v.tolist() == want_v
    assert (np.abs(u) == 10.0).any() and (np.abs(u) < 10.0).any()  # both regimes drawn


def test_one_edit_changes_the_scalar_sta_and_its_batch_twin():
    # The edit: the proportional term's gain doubled, in the template only. Algebra says it
    # is the law with k1 doubled; (2.0 * k1) * x is exactly the product the doubled gain gives.
    edited = dataclasses.replace(equations.STA, template=equations.STA.template.replace(
        STA_EULER, STA_EULER.replace("k1 *", "2.0 * k1 *")))
    assert edited.template != equations.STA.template

    class Edited(SuperTwisting):
        __slots__ = ()
        update = equations.scalar(edited)

    rng = np.random.default_rng(5)
    n = 200
    s, v, offset = _inputs(rng, n)
    gains = [(float(k1), 0.3) for k1 in rng.uniform(0.5, 5.0, n)]
    doubled = [(2.0 * k1, k2) for k1, k2 in gains]
    got_u, got_v = _scalar_run(Edited, gains, s, v, offset, True)
    want_u, want_v = _scalar_run(SuperTwisting, doubled, s, v, offset, True)
    assert (got_u, got_v) == (want_u, want_v)
    assert got_u != _scalar_run(SuperTwisting, gains, s, v, offset, True)[0]
    # ... and the batch engine's form, from the same edited template.
    batch = StaBatch([SuperTwisting(k1, k2, 1e-3, 10.0) for k1, k2 in gains])
    batch._update = equations.batch(edited, IMPLICIT=False, ANTI_WINDUP=True)
    batch.v = v.copy()
    assert batch.update(s, offset).tolist() == want_u
    assert batch.v.tolist() == want_v


def test_a_template_must_end_with_the_limit():
    bad = dataclasses.replace(equations.STA, template=equations.STA.template.replace(
        "u = limit(u, u_max)", "u = u"))
    with pytest.raises(ValueError, match="limit"):
        equations.scalar_source(bad)
