"""An independent closed-loop reference: the plant's ODE by scipy's solve_ivp, sample by sample.

No Loop, no supervisor, no simulated driver, no RK4: the plant's right-hand side
(``derivatives``, which tests/plant checks against the equations) integrated by RK45 at a
tight tolerance over each sample interval, with the law's command held (zero-order hold)
and the run's start-up written out from the safety rules as documented:

- the valve is enabled at cycle ``gate_cycles - 1`` (the supervisor needs that many healthy
  samples); the reference is the position read there plus the step; the law is reset;
- from the next cycle the law is stepped and its command ramps in over ``ramp_cycles``
  (``safety.startup_ramp_s``), then is clamped to +-u_max;
- the input disturbance A sin(w t) is added while the valve is enabled, held over each
  sample like the command (the simulated plant's digital-to-analog hold);
- ``stall = (k, m)``: a loop stall as the loop meets it: after cycle k (counted from the first
  row) m periods pass with no cycle, so the law is not stepped and the valve holds cycle k's
  command, then the next step is told the m + 1 periods since the previous one (or 1, with
  ``tell_periods=False``: what the laws were told before they took the elapsed time).  The
  plant and the disturbance run on through the stall; the rows cover every period.  With
  ``stall_law=False`` only the valve stalls: the law is stepped every period on every
  sample and its commands are dropped, the best any law could do through that stall.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from ehss_rt.plant import make_plant

# Absolute tolerances per state: i, x_s, x_s', p1, p2, x_l, x_l' (full) / dp instead of p1, p2.
_ATOL_FULL = 1e-12 * np.array([1.0, 1e-3, 1e-2, 1e9, 1e9, 1.0, 1.0])
_ATOL_INTERVAL = 1e-12 * np.array([1.0, 1e-3, 1e-2, 1e9, 1.0, 1.0])


def closed_loop(plant_cfg: dict[str, Any], law: Any, seconds: float, *, dt_s: float = 1e-3,
                step_m: float = 0.1, gate_cycles: int = 10, ramp_cycles: int = 50,
                u_max_v: float = 10.0, disturbance_v: float = 0.1,
                disturbance_hz: float = 2.0, rtol: float = 1e-9,
                peak_acceleration: bool = False, stall: tuple[int, int] | None = None,
                tell_periods: bool = True, stall_law: bool = True,
                on_step: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Rows from the first cycle with a reference: t (from 0), x, v, u (applied), reference,
    the law's velocity estimate (NaN where it has none or was not stepped); with
    ``peak_acceleration`` also the largest |x_l''| at any solver node. ``on_step(row)`` is
    called after each step of the law (to read its state)."""
    plant = make_plant(plant_cfg)
    y = np.array(plant.state(), dtype=float)
    atol = _ATOL_FULL if y.size == 7 else _ATOL_INTERVAL
    ix, iv = y.size - 2, y.size - 1
    omega = 2.0 * math.pi * disturbance_hz
    enable = gate_cycles - 1
    reference = math.nan
    stall_from, stall_to = (-1, -1) if stall is None else (
        enable + 1 + stall[0] + 1, enable + 1 + stall[0] + stall[1])  # cycles with no step
    rows: list[tuple[float, float, float, float, float]] = []
    peak = 0.0
    u_applied = 0.0
    for k in range(round(seconds / dt_s)):
        x, v = float(y[ix]), float(y[iv])
        if k == enable:
            reference = x + step_m
            law.reset()
        elif stall_from <= k <= stall_to:  # no cycle: the valve holds its command
            est = math.nan
            if not stall_law:
                law.step(reference, x, v, 1)
                law.u_applied_v = u_applied
                est = getattr(law, "velocity_est_mps", math.nan)
            rows.append((k * dt_s, x, v, u_applied, est))
            if on_step is not None and not stall_law:
                on_step(len(rows) - 1)
        elif k > enable:
            told = k == stall_to + 1 and stall_law and tell_periods
            periods = stall_to - stall_from + 2 if told else 1
            u = law.step(reference, x, v, periods) * min(1.0, (k - enable) / ramp_cycles)
            u_applied = max(-u_max_v, min(u_max_v, u))
            law.u_applied_v = u_applied
            rows.append((k * dt_s, x, v, u_applied, getattr(law, "velocity_est_mps", math.nan)))
            if on_step is not None:
                on_step(len(rows) - 1)
        else:
            u_applied = 0.0
        u_in = u_applied + disturbance_v * math.sin(omega * k * dt_s) if k >= enable else 0.0

        def rhs(_t: float, s: np.ndarray, u_in: float = u_in) -> tuple[float, ...]:
            return plant.derivatives(tuple(s), u_in)

        sol = solve_ivp(rhs, (k * dt_s, (k + 1) * dt_s), y, method="RK45", rtol=rtol,
                        atol=atol)
        assert sol.success, sol.message
        if peak_acceleration:
            for j in range(sol.y.shape[1]):
                peak = max(peak, abs(rhs(0.0, sol.y[:, j])[iv]))
        y = sol.y[:, -1]
    data = np.array(rows)
    return {"t_s": data[:, 0] - data[0, 0], "position_m": data[:, 1], "velocity_mps": data[:, 2],
            "u_v": data[:, 3], "velocity_est_mps": data[:, 4], "reference_m": reference,
            "peak_acceleration_mps2": peak}


def settling_time_s(t_s: np.ndarray, position_m: np.ndarray, target_m: float,
                    band_m: float) -> float | None:
    """Time of the first sample after the last one outside target +- band (None: never in)."""
    outside = np.flatnonzero(np.abs(position_m - target_m) > band_m)
    if outside.size == 0:
        return 0.0
    if outside[-1] == position_m.size - 1:
        return None
    return float(t_s[outside[-1] + 1])
