"""The identification schedule: which open-loop tests, where they start, where they stop.

A schedule is a preset (``default``, ``paper``) or a TOML file::

    [identify]                 # all optional
    start_m = 0.15             # start position of every test (default: mid-stroke)
    band_m = [0.1, 0.2]        # the stop rule's band (default: the middle third of the stroke)
    lookahead_s = 0.2          # stop when the position this far ahead leaves the band
    rest_s = 0.4               # 0 V before the excitation (the fit starts at its end)
    coast_s = 0.6              # 0 V after it (recorded and fitted: the coast-down)
    return_u_max_v = 3.0       # closed-loop return to the start position: command limit
    return_gain = 20.0         # V/sqrt(m)

    [[test]]
    name = "step+2"
    kind = "step"              # step | pulse | pulse_train | prbs | multisine
    amplitude_v = 2.0          # signed for step and pulse; peak for prbs and multisine
    duration_s = 1.5           # hold (step), width (pulse), length (the others)
    use = "fit"                # or "holdout": predicted, not fitted
    # pulse_train: period_s, width_pct; prbs: bit_s, seed; multisine: f_lo_hz, f_hi_hz, n_sines
    # start_m = 0.12           # this test's own start position

Everything is checked before anything moves (ConfigError, one line): amplitudes within the
supervisor's clamp, start inside the band, the band inside the soft limits, and the travel the
configured plant model predicts, with the stop rule, inside the soft limits.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.control.open_loop import DONE, FAILED, OpenLoopTest
from ehss_rt.plant.full import FullPlant
from ehss_rt.plant.params import PlantParams
from ehss_rt.schema import ConfigError

KINDS = ("step", "pulse", "pulse_train", "prbs", "multisine")
USES = ("fit", "holdout")

_TEST_KEYS = {"name", "kind", "amplitude_v", "duration_s", "use", "period_s", "width_pct",
              "bit_s", "seed", "f_lo_hz", "f_hi_hz", "n_sines", "start_m"}
_SETTING_KEYS = {"start_m", "band_m", "lookahead_s", "rest_s", "coast_s", "return_u_max_v",
                 "return_gain", "settle_tol_m", "settle_s"}


@dataclass(frozen=True)
class TestSpec:
    __test__ = False  # not a pytest class

    name: str
    kind: str
    amplitude_v: float
    duration_s: float
    use: str = "fit"
    period_s: float = 10.0
    width_pct: float = 20.0
    bit_s: float = 0.04
    seed: int = 1
    f_lo_hz: float = 0.3
    f_hi_hz: float = 8.0
    n_sines: int = 6
    start_m: float | None = None

    def profile(self, dt_s: float) -> list[float]:
        """The command at every cycle of the excitation."""
        n = max(1, round(self.duration_s / dt_s))
        a = self.amplitude_v
        if self.kind in ("step", "pulse"):
            return [a] * n
        t = np.arange(n) * dt_s
        if self.kind == "pulse_train":
            phase = np.mod(t, self.period_s) / self.period_s
            return np.where(phase < self.width_pct / 100.0, a, 0.0).tolist()
        if self.kind == "prbs":
            bit = max(1, round(self.bit_s / dt_s))
            rng = np.random.default_rng(self.seed)
            bits = rng.integers(0, 2, size=n // bit + 1) * 2 - 1
            # balanced: as many + as - bits, so the load does not walk away
            half = len(bits) // 2
            bits[:half], bits[half:] = 1, -1
            rng.shuffle(bits)
            return (a * np.repeat(bits, bit)[:n]).astype(float).tolist()
        # multisine: log-spaced tones, Schroeder phases (low crest factor), scaled to the peak
        f = np.geomspace(self.f_lo_hz, self.f_hi_hz, self.n_sines)
        k = np.arange(1, self.n_sines + 1)
        phases = -math.pi * k * (k - 1) / self.n_sines
        u = np.sin(2.0 * math.pi * np.outer(t, f) + phases).sum(axis=1)
        taper = np.minimum(1.0, np.minimum(t, t[-1] - t) / 0.1)  # 0.1 s in and out
        u = u * taper
        return (a * u / max(np.max(np.abs(u)), 1e-12)).tolist()


@dataclass(frozen=True)
class Schedule:
    name: str
    tests: tuple[TestSpec, ...]
    start_m: float
    band_m: tuple[float, float]
    lookahead_s: float = 0.2
    rest_s: float = 0.4
    coast_s: float = 0.6
    return_u_max_v: float = 3.0
    return_gain: float = 20.0
    settle_tol_m: float = 1.5e-3
    settle_s: float = 0.3

    def start_of(self, test: TestSpec) -> float:
        return self.start_m if test.start_m is None else test.start_m

    def law(self, test: TestSpec, dt_s: float, return_timeout_s: float = 30.0) -> OpenLoopTest:
        return OpenLoopTest(test.profile(dt_s), self.start_of(test), dt_s,
                            stop_lo_m=self.band_m[0], stop_hi_m=self.band_m[1],
                            return_gain=self.return_gain, return_u_max_v=self.return_u_max_v,
                            settle_tol_m=self.settle_tol_m, settle_s=self.settle_s,
                            rest_s=self.rest_s, coast_s=self.coast_s,
                            return_timeout_s=return_timeout_s, lookahead_s=self.lookahead_s)


def _default_tests() -> tuple[TestSpec, ...]:
    return (
        TestSpec("step+2", "step", 2.0, 1.5),
        TestSpec("step-2", "step", -2.0, 1.5),
        TestSpec("step+5", "step", 5.0, 1.0),
        TestSpec("step-5", "step", -5.0, 1.0),
        TestSpec("pulse+6", "pulse", 6.0, 0.1),
        TestSpec("pulse-6", "pulse", -6.0, 0.1),
        TestSpec("prbs", "prbs", 1.5, 3.0),
        TestSpec("step+3.5", "step", 3.5, 1.0, use="holdout"),
        TestSpec("multisine", "multisine", 2.0, 3.0, use="holdout"),
    )


def preset(name: str, stroke_m: float, safety: dict[str, Any]) -> Schedule:
    """``default``: both signs, several amplitudes, pulses, a PRBS, two held-out tests, all in
    the middle third of the stroke. ``paper``: Section 3's 5 V step and 5 V pulse train (10 s
    period, 20 % width), from near the low end, stopped before the soft limits."""
    if name == "default":
        return Schedule("default", _default_tests(), start_m=stroke_m / 2.0,
                        band_m=(stroke_m / 3.0, 2.0 * stroke_m / 3.0))
    if name == "paper":
        lo = safety["position_min_m"] + 0.02
        hi = safety["position_max_m"] - 0.02
        tests = (TestSpec("paper-step", "step", 5.0, 10.0),
                 TestSpec("paper-pulse", "pulse_train", 5.0, 20.0, period_s=10.0,
                          width_pct=20.0))
        return Schedule("paper", tests, start_m=lo + 0.02, band_m=(lo, hi))
    raise ConfigError(f"--schedule {name!r}: not a preset (default, paper) nor a file")


def _number(where: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{where}: must be > 0, got {value!r}")
    return float(value)


def load_schedule(spec: str, stroke_m: float, safety: dict[str, Any]) -> Schedule:
    """A preset name or a TOML file (see the module docstring)."""
    if spec in ("default", "paper"):
        return preset(spec, stroke_m, safety)
    path = Path(spec)
    if not path.is_file():
        raise ConfigError(f"--schedule {spec!r}: not a preset (default, paper) nor a file")
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    unknown = set(raw) - {"identify", "test"}
    if unknown:
        raise ConfigError(f"{path}: unknown table {sorted(unknown)[0]!r} (known: identify, test)")
    base = preset("default", stroke_m, safety)
    settings: dict[str, Any] = {}
    for key, value in raw.get("identify", {}).items():
        if key not in _SETTING_KEYS:
            raise ConfigError(f"{path}: unknown key 'identify.{key}'")
        if key == "band_m":
            if not (isinstance(value, list) and len(value) == 2):
                raise ConfigError(f"{path}: identify.band_m must be [low, high] in m")
            settings[key] = (_number(f"{path}: identify.band_m", value[0]),
                             _number(f"{path}: identify.band_m", value[1]))
        else:
            settings[key] = _number(f"{path}: identify.{key}", value,
                                    positive=key != "start_m")
    tests = []
    for i, t in enumerate(raw.get("test", [])):
        where = f"{path}: test {i + 1}"
        if not isinstance(t, dict):
            raise ConfigError(f"{where}: expected a table")
        for key in t:
            if key not in _TEST_KEYS:
                raise ConfigError(f"{where}: unknown key {key!r}")
        kind = t.get("kind")
        if kind not in KINDS:
            raise ConfigError(f"{where}: kind {kind!r} is not one of {', '.join(KINDS)}")
        use = t.get("use", "fit")
        if use not in USES:
            raise ConfigError(f"{where}: use {use!r} is not 'fit' or 'holdout'")
        kw: dict[str, Any] = {"name": str(t.get("name", f"{kind}-{i + 1}")), "kind": kind,
                              "use": use}
        kw["amplitude_v"] = _number(f"{where}: amplitude_v", t.get("amplitude_v"))
        kw["duration_s"] = _number(f"{where}: duration_s", t.get("duration_s"), positive=True)
        for key in ("period_s", "width_pct", "bit_s", "f_lo_hz", "f_hi_hz"):
            if key in t:
                kw[key] = _number(f"{where}: {key}", t[key], positive=True)
        for key in ("seed", "n_sines"):
            if key in t:
                if isinstance(t[key], bool) or not isinstance(t[key], int) or t[key] < 1:
                    raise ConfigError(f"{where}: {key} must be an integer >= 1")
                kw[key] = t[key]
        if "start_m" in t:
            kw["start_m"] = _number(f"{where}: start_m", t["start_m"])
        tests.append(TestSpec(**kw))
    if not tests:
        raise ConfigError(f"{path}: no [[test]] in the schedule")
    names = [t.name for t in tests]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: two tests share a name")
    return replace(base, name=str(path), tests=tuple(tests), **settings)


@dataclass
class Prediction:
    name: str
    start_m: float
    profile_s: float
    travel_uncut_m: float  # largest |x - start|: the whole profile and its coast, no stop rule
    leaves_band_uncut: bool
    stop_at_s: float | None  # when the stop rule would cut the excitation
    peak_m: tuple[float, float]  # lowest and highest position, with the stop rule
    duration_s: float  # excitation + coast, with the stop rule
    end_stop_uncut: bool = False  # without the stop rule the load would hit an end stop


def predict(schedule: Schedule, test: TestSpec, params: PlantParams, dt_s: float,
            front_end: str = "amplifier") -> Prediction:
    """Run the test's law against the plant model, from rest at its start position."""
    start = schedule.start_of(test)
    substeps = max(1, math.ceil(dt_s / 1e-3 - 1e-9))

    def plant() -> FullPlant:
        return FullPlant(params, front_end=front_end, substeps=substeps, nominal_dt_s=dt_s,
                         initial_position_m=min(max(start, 0.0), params.stroke),
                         i_fs_a=params.i_fs, tau_s=params.tau)

    profile = test.profile(dt_s)
    p = plant()
    lo_band, hi_band = schedule.band_m
    travel = 0.0
    leaves = stops = False
    for u in profile + [0.0] * max(1, round(schedule.coast_s / dt_s)):
        p.step(u, dt_s)
        travel = max(travel, abs(p.position_m - start))
        leaves = leaves or not lo_band <= p.position_m <= hi_band
        stops = stops or not 0.0 < p.position_m < params.stroke
    law = schedule.law(test, dt_s)
    p = plant()
    lo = hi = start
    k_excite = None
    limit = law.max_cycles()
    for k in range(limit):
        u = law.step(0.0, p.position_m, periods=1)  # a simulation: no period skipped
        if k_excite is None and law.excite_index >= 0:
            k_excite = k
        p.step(u, dt_s)
        lo, hi = min(lo, p.position_m), max(hi, p.position_m)
        if law.phase in (DONE, FAILED):
            break
    stop_at = law.stop_index * dt_s if law.stop_index >= 0 else None
    duration = (k - (k_excite or 0)) * dt_s
    return Prediction(test.name, start, len(profile) * dt_s, travel, leaves, stop_at,
                      (lo, hi), duration, stops)


