"""The paper's interval model (Eq. 23), integrated by fixed-step RK4 like FullPlant.

State (Eq. 23): x1 = i, x2 = x_s, x3 = x_s', x4 = dp = p1 - n p2, x5 = x_l, x6 = x_l'.

Differences from the printed Eq. 23, each for the reason given in FullPlant's module notes:
the spool force is signed, a4 x1|x1| (23c; ``force = "paper"`` gives 23c's a4 x1^2 as
printed); front end "amplifier" replaces 23a by the
current-loop lag di/dt = (i_fs*u/10 - i)/tau; the same hard stops apply, and dp is kept in
[-n p_s, p_s], the range p1, p2 in [0, p_s] allow. 23d is the paper's: a7 and a8 are its
intervals, computed with Eq. 17's printed formulas, so ``pressure_dynamics`` (a FullPlant
option) has nothing to change here.

Coefficients. The uncertain a1..a4, a7, a8 are taken from a box (the paper's Remark II
intervals unless another box is given):

* "mid": the middle of each interval.
* "corner:xxxxxx": one letter per uncertain coefficient, in the order a1 a2 a3 a4 a7 a8,
  l = low end, h = high end.
* "random": each drawn uniformly from its interval with random.Random(seed).

a7: the paper prints [315.55, 0] x 10^7; it is taken as the set [0, 3.1555e9] (lo <= hi).
Its "mid" is then the arithmetic midpoint 1.57775e9, half the valve's flow gain at an empty
chamber 1 (a7 has no physical midpoint: over p1, p2 and the stroke it really runs from
about -2.5e9 to +3.2e9, see coefficient_intervals). A corner with a7 = l is a plant whose
valve moves no oil: it is in the box as printed, so it is allowed, but the load never moves.
"""

from __future__ import annotations

import random

from ehss_rt.plant.full import AMP_INPUT_LIMIT_V, FORCES, FRONT_ENDS
from ehss_rt.plant.params import PAPER_INTERVALS, PlantParams

__all__ = ["COEFFICIENT_NAMES", "IntervalPlant", "UNCERTAIN", "select_coefficients"]

# Order of the letters in "corner:xxxxxx".
UNCERTAIN: tuple[str, ...] = ("a1", "a2", "a3", "a4", "a7", "a8")
_ALL: tuple[str, ...] = tuple(f"a{k}" for k in range(1, 11))
COEFFICIENT_NAMES = _ALL


def select_coefficients(
    box: dict[str, tuple[float, float]], coefficients: str = "mid", seed: int | None = 0
) -> dict[str, float]:
    """Pick a1..a10 from `box` as described in the module docstring."""
    for name in _ALL:
        if name not in box:
            raise ValueError(f"coefficient box lacks '{name}'")
    ivals = {name: (min(box[name]), max(box[name])) for name in _ALL}
    out = {name: 0.5 * (lo + hi) for name, (lo, hi) in ivals.items()}
    if coefficients == "mid":
        return out
    if coefficients == "random":
        rng = random.Random(seed)
        for name in UNCERTAIN:
            lo, hi = ivals[name]
            out[name] = rng.uniform(lo, hi)
        return out
    if coefficients.startswith("corner:"):
        letters = coefficients[len("corner:") :]
        if len(letters) != len(UNCERTAIN) or any(c not in "lh" for c in letters):
            raise ValueError(
                f"coefficients {coefficients!r}: a corner needs 6 letters l/h for "
                f"{' '.join(UNCERTAIN)}, e.g. 'corner:lhlhlh'"
            )
        for name, c in zip(UNCERTAIN, letters, strict=True):
            lo, hi = ivals[name]
            out[name] = lo if c == "l" else hi
        return out
    raise ValueError(
        f"coefficients must be 'mid', 'random' or 'corner:xxxxxx', got {coefficients!r}"
    )


