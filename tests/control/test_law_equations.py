"""One source per law: the scalar law's step and the batch engine's numpy form are generated
from the same template (ehss_rt.control.equations). A change to a law's equation is one edit,
and both forms follow it; the float and array forms agree to the last bit."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from ehss_rt.control import equations
from ehss_rt.control.differentiator import MAX_SUBSTEPS, LevantDifferentiator
from ehss_rt.control.ntsm import NtsmSta
from ehss_rt.control.pid import Pid
from ehss_rt.control.sta import SuperTwisting
from ehss_rt.control.sta_do import StaDo
from ehss_rt.sweep.batch import DiffBatch, NtsmLaw, PidLaw, StaBatch, StaDoLaw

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


def _diff_run(cls: type[LevantDifferentiator], lams: list[float], fs: np.ndarray
              ) -> list[list[float]]:
    """Each point's differentiator over the samples fs[:, j]; the estimates, sample by
    sample."""
    out = []
    for j, lam in enumerate(lams):
        d = cls(1.0, 1e-3, lambda_=lam)
        out.append([d.step(float(f)) for f in fs[:, j]])
    return np.array(out).T.tolist()


def _diff_signal(rng: np.random.Generator, n: int, steps: int) -> np.ndarray:
    """A drifting sine per point, with samples repeated so that e = 0 is hit exactly."""
    k = np.arange(steps)[:, None]
    fs = 0.05 + rng.uniform(1e-3, 1e-2, n) * np.sin(rng.uniform(1.0, 20.0, n) * k * 1e-3)
    fs[5::9] = fs[4::9][: fs[5::9].shape[0]]
    return fs


def test_differentiator_array_form_is_the_float_form_bit_for_bit():
    rng = np.random.default_rng(3)
    n, steps = 100, 60
    lams = rng.uniform(0.5, 5.0, n).tolist()
    fs = _diff_signal(rng, n, steps)
    want = _diff_run(LevantDifferentiator, lams, fs)
    batch = DiffBatch([LevantDifferentiator(1.0, 1e-3, lambda_=lam) for lam in lams])
    assert [batch.step(fs[k]).tolist() for k in range(steps)] == want


def test_one_edit_changes_the_scalar_differentiator_and_its_batch_twin():
    # The edit: the square-root term's gain doubled in the template; the same as lambda
    # doubled, exactly ((2.0 * lam) * x is the product the doubled gain gives).
    term = "u = v + lam * copysign(sqrt(abs(e)), e)"
    edited = dataclasses.replace(equations.DIFFERENTIATOR,
                                 template=equations.DIFFERENTIATOR.template.replace(
                                     term, term.replace("lam *", "2.0 * lam *")))
    assert edited.template != equations.DIFFERENTIATOR.template

    class Edited(LevantDifferentiator):
        __slots__ = ()
        step = equations.scalar(edited)

    rng = np.random.default_rng(8)
    n, steps = 50, 40
    lams = rng.uniform(0.5, 5.0, n).tolist()
    fs = _diff_signal(rng, n, steps)
    want = _diff_run(LevantDifferentiator, [2.0 * lam for lam in lams], fs)
    assert _diff_run(Edited, lams, fs) == want
    assert _diff_run(LevantDifferentiator, lams, fs) != want
    batch = DiffBatch([LevantDifferentiator(1.0, 1e-3, lambda_=lam) for lam in lams])
    batch._step = equations.batch(edited, IMPLICIT=False)
    assert [batch.step(fs[k]).tolist() for k in range(steps)] == want


def _law_runs(scalar_laws: list[Any], batch_law: Any, steps: int, seed: int
              ) -> tuple[list[list[float]], list[list[float]]]:
    """Each point's scalar law and the batch twin over the same positions (a step of 20 mm
    answered by a drifting sine, as a closed loop sees it), the valve given each command."""
    rng = np.random.default_rng(seed)
    n = len(scalar_laws)
    k = np.arange(steps)[:, None]
    pos = 0.05 + 0.02 * (1.0 - np.exp(-k * rng.uniform(5e-3, 5e-2, n))) \
        + 1e-4 * np.sin(rng.uniform(1.0, 50.0, n) * k * 1e-3)
    ref = np.full(n, 0.07)
    vel = np.gradient(pos, 1e-3, axis=0)
    want = []
    for j, law in enumerate(scalar_laws):
        law.reset()
        us = []
        for i in range(steps):
            us.append(law.step(0.07, float(pos[i, j]), float(vel[i, j]), 1))
            law.u_applied_v = us[-1]
        want.append(us)
    batch_law.reset(np.ones(n, dtype=bool))
    got = []
    for i in range(steps):
        u = batch_law.step(ref, pos[i], vel[i])
        if hasattr(batch_law, "applied"):
            batch_law.applied(u)
        got.append(u.tolist())
    return np.array(want).T.tolist(), got


def _sta_do_laws(n: int, form: str) -> list[StaDo]:
    rng = np.random.default_rng(21)
    return [StaDo(float(k1), float(k2), 1e-3, u_max_v=2.0, form=form, b0=float(b0))
            for k1, k2, b0 in zip(rng.uniform(3.0, 8.0, n), rng.uniform(0.005, 0.05, n),
                                  rng.uniform(0.005, 0.02, n), strict=True)]


@pytest.mark.parametrize("form", ["practical", "paper"])
def test_sta_do_array_form_is_the_float_form_bit_for_bit(form):
    want, got = _law_runs(_sta_do_laws(40, form), StaDoLaw(_sta_do_laws(40, form)), 300, 2)
    assert got == want
    assert any(abs(u) == 2.0 for row in got for u in row)  # the limit reached too


def test_one_edit_changes_the_scalar_sta_do_and_its_batch_twin():
    line = "offset = -rho_f * inv_b0  # Eq. 42 with b0"
    edited = dataclasses.replace(equations.STA_DO, template=equations.STA_DO.template.replace(
        line, line.replace("-rho_f", "-0.5 * rho_f")))  # half the compensation
    assert edited.template != equations.STA_DO.template

    class Edited(StaDo):
        __slots__ = ()
        step = equations.scalar(edited, MAX_SUBSTEPS=MAX_SUBSTEPS)

    def edited_laws() -> list[StaDo]:
        laws = _sta_do_laws(20, "practical")
        return [Edited(s.sta.k1, s.sta.k2, 1e-3, u_max_v=2.0, b0=s.b0) for s in laws]

    batch = StaDoLaw(edited_laws())
    batch._step = equations.batch(edited, PAPER=False)
    want, got = _law_runs(edited_laws(), batch, 200, 4)
    assert got == want
    original, _ = _law_runs(_sta_do_laws(20, "practical"),
                            StaDoLaw(_sta_do_laws(20, "practical")), 200, 4)
    assert want != original


def _ntsm_laws(n: int, velocity: str, beta_scale: float = 1.0,
               cls: type[NtsmSta] = NtsmSta) -> list[NtsmSta]:
    rng = np.random.default_rng(31)
    return [cls(float(k3), float(k4), beta_scale * float(b), 1e-3, u_max_v=2.0,
                    velocity=velocity)
            for k3, k4, b in zip(rng.uniform(3.0, 8.0, n), rng.uniform(0.005, 0.05, n),
                                 rng.uniform(0.5, 5.0, n), strict=True)]


def _pid_laws(n: int, kp_scale: float = 1.0, cls: type[Pid] = Pid) -> list[Pid]:
    rng = np.random.default_rng(41)
    return [cls(kp_scale * float(kp), float(ki), float(kd), float(tf), 1e-3, u_max_v=1.0)
            for kp, ki, kd, tf in zip(rng.uniform(20.0, 200.0, n), rng.uniform(0.0, 5.0, n),
                                      rng.uniform(0.0, 2.0, n), rng.uniform(0.005, 0.05, n),
                                      strict=True)]


@pytest.mark.parametrize(("make", "batch_cls"), [
    (lambda: _ntsm_laws(40, "differentiator"), NtsmLaw),
    (lambda: _ntsm_laws(40, "true"), NtsmLaw),
    (lambda: _pid_laws(40), PidLaw),
], ids=["ntsm_differentiator", "ntsm_true_velocity", "pid"])
def test_ntsm_and_pid_array_forms_are_the_float_forms_bit_for_bit(make, batch_cls):
    want, got = _law_runs(make(), batch_cls(make()), 300, 6)
    assert got == want
    limit = make()[0].u_max_v
    assert any(abs(u) == limit for row in got for u in row)  # the limit reached too


@pytest.mark.parametrize(("law", "line", "gain", "make", "batch_cls"), [
    (equations.NTSM, "beta1 *", "2.0 * beta1 *",
     lambda scale, cls=NtsmSta: _ntsm_laws(20, "differentiator", scale, cls), NtsmLaw),
    (equations.PID, "kp * e", "2.0 * kp * e",
     lambda scale, cls=Pid: _pid_laws(20, scale, cls), PidLaw),
], ids=["ntsm", "pid"])
def test_one_edit_changes_the_scalar_ntsm_and_pid_and_their_batch_twins(
        law, line, gain, make, batch_cls):
    # The edit: one gain doubled in the template only; the same law as that gain doubled
    # in the constructor, exactly ((2.0 * g) * x is the product the doubled gain gives).
    edited = dataclasses.replace(law, template=law.template.replace(line, gain))
    assert edited.template != law.template
    cls = type(make(1.0)[0])
    edited_cls = type("Edited", (cls,), {"__slots__": (), "step": equations.scalar(edited)})

    want, _ = _law_runs(make(2.0), batch_cls(make(2.0)), 200, 9)
    got_scalar, _ = _law_runs(make(1.0, edited_cls), batch_cls(make(1.0)), 200, 9)
    assert got_scalar == want
    batch = batch_cls(make(1.0))
    batch._step = equations.batch(edited)
    _, got_batch = _law_runs(make(1.0), batch, 200, 9)
    assert got_batch == want
    assert _law_runs(make(1.0), batch_cls(make(1.0)), 200, 9)[0] != want
