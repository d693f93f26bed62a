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

from ehss_rt.plant.params import PlantParams

__all__ = ["DP_REG_PA", "FORCES", "FRONT_ENDS", "PRESSURE_DYNAMICS", "FullPlant",
           "AMP_INPUT_LIMIT_V"]

FRONT_ENDS: tuple[str, ...] = ("amplifier", "coil")
# Solenoid force: sign(i) i^2 (two solenoids, a 4/3 valve) or i^2 as Eq. 9 prints it.
FORCES: tuple[str, ...] = ("two_solenoid", "paper")
# d(p1 - n p2)/dt: Eq. 13 and 14 per chamber, or Eq. 17 / 22d with its two sign slips.
PRESSURE_DYNAMICS: tuple[str, ...] = ("chambers", "paper")

# Transition pressure of the regularised orifice law: 0.03 % of p_s, far below any
# operating pressure drop, large enough to keep the slope at dp = 0 benign for RK4.
DP_REG_PA = 1000.0

# The DHZO reference input range: i_ref = i_fs * u / 10 V, saturating at +/-10 V.
AMP_INPUT_LIMIT_V = 10.0

#: Coulomb friction f_c sign(v) is smoothed as f_c v / (|v| + COULOMB_V_MPS): a sign function
#: would make the load equation discontinuous at rest, which a fixed-step RK4 cannot
#: integrate. At 5 mm/s the force is half f_c, at 50 mm/s (a slow move) 91 %. Its slope at
#: rest, f_c / (COULOMB_V_MPS m_l), is a stiff mode: the substep is shortened to keep
#: h f_c / (COULOMB_V_MPS m_l) <= COULOMB_H_LAMBDA (RK4 is stable to 2.78 on the real axis).
COULOMB_V_MPS = 0.005
COULOMB_H_LAMBDA = 1.5