def check_schedule(schedule: Schedule, params: PlantParams, dt_s: float, safety: dict[str, Any],
                   front_end: str = "amplifier") -> list[Prediction]:
    """Refuse (ConfigError) what cannot be run safely; the predictions of what can."""
    u_max = safety["u_max_v"]
    lo_lim, hi_lim = safety["position_min_m"], safety["position_max_m"]
    band_lo, band_hi = schedule.band_m
    if not band_lo < band_hi:
        raise ConfigError(f"schedule {schedule.name}: band_m [{band_lo}, {band_hi}] is empty")
    if band_lo < lo_lim or band_hi > hi_lim:
        raise ConfigError(f"schedule {schedule.name}: band_m [{band_lo}, {band_hi}] m leaves "
                          f"the soft limits [{lo_lim}, {hi_lim}] m")
    out = []
    for test in schedule.tests:
        start = schedule.start_of(test)
        if not band_lo < start < band_hi:
            raise ConfigError(f"test {test.name!r}: start {start} m is outside the band "
                              f"[{band_lo}, {band_hi}] m")
        if abs(test.amplitude_v) > u_max:
            raise ConfigError(f"test {test.name!r}: amplitude {test.amplitude_v} V beyond "
                              f"safety.u_max_v = {u_max} V")
        if abs(test.amplitude_v) == 0.0:
            raise ConfigError(f"test {test.name!r}: amplitude 0 V excites nothing")
        pred = predict(schedule, test, params, dt_s, front_end)
        if pred.peak_m[0] < lo_lim or pred.peak_m[1] > hi_lim:
            raise ConfigError(
                f"test {test.name!r} would leave the stroke: the model predicts "
                f"{pred.peak_m[0]:.4f}..{pred.peak_m[1]:.4f} m with the stop rule, beyond the "
                f"soft limits [{lo_lim}, {hi_lim}] m")
        out.append(pred)
    return out


