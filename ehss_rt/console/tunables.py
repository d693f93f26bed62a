"""The parameters that may change while the loop runs: name, unit, range, and how to apply.

The set depends on the run: the law's gains (``controller.<law>.*``), the reference's shape
(``reference.*``) and the supervisor's limits (``safety.*``, which may only be tightened
while live). Names are the config's dotted keys, so a saved set is a config ``ehss-rt run``
reads. Units and ranges come from the config schema where it gives them; the gains, which
the schema only bounds below (>= 0), get a live-tuning window here, wide enough for any
sensible gain and narrow enough that a typo (4.7 -> 47000) is refused.

Bumpless (what a change does to the law's state; nothing is reset):

- STA k1, k2 (and NTSM k3, k4): the integrator v is kept; u moves by the k1 term's change only.
- STA+DO b0: the filtered estimate is rescaled so the compensation voltage is continuous;
  w_q: the filter state is kept, only its time constant changes.
- NTSM beta1: moves the surface s2 (Eq. 43), so the STA term sees a new s2 at once.
- differentiator L: the state is kept; lambda and alpha follow L (1.5 sqrt(L), 1.1 L).
- PID ki: the integral is rescaled so ki * integral is continuous; kp, kd: their own term
  moves at once (a proportional term has no state to absorb a change).
- reference: a new amplitude is a new step target from the same base; a sine's new
  frequency keeps its phase continuous.

The loop is the judge (:mod:`ehss_rt.core.mailbox`): each binding carries its tighten-only
direction, checked against the value the loop uses when it applies the change, and
:func:`make_judge` gives it the rules across values: the position limits stay in order, and
every level the reference will visit (base + offset + amplitude, a sine's both peaks, a
ramp's end, a profile's extremes) lies inside them. :func:`check_changes` is the console's
courtesy check of the same rules, so that most refusals need no round trip to the loop.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from ehss_rt.config import REFERENCE, SAFETY
from ehss_rt.core.mailbox import (
    APPLIED,
    REFUSED_LIMITS,
    REFUSED_NO_BASE,
    REFUSED_TARGET,
    Binding,
    Judge,
)

# tighten: "down" = may only decrease while live, "up" = may only increase.


@dataclass(frozen=True)
class Tunable:
    name: str
    unit: str
    min: float
    max: float
    doc: str
    tighten: str = ""  # "", "down" or "up"
    min_exclusive: bool = False

    def describe(self, value: float) -> dict[str, Any]:
        d = asdict(self)
        d["type"] = "float"
        d["value"] = value
        return d


def _gain(name: str, unit: str, hi: float, doc: str, lo: float = 0.0,
          exclusive: bool = False) -> Tunable:
    return Tunable(name, unit, lo, hi, doc, min_exclusive=exclusive)


def _ref(key: str, lo: float, hi: float, doc: str = "") -> Tunable:
    spec = REFERENCE[key]
    return Tunable(f"reference.{key}", spec.unit, lo, hi, doc or spec.doc)


def declared(cfg: dict[str, Any], resolved: dict[str, Any]) -> list[Tunable]:
    """The tunables of this run, in display order. ``resolved`` is the controller section
    with b0 filled in (the runner identifies it when the config leaves it out)."""
    kind = resolved["kind"]
    out: list[Tunable] = []
    if kind in ("sta", "sta_do"):
        out += [_gain("controller.sta.k1", "V/m^0.5", 100.0, "STA proportional gain (Eq. 38)"),
                _gain("controller.sta.k2", "V/s", 100.0, "STA integral gain (Eq. 38)")]
    if kind == "sta_do":
        out += [_gain("controller.do.b0", "m/s/V", 1.0, "observer's nominal input gain",
                      lo=1e-5, exclusive=True),
                _gain("controller.do.w_q_rad_s", "rad/s", 100.0, "observer's low-pass",
                      lo=1e-3, exclusive=True)]
    if kind == "ntsm":
        out += [_gain("controller.ntsm.k3", "V/m^0.5", 100.0, "NTSM-STA gain (Eq. 44)"),
                _gain("controller.ntsm.k4", "V/s", 100.0, "NTSM-STA integral gain (Eq. 44)"),
                _gain("controller.ntsm.beta1", "s^(5/3)/m^(2/3)", 100.0,
                      "surface weight (Eq. 43)")]
    d = resolved.get("differentiator") or {}
    if kind in ("sta_do", "ntsm") and d.get("lambda") is None and d.get("alpha") is None:
        out.append(_gain("controller.differentiator.L", "m/s^2", 1000.0,
                         "differentiator bound (Eq. 40)", lo=1e-6, exclusive=True))
    if kind == "pid":
        out += [_gain("controller.pid.kp", "V/m", 10000.0, "proportional gain"),
                _gain("controller.pid.ki", "V/(m s)", 10000.0, "integral gain"),
                _gain("controller.pid.kd", "V s/m", 1000.0, "derivative gain"),
                _gain("controller.pid.tf_s", "s", 1.0, "derivative filter", lo=1e-5,
                      exclusive=True)]
    ref_kind = cfg["reference"]["kind"]
    stroke = SAFETY["position_max_m"].max or 0.3
    if ref_kind in ("step", "pulse", "sine"):
        out.append(_ref("amplitude_m", -stroke, stroke,
                        "step target (from the base), pulse / sine amplitude"))
    if ref_kind == "ramp":
        out.append(_ref("amplitude_m", 0.0, stroke, "ramp travel (a bound on |travel|)"))
    out.append(_ref("offset_m", -stroke, stroke))
    if ref_kind == "sine":
        out.append(Tunable("reference.frequency_hz", "Hz", 1e-3, 50.0,
                           "sine frequency (saved as period_s)", min_exclusive=False))
    if ref_kind == "ramp":
        out.append(_ref("rate_mps", -1.0, 1.0))
    s = cfg["safety"]
    out += [
        Tunable("safety.u_max_v", "V", 0.0, s["u_max_v"], SAFETY["u_max_v"].doc, "down", True),
        Tunable("safety.position_min_m", "m", s["position_min_m"], SAFETY["position_max_m"].max
                or 0.3, SAFETY["position_min_m"].doc, "up"),
        Tunable("safety.position_max_m", "m", 0.0, s["position_max_m"],
                SAFETY["position_max_m"].doc, "down"),
    ]
    if s["velocity_max_mps"] > 0.0:  # 0 = off: switching a limit on live is not offered
        out.append(Tunable("safety.velocity_max_mps", "m/s", 0.0, s["velocity_max_mps"],
                           SAFETY["velocity_max_mps"].doc, "down", True))
    return out


class ChangeError(ValueError):
    """A change refused before it reaches the loop; the message says why, naming the key."""


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ChangeError(f"{name}: expected a number, got {type(value).__name__} {value!r:.40}")
    try:
        x = float(value)
    except OverflowError:
        raise ChangeError(f"{name}: {str(value)[:20]}... is too large") from None
    if not math.isfinite(x):
        raise ChangeError(f"{name}: {value!r} is not a finite number")
    return x


def check_changes(changes: Any, tunables: dict[str, Tunable], live: dict[str, float],
                  position_m: float | None = None, max_entries: int = 32) -> dict[str, float]:
    """Validate a change request (all or nothing); returns the clean values.

    ``live`` holds the current values; the limits may only tighten relative to them, and a
    new limit must keep the current ``position_m`` inside."""
    if not isinstance(changes, dict):
        raise ChangeError("expected a JSON object {\"name\": value, ...}")
    if not changes:
        raise ChangeError("no values given")
    if len(changes) > max_entries:
        raise ChangeError(f"at most {max_entries} values per change")
    clean: dict[str, float] = {}
    for name, value in changes.items():
        spec = tunables.get(name)
        if spec is None:
            raise ChangeError(f"unknown parameter {str(name)[:60]!r} (tunable: "
                              f"{', '.join(tunables)})")
        x = _number(name, value)
        unit = f" {spec.unit}" if spec.unit else ""
        if x < spec.min or (spec.min_exclusive and x == spec.min):
            op = ">" if spec.min_exclusive else ">="
            why = " (limits may only be tightened while live)" if spec.tighten == "up" else ""
            raise ChangeError(f"{name}: {x!r} out of range: must be {op} {spec.min}{unit}{why}")
        if x > spec.max:
            why = " (limits may only be tightened while live)" if spec.tighten == "down" else ""
            raise ChangeError(f"{name}: {x!r} out of range: must be <= {spec.max}{unit}{why}")
        old = live.get(name)
        if old is not None and ((spec.tighten == "down" and x > old)
                                or (spec.tighten == "up" and x < old)):
            way = "raised" if spec.tighten == "down" else "lowered"
            raise ChangeError(f"{name}: {x!r} would loosen the limit ({old!r}{unit}); limits "
                              f"may only be tightened while live, not {way}")
        clean[name] = x
    lo = clean.get("safety.position_min_m", live.get("safety.position_min_m"))
    hi = clean.get("safety.position_max_m", live.get("safety.position_max_m"))
    if lo is not None and hi is not None and lo >= hi:
        raise ChangeError(f"safety.position_min_m ({lo}) must stay below safety.position_max_m"
                          f" ({hi})")
    if position_m is not None and math.isfinite(position_m) and lo is not None and (
            hi is not None) and not lo < position_m < hi and (
            "safety.position_min_m" in clean or "safety.position_max_m" in clean):
        raise ChangeError(f"position limits [{lo}, {hi}] m would not contain the load "
                          f"(at {position_m:.4f} m): that would trip at once")
    return clean


def bind(tunables: list[Tunable], controller: Any, reference: Any, supervisor: Any,
         loop: Any) -> list[Binding]:
    """Getters and setters on the live objects, for the loop's end of the mailbox. Each setter
    runs at a cycle boundary, between two control steps."""
    out = []
    for t in tunables:
        get, put = _accessors(t.name, controller, reference, supervisor, loop)
        out.append(Binding(t.name, t.min, t.max, get, put, _TIGHTEN[t.tighten],
                           t.min_exclusive))
    return out


_TIGHTEN = {"": 0, "down": -1, "up": 1}
_OK = (APPLIED, 0, 0.0, 0.0)


def reference_span(reference: Any, base_m: float, offset_m: float, amplitude_m: float,
                   rate_mps: float) -> tuple[float, float]:
    """The lowest and highest level ``reference`` will visit with these values (a ramp's
    ``amplitude_m`` is the bound on its travel, in the direction of ``rate_mps``)."""
    level = base_m + offset_m
    kind = type(reference).__name__
    if kind == "Sine":
        return level - abs(amplitude_m), level + abs(amplitude_m)
    if kind == "Ramp":
        end = level + math.copysign(amplitude_m, rate_mps) if rate_mps else level
        return min(level, end), max(level, end)
    if kind == "Profile":
        return level + min(reference.positions_m), level + max(reference.positions_m)
    return min(level, level + amplitude_m), max(level, level + amplitude_m)  # step, pulse


def make_judge(tunables: list[Tunable], reference: Any, loop: Any) -> tuple[Judge, int]:
    """The rules across values that the loop checks when it applies a change (after each
    value's range and tighten-only direction): the position limits stay in order, and the
    reference's levels stay inside them. Returns the judge and the bit mask of the tunables
    whose change it needs to see (the others, the gains, cannot break these rules).
    Before the valve is enabled a relative reference has no base yet (it becomes the
    position at enable, anywhere inside the limits): no level can be checked, so a change
    of the reference or of the position limits is refused until then (the gains are not
    concerned). A change judged in the cycle of the enable is refused too: the base is set
    at that cycle's end."""
    at = {t.name: j for j, t in enumerate(tunables)}
    lo_j, hi_j = at["safety.position_min_m"], at["safety.position_max_m"]
    offset_j = at["reference.offset_m"]
    amplitude_j = at.get("reference.amplitude_m", -1)
    rate_j = at.get("reference.rate_mps", -1)
    watched = 0
    for name, j in at.items():
        if name.startswith("reference.") or name in ("safety.position_min_m",
                                                     "safety.position_max_m"):
            watched |= 1 << j

    def judge(proposed: list[float], touched: int) -> tuple[int, int, float, float]:
        lo, hi = proposed[lo_j], proposed[hi_j]
        if not lo < hi:
            return REFUSED_LIMITS, lo_j, lo, hi
        base = reference.base_m
        if not math.isfinite(base):
            if loop.relative_reference:
                bits = touched & watched
                first = (bits & -bits).bit_length() - 1  # the first watched tunable changed
                return REFUSED_NO_BASE, first, proposed[first], math.nan
            base = 0.0  # what the enable will set
        low, high = reference_span(
            reference, base, proposed[offset_j],
            proposed[amplitude_j] if amplitude_j >= 0 else 0.0,
            proposed[rate_j] if rate_j >= 0 else getattr(reference, "slope_mps", 0.0))
        if high > hi:
            return REFUSED_TARGET, hi_j, high, hi
        if low < lo:
            return REFUSED_TARGET, lo_j, low, lo
        return _OK

    return judge, watched


def _accessors(name: str, ctrl: Any, ref: Any, sup: Any, loop: Any) -> tuple[Any, Any]:
    section, _, key = name.partition(".")
    if section == "controller":
        part, _, gain = key.partition(".")
        if part == "differentiator":
            return (lambda: ctrl.diff.L), (lambda v, t: ctrl.diff.set_bound(v))
        if part == "sta" and hasattr(ctrl, "sta"):  # STA+DO: the STA core holds k1, k2
            return (lambda: getattr(ctrl.sta, gain)), (lambda v, t: ctrl.set_gains(**{gain: v}))
        if part == "ntsm" and gain in ("k3", "k4"):
            core = {"k3": "k1", "k4": "k2"}[gain]
            return (lambda: getattr(ctrl.sta, core)), (lambda v, t: ctrl.set_gains(**{gain: v}))
        return (lambda: getattr(ctrl, gain)), (lambda v, t: ctrl.set_gains(**{gain: v}))
    if section == "reference":
        if key == "frequency_hz":
            return (lambda: ref.omega / (2.0 * math.pi)), (
                lambda v, t: _sine_frequency(ref, t - loop.t_enable_s, v))
        attr = _REFERENCE_ATTRS.get((type(ref).__name__, key), key)
        return (lambda: getattr(ref, attr)), (lambda v, t: setattr(ref, attr, v))
    if key == "u_max_v":
        return (lambda: sup.u_max), (lambda v, t: _tighten_command_limit(ctrl, sup, v))
    attr = {"position_min_m": "pos_min", "position_max_m": "pos_max",
            "velocity_max_mps": "vel_max"}[key]
    return (lambda: getattr(sup, attr)), (lambda v, t: setattr(sup, attr, v))


def _tighten_command_limit(ctrl: Any, sup: Any, volts: float) -> None:
    """One command limit, live too: the supervisor's clamp and the u_max of the law's
    anti-windup (and of the STA core inside STA+DO / NTSM) move together, so the law never
    integrates against a limit the valve no longer gets. Only tightening is allowed live."""
    sup.u_max = volts
    for law in (ctrl, getattr(ctrl, "sta", None)):
        if law is not None and getattr(law, "u_max_v", volts) > volts:
            law.u_max_v = volts


# Where a reference keeps a config key under another name (a ramp's travel is a bound).
_REFERENCE_ATTRS = {("Ramp", "rate_mps"): "slope_mps", ("Ramp", "amplitude_m"): "limit_m"}


def _sine_frequency(ref: Any, tau: float, hz: float) -> None:
    """A new frequency with the phase kept: omega_old (tau - start_old) = omega_new (tau -
    start_new) at the reference's own time tau of this cycle."""
    omega = 2.0 * math.pi * hz
    if tau > ref.start_s:
        ref.start_s = tau - ref.omega * (tau - ref.start_s) / omega
    ref.omega = omega