def dead_band(u: float, band_v: float) -> float:
    """The valve's dead band, referred to its input: nothing within +-band_v, the command less
    band_v beyond it (a spool overlap the amplifier does not compensate)."""
    if u > band_v:
        return u - band_v
    if u < -band_v:
        return u + band_v
    return 0.0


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
        """Right-hand side at `state` for input u, without the stops (reference solvers).

        step() inlines exactly this; tests/plant checks that the two agree.
        """
        (r1, r2, r, inv_n2, r1n2, cf, a5, a6, cq, dp2reg, ps, beta, aa, ab, v10, v20, bl,
         inv_ml, kamp, inv_tau, _, _, beta2, fcm, udb) = self._c  # fmt: skip
        signed = self._signed
        i, xs, vs, p1, p2, xl, vl = state
        rl = r2 - r1 * xs  # Eq. 2
        if self._amp:
            if u > AMP_INPUT_LIMIT_V:
                u = AMP_INPUT_LIMIT_V
            elif u < -AMP_INPUT_LIMIT_V:
                u = -AMP_INPUT_LIMIT_V
        if udb:  # in the valve, after the amplifier's input range
            u = dead_band(u, udb)
        if self._amp:
            di = (kamp * u - i) * inv_tau
        else:
            di = rl * inv_n2 * (u - i * r - i * r1n2 / (rl * rl) * vs)  # Eq. 8
        dvs = cf * i * (abs(i) if signed else i) / (rl * rl) - a5 * vs - a6 * xs  # Eq. 12
        if xs >= 0.0:
            d1 = ps - p1  # supply -> chamber 1
            d2 = p2  # chamber 2 -> tank
        else:
            d1 = p1  # chamber 1 -> tank (q1 < 0)
            d2 = ps - p2  # supply -> chamber 2 (q2 < 0)
        q1 = cq * xs * d1 / math.sqrt(math.sqrt(d1 * d1 + dp2reg))
        q2 = cq * xs * d2 / math.sqrt(math.sqrt(d2 * d2 + dp2reg))
        dp1 = beta * (q1 - aa * vl) / (v10 + aa * xl)  # Eq. 13
        dp2 = beta2 * (ab * vl - q2) / (v20 - ab * xl)  # Eq. 14 (negated: Eq. 17)
        dvl = (aa * p1 - ab * p2 - bl * vl) * inv_ml  # Eq. 19-20
        if fcm:
            dvl -= fcm * vl / (abs(vl) + COULOMB_V_MPS)  # Coulomb friction (not the paper's)
        return (di, vs, dvs, dp1, dp2, vl, dvl)

    def step(self, valve_volts: float, dt_s: float) -> None:
        """Advance dt_s with the input held, in ceil(dt_s/h_max) RK4 substeps."""
        if not dt_s > 0.0:
            return
        nsub = int(dt_s * self._inv_h_max - 1e-6) + 1
        h = dt_s / nsub
        hh = 0.5 * h
        h6 = h / 6.0
        (r1, r2, r, inv_n2, r1n2, cf, a5, a6, cq, dp2reg, ps, beta, aa, ab, v10, v20, bl,
         inv_ml, kamp, inv_tau, xsmax, stroke, beta2, fcm, udb) = self._c  # fmt: skip
        sqrt = math.sqrt
        amp = self._amp
        signed = self._signed
        u = valve_volts
        vc = COULOMB_V_MPS
        if amp:
            if u > AMP_INPUT_LIMIT_V:
                u = AMP_INPUT_LIMIT_V
            elif u < -AMP_INPUT_LIMIT_V:
                u = -AMP_INPUT_LIMIT_V
        if udb:  # in the valve, after the amplifier's input range
            u = dead_band(u, udb)
        if amp:
            iref = kamp * u
        else:
            iref = 0.0
        i = self.i
        xs = self.x_s
        vs = self.x_s_dot
        p1 = self.p1
        p2 = self.p2
        xl = self.position_m
        vl = self.velocity_mps
        for _ in range(nsub):
            # ---- stage 1 at (i, xs, vs, p1, p2, xl, vl)
            rl = r2 - r1 * xs  # Eq. 2
            rl2 = rl * rl
            if amp:
                k1i = (iref - i) * inv_tau
            else:
                k1i = rl * inv_n2 * (u - i * r - i * r1n2 / rl2 * vs)  # Eq. 8
            k1v = cf * i * (abs(i) if signed else i) / rl2 - a5 * vs - a6 * xs  # Eq. 12
            if xs >= 0.0:
                d1 = ps - p1
                d2 = p2
            else:
                d1 = p1
                d2 = ps - p2
            q1 = cq * xs * d1 / sqrt(sqrt(d1 * d1 + dp2reg))
            q2 = cq * xs * d2 / sqrt(sqrt(d2 * d2 + dp2reg))
            k1p1 = beta * (q1 - aa * vl) / (v10 + aa * xl)  # Eq. 13
            k1p2 = beta2 * (ab * vl - q2) / (v20 - ab * xl)  # Eq. 14
            k1a = (aa * p1 - ab * p2 - bl * vl) * inv_ml  # Eq. 20
            if fcm:
                k1a -= fcm * vl / (abs(vl) + vc)
            k1x = vs
            k1l = vl
            # ---- stage 2 at y + h/2 k1
            si = i + hh * k1i
            sxs = xs + hh * k1x
            svs = vs + hh * k1v
            sp1 = p1 + hh * k1p1
            sp2 = p2 + hh * k1p2
            sxl = xl + hh * k1l
            svl = vl + hh * k1a
            rl = r2 - r1 * sxs
            rl2 = rl * rl
            if amp:
                k2i = (iref - si) * inv_tau
            else:
                k2i = rl * inv_n2 * (u - si * r - si * r1n2 / rl2 * svs)
            k2v = cf * si * (abs(si) if signed else si) / rl2 - a5 * svs - a6 * sxs
            if sxs >= 0.0:
                d1 = ps - sp1
                d2 = sp2
            else:
                d1 = sp1
                d2 = ps - sp2
            q1 = cq * sxs * d1 / sqrt(sqrt(d1 * d1 + dp2reg))
            q2 = cq * sxs * d2 / sqrt(sqrt(d2 * d2 + dp2reg))
            k2p1 = beta * (q1 - aa * svl) / (v10 + aa * sxl)
            k2p2 = beta2 * (ab * svl - q2) / (v20 - ab * sxl)
            k2a = (aa * sp1 - ab * sp2 - bl * svl) * inv_ml
            if fcm:
                k2a -= fcm * svl / (abs(svl) + vc)
            k2x = svs
            k2l = svl
            # ---- stage 3 at y + h/2 k2
            si = i + hh * k2i
            sxs = xs + hh * k2x
            svs = vs + hh * k2v
            sp1 = p1 + hh * k2p1
            sp2 = p2 + hh * k2p2
            sxl = xl + hh * k2l
            svl = vl + hh * k2a
            rl = r2 - r1 * sxs
            rl2 = rl * rl
            if amp:
                k3i = (iref - si) * inv_tau
            else:
                k3i = rl * inv_n2 * (u - si * r - si * r1n2 / rl2 * svs)
            k3v = cf * si * (abs(si) if signed else si) / rl2 - a5 * svs - a6 * sxs
            if sxs >= 0.0:
                d1 = ps - sp1
                d2 = sp2
            else:
                d1 = sp1
                d2 = ps - sp2
            q1 = cq * sxs * d1 / sqrt(sqrt(d1 * d1 + dp2reg))
            q2 = cq * sxs * d2 / sqrt(sqrt(d2 * d2 + dp2reg))
            k3p1 = beta * (q1 - aa * svl) / (v10 + aa * sxl)
            k3p2 = beta2 * (ab * svl - q2) / (v20 - ab * sxl)
            k3a = (aa * sp1 - ab * sp2 - bl * svl) * inv_ml
            if fcm:
                k3a -= fcm * svl / (abs(svl) + vc)
            k3x = svs
            k3l = svl
            # ---- stage 4 at y + h k3
            si = i + h * k3i
            sxs = xs + h * k3x
            svs = vs + h * k3v
            sp1 = p1 + h * k3p1
            sp2 = p2 + h * k3p2
            sxl = xl + h * k3l
            svl = vl + h * k3a
            rl = r2 - r1 * sxs
            rl2 = rl * rl
            if amp:
                k4i = (iref - si) * inv_tau
            else:
                k4i = rl * inv_n2 * (u - si * r - si * r1n2 / rl2 * svs)
            k4v = cf * si * (abs(si) if signed else si) / rl2 - a5 * svs - a6 * sxs
            if sxs >= 0.0:
                d1 = ps - sp1
                d2 = sp2
            else:
                d1 = sp1
                d2 = ps - sp2
            q1 = cq * sxs * d1 / sqrt(sqrt(d1 * d1 + dp2reg))
            q2 = cq * sxs * d2 / sqrt(sqrt(d2 * d2 + dp2reg))
            k4p1 = beta * (q1 - aa * svl) / (v10 + aa * sxl)
            k4p2 = beta2 * (ab * svl - q2) / (v20 - ab * sxl)
            k4a = (aa * sp1 - ab * sp2 - bl * svl) * inv_ml
            if fcm:
                k4a -= fcm * svl / (abs(svl) + vc)
            # k4x = svs and k4l = svl are used directly below.
            # ---- combine
            i += h6 * (k1i + 2.0 * (k2i + k3i) + k4i)
            xs += h6 * (k1x + 2.0 * (k2x + k3x) + svs)
            vs += h6 * (k1v + 2.0 * (k2v + k3v) + k4v)
            p1 += h6 * (k1p1 + 2.0 * (k2p1 + k3p1) + k4p1)
            p2 += h6 * (k1p2 + 2.0 * (k2p2 + k3p2) + k4p2)
            xl += h6 * (k1l + 2.0 * (k2l + k3l) + svl)
            vl += h6 * (k1a + 2.0 * (k2a + k3a) + k4a)
            # ---- stops: clamp the position, drop velocity that pushes into the stop
            if xs > xsmax:
                xs = xsmax
                if vs > 0.0:
                    vs = 0.0
            elif xs < -xsmax:
                xs = -xsmax
                if vs < 0.0:
                    vs = 0.0
            if xl > stroke:
                xl = stroke
                if vl > 0.0:
                    vl = 0.0
            elif xl < 0.0:
                xl = 0.0
                if vl < 0.0:
                    vl = 0.0
            if p1 < 0.0:
                p1 = 0.0
            elif p1 > ps:
                p1 = ps
            if p2 < 0.0:
                p2 = 0.0
            elif p2 > ps:
                p2 = ps
        self.i = i
        self.x_s = xs
        self.x_s_dot = vs
        self.p1 = p1
        self.p2 = p2
        self.position_m = xl
        self.velocity_mps = vl
