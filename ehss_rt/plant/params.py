"""Rig parameters, and the a1..a10 coefficient intervals of the paper's Remark II."""

from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from ehss_rt.resources import config_path

__all__ = [
    "PAPER_INTERVALS",
    "PlantParams",
    "coefficient_intervals",
    "compare_intervals",
    "load_params",
    "is_identified",
    "IDENTIFIED_MARK",
    "LAND_REL_TOL",
]

#: The first line of a parameter file `ehss-rt identify` wrote ends with this.
IDENTIFIED_MARK = "SI units throughout: IDENTIFIED by"


@dataclass(frozen=True)
class PlantParams:
    """All physical parameters of the rig, SI units (see config/plant-paper.toml)."""

    N: float  # coil turns
    R1: float  # 1/H
    R2: float  # 1/H
    R: float  # ohm
    i_rated: float  # A
    m_s: float  # kg
    b: float  # N s/m
    k: float  # N/m
    x_s_max: float  # m
    bore: float  # m
    rod: float  # m
    stroke: float  # m
    m_l: float  # kg
    b_l: float  # N s/m
    p_s: float  # Pa
    beta: float  # Pa
    c_d: float  # -
    rho: float  # kg/m^3
    omega: float  # m
    v_i: float  # m^3
    v_f: float  # m^3
    v_p1: float  # m^3
    v_p2: float  # m^3
    i_fs: float  # A
    tau: float  # s
    # Not in the paper's model (0 = none): what `ehss-rt identify --fit ...,f_c,u_db` can
    # find on a rig. Optional in a parameter file.
    f_c: float = 0.0  # N, Coulomb friction of the load (smoothed, see plant/full.py)
    u_db: float = 0.0  # V, the valve's dead band, referred to its input

    @property
    def A_a(self) -> float:
        """Piston (cap side) area, m^2."""
        return math.pi / 4.0 * self.bore * self.bore

    @property
    def A_b(self) -> float:
        """Annulus (rod side) area, m^2."""
        return math.pi / 4.0 * (self.bore * self.bore - self.rod * self.rod)

    @property
    def n(self) -> float:
        """Area ratio A_b/A_a (Eq. 15)."""
        return self.A_b / self.A_a

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


_FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(PlantParams))

#: Keys a parameter file may leave out, with the value they then take.
OPTIONAL_KEYS: dict[str, float] = {"f_c": 0.0, "u_db": 0.0}

# Names whose value must be strictly positive for the model to make sense (a zero mass,
# volume or time constant would divide by zero in the plant).
_POSITIVE = frozenset(_FIELD_NAMES) - set(OPTIONAL_KEYS)


def _validate(p: PlantParams, source: str) -> None:
    for name in _POSITIVE:
        if not getattr(p, name) > 0.0:
            raise ValueError(f"{source}: parameter '{name}' must be > 0, got {getattr(p, name)}")
    if not 0.0 <= p.f_c < p.p_s * p.A_a:  # beyond the cylinder's force nothing could move
        raise ValueError(f"{source}: parameter 'f_c' must lie in [0, p_s*A_a = "
                         f"{p.p_s * p.A_a:.4g} N), got {p.f_c}")
    if not 0.0 <= p.u_db < 10.0:
        raise ValueError(f"{source}: parameter 'u_db' must lie in [0, 10) V, got {p.u_db}")
    if p.rod >= p.bore:
        raise ValueError(f"{source}: parameter 'rod' must be smaller than 'bore'")
    # Eq. 14: v2 = v_f - A_b x_l must stay positive up to the end stop.
    if p.v_f + p.v_p2 <= p.A_b * p.stroke:
        raise ValueError(
            f"{source}: parameter 'v_f' (+ v_p2) must exceed A_b*stroke = {p.A_b * p.stroke:.4g}"
        )
    # Eq. 2: R_l = R2 - R1 x_s must stay positive over the spool travel.
    if p.R2 - p.R1 * p.x_s_max <= 0.0:
        raise ValueError(f"{source}: parameter 'R2' must exceed R1*x_s_max")