def format_plan(schedule: Schedule, predictions: Sequence[Prediction]) -> str:
    by_name = {p.name: p for p in predictions}
    lines = [f"schedule {schedule.name}: {len(schedule.tests)} tests, start "
             f"{schedule.start_m:.3f} m, stop band [{schedule.band_m[0]:.3f}, "
             f"{schedule.band_m[1]:.3f}] m (lookahead {schedule.lookahead_s} s)",
             f"  {'test':<12} {'kind':<11} {'volts':>6} {'length':>7} {'use':<8} "
             f"{'uncut travel':>12} {'stop at':>8} {'range with stop rule':>22}"]
    for t in schedule.tests:
        p = by_name[t.name]
        stop = f"{p.stop_at_s:.2f} s" if p.stop_at_s is not None else "-"
        uncut = (">" if p.end_stop_uncut else "") + f"{p.travel_uncut_m * 1000:.1f} mm" + (
            "!" if p.leaves_band_uncut else "")
        lines.append(f"  {t.name:<12} {t.kind:<11} {t.amplitude_v:>6.2f} {t.duration_s:>5.2f} s "
                     f"{t.use:<8} {uncut:>12} {stop:>8} "
                     f"{p.peak_m[0]:>10.4f}..{p.peak_m[1]:.4f} m")
    lines.append("  (! : the whole profile would leave the band, the stop rule cuts it; > : it "
                 "would hit an end stop. Predicted with the configured plant model.)")
    return "\n".join(lines)
