"""The full 7-state EHSS plant (Eq. 8, 12, 13, 14, 19-21), integrated by fixed-step RK4.

State: coil current i, spool x_s and x_s', chamber pressures p1 and p2, load x_l and x_l'.

The paper's own forms are selectable beside the ones that work (docs/fidelity.md):

* ``force``: ``"two_solenoid"`` (default), sign(i) i^2 N^2 R1 / (2 R_l^2): the DHZO is a 4/3
  valve with two solenoids, so a negative current pushes the spool the other way (Eq. 12
  with i|i|). ``"paper"``: i^2 as Eq. 9 prints it, one way only: a negative command still
  opens the valve towards extension, and the closed loop runs away once the current turns
  negative.
* ``pressure_dynamics``: ``"chambers"`` (default), p1 by Eq. 13 and p2 by Eq. 14, so
  d(p1 - n p2)/dt is Eq. 16 worked out correctly (the q2 and n A_b/(v2 + v_p2) terms
  added). ``"paper"``: d(p1 - n p2)/dt is Eq. 17 / 22d as printed, with both sign slips.
  Eq. 22d needs p1 and p2 themselves (sqrt(p_s - p1), sqrt(p2)), which its 6-state vector
  does not hold; p1 is kept by Eq. 13 and p2 = (p1 - dp) / n, which makes chamber 2 run
  Eq. 14 negated (its pressure falls as oil flows in). Implemented as exactly that.

Physics beyond the paper's printed model (docs/model.md, section 3):

* Orifice flows exist for both spool directions: x_s > 0 connects supply -> chamber 1 and
  chamber 2 -> tank; x_s < 0 connects chamber 1 -> tank and supply -> chamber 2.
* Front end "coil": u is the coil voltage (Eq. 8). Front end "amplifier": the valve's
  integral electronics regulate the current to i_fs*u/10 V with a first-order lag tau;
  their reference input saturates at +/-10 V.
* Hard stops: spool at +/-x_s_max and load at 0 and stroke clamp the position and zero the
  velocity into the stop; p1, p2 are kept in [0, p_s] (cavitation below, and above p_s the
  port reliefs of a real power unit).

Numerics. The orifice law sqrt(dp) has an infinite slope at dp = 0, which would make the
pressure equations infinitely stiff whenever a chamber approaches p_s or 0. It is replaced
by the signed, smooth g(dp) = dp / (dp^2 + DP_REG^2)^(1/4): equal to sign(dp) sqrt(|dp|)
within 0.25 % for |dp| > 10 DP_REG, slope 1/sqrt(DP_REG) at zero, and it also lets the flow
reverse when an RK4 stage overshoots a pressure bound instead of taking sqrt of a negative.

Step size. step(u, dt) splits dt into ceil(dt / h_max) RK4 substeps with
h_max = nominal_dt_s / substeps, so a late real-clock tick (0.5..5 ms) gets proportionally
more substeps and the step size never grows beyond what was checked for stability.
With the shipped parameters the fastest modes over the operating range are the spool
(-187 s^-1, up to -200 s^-1 with the solenoid's negative stiffness at 3 A), the amplifier
lag (-100 s^-1), the regularised orifice (up to ~140 s^-1 as a chamber's dp -> 0) and the
hydraulic mode (~45 rad/s undamped): |lambda h| <= 0.05 at 1 kHz x 4 substeps, and 0.2 at
one substep, against RK4's real-axis limit of 2.79 (tests/plant scans the Jacobian). So
stability does not set the default; accuracy and margin do. Against LSODA at rtol 1e-10
over 20 s of Section 3's pulse (0.5 V) the load position error is ~1e-10 m at 1 substep,
~4e-12 m at 2 and ~1e-12 m at 4. Default 4: ~12 us per 1 ms tick, and it keeps RK4 stable
for parameter files with a 10x stiffer bulk modulus (the orifice and hydraulic modes scale
with beta).
"""

from __future__ import annotations

import math

