"""Control laws of the paper (Eq. 38, 40-44) and a PID baseline, and their factory.

Every law: constructor (gains, ``dt_s``, ``u_max_v``), ``reset()``,
``step(reference_m, position_m, velocity_mps=nan, periods=1) -> volts`` (limited to +-u_max_v;
``periods``: the sample periods since the previous step, which the loop passes as missed + 1
after a stall, and each law integrates over, docs/fidelity.md), plain-float
attributes ``s``, ``velocity_est_mps``, ``rho_hat`` (NaN where a law has none), and two
plain-float inputs the loop sets every cycle (attribute stores: no call, no allocation):

- ``reference_rate_mps`` before ``step``: the reference's own derivative (NTSM's e' = x' -
  x_ref', Eq. 43);
- ``u_applied_v`` after the write: the command the valve was given this cycle (after the
  supervisor's ramp, clamp and slew, 0 V while held or in a dry run), the disturbance
  observer's known input in the next cycle (Eq. 41).  ``step`` leaves its own command
  there, for a law stepped without a loop.

``u_max_v`` is the one command limit the runner resolves (the smallest of
``safety.u_max_v`` and the valve driver's ``limit_v``), so the anti-windup knows the limit the
valve really has.

``make_controller(cfg, dt_s, u_max_v)`` builds one from the resolved ``[controller]`` section::

    [controller]
    kind = "sta_do"        # "sta" | "sta_do" | "ntsm" | "pid"
    preset = "simulation"  # gains of Section 6, or "experiment" (Section 8)
    [controller.sta]       # k1, k2 (None -> preset), discretization, anti_windup
    [controller.do]        # form = "practical" | "paper", b0, w_q_rad_s
    [controller.differentiator]  # L, lambda, alpha (None -> from L), discretization
    [controller.ntsm]      # k3, k4, beta1 (None -> preset), velocity = "differentiator" | "true"
    [controller.pid]       # kp, ki, kd, tf_s

``[controller.sta]`` discretization/anti_windup apply to the STA core of "sta", "sta_do" and
"ntsm"; k1/k2 are used by "sta" and "sta_do", k3/k4/beta1 by "ntsm".

Default differentiator bound L = 1 m/s^2 (``L_DEFAULT``), a bound on the load acceleration
|x_l''| in the closed loop: on the plant (amplifier front end, paper's scenario) the peak is
0.12 m/s^2 with STA and 0.53 m/s^2 with NTSM (which commands up to 3.2 V), measured with
scipy's solve_ivp on the plant's ODE; tests/control/test_differentiator_on_plant.py checks
L_DEFAULT covers them 1.5x over.  Within that, L is kept low
because the differentiator's noise error grows as sqrt(L * noise) (tests: <= 4 sqrt(L eta)):
with a 1 um quantised encoder the velocity estimate is good to ~1e-3 m/s.  The physical
bound A_a p_s / m_l ~ 380 m/s^2 holds only against the stops and would make the estimate
~20x noisier.
"""

from __future__ import annotations

import copy
from typing import Any

from ehss_rt.control.differentiator import L_DEFAULT, LevantDifferentiator
from ehss_rt.control.ntsm import NtsmSta
from ehss_rt.control.pid import KD_DEFAULT, KI_DEFAULT, KP_DEFAULT, TF_DEFAULT_S, Pid
from ehss_rt.control.sta import SuperTwisting
from ehss_rt.control.sta_do import B0_DEFAULT, W_Q_DEFAULT_RAD_S, StaDo

__all__ = [
    "CONTROLLER_DEFAULTS",
    "KINDS",
    "PRESETS",
    "Controller",
    "LevantDifferentiator",
    "NtsmSta",
    "Pid",
    "StaDo",
    "SuperTwisting",
    "make_controller",
]

KINDS = ("sta", "sta_do", "ntsm", "pid")

