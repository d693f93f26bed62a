"""One source per equation: the scalar step, derivatives() and the batch engine's numpy form
are generated from the same templates (ehss_rt.plant.equations). A change to an equation is
one edit, and every form follows it; the float and array forms agree to the last bit."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from ehss_rt.plant import equations, load_params
from ehss_rt.plant.full import FullPlant
from ehss_rt.plant.interval import IntervalPlant
from ehss_rt.sweep.batch import FullBatch

VISCOUS = "d_vl = (aa * p1 - ab * p2 - bl * vl) * inv_ml"


def _states(rng: np.random.Generator, n: int, p_s: float) -> np.ndarray:
    """Random full-model states over the operating range, spool both ways."""
    return np.array([rng.uniform(-1.0, 1.0, n), rng.uniform(-2e-4, 2e-4, n),
                     rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, p_s, n),
                     rng.uniform(0.0, p_s, n), rng.uniform(0.0, 0.3, n),
                     rng.uniform(-0.2, 0.2, n)])


@pytest.mark.parametrize(("amp", "signed", "friction", "dead_band"),
                         [f for f in itertools.product((True,), (True, False), (True, False),
                                                       (True, False))])
def test_the_array_form_is_the_float_form_bit_for_bit(amp, signed, friction, dead_band):
    params = dataclasses.replace(load_params(), f_c=300.0, u_db=0.2)
    plant = FullPlant(params, force="two_solenoid" if signed else "paper")
    flags = equations.flags_of(amp, signed, friction, dead_band)
    _, derivatives = equations.scalar(equations.FULL, **flags)
    iref, rhs, _ = equations.batch(equations.FULL, **flags)
    rng = np.random.default_rng(7)
    x = _states(rng, 200, params.p_s)
    u = rng.uniform(-12.0, 12.0, 200)  # beyond the amplifier's range too
    c = [np.full(200, v) for v in plant._c]
    out = np.empty_like(x)
    rhs(x, iref(u, c), out, c)
    want = np.array([derivatives(plant, tuple(x[:, j].tolist()), float(u[j]))
                     for j in range(200)]).T
    assert np.array_equal(out, want)


def test_one_edit_changes_the_scalar_step_derivatives_and_the_batch():
    # The edit: twice the viscous friction, written in the load's equation only. Physics
    # says it is the same plant as b_l doubled in the parameters, with the equations as
    # shipped; (2.0 * bl) * vl is exactly the product the doubled parameter gives.
    edited = dataclasses.replace(equations.FULL, rhs=equations.FULL.rhs.replace(
        VISCOUS, VISCOUS.replace("bl * vl", "2.0 * bl * vl")))
    assert edited.rhs != equations.FULL.rhs
    params = load_params()
    doubled = FullPlant(dataclasses.replace(params, b_l=2.0 * params.b_l))
    plant = FullPlant(params)
    flags = equations.flags_of(True, True)
    plant._step, plant._derivatives = equations.scalar(edited, **flags)
    state = (0.1, 5e-5, 0.01, 2.0e6, 1.5e6, 0.1, 0.05)
    assert plant.derivatives(state, 1.0) == doubled.derivatives(state, 1.0)
    assert plant.derivatives(state, 1.0) != FullPlant(params).derivatives(state, 1.0)
    for k in range(300):
        u = 2.0 if k < 150 else -1.0
        plant.step(u, 1e-3)
        doubled.step(u, 1e-3)
    assert plant.state() == doubled.state()
    # ... and the batch engine, from the same edited template.
    batch = FullBatch([FullPlant(params)])
    batch._iref, batch._rhs, batch._limit = equations.batch(edited, **flags)
    reference = FullPlant(dataclasses.replace(params, b_l=2.0 * params.b_l))
    for k in range(300):
        u = 2.0 if k < 150 else -1.0
        batch.step(np.array([u]), 1e-3)
        reference.step(u, 1e-3)
    assert batch.x[:, 0].tolist() == list(reference.state())


def test_the_interval_model_steps_as_its_derivatives_say():
    # Eq. 23 in the coil form: one explicit Euler-free check, RK4 by hand on derivatives().
    plant = IntervalPlant(load_params(), front_end="coil", substeps=1)
    y = plant.state()
    f = plant.derivatives
    h = 1e-3
    k1 = f(y, 1.0)
    k2 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k1, strict=True)), 1.0)
    k3 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k2, strict=True)), 1.0)
    k4 = f(tuple(a + h * b for a, b in zip(y, k3, strict=True)), 1.0)
    want = [a + h / 6.0 * (b + 2.0 * (c + d) + e)
            for a, b, c, d, e in zip(y, k1, k2, k3, k4, strict=True)]
    plant.step(1.0, h)
    assert plant.state() == pytest.approx(want, rel=1e-14, abs=1e-18)


def test_a_template_if_must_assign_the_same_names_both_ways():
    bad = dataclasses.replace(equations.FULL, rhs=equations.FULL.rhs.replace(
        "    d2 = ps - p2  # supply", "    d3 = ps - p2  # supply"))
    with pytest.raises(ValueError, match="both branches"):
        equations.numpy_source(bad, equations.flags_of(True, True))
