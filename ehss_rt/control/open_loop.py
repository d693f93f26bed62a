"""One open-loop identification test, as a control law the loop runs (the paper's Section 3).

Phases, recorded in the ``s`` column (and the velocity estimate in ``velocity_est_mps``):

* ``RETURN`` (0): closed loop to the test's start position, u = k sign(e) sqrt|e| (the STA's
  proportional term: on a valve whose flow goes as u|u| it makes the approach linear in e),
  limited to ``return_u_max_v``, until |e| < ``settle_tol_m`` for ``settle_s``.
* ``REST`` (1): 0 V for ``rest_s``: the spool centres, the load comes to rest; the fit takes
  the start position from the end of this phase.
* ``EXCITE`` (2): the precomputed command profile, open loop. Stop rule: when the position
  predicted ``lookahead_s`` ahead (from a velocity over the last ``velocity_window_s``) leaves
  [stop_lo_m, stop_hi_m], the command goes to 0 V at once, so the load coasts to rest inside
  the band, before any soft limit. Every supervisor limit stays live behind this rule.
* ``COAST`` (3, profile finished) or ``STOPPED`` (4, the stop rule fired): 0 V for ``coast_s``.
* ``DONE`` (5): the law asks the supervisor for a controlled stop (its ramp-out, then the valve
  disabled), which ends the run; ``FAILED`` (6): the start position was not reached within
  ``return_timeout_s``; 0 V, and the same controlled stop.

Not a feedback law during the excitation: that is the point of the test.

Elapsed time: every duration above is counted in sample periods, and ``step(..., periods)``
advances the counts by the periods since the previous step, so after a stall the profile
plays the sample for the time it is now (the missed samples are lost: the valve held the
last one, and the recording's times show the gap to the fit), and a rest or coast is as long
in time as asked.  The velocity divides by the periods its window really spans.
"""

from __future__ import annotations

from collections.abc import Sequence
from math import copysign, nan, sqrt
from typing import Any

RETURN, REST, EXCITE, COAST, STOPPED, DONE, FAILED = range(7)
PHASE_NAMES = ("return", "rest", "excite", "coast", "stopped", "done", "failed")