def params_from_mapping(data: dict[str, Any], source: str = "parameters") -> PlantParams:
    """Build PlantParams from a flat mapping; unknown or missing keys raise ValueError."""
    for key in data:
        if key not in _FIELD_NAMES:
            raise ValueError(f"{source}: unknown parameter key '{key}'")
    values: dict[str, float] = {}
    for name in _FIELD_NAMES:
        if name not in data:
            if name in OPTIONAL_KEYS:
                values[name] = OPTIONAL_KEYS[name]
                continue
            raise ValueError(f"{source}: missing parameter key '{name}'")
        v = data[name]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"{source}: parameter key '{name}' must be a number, got {v!r}")
        values[name] = float(v)
    p = PlantParams(**values)
    _validate(p, source)
    return p


def load_params(name: str = "plant-paper.toml", base_dir: Path | str | None = None) -> PlantParams:
    """Load a parameter file, resolved by ehss_rt.resources.config_path."""
    path = config_path(name, Path(base_dir) if base_dir is not None else None)
    return _read_params(str(path), path.stat().st_mtime_ns)


def is_identified(path: Path) -> bool:
    """Whether `ehss-rt identify` wrote the parameter file at ``path`` (its two header lines:
    IDENTIFIED_MARK, then "`ehss-rt identify` on <date> from ...")."""
    try:
        with open(path, encoding="utf-8") as fh:
            first, second = fh.readline(), fh.readline()
    except (OSError, UnicodeDecodeError):
        return False
    return first.rstrip().endswith(IDENTIFIED_MARK) and "`ehss-rt identify`" in second


@functools.lru_cache(maxsize=64)
def _read_params(path: str, mtime_ns: int) -> PlantParams:
    """One parse per file version: a sweep builds thousands of plants from one file
    (PlantParams is frozen, so sharing it is safe)."""
    with open(path, "rb") as fh:
        data = tomllib.load(fh)
    return params_from_mapping(data, source=path)


# Remark II, as printed. a7 is printed "[315.55, 0] x 10^7" and a8 "1.64e6 [2.9, 1.4]"
# (upper end first); stored here lo <= hi. a5, a6, a9, a10 are points.
PAPER_INTERVALS: dict[str, tuple[float, float]] = {
    "a1": (7.124e-3, 7.159e-3),
    "a2": (22.79e-3, 22.91e-3),
    "a3": (0.9828, 0.9876),
    "a4": (137.268, 138.628),
    "a5": (200.0, 200.0),
    "a6": (2400.0, 2400.0),
    "a7": (0.0, 315.55e7),
    "a8": (1.64e6 * 1.4, 1.64e6 * 2.9),
    "a9": (0.0001256, 0.0001256),
    "a10": (40.0, 40.0),
}

# a1..a6, a9, a10 must land within the paper's interval widened by this relative tolerance
# (the paper prints 4..6 significant digits).
LAND_REL_TOL = 1e-3

# a7 and a8 hinge on the unrecoverable parameters: they are only required to overlap.
_OVERLAP_ONLY = frozenset({"a7", "a8"})


