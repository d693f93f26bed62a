"""An open-loop command profile for identification (the paper's Section 3 does such a test).

+u for ``hold_s``, 0 V for ``rest_s``, -u for ``hold_s``, then 0 V: the load moves out and
back, and its steady velocity over u in each direction is the input gain b0 that the
practical disturbance observer needs. Not a feedback law: the supervisor still watches
every limit while it runs.
"""

from __future__ import annotations

from math import nan


class OpenLoopSteps:
    __slots__ = ("u_v", "hold_cycles", "rest_cycles", "k", "s", "velocity_est_mps", "rho_hat",
                 "reference_rate_mps", "u_applied_v")

    def __init__(self, u_v: float, hold_s: float, rest_s: float, dt_s: float) -> None:
        self.u_v = u_v
        self.hold_cycles = round(hold_s / dt_s)
        self.rest_cycles = round(rest_s / dt_s)
        self.s = nan
        self.velocity_est_mps = nan
        self.rho_hat = nan
        self.reference_rate_mps = 0.0  # set by the loop (unused)
        self.u_applied_v = 0.0  # set by the loop after the write (unused)
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def step(self, reference_m: float, position_m: float, velocity_mps: float = nan) -> float:
        k = self.k
        self.k = k + 1
        hold, rest = self.hold_cycles, self.rest_cycles
        if k < hold:
            return self.u_v
        if k < hold + rest:
            return 0.0
        if k < 2 * hold + rest:
            return -self.u_v
        return 0.0

    def duration_s(self, dt_s: float) -> float:
        return (2 * self.hold_cycles + 2 * self.rest_cycles) * dt_s