from ehss_rt.plant import equations
from ehss_rt.plant.equations import AMP_INPUT_LIMIT_V, COULOMB_V_MPS
from ehss_rt.plant.params import PlantParams

__all__ = ["AMP_INPUT_LIMIT_V", "COULOMB_V_MPS", "DP_REG_PA", "FORCES", "FRONT_ENDS",
           "PRESSURE_DYNAMICS", "FullPlant"]

FRONT_ENDS: tuple[str, ...] = ("amplifier", "coil")
# Solenoid force: sign(i) i^2 (two solenoids, a 4/3 valve) or i^2 as Eq. 9 prints it.
FORCES: tuple[str, ...] = ("two_solenoid", "paper")
# d(p1 - n p2)/dt: Eq. 13 and 14 per chamber, or Eq. 17 / 22d with its two sign slips.
PRESSURE_DYNAMICS: tuple[str, ...] = ("chambers", "paper")

# Transition pressure of the regularised orifice law: 0.03 % of p_s, far below any
# operating pressure drop, large enough to keep the slope at dp = 0 benign for RK4.
DP_REG_PA = 1000.0

#: Coulomb friction is smoothed (equations.COULOMB_V_MPS). Its slope at rest,
#: f_c / (COULOMB_V_MPS m_l), is a stiff mode: the substep is shortened to keep
#: h f_c / (COULOMB_V_MPS m_l) <= COULOMB_H_LAMBDA (RK4 is stable to 2.78 on the real axis).
COULOMB_H_LAMBDA = 1.5


