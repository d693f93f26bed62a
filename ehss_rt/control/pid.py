"""PID baseline (not in the paper): e = x_ref - x, u = kp e + ki int e dt - kd x_f'.

- Derivative on the measurement (no derivative kick at a reference step), filtered by a first
  order lag with time constant tf_s, discretised exactly (ZOH): the filter state x_f follows
  x_f' = (x - x_f) / tf_s, a = 1 - exp(-dt / tf_s), and x_f' = (x - x_f) / tf_s is the
  filtered derivative.  x_f starts at the first measurement.
- Conditioned anti-windup (clamping): the integral is not updated when the unlimited command
  is beyond +-u_max and the update would push it further out.
- Output limited to +-u_max.
- Elapsed time: ``step(..., periods)`` is told the sample periods since the previous step.
  Each step integrates the period after it (the command it returns is held over that period);
  told p > 1, a step first adds the gap's other p - 1 periods. The integral: explicit Euler
  with the last error held, (p - 1) times the last increment (0 if the anti-windup froze it),
  as the STA's integrator does. The filter: its own recursion over the p - 1 missing samples
  taken on the line from the last sample to this one (as the differentiator bridges a gap),
  in closed form: with d = (x - x_last) / p the error x_f - x settles geometrically to -d / a,
  so x_f = x - d / a + (1 - a)^(p - 1) (x_f - x_last - d + d / a), stable for any p, and the
  derivative after the gap is the gap's slope, not a kick of the whole displacement.

Default gains (``KP_DEFAULT`` ...) were tuned on the plant (ehss_rt.plant full model,
amplifier front end) for the paper's 0.1 m step with the 0.1 sin(4 pi t) V input disturbance:
kp = 100 V/m, ki = 2 V/(m s), kd = 0 settles (2 % band) in ~4.7 s with < 1 % overshoot; the
neighbourhood kp 80..120, ki 2, kd 0..1 all settle (0.5..6.7 s).  The valve force goes as
u|u|, so the small-signal gain vanishes at u = 0: a low kp leaves a creeping approach
(kp = 20: not settled in 30 s) and a large ki then makes a slow limit cycle around the target
(kp = 80, ki = 5: not settled).  Derivative action on the measurement only slowed the final
approach in that scan (kd = 1..5: +0.4..0.7 s), so kd defaults to 0.
"""

from __future__ import annotations

from math import exp, isfinite, nan

from ehss_rt.control import equations

KP_DEFAULT = 100.0  # V/m: 10 V (the limit) at the paper's 0.1 m step
KI_DEFAULT = 2.0  # V/(m s)
KD_DEFAULT = 0.0  # V s/m: available, but D on the measurement did not help on this plant
TF_DEFAULT_S = 0.02


class Pid:
    """PID with filtered derivative on the measurement and clamping anti-windup."""

    __slots__ = (
        "kp",
        "ki",
        "kd",
        "tf_s",
        "dt_s",
        "u_max_v",
        "_a",
        "_inv_tf",
        "integral",
        "di",
        "x_f",
        "x_last",
        "_started",
        "s",
        "velocity_est_mps",
        "rho_hat",
        "reference_rate_mps",
        "u_applied_v",
    )

    def __init__(
        self,
        kp: float = KP_DEFAULT,
        ki: float = KI_DEFAULT,
        kd: float = KD_DEFAULT,
        tf_s: float = TF_DEFAULT_S,
        dt_s: float = 1e-3,
        u_max_v: float = 10.0,
    ) -> None:
        for name, val in (("kp", kp), ("ki", ki), ("kd", kd)):
            if not (isfinite(val) and val >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {val}")
        if not (isfinite(tf_s) and tf_s > 0.0):
            raise ValueError(f"tf_s must be > 0, got {tf_s}")
        if not (isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if not (u_max_v > 0.0):
            raise ValueError(f"u_max_v must be > 0, got {u_max_v}")
        self.kp = float(kp)
        self.ki = float(ki)
        self.kd = float(kd)
        self.tf_s = float(tf_s)
        self.dt_s = float(dt_s)
        self.u_max_v = float(u_max_v)
        self._a = 1.0 - exp(-self.dt_s / self.tf_s)
        self._inv_tf = 1.0 / self.tf_s
        self.rho_hat = nan
        self.reference_rate_mps = 0.0  # set by the loop (unused)
        self.u_applied_v = 0.0  # set by the loop after the write (unused)
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.di = 0.0  # the last step's integral increment (held over a gap)
        self.x_f = 0.0
        self.x_last = 0.0
        self._started = False
        self.s = 0.0
        self.velocity_est_mps = nan

    def set_gains(self, kp: float | None = None, ki: float | None = None,
                  kd: float | None = None, tf_s: float | None = None) -> None:
        """New gains from the next step on (live tuning). Bumpless in the integral term: the
        stored integral is rescaled by ki_old / ki_new so ki * integral is continuous (a new
        kp or kd still moves u by its own term, which has no state to absorb it); a ki too
        small for that in a float restarts the integral, as ki = 0 does."""
        for name, val in (("kp", kp), ("ki", ki), ("kd", kd)):
            if val is not None and not (isfinite(val) and val >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {val}")
        if tf_s is not None and not (isfinite(tf_s) and tf_s > 0.0):
            raise ValueError(f"tf_s must be > 0, got {tf_s}")
        if ki is not None:
            scaled = self.integral * (self.ki / float(ki)) if ki > 0.0 else 0.0
            # a ki so small (1e-320, or 1e-305 after 1e4) that ki_old / ki overflows cannot
            # carry the integral term in a float: it acts as ki = 0 at the switch (the
            # integral restarts from 0), never an infinite or NaN integral
            self.integral = scaled if isfinite(scaled) else 0.0
            self.ki = float(ki)
        if kp is not None:
            self.kp = float(kp)
        if kd is not None:
            self.kd = float(kd)
        if tf_s is not None:
            self.tf_s = float(tf_s)
            self._a = 1.0 - exp(-self.dt_s / self.tf_s)
            self._inv_tf = 1.0 / self.tf_s

    # The PID step generated from the law's one template (ehss_rt.control.equations.PID),
    # which the batch engine's form comes from too.
    step = equations.scalar(equations.PID)