class OpenLoopTest:
    __slots__ = ("profile", "n_profile", "start_m", "dt_s", "stop_lo_m", "stop_hi_m",
                 "return_gain", "return_u_max_v", "settle_tol_m", "settle_cycles",
                 "rest_cycles", "coast_cycles", "timeout_cycles", "lookahead_s", "window",
                 "ring", "ring_k", "ring_i", "phase", "k", "phase_k", "settled", "s",
                 "velocity_est_mps", "rho_hat", "supervisor", "stop_index", "excite_index",
                 "_filled", "reference_rate_mps", "u_applied_v")

    def __init__(self, profile_v: Sequence[float], start_m: float, dt_s: float, *,
                 stop_lo_m: float, stop_hi_m: float, return_gain: float = 20.0,
                 return_u_max_v: float = 3.0, settle_tol_m: float = 1.5e-3,
                 settle_s: float = 0.3, rest_s: float = 0.4, coast_s: float = 0.6,
                 return_timeout_s: float = 30.0, lookahead_s: float = 0.2,
                 velocity_window_s: float = 0.02) -> None:
        self.profile = [float(u) for u in profile_v]  # plain floats: read in the cycle
        self.n_profile = len(self.profile)
        self.start_m = float(start_m)
        self.dt_s = dt_s
        self.stop_lo_m = float(stop_lo_m)
        self.stop_hi_m = float(stop_hi_m)
        self.return_gain = float(return_gain)
        self.return_u_max_v = float(return_u_max_v)
        self.settle_tol_m = float(settle_tol_m)
        self.settle_cycles = max(1, round(settle_s / dt_s))
        self.rest_cycles = max(1, round(rest_s / dt_s))
        self.coast_cycles = max(1, round(coast_s / dt_s))
        self.timeout_cycles = max(1, round(return_timeout_s / dt_s))
        self.lookahead_s = float(lookahead_s)
        self.window = max(2, round(velocity_window_s / dt_s))
        self.ring = [0.0] * self.window
        self.ring_k = [0] * self.window  # the period (self.k) of each ring entry
        self.supervisor: Any = None
        self.reference_rate_mps = 0.0  # set by the loop every cycle (unused: open loop)
        self.u_applied_v = 0.0  # set by the loop after the write (unused)
        self.reset()

    def bind_supervisor(self, supervisor: Any) -> None:
        """The runner hands over the supervisor: the law ends its run with a controlled stop."""
        self.supervisor = supervisor

    def reset(self) -> None:
        self.phase = RETURN
        self.k = 0  # sample periods since reset (a skipped one counts)
        self.phase_k = 0  # periods in the current phase
        self.settled = 0
        self.ring_i = 0
        self._filled = 0
        self.s = float(RETURN)
        self.velocity_est_mps = nan
        self.rho_hat = nan
        self.stop_index = -1  # profile index at which the stop rule fired
        self.excite_index = -1  # period (since reset) of the first excitation sample

    def _enter(self, phase: int) -> None:
        self.phase = phase
        self.phase_k = 0
        self.s = float(phase)
        if (phase == DONE or phase == FAILED) and self.supervisor is not None:
            self.supervisor.request_stop()

    def step(self, reference_m: float, position_m: float, velocity_mps: float = nan,
             periods: int = 1) -> float:
        self.k += periods
        # Velocity over the last `window` samples (a ring of plain floats, no allocation).
        ring, ring_k, i, w = self.ring, self.ring_k, self.ring_i, self.window
        oldest = ring[i]
        oldest_k = ring_k[i]
        ring[i] = position_m
        ring_k[i] = self.k
        self.ring_i = i + 1 if i + 1 < w else 0
        if self._filled < w:
            self._filled += 1
            v = 0.0
        else:  # ring[i] held the sample w steps ago, self.k - oldest_k periods ago
            v = (position_m - oldest) / ((self.k - oldest_k) * self.dt_s)
        self.velocity_est_mps = v
        phase = self.phase
        self.phase_k += periods
        if phase == RETURN:
            e = self.start_m - position_m
            if -self.settle_tol_m < e < self.settle_tol_m:
                self.settled += periods
                if self.settled >= self.settle_cycles:
                    self._enter(REST)
                    return 0.0
            else:
                self.settled = 0
            if self.phase_k >= self.timeout_cycles:
                self._enter(FAILED)
                return 0.0
            u = self.return_gain * copysign(sqrt(e if e > 0.0 else -e), e)
            lim = self.return_u_max_v
            return lim if u > lim else (-lim if u < -lim else u)
        if phase == REST:
            if self.phase_k >= self.rest_cycles:
                self._enter(EXCITE)
                self.excite_index = self.k - 1
                return self._excite(position_m, v)
            return 0.0
        if phase == EXCITE:
            return self._excite(position_m, v)
        if phase == COAST or phase == STOPPED:
            if self.phase_k >= self.coast_cycles:
                self._enter(DONE)
            return 0.0
        return 0.0

    def _excite(self, position_m: float, v: float) -> float:
        j = self.k - 1 - self.excite_index
        ahead = position_m + v * self.lookahead_s
        if ahead > self.stop_hi_m or ahead < self.stop_lo_m:
            self.stop_index = j
            self._enter(STOPPED)
            return 0.0
        if j >= self.n_profile:
            self._enter(COAST)
            return 0.0
        return self.profile[j]

    def max_cycles(self) -> int:
        """An upper bound on the run's length (the loop's duration)."""
        return (self.timeout_cycles + self.settle_cycles + self.rest_cycles + self.n_profile
                + self.coast_cycles + 2)

    def describe(self) -> dict[str, Any]:
        return {"kind": "open_loop", "start_m": self.start_m, "stop_lo_m": self.stop_lo_m,
                "stop_hi_m": self.stop_hi_m, "lookahead_s": self.lookahead_s,
                "return_gain": self.return_gain, "return_u_max_v": self.return_u_max_v,
                "rest_s": self.rest_cycles * self.dt_s, "coast_s": self.coast_cycles * self.dt_s,
                "profile_s": self.n_profile * self.dt_s}