def coefficient_intervals(p: PlantParams) -> dict[str, tuple[float, float]]:
    """a1..a10 with the paper's formulas over x_s in +/-x_s_max, x_l in [0, stroke] and
    p1, p2 in [0, p_s].

    Each a_i is monotonic in each variable it depends on, so the extremes sit at the ends of
    the ranges and are evaluated there exactly. a7 and a8 use the paper's printed formulas
    (with the sign slip of Eq. 17, the n*A_b term subtracted), because those are what its
    intervals were computed with; the plant itself integrates Eq. 13/14.
    """
    n2 = p.N * p.N
    rl_lo = p.R2 - p.R1 * p.x_s_max  # Eq. 2 at x_s = +x_s_max
    rl_hi = p.R2 + p.R1 * p.x_s_max  # at x_s = -x_s_max
    a1 = (rl_lo / n2, rl_hi / n2)
    a2 = (p.R * rl_lo / n2, p.R * rl_hi / n2)
    a3 = (p.R1 / rl_hi, p.R1 / rl_lo)
    a4 = (n2 * p.R1 / (2.0 * rl_hi * rl_hi * p.m_s), n2 * p.R1 / (2.0 * rl_lo * rl_lo * p.m_s))
    a5 = p.b / p.m_s
    a6 = p.k / p.m_s

    a_a, a_b, n = p.A_a, p.A_b, p.n
    # Total volumes under Eq. 13/14: chamber 1 smallest at x_l = 0, chamber 2 at x_l = stroke.
    v1_min = p.v_i + p.v_p1
    v1_max = p.v_i + a_a * p.stroke + p.v_p1
    v2_min = p.v_f - a_b * p.stroke + p.v_p2
    v2_max = p.v_f + p.v_p2
    sq_ps = math.sqrt(p.p_s)
    kq = p.beta * p.c_d * p.omega / math.sqrt(p.rho)
    # a7: first term largest at p1 = 0, x_l = 0; second (subtracted) largest at p2 = p_s,
    # x_l = stroke; the two pressures are independent.
    a7 = (-kq * n * sq_ps / v2_min, kq * sq_ps / v1_min)
    # a8 decreases along the stroke: A_a/v1 falls and n A_b/v2 rises with x_l.
    a8 = (
        p.beta * (a_a / v1_max - n * a_b / v2_min),
        p.beta * (a_a / v1_min - n * a_b / v2_max),
    )
    a9 = a_a / p.m_l
    a10 = p.b_l / p.m_l
    return {
        "a1": a1,
        "a2": a2,
        "a3": a3,
        "a4": a4,
        "a5": (a5, a5),
        "a6": (a6, a6),
        "a7": a7,
        "a8": a8,
        "a9": (a9, a9),
        "a10": (a10, a10),
    }


def compare_intervals(p: PlantParams) -> list[dict[str, Any]]:
    """For each a_i: our interval beside the paper's, whether it lands/overlaps, and the
    differences.

    Row keys: name, ours, paper, criterion ("lands" or "overlaps"), ok, lo_diff, hi_diff
    (ours - paper at each end, relative to the paper's largest end magnitude), overlap
    (the common interval or None) and overlap_fraction (share of the paper's interval
    covered by ours; 1.0 for a matching point).
    """
    ours = coefficient_intervals(p)
    rows: list[dict[str, Any]] = []
    for name, (plo, phi) in PAPER_INTERVALS.items():
        olo, ohi = ours[name]
        scale = max(abs(plo), abs(phi))
        lo_diff = (olo - plo) / scale
        hi_diff = (ohi - phi) / scale
        c_lo, c_hi = max(olo, plo), min(ohi, phi)
        overlap = (c_lo, c_hi) if c_lo <= c_hi else None
        width = phi - plo
        if name in _OVERLAP_ONLY:
            criterion = "overlaps"
            ok = overlap is not None
        else:
            criterion = "lands"
            tol = LAND_REL_TOL * scale
            ok = olo >= plo - tol and ohi <= phi + tol
        if width > 0.0:
            frac = 0.0 if overlap is None else (c_hi - c_lo) / width
        else:
            # A printed point is matched to its printed precision, not exactly.
            frac = 1.0 if ok else 0.0
        rows.append(
            {
                "name": name,
                "ours": (olo, ohi),
                "paper": (plo, phi),
                "criterion": criterion,
                "ok": ok,
                "lo_diff": lo_diff,
                "hi_diff": hi_diff,
                "overlap": overlap,
                "overlap_fraction": frac,
            }
        )
    return rows
