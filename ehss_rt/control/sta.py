"""Super-twisting algorithm (STA) on the sliding variable s = e = x - x_ref (paper Eq. 34, 38).

Continuous law (Eq. 38)::

    u = -k1 |s|^(1/2) sgn(s) + v,      dv/dt = -k2 sgn(s)

Two discretisations at the sample time h = dt_s:

``"euler"`` (the paper's, explicit Euler)::

    u_k = -k1 |s_k|^(1/2) sgn(s_k) + v_k,      v_(k+1) = v_k - h k2 sgn(s_k)

``"implicit"`` (Brogliato, Polyakov, Efimov, "The implicit discretization of the
super-twisting sliding-mode control algorithm", IEEE TAC 65(8), 2020). The closed form solves,
for the *nominal* model s' = u (unit input gain, no disturbance, no lag), the implicit system::

    s+ = s_k + h u,   u = -k1 |s+|^(1/2) sgn(s+) + v+,   v+ = v_k - h k2 sgn(s+)

with sgn set-valued at 0. With w = s_k + h v_k:

- |w| <= h^2 k2: s+ = 0, v+ = -s_k / h, u = v+ = -s_k / h  (lands on the surface);
- otherwise: sigma = sgn(w), r = sqrt|s+| = (-h k1 + sqrt(h^2 k1^2 + 4 (|w| - h^2 k2))) / 2,
  v+ = v_k - h k2 sigma, u = -k1 r sigma + v+.

These were checked (tests/control/test_sta.py): in both branches s+ = s_k + h u satisfies
s+ = s_k + h (-k1 |s+|^(1/2) sgn(s+) + v+) and v+ = v_k - h k2 sgn(s+).  (A form sometimes
quoted, "s+ = -h k1 sqrt|s+| sgn + h v+", drops the s_k term; the identity holds with it.)

What "s" and "u" mean here: the closed form treats u as the *rate* of s. On the rig u is a valve
voltage and ds/dt = x_l' is about 0.02 m/s per volt, with spool/pressure lags, so s+ is only a
prediction of the controller's own model, not of the plant.  The inner branch's u = -s_k/h
looks like a deadbeat gain of 1/h, but the branch condition |s_k + h v_k| <= h^2 k2 means
u = v_k + O(h k2) there; the real difference from Euler is a boundary layer
|s| <~ (h k1)^2 (22 um at k1 = 4.7, h = 1 ms) in which u ~ -s_k/h, i.e. a local proportional
gain of 1/h V/m, with |u - v| <~ h k1^2 (0.022 V).  Outside it the two forms agree to
O(h k1^2).

Anti-windup (conditioned integration): when the output (STA plus any offset added by the
caller, e.g. the disturbance compensation of STA+DO) is beyond +-u_max and the integrator
update would push it further into saturation, the update of v is skipped.

Elapsed time: ``periods`` is the number of sample periods since the previous step (1 when the
loop skipped none; the loop passes missed + 1 after a stall).  The increment dv a step takes
is v's change over the *next* period, dv = -h k2 sigma with |sigma| <= 1 in both forms (the
implicit inner branch's dv = -(s_k + h v_k) / h is bounded by h k2 by its own condition), and
the valve held that step's command through the gap.  A step told p > 1 first adds the
(p - 1) periods that step did not integrate, (p - 1) dv: explicit Euler of v' = -k2 sgn(s)
over the elapsed time with the sign of the last sample held.  That is exact for the held sign
and needs no substeps or cap: v' is bounded by k2, so the catch-up moves v by at most
(p - 1) h k2 (0.01 V per second of stall at the simulation gains); it is wrong only by the
part of the gap after s changed sign, which no sample showed.
"""

from __future__ import annotations

from math import isfinite, nan

from ehss_rt.control import equations

DISCRETIZATIONS = ("euler", "implicit")


class SuperTwisting:
    """STA position controller (Eq. 38); also the STA core of STA+DO (Eq. 42) and NTSM (Eq. 44).

    ``step(reference_m, position_m)`` uses s = position - reference.  ``update(s, offset_v)``
    runs the law on any sliding variable and adds ``offset_v`` before limiting (used by the
    composite laws so that the anti-windup sees the total command).
    """

    __slots__ = (
        "k1",
        "k2",
        "dt_s",
        "u_max_v",
        "discretization",
        "anti_windup",
        "_implicit",
        "_h2k2",
        "_hk1",
        "_hk2",
        "s",
        "v",
        "dv",
        "u_unlimited_v",
        "saturated",
        "velocity_est_mps",
        "rho_hat",
        "reference_rate_mps",
        "u_applied_v",
    )

    def __init__(
        self,
        k1: float,
        k2: float,
        dt_s: float,
        u_max_v: float = 10.0,
        discretization: str = "euler",
        anti_windup: bool = True,
    ) -> None:
        if not (isfinite(k1) and isfinite(k2) and k1 >= 0.0 and k2 >= 0.0):
            raise ValueError(f"STA gains must be finite and >= 0, got k1={k1}, k2={k2}")
        if not (isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        if not (u_max_v > 0.0):
            raise ValueError(f"u_max_v must be > 0, got {u_max_v}")
        if discretization not in DISCRETIZATIONS:
            raise ValueError(
                f"discretization must be one of {DISCRETIZATIONS}, got {discretization!r}"
            )
        self.k1 = float(k1)
        self.k2 = float(k2)
        self.dt_s = float(dt_s)
        self.u_max_v = float(u_max_v)
        self.discretization = discretization
        self.anti_windup = bool(anti_windup)
        self._implicit = discretization == "implicit"
        self._h2k2 = self.dt_s * self.dt_s * self.k2
        self._hk1 = self.dt_s * self.k1
        self._hk2 = self.dt_s * self.k2
        self.velocity_est_mps = nan
        self.rho_hat = nan
        self.reference_rate_mps = 0.0  # set by the loop (unused: s = e, Eq. 34)
        self.u_applied_v = 0.0  # set by the loop after the write (unused)
        self.reset()

    def reset(self) -> None:
        self.s = 0.0
        self.v = 0.0
        self.dv = 0.0  # v's increment for the period after the last step (held over a gap)
        self.u_unlimited_v = 0.0
        self.saturated = False

    def set_gains(self, k1: float | None = None, k2: float | None = None) -> None:
        """New gains from the next step on (live tuning). Bumpless: the integrator v is kept,
        so u moves only by the k1 term's change, -(k1_new - k1_old) |s|^(1/2) sgn(s)."""
        k1 = self.k1 if k1 is None else float(k1)
        k2 = self.k2 if k2 is None else float(k2)
        if not (isfinite(k1) and isfinite(k2) and k1 >= 0.0 and k2 >= 0.0):
            raise ValueError(f"STA gains must be finite and >= 0, got k1={k1}, k2={k2}")
        self.k1, self.k2 = k1, k2
        self._h2k2 = self.dt_s * self.dt_s * k2
        self._hk1 = self.dt_s * k1
        self._hk2 = self.dt_s * k2

    def step(self, reference_m: float, position_m: float, velocity_mps: float = nan,
             periods: int = 1) -> float:
        # Eq. 34 (s = x5 - x5d) and Eq. 38
        return self.update(position_m - reference_m, 0.0, periods)

    # One sample of Eq. 38 on sliding variable ``s``, ``periods`` sample periods after the
    # previous one; returns the limited command. Generated from the one template of the law
    # (ehss_rt.control.equations.STA), which the batch engine's form comes from too.
    update = equations.scalar(equations.STA)
