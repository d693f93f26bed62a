"""Step-response and effort metrics of a closed-loop run (not used in the real-time path).

The paper's Table 2 reports ||u||_2, ||u||_inf and ||e(x_l)||_1 without saying whether the
norms are sums over samples or time integrals (nor the sample time).  Both are returned:
``u_l2_sum`` = sqrt(sum u_k^2), ``u_l2_int`` = sqrt(sum u_k^2 dt), ``e_l1_sum`` = sum |e_k|,
``e_l1_int`` = sum |e_k| dt.  At dt = 1 ms they differ by factors sqrt(1000) and 1000.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

SETTLING_BAND = 0.02  # fraction of the step size


def compute_metrics(
    t_s: Sequence[float] | np.ndarray,
    reference_m: Sequence[float] | np.ndarray,
    position_m: Sequence[float] | np.ndarray,
    command_v: Sequence[float] | np.ndarray,
    dt_s: float,
    step_from_m: float | None = None,
    step_to_m: float | None = None,
) -> dict[str, Any]:
    """Metrics of one run; e = position - reference sample by sample.

    Step: from ``step_from_m`` (default position[0], the initial position) to ``step_to_m``
    (default reference[-1]); step size = |to - from| (must be > 0).

    Keys (plain floats / bools / None, JSON serialisable):

    - ``settled``: position within the 2 % band (of the step size) around ``step_to_m`` at the
      last sample;
    - ``settling_time_s``: t at the first sample of the final in-band stretch, relative to
      t[0] (0.0 if always in the band); None if not settled by the end;
    - ``overshoot_pct``: max excursion beyond ``step_to_m`` in the step direction, % of step;
    - ``steady_state_error_m``: mean |e| over the last 10 % of the samples;
    - ``u_l2_sum`` sqrt(sum u^2), ``u_l2_int`` sqrt(sum u^2 dt), ``u_inf`` max |u|;
    - ``e_l1_sum`` sum |e|, ``e_l1_int`` sum |e| dt;
    - ``u_total_variation`` sum |u_k - u_(k-1)| (a chattering index).
    """
    t = np.asarray(t_s, dtype=float)
    r = np.asarray(reference_m, dtype=float)
    x = np.asarray(position_m, dtype=float)
    u = np.asarray(command_v, dtype=float)
    n = t.size
    if n == 0 or r.size != n or x.size != n or u.size != n:
        raise ValueError(
            f"t, reference, position, command must have the same non-zero length "
            f"(got {t.size}, {r.size}, {x.size}, {u.size})"
        )
    if not dt_s > 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    x_from = float(x[0]) if step_from_m is None else float(step_from_m)
    x_to = float(r[-1]) if step_to_m is None else float(step_to_m)
    step = x_to - x_from
    if step == 0.0:
        raise ValueError("step size is zero: give step_from_m / step_to_m")
    direction = 1.0 if step > 0.0 else -1.0
    band = SETTLING_BAND * abs(step)

    outside = np.abs(x - x_to) > band
    settled = bool(not outside[-1])
    if not settled:
        settling_time: float | None = None
    elif not outside.any():
        settling_time = 0.0
    else:
        last_out = int(np.flatnonzero(outside)[-1])
        settling_time = float(t[last_out + 1] - t[0])

    excursion = float(np.max(direction * (x - x_to)))
    overshoot = max(0.0, excursion) / abs(step) * 100.0

    e = x - r
    abs_e = np.abs(e)
    n_tail = max(1, int(np.ceil(0.1 * n)))
    du = np.abs(np.diff(u)) if n > 1 else np.zeros(0)
    return {
        "settled": settled,
        "settling_time_s": settling_time,
        "overshoot_pct": float(overshoot),
        "steady_state_error_m": float(np.mean(abs_e[-n_tail:])),
        "u_l2_sum": float(np.sqrt(np.sum(u * u))),
        "u_l2_int": float(np.sqrt(np.sum(u * u) * dt_s)),
        "u_inf": float(np.max(np.abs(u))),
        "e_l1_sum": float(np.sum(abs_e)),
        "e_l1_int": float(np.sum(abs_e) * dt_s),
        "u_total_variation": float(np.sum(du)),
    }


class MetricsTrace:
    """Recording off: the few columns the metrics need, kept in memory (no file).

    Rows go into lists of floats allocated before the run (``n_rows``), so the cycle only
    stores references; rows beyond ``n_rows`` are dropped. It has the recorder API the loop
    and the runner use (``open``, ``appender``, ``close``), and reports no rows recorded.
    """

    NAMES = ("t_s", "reference_m", "position_m", "error_m", "u_out_v", "state")

    def __init__(self, n_rows: int) -> None:
        self.n_rows = n_rows
        self.cols: dict[str, list[float]] = {name: [0.0] * n_rows for name in self.NAMES}
        self.rows = 0

    def open(self) -> MetricsTrace:
        return self

    def appender(self) -> Any:
        t, r, x, e, u, st = (self.cols[name] for name in self.NAMES)
        n_rows = self.n_rows

        # Every column of ehss_rt.core.signals.COLUMNS by position, so a call allocates nothing.
        def append(t_s: float, cycle: int, reference_m: float, position_m: float,
                   error_m: float, u_cmd_v: float, u_out_v: float, u_applied_v: float,
                   s: float, velocity_est_mps: float, rho_hat: float, read_us: float,
                   control_us: float, safety_us: float, write_us: float, record_us: float,
                   tet_us: float, wake_latency_us: float, sample_age_us: float,
                   sensor_status: int, state: int, flags: int, overruns: int,
                   skipped: int) -> None:
            i = self.rows
            if i < n_rows:
                t[i] = t_s
                r[i] = reference_m
                x[i] = position_m
                e[i] = error_m
                u[i] = u_out_v
                st[i] = state
                self.rows = i + 1

        return append

    def close(self) -> int:
        return 0

    def columns(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(col[: self.rows], dtype=float) for name, col in self.cols.items()}
