"""Levant's first-order robust exact differentiator (paper Eq. 40).

Continuous form (Eq. 40), f the measured signal::

    z' = u = lambda |f - z|^(1/2) sgn(f - z) + v,      v' = alpha sgn(f - z)

u is the derivative estimate (returned by ``step``); z estimates f.  The paper prints Eq. 40
as x_hat_5 = v + w1, dv/dt = w2, the first line without its dot; d(x_hat_5)/dt = v + w1
(Levant's differentiator, z' = u here) is meant, and is what is implemented.

Gains from a bound L on |f''|: lambda = 1.5 sqrt(L), alpha = 1.1 L, either can be
overridden.  These are the customary values (Levant 2003, found by simulation), not
Levant's (1998) proved sufficient condition alpha > C, lambda^2 >= 4 C (alpha + C) /
(alpha - C) for |f''| <= C, which at C = L would need lambda >= 9.2 sqrt(L).  With the
customary gains the 1998 condition holds for C <= about L / 3.3; tests/control
(test_differentiator_on_plant.py) measures the plant's |x_l''| in the paper's scenario
with an independent solver and checks convergence there with L_DEFAULT and with L only 1.5x
the measured peak.

``"euler"``: explicit Euler, e_k = f_k - z_k, u_k = lambda |e_k|^(1/2) sgn(e_k) + v_k,
z_(k+1) = z_k + h u_k, v_(k+1) = v_k + h alpha sgn(e_k).

``"implicit"``: solves, with f = f_k held over the step and sgn set-valued at 0::

    z+ = z + h (lambda |f - z+|^(1/2) sgn(f - z+) + v+),   v+ = v + h alpha sgn(f - z+)

closed form, a = h lambda, b = f - z - h v:

- b < -h^2 alpha:  r = (-a + sqrt(a^2 - 4 (b + alpha h^2))) / 2, v+ = v - h alpha,
  u = -lambda r + v+  (f - z+ = -r^2);
- |b| <= h^2 alpha: v+ = v + b / h, u = (f - z) / h  (z+ = f);
- b > h^2 alpha:   r = (-a + sqrt(a^2 + 4 (b - alpha h^2))) / 2, v+ = v + h alpha,
  u = lambda r + v+  (f - z+ = r^2);

then z+ = z + h u.  These closed forms were re-derived from the implicit equations and are checked
against the implicit equations above in tests/control/test_differentiator.py: they are right.

Initialisation: on the first sample after ``reset()`` z is set to f (and v to 0), so a
measurement that does not start at 0 (the rig starts at 0.05 m) does not produce a start-up
transient of order lambda sqrt(f0).

Elapsed time: ``step(f, periods)`` is told the sample periods since the previous sample (1
when none was skipped).  One explicit Euler step over a gap of p periods would hold sgn(e)
and the derivative estimate over all of it: v would move by p h alpha (0.11 m/s after a 0.1 s
stall, ten times the rig's velocities) and z by p h u, an overshoot the next samples then
chatter out.  Instead the gap is substepped in whole periods at the law's own h (the same
step as every other sample, so the same stability and accuracy), fed the measurement
interpolated linearly from the last sample to this one: the one assumption a gap allows, and
the one that makes the estimate after it the slope over the gap, within L p h / 2 of the
true derivative (|f''| <= L).  At most ``MAX_SUBSTEPS`` periods are substepped: each costs
about 0.35 us (tools/bench_control.py: STA+DO told 101 periods, 34 us; told one, 1 us), so
the cap keeps the cycle after a stall within ~70 us of extra work; a gap that long is a
stall of its own.
A longer gap restarts the differentiator on the gap's slope: u = v = (f - f_last) / (p h).
"""

from __future__ import annotations

from math import isfinite, nan, sqrt

from ehss_rt.control import equations

DISCRETIZATIONS = ("euler", "implicit")
L_DEFAULT = 1.0  # m/s^2, bound on |x_l''| for the rig; see the module docstring
MAX_SUBSTEPS = 200  # periods of a gap substepped; a longer gap restarts on its slope


