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

from ehss_rt.plant import equations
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
        "_step",
        "_derivatives",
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
        assert len(self._c) == len(equations.INTERVAL.constants)
        self._step, self._derivatives = equations.scalar(
            equations.INTERVAL, **equations.flags_of(self._amp, self._signed))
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
        """Right-hand side of Eq. 23 at `state`, without the stops (reference solvers);
        generated from the same equations as step() (ehss_rt.plant.equations)."""
        return self._derivatives(self, state, u)

    def step(self, valve_volts: float, dt_s: float) -> None:
        """Advance dt_s with the input held, in ceil(dt_s/h_max) RK4 substeps (the code
        generated from ehss_rt.plant.equations for this plant's options)."""
        self._step(self, valve_volts, dt_s)
