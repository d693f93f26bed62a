"""The plant file's optional Coulomb friction f_c and valve dead band u_db (not the paper's
model): each checked against what it means physically, written out here, not against the
plant's own constants."""

from __future__ import annotations

from dataclasses import replace

import pytest

from ehss_rt.plant import FullPlant
from ehss_rt.plant.params import load_params, params_from_mapping

P = load_params()


def _steady_speed(params, u_v: float, seconds: float = 2.0) -> float:
    plant = FullPlant(params, initial_position_m=0.15, i_fs_a=params.i_fs, tau_s=params.tau)
    for _ in range(round(seconds * 1000)):
        plant.step(u_v, 1e-3)
    return plant.velocity_mps


def test_a_command_inside_the_dead_band_moves_nothing_and_beyond_it_less_the_band() -> None:
    band = replace(P, u_db=0.5)
    assert _steady_speed(band, 0.45) == 0.0 and _steady_speed(band, -0.45) == 0.0
    # beyond the band the valve sees u - 0.5 V: 2.5 V with the band is 2.0 V without it
    assert _steady_speed(band, 2.5) == pytest.approx(_steady_speed(P, 2.0), rel=1e-9)
    assert _steady_speed(band, -2.5) == pytest.approx(_steady_speed(P, -2.0), rel=1e-9)


def test_coulomb_friction_costs_the_force_f_c_while_moving() -> None:
    """At a steady speed v the load's force balance A_a p1 - A_b p2 = b_l v + f_c sgn(v): the
    same speed as without friction needs the pressure difference f_c more. Equivalently, at a
    given valve command friction lowers the speed; and a viscous friction raised by
    f_c / v (the same force at that speed) lowers it as much, to within the smoothing."""
    f_c = 150.0
    v0 = _steady_speed(P, 3.0)
    v_fric = _steady_speed(replace(P, f_c=f_c), 3.0)
    assert 0.0 < v_fric < v0
    smooth = v_fric / (abs(v_fric) + 0.005)  # the documented smoothing at that speed
    v_visc = _steady_speed(replace(P, b_l=P.b_l + f_c * smooth / v_fric), 3.0)
    assert v_fric == pytest.approx(v_visc, rel=2e-3)


def test_a_stiff_friction_shortens_the_substep_and_stays_accurate() -> None:
    """(The inline RK4 against derivatives() with f_c and u_db: tests/plant/test_plant_forms.py.)
    2 kN of friction smoothed over 5 mm/s is a mode at 4 000 1/s, beyond what RK4 at the
    default 0.25 ms resolves: the plant's own 1 kHz stepping must still follow an implicit
    (Radau) solution of the same right-hand side to well under a sensor step."""
    from scipy.integrate import solve_ivp

    params = replace(P, f_c=2000.0)
    plant = FullPlant(params, initial_position_m=0.15)
    y = plant.state()
    for u, n in ((5.0, 300), (0.0, 700)):
        sol = solve_ivp(lambda _t, s, u=u: plant.derivatives(tuple(s), u), (0.0, n * 1e-3), y,
                        method="Radau", rtol=1e-10, atol=1e-12)
        y = tuple(sol.y[:, -1])
        for _ in range(n):
            plant.step(u, 1e-3)
        assert plant.position_m == pytest.approx(y[5], abs=1e-6)
        assert plant.velocity_mps == pytest.approx(y[6], abs=1e-5)
    assert plant.position_m > 0.151  # it moved against the friction


def test_the_interval_model_refuses_them() -> None:
    from ehss_rt.plant import make_plant

    with pytest.raises(ValueError, match="interval model"):
        make_plant({"model": "interval", "params": {"u_db": 0.2}})


def test_the_keys_are_optional_and_checked() -> None:
    values = {k: v for k, v in P.as_dict().items() if k not in ("f_c", "u_db")}
    assert params_from_mapping(values).f_c == 0.0
    for bad in ({"f_c": -1.0}, {"f_c": P.p_s * P.A_a}, {"u_db": 10.0}, {"u_db": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            params_from_mapping({**values, **bad})
