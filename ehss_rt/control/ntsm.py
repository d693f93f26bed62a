"""STA on the non-singular terminal sliding surface (paper Eq. 43, 44).

    s2 = e + beta1 sgn(e') |e'|^(5/3),   e = x - x_ref,  e' = x' - x_ref'
    u2 = -k3 |s2|^(1/2) sgn(s2) - k4 int sgn(s2) dt

x_ref' is the reference's own derivative, which the loop sets in ``reference_rate_mps``
before each step (ehss_rt.reference: 0 for a step, the slope of a ramp, A w cos(w t) for a
sine, the profile's slope or velocity column for a CSV profile).  Left at 0 (a law stepped on
its own), the surface is the step-reference one, e' = x'.

The paper writes e'^(5/3); for e' < 0 that is read as the odd power sgn(e')|e'|^(5/3) (a
negative float is never raised to a fractional power).  e' comes from the Levant
differentiator on the position (``velocity="differentiator"``, output feedback), or, in
simulation only, from the true load velocity passed to ``step`` (``velocity="true"``); in that
mode a NaN velocity counts as 0 (surface reduces to s2 = e) rather than poisoning the command.
The STA core (discretisation, anti-windup) is :class:`ehss_rt.control.sta.SuperTwisting`.
``periods`` (sample periods since the previous step) goes to the differentiator and the STA,
which bridge a gap as their modules describe.
"""

from __future__ import annotations

from math import isfinite, nan

from ehss_rt.control import equations
from ehss_rt.control.differentiator import LevantDifferentiator, differentiator_for
from ehss_rt.control.sta import SuperTwisting

VELOCITY_SOURCES = ("differentiator", "true")


class NtsmSta:
    """STA (Eq. 44) on the non-singular terminal surface (Eq. 43)."""

    __slots__ = (
        "dt_s",
        "u_max_v",
        "beta1",
        "velocity",
        "_true_velocity",
        "sta",
        "diff",
        "s",
        "e_m",
        "velocity_est_mps",
        "rho_hat",
        "reference_rate_mps",
        "u_applied_v",
    )

    def __init__(
        self,
        k3: float,
        k4: float,
        beta1: float,
        dt_s: float,
        u_max_v: float = 10.0,
        velocity: str = "differentiator",
        differentiator: LevantDifferentiator | None = None,
        discretization: str = "euler",
        anti_windup: bool = True,
    ) -> None:
        if velocity not in VELOCITY_SOURCES:
            raise ValueError(f"velocity must be one of {VELOCITY_SOURCES}, got {velocity!r}")
        if not (isfinite(beta1) and beta1 >= 0.0):
            raise ValueError(f"beta1 must be finite and >= 0, got {beta1}")
        self.sta = SuperTwisting(k3, k4, dt_s, u_max_v, discretization, anti_windup)
        self.diff = differentiator_for(self.sta.dt_s, differentiator)
        self.dt_s = self.sta.dt_s
        self.u_max_v = self.sta.u_max_v
        self.beta1 = float(beta1)
        self.velocity = velocity
        self._true_velocity = velocity == "true"
        self.rho_hat = nan
        self.reference_rate_mps = 0.0  # set by the loop before step: d(x_ref)/dt
        self.reset()

    def reset(self) -> None:
        self.sta.reset()
        self.diff.reset()
        self.s = 0.0
        self.e_m = 0.0
        self.velocity_est_mps = nan
        self.u_applied_v = 0.0  # set by the loop after the write (unused by this law)

    def set_gains(self, k3: float | None = None, k4: float | None = None,
                  beta1: float | None = None) -> None:
        """New gains from the next step on (live tuning); bumpless: the STA integrator and the
        differentiator are kept (a new beta1 moves the surface, Eq. 43, and so s2)."""
        if beta1 is not None and not (isfinite(beta1) and beta1 >= 0.0):
            raise ValueError(f"beta1 must be finite and >= 0, got {beta1}")
        self.sta.set_gains(k3, k4)
        if beta1 is not None:
            self.beta1 = float(beta1)

    # Eq. 43, 44: the surface generated from the law's one template
    # (ehss_rt.control.equations.NTSM), which the batch engine's form comes from too.
    step = equations.scalar(equations.NTSM)
