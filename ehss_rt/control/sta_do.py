"""STA with disturbance observer (paper Eq. 39, 41, 42), two forms.

The observer's known input u_(k-1) is the command the valve was given in the previous cycle,
``u_applied_v``, which the loop sets after every write: after the supervisor's start-up ramp,
clamp, slew limit and stop ramp, and 0 V while the valve is held (start-up gating, a dry
run).  Feeding the law's own command instead would make the observer take a command the
valve never got for a disturbance (rho_hat = -b0 u in a dry run).  Stepped on its own (no
loop reporting), ``step`` leaves its own limited command there, as the previous behaviour.

``form="paper"`` (faithful): the plant is taken as dx5/dt = u + x5 + rho_d with unit input gain
(Eq. 39); x5' comes from the Levant differentiator (Eq. 40, 41) and, because Eq. 42 would be an
algebraic loop at a fixed sample time, the previous sample's applied command is used::

    rho_hat_d = xdot_hat - x - u_(k-1)                                     (Eq. 41)
    u_k = u_sta,k - (x + rho_hat_d) = u_sta,k + u_(k-1) - xdot_hat          (Eq. 42)

On the rig the gain from u to x_l' is ~0.02 m/s/V, not 1, so rho_hat_d ~ -u and Eq. 42 feeds
u back on itself with gain ~1 per sample: the loop runs away to the +-u_max limit
(docs/model.md, section 4; docs/fidelity.md).  Kept because it is the paper's law.

``form="practical"``: nominal input gain b0 and a first-order low-pass filter::

    dx/dt = b0 u + rho
    rho_hat_k = xdot_hat_k - b0 u_(k-1)
    rho_f,k = rho_f,(k-1) + a (rho_hat_k - rho_f,(k-1)),  a = 1 - exp(-w_q dt)   (exact ZOH)
    u_k = u_sta,k - rho_f,k / b0

Defaults, from the plant (ehss_rt.plant full model, amplifier front end, i_fs = 0.2 A):

- b0: by default (``controller.do.b0`` absent) the runner identifies it from the configured
  plant model with :func:`ehss_rt.plant.identify_input_gain` (open-loop +-1.5 V step, steady
  velocity over u), so it follows the plant: 0.0078 on the full model, 0.0154 on the interval
  model. ``B0_DEFAULT = 0.008`` m/s/V is the full model's value, used when a law is built on
  its own.  The solenoid force goes as i|i| (signed square) and the spool
  sits on its spring, so the steady load velocity is ~c u|u|: the secant gain v/u grows with
  |u|.  Open loop on the plant: v/u = 0.0052 m/s/V at +-1 V (0.0055 / 0.0049), 0.0078 at
  +-1.5 V, 0.011 at 2 V.  b0 is the secant gain at ~1.5 V, the largest command of the STA on
  the paper's step (k1 sqrt(0.1 m) = 1.49 V), i.e. 1.5x the 1 V value.  Why not lower: the DO
  forces the nominal response x' ~ b0 u_sta, so a b0 below the gain the plant actually has
  during the move slows the loop down (b0 = 0.005: e_l1 23 % *worse* than STA alone);
  larger b0 makes it faster (0.02: settles in 11 s, e_l1 -58 %, but 2.8 % overshoot and it
  relies on the DO cancelling a gain it has mis-modelled by 4x).  A b0 of 0.02 was
  identified on an earlier plant reconstruction with ~4x the valve flow gain.
  tests/test_paper_scenario.py identifies b0 from an open-loop +-1 V run on the plant and
  checks the default is within a factor 2.
- ``W_Q_DEFAULT_RAD_S = 1.0`` rad/s: far below the hydraulic (pressure/load) mode (~45 rad/s
  on the shipped parameters, ~21 rad/s on that earlier reconstruction) and below the 4 pi
  rad/s test disturbance, which is therefore mostly left to the STA. On that earlier
  reconstruction 0.5 .. 2 rad/s settled and 10 rad/s diverged; without the filter the
  compensation integrates with gain 1/dt and destabilises the loop against the spool/pressure
  lags. On the shipped plant 0.5 .. 10 rad/s all settle; higher w_q buys little e_l1 (-3 % at
  10 rad/s) for 13x the command's total variation.

Anti-windup: the STA integrator is frozen on the *total* command (STA + compensation).

Elapsed time: ``step(..., periods)`` is told the sample periods since the previous step. The
STA integrates the gap with its last rate held (sta.py). The estimators run through it as the
differentiator does on its own (differentiator.py): each of the gap's p - 1 missing samples,
the position interpolated on the line from the last sample to this one, goes through the
differentiator and the observer's filter, with the known input u_(k-1) the command the valve
held through the gap; so after a gap rho_f is what it would have been had the samples been
on that line, not the filter's response to this sample held over the whole gap (which, on
the step response, moved the command 0.02 V off after a 0.1 s stall).  Beyond the
differentiator's ``MAX_SUBSTEPS`` it restarts on the gap's slope and the filter takes this
sample over the gap, the exact ZOH a_p = 1 - exp(-w_q p dt) (stable for any p).
"""

