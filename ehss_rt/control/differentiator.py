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

then z+ = z + h u.  The formulas handed down with the brief were re-derived and are checked
against the implicit equations above in tests/control/test_differentiator.py: they are right.

Initialisation: on the first sample after ``reset()`` z is set to f (and v to 0), so a
measurement that does not start at 0 (the rig starts at 0.05 m) does not produce a start-up
transient of order lambda sqrt(f0).
"""

from __future__ import annotations

from math import copysign, isfinite, nan, sqrt

DISCRETIZATIONS = ("euler", "implicit")
L_DEFAULT = 1.0  # m/s^2, bound on |x_l''| for the rig; see the module docstring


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
        "_started",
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
        self._started = False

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

    def step(self, f: float) -> float:
        # Eq. 40
        if not self._started:
            self.z = f
            self.v = 0.0
            self._started = True
        h = self.dt_s
        z = self.z
        v = self.v
        if self._implicit:
            a = self._a
            h2alpha = self._h2alpha
            b = f - z - h * v
            if b < -h2alpha:
                c = -(b + h2alpha)  # > 0; the same root without cancellation (see sta.py)
                r = 2.0 * c / (a + sqrt(a * a + 4.0 * c))
                v = v - self._halpha
                u = v - self.lam * r
            elif b <= h2alpha:
                v = v + b / h
                u = (f - z) / h
            else:
                c = b - h2alpha  # > 0
                r = 2.0 * c / (a + sqrt(a * a + 4.0 * c))
                v = v + self._halpha
                u = v + self.lam * r
        else:
            e = f - z
            u = v + self.lam * copysign(sqrt(abs(e)), e)
            if e > 0.0:
                v = v + self._halpha
            elif e < 0.0:
                v = v - self._halpha
        self.z = z + h * u
        self.v = v
        self.u = u
        return u


def differentiator_for(dt_s: float, given: LevantDifferentiator | None = None
                       ) -> LevantDifferentiator:
    """``given``, checked to run at ``dt_s``, or the default differentiator (L_DEFAULT)."""
    if given is None:
        return LevantDifferentiator(L_DEFAULT, dt_s)
    if given.dt_s != dt_s:
        raise ValueError("differentiator dt_s differs from the controller's")
    return given
