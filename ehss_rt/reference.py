"""Reference generators: position set-point as a function of time since the valve was enabled.

``at(t_s)`` is called once per cycle: plain float arithmetic, no allocation. ``base_m`` is the
position measured at enable when ``reference.relative`` is true (the paper's 0.1 m step is
taken from where the load rests), else 0; before enable it is NaN, so the recording shows no
reference (and no error) while the valve is still held.

``at(t_s)`` also leaves the reference's own time derivative in ``rate_mps`` (plain float), for
the laws whose sliding variable holds the error's derivative (NTSM, Eq. 43: e' = x' - x_ref'):

- step and pulse: 0. The jump itself is an impulse no sample can hold; the error carries it.
- ramp: the rate while it travels, 0 before its start and after its travel.
- sine: A w cos(w tau) from its start, 0 before.
- CSV profile: a third column ``velocity_m_per_s`` when the file has one (linearly
  interpolated); otherwise the slope of the segment the time is in, the exact derivative of
  the piecewise-linear profile being tracked (0 outside the profile, where it is held).
"""

from __future__ import annotations

import bisect
import csv
import math
from pathlib import Path
from typing import Any

from ehss_rt.config import ConfigError
from ehss_rt.resources import config_path


class Reference:
    def __init__(self, offset_m: float, start_s: float) -> None:
        self.base_m = float("nan")  # no reference until the valve is enabled
        self.offset_m = offset_m
        self.start_s = start_s
        self.rate_mps = 0.0  # d(reference)/dt at the last at(), m/s

    def at(self, t_s: float) -> float:
        raise NotImplementedError


class Step(Reference):
    def __init__(self, amplitude_m: float, offset_m: float, start_s: float) -> None:
        super().__init__(offset_m, start_s)
        self.amplitude_m = amplitude_m

    def at(self, t_s: float) -> float:
        if t_s >= self.start_s:
            return self.base_m + self.offset_m + self.amplitude_m
        return self.base_m + self.offset_m


class Pulse(Reference):
    """A pulse train (Section 3 of the paper: period 10 s, width 20 %)."""

    def __init__(self, amplitude_m: float, period_s: float, width_pct: float, offset_m: float,
                 start_s: float) -> None:
        super().__init__(offset_m, start_s)
        self.amplitude_m = amplitude_m
        self.period_s = period_s
        self.on_s = period_s * width_pct / 100.0

    def at(self, t_s: float) -> float:
        level = self.base_m + self.offset_m
        if t_s >= self.start_s and (t_s - self.start_s) % self.period_s < self.on_s:
            return level + self.amplitude_m
        return level


class Ramp(Reference):
    def __init__(self, rate_mps: float, amplitude_m: float, offset_m: float,
                 start_s: float) -> None:
        super().__init__(offset_m, start_s)
        self.slope_mps = rate_mps
        self.limit_m = abs(amplitude_m)  # the ramp stops after travelling this far

    def at(self, t_s: float) -> float:
        travel = 0.0 if t_s < self.start_s else (t_s - self.start_s) * self.slope_mps
        limit = self.limit_m
        if travel >= limit:
            travel = limit
            self.rate_mps = 0.0
        elif travel <= -limit:
            travel = -limit
            self.rate_mps = 0.0
        else:
            self.rate_mps = self.slope_mps if t_s >= self.start_s else 0.0
        return self.base_m + self.offset_m + travel


class Sine(Reference):
    def __init__(self, amplitude_m: float, period_s: float, offset_m: float,
                 start_s: float) -> None:
        super().__init__(offset_m, start_s)
        self.amplitude_m = amplitude_m
        self.omega = 2.0 * math.pi / period_s

    def at(self, t_s: float) -> float:
        if t_s < self.start_s:
            self.rate_mps = 0.0
            return self.base_m + self.offset_m
        phase = self.omega * (t_s - self.start_s)
        self.rate_mps = self.amplitude_m * self.omega * math.cos(phase)
        return self.base_m + self.offset_m + self.amplitude_m * math.sin(phase)