from __future__ import annotations

from math import exp, isfinite, nan

from ehss_rt.control import equations
from ehss_rt.control.differentiator import MAX_SUBSTEPS, LevantDifferentiator, differentiator_for
from ehss_rt.control.sta import SuperTwisting

FORMS = ("practical", "paper")
B0_DEFAULT = 0.008
W_Q_DEFAULT_RAD_S = 1.0


class StaDo:
    """STA (Eq. 38) plus disturbance observer (Eq. 41) and compensation (Eq. 42)."""

    __slots__ = (
        "dt_s",
        "u_max_v",
        "form",
        "b0",
        "w_q_rad_s",
        "_paper",
        "_a",
        "_decay",
        "_inv_b0",
        "sta",
        "diff",
        "s",
        "velocity_est_mps",
        "rho_hat",
        "rho_raw",
        "u_applied_v",
        "reference_rate_mps",
    )

    def __init__(
        self,
        k1: float,
        k2: float,
        dt_s: float,
        u_max_v: float = 10.0,
        form: str = "practical",
        b0: float = B0_DEFAULT,
        w_q_rad_s: float = W_Q_DEFAULT_RAD_S,
        differentiator: LevantDifferentiator | None = None,
        discretization: str = "euler",
        anti_windup: bool = True,
    ) -> None:
        if form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}, got {form!r}")
        if not (isfinite(b0) and b0 > 0.0):
            raise ValueError(f"b0 must be finite and > 0, got {b0}")
        if not (isfinite(w_q_rad_s) and w_q_rad_s > 0.0):
            raise ValueError(f"w_q_rad_s must be finite and > 0, got {w_q_rad_s}")
        self.sta = SuperTwisting(k1, k2, dt_s, u_max_v, discretization, anti_windup)
        self.diff = differentiator_for(self.sta.dt_s, differentiator)
        self.dt_s = self.sta.dt_s
        self.u_max_v = self.sta.u_max_v
        self.form = form
        self._paper = form == "paper"
        self.b0 = float(b0)
        self.w_q_rad_s = float(w_q_rad_s)
        self._decay = exp(-self.w_q_rad_s * self.dt_s)
        self._a = 1.0 - self._decay
        self._inv_b0 = 1.0 / self.b0
        self.reference_rate_mps = 0.0  # set by the loop (unused: s = e, Eq. 34)
        self.reset()

    def reset(self) -> None:
        self.sta.reset()
        self.diff.reset()
        self.s = 0.0
        self.velocity_est_mps = nan
        self.rho_hat = 0.0
        self.rho_raw = 0.0
        self.u_applied_v = 0.0  # the valve's command of the previous cycle (set by the loop)

    def set_gains(self, k1: float | None = None, k2: float | None = None,
                  b0: float | None = None, w_q_rad_s: float | None = None) -> None:
        """New gains from the next step on (live tuning), bumpless: the STA integrator and the
        observer's filter are kept; on a new b0 the filtered estimate is rescaled by
        b0_new / b0_old so that the compensation -rho_f / b0 is continuous."""
        if b0 is not None and not (isfinite(b0) and b0 > 0.0):
            raise ValueError(f"b0 must be finite and > 0, got {b0}")
        if w_q_rad_s is not None and not (isfinite(w_q_rad_s) and w_q_rad_s > 0.0):
            raise ValueError(f"w_q_rad_s must be finite and > 0, got {w_q_rad_s}")
        self.sta.set_gains(k1, k2)
        if b0 is not None and not self._paper:
            self.rho_hat *= float(b0) * self._inv_b0
        if b0 is not None:
            self.b0 = float(b0)
            self._inv_b0 = 1.0 / self.b0
        if w_q_rad_s is not None:
            self.w_q_rad_s = float(w_q_rad_s)
            self._decay = exp(-self.w_q_rad_s * self.dt_s)
            self._a = 1.0 - self._decay

    # Eq. 39-42: the observer and compensation generated from the law's one template
    # (ehss_rt.control.equations.STA_DO), which the batch engine's form comes from too.
    step = equations.scalar(equations.STA_DO, MAX_SUBSTEPS=MAX_SUBSTEPS)

    def _bridge(self, position_m: float, periods: int) -> None:
        """The gap's missing samples through the differentiator and the filter (Eq. 40, 41;
        the module docstring): positions on the line to ``position_m``, the valve's held
        command as the known input."""
        diff = self.diff
        f_last = diff.f
        df = (position_m - f_last) / periods
        b0_u = self.b0 * self.u_applied_v
        a = self._a
        rho_f = self.rho_hat
        j = 1
        while j < periods:
            rho_f += a * (diff.step(f_last + j * df) - b0_u - rho_f)
            j += 1
        self.rho_hat = rho_f