class IntervalPlant:
    """Eq. 23 with fixed a_i. Same stepping API as FullPlant."""

    __slots__ = (
        "params",
        "front_end",
        "force",
        "substeps",
        "nominal_dt_s",
        "initial_position_m",
        "initial_p2_fraction",
        "i_fs_a",
        "tau_s",
        "coefficients",
        "selection",
        "seed",
        "_amp",
        "_signed",
        "_inv_h_max",
        "_c",
        "i",
        "x_s",
        "x_s_dot",
        "dp",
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
        coefficients: str = "mid",
        seed: int | None = 0,
        box: dict[str, tuple[float, float]] | None = None,
        nominal_dt_s: float = 1e-3,
        overrides: dict[str, float] | None = None,
        force: str = "two_solenoid",
    ) -> None:
        if front_end not in FRONT_ENDS:
            raise ValueError(f"front_end must be one of {FRONT_ENDS}, got {front_end!r}")
        if force not in FORCES:
            raise ValueError(f"force must be one of {FORCES}, got {force!r}")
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
        # Kept for API symmetry: the model starts force-balanced, p1 = n p2, i.e. dp = 0,
        # whatever the fraction.
        self.initial_p2_fraction = float(initial_p2_fraction)
        self.i_fs_a = float(i_fs_a)
        self.tau_s = float(tau_s)
        self.selection = coefficients
        self.seed = seed
        self.coefficients = select_coefficients(
            PAPER_INTERVALS if box is None else box, coefficients, seed
        )
        # Explicit values (one point of a sweep) take the place of the selection's.
        self.coefficients.update(overrides or {})
        self._amp = front_end == "amplifier"
        self.force = force
        self._signed = force == "two_solenoid"
        self._inv_h_max = substeps / self.nominal_dt_s
        a = self.coefficients
        self._c = (
            a["a1"],  # 0
            a["a2"],  # 1
            a["a3"],  # 2
            a["a4"],  # 3
            a["a5"],  # 4
            a["a6"],  # 5
            a["a7"],  # 6
            a["a8"],  # 7
            a["a9"],  # 8
            a["a10"],  # 9
            self.i_fs_a / AMP_INPUT_LIMIT_V,  # 10
            1.0 / self.tau_s,  # 11
            params.x_s_max,  # 12
            params.stroke,  # 13
            -params.n * params.p_s,  # 14: dp at p1 = 0, p2 = p_s
            params.p_s,  # 15: dp at p1 = p_s, p2 = 0
        )
        self.reset()

    def reset(self) -> None:
        """Back to rest at the initial position with dp = 0 (forces balanced)."""
        self.i = 0.0
        self.x_s = 0.0
        self.x_s_dot = 0.0
        self.dp = 0.0
        self.position_m = self.initial_position_m
        self.velocity_mps = 0.0

    def state(self) -> tuple[float, ...]:
        """(x1..x6) of Eq. 23: (i, x_s, x_s_dot, dp, x_l, x_l_dot)."""
        return (self.i, self.x_s, self.x_s_dot, self.dp, self.position_m, self.velocity_mps)

    def set_state(self, state: tuple[float, ...]) -> None:
        (
            self.i,
            self.x_s,
            self.x_s_dot,
            self.dp,
            self.position_m,
            self.velocity_mps,
        ) = (float(v) for v in state)

    def derivatives(self, state: tuple[float, ...], u: float) -> tuple[float, ...]:
        """Right-hand side of Eq. 23 at `state`, without the stops (reference solvers)."""
        a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, kamp, inv_tau, _, _, _, _ = self._c
        x1, x2, x3, x4, _, x6 = state
        signed = self._signed
        if self._amp:
            if u > AMP_INPUT_LIMIT_V:
                u = AMP_INPUT_LIMIT_V
            elif u < -AMP_INPUT_LIMIT_V:
                u = -AMP_INPUT_LIMIT_V
            d1 = (kamp * u - x1) * inv_tau
        else:
            d1 = a1 * u - a2 * x1 - a3 * x1 * x3  # 23a
        d3 = a4 * x1 * (abs(x1) if signed else x1) - a5 * x3 - a6 * x2  # 23c
        d4 = a7 * x2 - a8 * x6  # 23d
        d6 = a9 * x4 - a10 * x6  # 23f
        return (d1, x3, d3, d4, x6, d6)

    def step(self, valve_volts: float, dt_s: float) -> None:
        """Advance dt_s with the input held, in ceil(dt_s/h_max) RK4 substeps."""
        if not dt_s > 0.0:
            return
        nsub = int(dt_s * self._inv_h_max - 1e-6) + 1
        h = dt_s / nsub
        hh = 0.5 * h
        h6 = h / 6.0
        (a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, kamp, inv_tau, xsmax, stroke, dpmin,
         dpmax) = self._c  # fmt: skip
        amp = self._amp
        signed = self._signed
        u = valve_volts
        if amp:
            if u > AMP_INPUT_LIMIT_V:
                u = AMP_INPUT_LIMIT_V
            elif u < -AMP_INPUT_LIMIT_V:
                u = -AMP_INPUT_LIMIT_V
            iref = kamp * u
        else:
            iref = 0.0
        a1u = a1 * u
        x1 = self.i
        x2 = self.x_s
        x3 = self.x_s_dot
        x4 = self.dp
        x5 = self.position_m
        x6 = self.velocity_mps
        for _ in range(nsub):
            # stage 1
            if amp:
                k1a = (iref - x1) * inv_tau
            else:
                k1a = a1u - a2 * x1 - a3 * x1 * x3  # 23a
            k1b = x3  # 23b
            k1c = a4 * x1 * (abs(x1) if signed else x1) - a5 * x3 - a6 * x2  # 23c
            k1d = a7 * x2 - a8 * x6  # 23d
            k1e = x6  # 23e
            k1f = a9 * x4 - a10 * x6  # 23f
            # stage 2
            s1 = x1 + hh * k1a
            s2 = x2 + hh * k1b
            s3 = x3 + hh * k1c
            s4 = x4 + hh * k1d
            s6 = x6 + hh * k1f
            if amp:
                k2a = (iref - s1) * inv_tau
            else:
                k2a = a1u - a2 * s1 - a3 * s1 * s3
            k2b = s3
            k2c = a4 * s1 * (abs(s1) if signed else s1) - a5 * s3 - a6 * s2
            k2d = a7 * s2 - a8 * s6
            k2e = s6
            k2f = a9 * s4 - a10 * s6
            # stage 3
            s1 = x1 + hh * k2a
            s2 = x2 + hh * k2b
            s3 = x3 + hh * k2c
            s4 = x4 + hh * k2d
            s6 = x6 + hh * k2f
            if amp:
                k3a = (iref - s1) * inv_tau
            else:
                k3a = a1u - a2 * s1 - a3 * s1 * s3
            k3b = s3
            k3c = a4 * s1 * (abs(s1) if signed else s1) - a5 * s3 - a6 * s2
            k3d = a7 * s2 - a8 * s6
            k3e = s6
            k3f = a9 * s4 - a10 * s6
            # stage 4
            s1 = x1 + h * k3a
            s2 = x2 + h * k3b
            s3 = x3 + h * k3c
            s4 = x4 + h * k3d
            s6 = x6 + h * k3f
            if amp:
                k4a = (iref - s1) * inv_tau
            else:
                k4a = a1u - a2 * s1 - a3 * s1 * s3
            k4c = a4 * s1 * (abs(s1) if signed else s1) - a5 * s3 - a6 * s2
            k4d = a7 * s2 - a8 * s6
            k4f = a9 * s4 - a10 * s6
            # combine (k4b = s3, k4e = s6)
            x1 += h6 * (k1a + 2.0 * (k2a + k3a) + k4a)
            x2 += h6 * (k1b + 2.0 * (k2b + k3b) + s3)
            x3 += h6 * (k1c + 2.0 * (k2c + k3c) + k4c)
            x4 += h6 * (k1d + 2.0 * (k2d + k3d) + k4d)
            x5 += h6 * (k1e + 2.0 * (k2e + k3e) + s6)
            x6 += h6 * (k1f + 2.0 * (k2f + k3f) + k4f)
            # stops: clamp the position, drop velocity that pushes into the stop
            if x2 > xsmax:
                x2 = xsmax
                if x3 > 0.0:
                    x3 = 0.0
            elif x2 < -xsmax:
                x2 = -xsmax
                if x3 < 0.0:
                    x3 = 0.0
            if x5 > stroke:
                x5 = stroke
                if x6 > 0.0:
                    x6 = 0.0
            elif x5 < 0.0:
                x5 = 0.0
                if x6 < 0.0:
                    x6 = 0.0
            if x4 > dpmax:
                x4 = dpmax
            elif x4 < dpmin:
                x4 = dpmin
        self.i = x1
        self.x_s = x2
        self.x_s_dot = x3
        self.dp = x4
        self.position_m = x5
        self.velocity_mps = x6