class LevantDifferentiator:
    """First-order robust exact differentiator (Eq. 40). ``step(f)`` returns df/dt estimate."""

    __slots__ = (
        "L",
        "lam",
        "alpha",
        "dt_s",
        "discretization",
        "_implicit",
        "_a",
        "_h2alpha",
        "_halpha",
        "z",
        "v",
        "u",
        "f",
        "started",
    )

    def __init__(
        self,
        L: float,
        dt_s: float,
        lambda_: float | None = None,
        alpha: float | None = None,
        discretization: str = "euler",
    ) -> None:
        if not (isfinite(L) and L > 0.0):
            raise ValueError(f"L must be finite and > 0, got {L}")
        if not (isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if discretization not in DISCRETIZATIONS:
            raise ValueError(
                f"discretization must be one of {DISCRETIZATIONS}, got {discretization!r}"
            )
        self.L = float(L)
        self.lam = 1.5 * sqrt(self.L) if lambda_ is None else float(lambda_)
        self.alpha = 1.1 * self.L if alpha is None else float(alpha)
        if not (self.lam > 0.0 and self.alpha > 0.0):
            raise ValueError(f"lambda and alpha must be > 0, got {self.lam}, {self.alpha}")
        self.dt_s = float(dt_s)
        self.discretization = discretization
        self._implicit = discretization == "implicit"
        self._a = self.dt_s * self.lam
        self._h2alpha = self.dt_s * self.dt_s * self.alpha
        self._halpha = self.dt_s * self.alpha
        self.reset()

    def reset(self) -> None:
        self.z = 0.0
        self.v = 0.0
        self.u = nan
        self.f = nan  # the last sample
        self.started = False

    def set_bound(self, L: float) -> None:
        """A new bound L (live tuning) with lambda = 1.5 sqrt(L), alpha = 1.1 L as at
        construction; the state (z, v) is kept, so the estimate moves on without a restart."""
        if not (isfinite(L) and L > 0.0):
            raise ValueError(f"L must be finite and > 0, got {L}")
        self.L = float(L)
        self.lam = 1.5 * sqrt(self.L)
        self.alpha = 1.1 * self.L
        self._a = self.dt_s * self.lam
        self._h2alpha = self.dt_s * self.dt_s * self.alpha
        self._halpha = self.dt_s * self.alpha

    # Eq. 40: one sample f, periods sample periods after the previous one; returns the
    # derivative estimate. Generated from the law's one template
    # (ehss_rt.control.equations.DIFFERENTIATOR), which the batch engine's form comes from too.
    step = equations.scalar(equations.DIFFERENTIATOR)

    def _bridge(self, f: float, periods: int) -> bool:
        """The gap before sample ``f``: its periods - 1 missing samples, interpolated; True
        when the gap was too long and the differentiator restarted on ``f`` instead (the
        step is then done: z predicts the next sample, u = v = the gap's slope)."""
        f_last = self.f
        if periods - 1 > MAX_SUBSTEPS:
            slope = (f - f_last) / (periods * self.dt_s)
            # z as a step leaves it: Euler's predicts the next sample, the implicit one's is f
            self.z = f if self._implicit else f + self.dt_s * slope
            self.v = slope
            self.u = slope
            self.f = f
            return True
        df = (f - f_last) / periods
        j = 1
        while j < periods:
            self.step(f_last + j * df)
            j += 1
        return False


def differentiator_for(dt_s: float, given: LevantDifferentiator | None = None
                       ) -> LevantDifferentiator:
    """``given``, checked to run at ``dt_s``, or the default differentiator (L_DEFAULT)."""
    if given is None:
        return LevantDifferentiator(L_DEFAULT, dt_s)
    if given.dt_s != dt_s:
        raise ValueError("differentiator dt_s differs from the controller's")
    return given