#: Gains of the paper: Section 6 (simulation) and Section 8 (experiment).
PRESETS: dict[str, dict[str, float]] = {
    "simulation": {"k1": 4.7, "k2": 0.01, "k3": 10.0, "k4": 0.008, "beta1": 1.0},
    "experiment": {"k1": 2.5, "k2": 0.04, "k3": 4.7, "k4": 0.056, "beta1": 1.0},
}

#: Nested defaults of the ``[controller]`` section; None = taken from the preset / from L.
CONTROLLER_DEFAULTS: dict[str, Any] = {
    "kind": "sta_do",
    "preset": "simulation",
    "sta": {"k1": None, "k2": None, "discretization": "euler", "anti_windup": True},
    # b0 None: identified from the configured plant model at start-up (ehss_rt.runner), or
    # B0_DEFAULT when the law is built on its own. On the rig, set it from an open-loop test.
    "do": {"form": "practical", "b0": None, "w_q_rad_s": W_Q_DEFAULT_RAD_S},
    "differentiator": {"L": L_DEFAULT, "lambda": None, "alpha": None, "discretization": "euler"},
    "ntsm": {"k3": None, "k4": None, "beta1": None, "velocity": "differentiator"},
    "pid": {"kp": KP_DEFAULT, "ki": KI_DEFAULT, "kd": KD_DEFAULT, "tf_s": TF_DEFAULT_S},
}

Controller = SuperTwisting | StaDo | NtsmSta | Pid


def _merge(cfg: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(CONTROLLER_DEFAULTS)
    for key, val in cfg.items():
        if key not in out:
            raise ValueError(f"unknown key controller.{key}")
        if isinstance(out[key], dict):
            if val is None:
                continue
            if not isinstance(val, dict):
                raise ValueError(f"controller.{key} must be a table, got {type(val).__name__}")
            for sub, subval in val.items():
                if sub not in out[key]:
                    raise ValueError(f"unknown key controller.{key}.{sub}")
                if subval is not None:
                    out[key][sub] = subval
        elif val is not None:
            out[key] = val
    return out


def make_controller(cfg: dict[str, Any], dt_s: float, u_max_v: float = 10.0) -> Controller:
    """Build the controller described by the resolved ``[controller]`` config section."""
    c = _merge(cfg)
    kind = c["kind"]
    if kind not in KINDS:
        raise ValueError(f"controller.kind must be one of {KINDS}, got {kind!r}")
    if c["preset"] not in PRESETS:
        raise ValueError(f"controller.preset must be one of {tuple(PRESETS)}, got {c['preset']!r}")
    preset = PRESETS[c["preset"]]
    sta = c["sta"]
    disc = sta["discretization"]
    aw = bool(sta["anti_windup"])

    def gain(section: str, name: str) -> float:
        val = c[section][name]
        return float(preset[name] if val is None else val)

    if kind == "pid":
        p = c["pid"]
        return Pid(float(p["kp"]), float(p["ki"]), float(p["kd"]), float(p["tf_s"]), dt_s, u_max_v)
    if kind == "sta":
        return SuperTwisting(gain("sta", "k1"), gain("sta", "k2"), dt_s, u_max_v, disc, aw)
    d = c["differentiator"]
    diff = LevantDifferentiator(
        float(d["L"]),
        dt_s,
        None if d["lambda"] is None else float(d["lambda"]),
        None if d["alpha"] is None else float(d["alpha"]),
        d["discretization"],
    )
    if kind == "sta_do":
        do = c["do"]
        return StaDo(
            gain("sta", "k1"),
            gain("sta", "k2"),
            dt_s,
            u_max_v,
            form=do["form"],
            b0=B0_DEFAULT if do["b0"] is None else float(do["b0"]),
            w_q_rad_s=float(do["w_q_rad_s"]),
            differentiator=diff,
            discretization=disc,
            anti_windup=aw,
        )
    n = c["ntsm"]
    return NtsmSta(
        gain("ntsm", "k3"),
        gain("ntsm", "k4"),
        gain("ntsm", "beta1"),
        dt_s,
        u_max_v,
        velocity=n["velocity"],
        differentiator=diff,
        discretization=disc,
        anti_windup=aw,
    )