class FullPlant:
    """The 7-state model. Hot path: plain floats, no allocation per substep."""

    __slots__ = (
        "params",
        "front_end",
        "force",
        "pressure_dynamics",
        "substeps",
        "nominal_dt_s",
        "initial_position_m",
        "initial_p2_fraction",
        "i_fs_a",
        "tau_s",
        "_amp",
        "_signed",
        "_inv_h_max",
        "_c",
        "_step",
        "_derivatives",
        "i",
        "x_s",
        "x_s_dot",
        "p1",
        "p2",
        "position_m",
        "velocity_mps",
    )

    def __init__(
        self,
        params: PlantParams,
        front_end: str = "amplifier",
        substeps: int = 4,
        initial_position_m: float = 0.05,
        initial_p2_fraction: float = 0.5,
        i_fs_a: float = 0.2,
        tau_s: float = 0.01,
        nominal_dt_s: float = 1e-3,
        force: str = "two_solenoid",
        pressure_dynamics: str = "chambers",
    ) -> None:
        if front_end not in FRONT_ENDS:
            raise ValueError(f"front_end must be one of {FRONT_ENDS}, got {front_end!r}")
        if force not in FORCES:
            raise ValueError(f"force must be one of {FORCES}, got {force!r}")
        if pressure_dynamics not in PRESSURE_DYNAMICS:
            raise ValueError(f"pressure_dynamics must be one of {PRESSURE_DYNAMICS}, "
                             f"got {pressure_dynamics!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if not 0.0 <= initial_position_m <= params.stroke:
            raise ValueError(
                f"initial_position_m must lie in [0, {params.stroke}], got {initial_position_m}"
            )
        if not 0.0 <= initial_p2_fraction <= 1.0:
            raise ValueError(f"initial_p2_fraction must lie in [0, 1], got {initial_p2_fraction}")
        if not (i_fs_a > 0.0 and tau_s > 0.0 and nominal_dt_s > 0.0):
            raise ValueError("i_fs_a, tau_s and nominal_dt_s must be > 0")
        self.params = params
        self.front_end = front_end
        self.substeps = substeps
        self.nominal_dt_s = float(nominal_dt_s)
        self.initial_position_m = float(initial_position_m)
        self.initial_p2_fraction = float(initial_p2_fraction)
        self.i_fs_a = float(i_fs_a)
        self.tau_s = float(tau_s)
        self._amp = front_end == "amplifier"
        self.force = force
        self._signed = force == "two_solenoid"
        self.pressure_dynamics = pressure_dynamics
        self._inv_h_max = substeps / self.nominal_dt_s
        p = params
        if p.f_c > 0.0:  # the friction's stiff mode at rest sets a shorter substep
            self._inv_h_max = max(self._inv_h_max,
                                  p.f_c / (COULOMB_V_MPS * p.m_l * COULOMB_H_LAMBDA))
        n2 = p.N * p.N
        # Constants of the right-hand side, grouped once so step() reads them into locals.
        self._c = (
            p.R1,  # 0
            p.R2,  # 1
            p.R,  # 2
            1.0 / n2,  # 3: Eq. 8 R_l/N^2
            p.R1 * n2,  # 4: Eq. 8 back-EMF R1 N^2
            n2 * p.R1 / (2.0 * p.m_s),  # 5: Eq. 12 force / (R_l^2 m_s)
            p.b / p.m_s,  # 6
            p.k / p.m_s,  # 7
            p.c_d * p.omega / math.sqrt(p.rho),  # 8: orifice gain
            DP_REG_PA * DP_REG_PA,  # 9
            p.p_s,  # 10
            p.beta,  # 11
            p.A_a,  # 12
            p.A_b,  # 13
            p.v_i + p.v_p1,  # 14: Eq. 13 v1 + v_p1 at x_l = 0
            p.v_f + p.v_p2,  # 15: Eq. 14 v2 + v_p2 at x_l = 0
            p.b_l,  # 16
            1.0 / p.m_l,  # 17
            self.i_fs_a / AMP_INPUT_LIMIT_V,  # 18: amplifier A per V
            1.0 / self.tau_s,  # 19
            p.x_s_max,  # 20
            p.stroke,  # 21
            # 22: Eq. 14's beta, or -beta for Eq. 17/22d as printed: with p1 by Eq. 13,
            # d(p1 - n p2)/dt equals Eq. 17 exactly when chamber 2 runs Eq. 14 negated.
            p.beta if pressure_dynamics == "chambers" else -p.beta,
            p.f_c / p.m_l,  # 23: Coulomb friction / m_l
            p.u_db,  # 24: valve dead band, V
        )
        assert len(self._c) == len(equations.FULL.constants)
        self._step, self._derivatives = equations.scalar(equations.FULL, **equations.flags_of(
            self._amp, self._signed, p.f_c > 0.0, p.u_db > 0.0))
        self.reset()

    def reset(self) -> None:
        """Back to rest at the initial position, forces balanced (A_a p1 = A_b p2)."""
        p = self.params
        self.i = 0.0
        self.x_s = 0.0
        self.x_s_dot = 0.0
        self.p2 = self.initial_p2_fraction * p.p_s
        self.p1 = p.n * self.p2
        self.position_m = self.initial_position_m
        self.velocity_mps = 0.0

    def state(self) -> tuple[float, ...]:
        """(i, x_s, x_s_dot, p1, p2, x_l, x_l_dot)."""
        return (
            self.i,
            self.x_s,
            self.x_s_dot,
            self.p1,
            self.p2,
            self.position_m,
            self.velocity_mps,
        )

    def set_state(self, state: tuple[float, ...]) -> None:
        """Overwrite the state (tests, and starting a run from a given operating point)."""
        (
            self.i,
            self.x_s,
            self.x_s_dot,
            self.p1,
            self.p2,
            self.position_m,
            self.velocity_mps,
        ) = (float(v) for v in state)

    def derivatives(self, state: tuple[float, ...], u: float) -> tuple[float, ...]:
        """Right-hand side at `state` for input u, without the stops (reference solvers);
        generated from the same equations as step() (ehss_rt.plant.equations)."""
        return self._derivatives(self, state, u)

    def step(self, valve_volts: float, dt_s: float) -> None:
        """Advance dt_s with the input held, in ceil(dt_s/h_max) RK4 substeps (the code
        generated from ehss_rt.plant.equations for this plant's options)."""
        self._step(self, valve_volts, dt_s)