class Profile(Reference):
    """A CSV profile (columns t_s, position_m[, velocity_m_per_s]), linearly interpolated,
    held at its ends. Without a velocity column the derivative is the segment's slope."""

    def __init__(self, times_s: list[float], positions_m: list[float], offset_m: float,
                 start_s: float, velocities_mps: list[float] | None = None) -> None:
        super().__init__(offset_m, start_s)
        self.times_s = times_s
        self.positions_m = positions_m
        self.velocities_mps = velocities_mps
        self._i = 0  # the cycle's time only moves forward: start the search where it was

    def at(self, t_s: float) -> float:
        ts = self.times_s
        xs = self.positions_m
        tau = t_s - self.start_s
        base = self.base_m + self.offset_m
        if tau <= ts[0]:
            self.rate_mps = 0.0
            return base + xs[0]
        if tau >= ts[-1]:
            self.rate_mps = 0.0
            return base + xs[-1]
        i = self._i
        if not ts[i] <= tau < ts[i + 1]:
            i = bisect.bisect_right(ts, tau) - 1
            self._i = i
        span = ts[i + 1] - ts[i]
        frac = (tau - ts[i]) / span
        vs = self.velocities_mps
        if vs is None:
            self.rate_mps = (xs[i + 1] - xs[i]) / span
        else:
            self.rate_mps = vs[i] + frac * (vs[i + 1] - vs[i])
        return base + xs[i] + frac * (xs[i + 1] - xs[i])


def read_profile(name: str, base_dir: str = "") -> tuple[list[float], list[float]]:
    """The profile's times and positions (see :func:`read_profile_columns`)."""
    times, values, _ = read_profile_columns(name, base_dir)
    return times, values


def read_profile_columns(name: str, base_dir: str = ""
                         ) -> tuple[list[float], list[float], list[float] | None]:
    """Times, positions and, if every row has a third column, velocities of a CSV profile."""
    try:
        path: Path = config_path(name, Path(base_dir) if base_dir else None)
    except FileNotFoundError:
        raise ConfigError(f"reference.file: not found: {name}") from None
    times: list[float] = []
    values: list[float] = []
    rates: list[float] = []
    with open(path, newline="") as fh:
        for lineno, row in enumerate(csv.reader(fh), 1):
            if not row or row[0].lstrip().startswith("#"):
                continue
            try:
                t, x = float(row[0]), float(row[1])
                v = float(row[2]) if len(row) > 2 and row[2].strip() else None
            except (ValueError, IndexError):
                if lineno == 1:
                    continue  # header
                raise ConfigError(f"reference.file: {path}:{lineno}: expected t_s, position_m"
                                  "[, velocity_m_per_s]") from None
            if times and t <= times[-1]:
                raise ConfigError(f"reference.file: {path}:{lineno}: time must increase")
            if v is not None and not math.isfinite(v):
                raise ConfigError(f"reference.file: {path}:{lineno}: velocity is not finite")
            if (v is None) != (len(rates) < len(times)) and times:
                raise ConfigError(f"reference.file: {path}:{lineno}: give the velocity column "
                                  "on every row or on none")
            times.append(t)
            values.append(x)
            if v is not None:
                rates.append(v)
    if len(times) < 2:
        raise ConfigError(f"reference.file: {path}: needs at least two rows")
    return times, values, (rates if rates else None)


def make_reference(ref: dict[str, Any], base_dir: str = "") -> Reference:
    kind = ref["kind"]
    if kind == "step":
        return Step(ref["amplitude_m"], ref["offset_m"], ref["start_s"])
    if kind == "pulse":
        return Pulse(ref["amplitude_m"], ref["period_s"], ref["width_pct"], ref["offset_m"],
                     ref["start_s"])
    if kind == "ramp":
        return Ramp(ref["rate_mps"], ref["amplitude_m"], ref["offset_m"], ref["start_s"])
    if kind == "sine":
        return Sine(ref["amplitude_m"], ref["period_s"], ref["offset_m"], ref["start_s"])
    times, values, rates = read_profile_columns(ref["file"], base_dir)
    return Profile(times, values, ref["offset_m"], ref["start_s"], rates)
