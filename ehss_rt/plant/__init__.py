"""Plant models of the EHSS rig: the full 7-state model and the paper's interval model."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ehss_rt.plant.full import FORCES, FRONT_ENDS, PRESSURE_DYNAMICS, FullPlant
from ehss_rt.plant.interval import COEFFICIENT_NAMES, IntervalPlant
from ehss_rt.plant.params import (
    LAND_REL_TOL,
    PAPER_INTERVALS,
    PlantParams,
    coefficient_intervals,
    compare_intervals,
    is_identified,
    load_params,
    params_from_mapping,
)
from ehss_rt.resources import config_path
from ehss_rt.schema import ConfigError

__all__ = [
    "FullPlant",
    "IntervalPlant",
    "PAPER_INTERVALS",
    "PLANT_DEFAULTS",
    "PlantParams",
    "b0_from_plant_file",
    "coefficient_intervals",
    "compare_intervals",
    "format_model_report",
    "identify_input_gain",
    "load_params",
    "make_plant",
    "override_params",
    "model_report",
    "resolve_plant_config",
]

MODELS: tuple[str, ...] = ("full", "interval")

# Defaults of the [plant] config section. i_fs_a and tau_s default to the parameter file's
# i_fs and tau (None here), so the file stays the single place those are set.
PLANT_DEFAULTS: dict[str, Any] = {
    "model": "full",
    "front_end": "amplifier",
    "force": "two_solenoid",
    "pressure_dynamics": "chambers",
    "parameters": "plant-paper.toml",
    "substeps": 4,
    "initial_position_m": 0.05,
    "initial_p2_fraction": 0.5,
    "i_fs_a": None,
    "tau_s": None,
    "coefficients": "mid",
    "seed": 0,
    # Per-run overrides (a sweep point, `--set plant.params.beta=...`): entries of the
    # parameter file by name, and interval-model coefficients a1..a10 (None = unchanged).
    "params": {},
    "a": {},
}


def resolve_plant_config(
    plant_cfg: dict[str, Any] | None, base_dir: Path | str | None = None
) -> tuple[dict[str, Any], PlantParams]:
    """Fill defaults into a [plant] section, check it, and load its parameter file.

    Unknown keys raise ValueError (a misspelt key would otherwise silently fall back to a
    default). Keys starting with "_" are metadata of the config loader: "_base_dir" (the
    directory of the config file, "" for none) is used when base_dir is not given; others
    are ignored.
    """
    cfg = {}
    for key, value in (plant_cfg or {}).items():
        if key.startswith("_"):
            if key == "_base_dir" and base_dir is None and value:
                base_dir = value
            continue
        if key not in PLANT_DEFAULTS:
            raise ValueError(f"[plant]: unknown key '{key}' (known: {', '.join(PLANT_DEFAULTS)})")
        cfg[key] = value
    merged = {**PLANT_DEFAULTS, **cfg}
    if merged["model"] not in MODELS:
        raise ValueError(f"[plant] model must be one of {MODELS}, got {merged['model']!r}")
    if merged["front_end"] not in FRONT_ENDS:
        raise ValueError(
            f"[plant] front_end must be one of {FRONT_ENDS}, got {merged['front_end']!r}"
        )
    if merged["force"] not in FORCES:
        raise ValueError(f"[plant] force must be one of {FORCES}, got {merged['force']!r}")
    if merged["pressure_dynamics"] not in PRESSURE_DYNAMICS:
        raise ValueError(f"[plant] pressure_dynamics must be one of {PRESSURE_DYNAMICS}, "
                         f"got {merged['pressure_dynamics']!r}")
    params = load_params(str(merged["parameters"]), base_dir)
    params = override_params(params, merged["params"] or {})
    if merged["model"] == "interval" and (params.f_c or params.u_db):
        raise ValueError("[plant] f_c and u_db (Coulomb friction, valve dead band) are not in "
                         "the interval model (Eq. 23): use model = 'full'")
    merged["a"] = _coefficient_overrides(merged["a"] or {})
    if merged["i_fs_a"] is None:
        merged["i_fs_a"] = params.i_fs
    if merged["tau_s"] is None:
        merged["tau_s"] = params.tau
    for key in ("initial_position_m", "initial_p2_fraction", "i_fs_a", "tau_s"):
        v = merged[key]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"[plant] {key} must be a number, got {v!r}")
        merged[key] = float(v)
    for key in ("substeps", "seed"):
        v = merged[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"[plant] {key} must be an integer, got {v!r}")
    merged["_base_dir"] = None if base_dir is None else str(base_dir)
    return merged, params


def make_plant(
    plant_cfg: dict[str, Any] | None = None, base_dir: Path | str | None = None
) -> FullPlant | IntervalPlant:
    """Build the plant a resolved [plant] config section describes (missing keys: defaults).

    base_dir is where a relative `parameters` file name is looked up first (the directory
    of the config that names it), then the shipped config/.
    """
    cfg, params = resolve_plant_config(plant_cfg, base_dir)
    common: dict[str, Any] = {
        "front_end": cfg["front_end"],
        "force": cfg["force"],
        "substeps": cfg["substeps"],
        "initial_position_m": cfg["initial_position_m"],
        "initial_p2_fraction": cfg["initial_p2_fraction"],
        "i_fs_a": cfg["i_fs_a"],
        "tau_s": cfg["tau_s"],
    }
    if cfg["model"] == "interval":  # Eq. 23d is already the paper's (see interval.py)
        return IntervalPlant(params, coefficients=cfg["coefficients"], seed=cfg["seed"],
                             overrides=cfg["a"], **common)
    return FullPlant(params, pressure_dynamics=cfg["pressure_dynamics"], **common)


def override_params(params: PlantParams, given: dict[str, Any]) -> PlantParams:
    """The parameter file's values with some replaced (None = keep); checked like the file."""
    changes = {k: v for k, v in given.items() if v is not None}
    if not changes:
        return params
    return params_from_mapping({**params.as_dict(), **changes}, source="[plant.params]")


def _coefficient_overrides(given: dict[str, Any]) -> dict[str, float]:
    out = {}
    for name, v in given.items():
        if name not in COEFFICIENT_NAMES:
            raise ValueError(f"[plant.a]: unknown coefficient '{name}' (known: a1..a10)")
        if v is not None:
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"[plant.a] {name} must be a number, got {v!r}")
            out[name] = float(v)
    return out


def model_report(
    plant_cfg: dict[str, Any] | None = None, base_dir: Path | str | None = None
) -> dict[str, Any]:
    """Data behind `ehss-rt model [--json]`: a1..a10 from the parameter file beside the
    paper's Remark II intervals. JSON-serialisable (tuples become lists)."""
    cfg, params = resolve_plant_config(plant_cfg, base_dir)
    rows = compare_intervals(params)
    report: dict[str, Any] = {
        "parameters_file": str(config_path(str(cfg["parameters"]), _as_path(cfg["_base_dir"]))),
        "model": cfg["model"],
        "front_end": cfg["front_end"],
        "land_rel_tol": LAND_REL_TOL,
        "coefficients": [
            {
                **row,
                "ours": list(row["ours"]),
                "paper": list(row["paper"]),
                "overlap": None if row["overlap"] is None else list(row["overlap"]),
            }
            for row in rows
        ],
        "all_ok": all(row["ok"] for row in rows),
        "parameters": params.as_dict(),
        "derived": {"A_a": params.A_a, "A_b": params.A_b, "n": params.n},
        "notes": [
            "a1..a6, a9, a10 must land within the paper's interval (rel tol "
            f"{LAND_REL_TOL:g}); a7, a8 depend on unrecoverable parameters and must overlap.",
            "a7, a8 use the paper's printed formulas (Eq. 17 sign slip included); the full "
            "plant integrates Eq. 13/14 per chamber (plant.pressure_dynamics = 'paper': "
            "Eq. 17 as printed).",
            "The paper's a7 lower end 0 ignores the -n sqrt(p2) term; over p2 in [0, p_s] a7 "
            "goes negative.",
        ],
    }
    if cfg["model"] == "interval":
        plant = IntervalPlant(params, coefficients=cfg["coefficients"], seed=cfg["seed"])
        report["interval_selection"] = cfg["coefficients"]
        report["interval_seed"] = cfg["seed"]
        report["interval_values"] = dict(plant.coefficients)
    return report


def _as_path(base_dir: Path | str | None) -> Path | None:
    return None if base_dir is None else Path(base_dir)


def _fmt(x: float) -> str:
    if x == 0.0:
        return "0"
    if not math.isfinite(x):
        return str(x)
    return f"{x:.5g}"


def _fmt_ival(lo: float, hi: float) -> str:
    if lo == hi:
        return _fmt(lo)
    return f"[{_fmt(lo)}, {_fmt(hi)}]"


def format_model_report(report: dict[str, Any]) -> str:
    """A readable table of model_report()'s result."""
    lines = [
        f"parameters: {report['parameters_file']}",
        f"model: {report['model']}, front end: {report['front_end']}",
        "",
    ]
    header = ("coef", "ours", "paper", "check", "ok", "lo diff", "hi diff", "overlap")
    table = [header]
    for row in report["coefficients"]:
        table.append(
            (
                row["name"],
                _fmt_ival(*row["ours"]),
                _fmt_ival(*row["paper"]),
                row["criterion"],
                "yes" if row["ok"] else "NO",
                f"{row['lo_diff']:+.2e}",
                f"{row['hi_diff']:+.2e}",
                f"{100.0 * row['overlap_fraction']:.1f} %",
            )
        )
    widths = [max(len(r[c]) for r in table) for c in range(len(header))]
    for k, r in enumerate(table):
        lines.append("  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    lines.append("")
    lines.append(
        "diff: (ours - paper) at each end, relative to the paper's largest end; "
        "overlap: share of the paper's interval covered by ours."
    )
    lines.append("all coefficients land/overlap: " + ("yes" if report["all_ok"] else "NO"))
    if "interval_values" in report:
        lines.append("")
        lines.append(
            f"interval model coefficients ({report['interval_selection']}, "
            f"seed {report['interval_seed']}):"
        )
        for name, v in report["interval_values"].items():
            lines.append(f"  {name} = {_fmt(v)}")
    for note in report.get("notes", []):
        lines.append(f"note: {note}")
    return "\n".join(lines)


IDENTIFY_U_V = 1.5


def identify_input_gain(plant_cfg: dict[str, Any] | None = None, base_dir: Path | str | None = None,
                        u_v: float = IDENTIFY_U_V, seconds: float = 2.0,
                        dt_s: float = 1e-3) -> float:
    """The input gain b0 [m/s/V] of dx_l/dt = b0 u + rho, from an open-loop step on the model.

    The paper's Section 3 does an open-loop test on the rig; this does one on the configured
    plant: +u_v and -u_v from rest, the steady load velocity over u, averaged over both signs
    (the rod side makes them differ). The solenoid force goes as i|i|, so the secant gain grows
    with |u|; 1.5 V is the STA's largest command on the paper's step (k1 sqrt(0.1 m) = 1.49 V).
    A leg ends early, on the velocity it has then, when the load comes within 10 mm of a stroke
    end: a fast plant (the interval box's upper a7) would otherwise be stopped by the end stop
    and read as half its gain.
    """
    gains = []
    for sign in (1.0, -1.0):
        plant = make_plant(plant_cfg, base_dir)
        stroke_m = plant.params.stroke
        for _ in range(round(seconds / dt_s)):
            plant.step(sign * u_v, dt_s)
            if not 0.01 <= plant.position_m <= stroke_m - 0.01:
                break
        gains.append(plant.velocity_mps / (sign * u_v))
    return 0.5 * (gains[0] + gains[1])


def b0_from_plant_file(plant_cfg: dict[str, Any]) -> float:
    """``controller.do.b0 = "from-plant-file"``: the input gain of the parameter file
    configured as ``plant.parameters``, which must be one `ehss-rt identify` wrote (the rig's
    own plant, not the shipped reconstruction). The same open-loop test as the identification
    report's ``b0_mps_per_v``: that file, on the configured valve front end, no other override.
    Raises ConfigError (one line) for any other file or a gain that is not positive."""
    base_dir = plant_cfg.get("_base_dir") or None
    name = str(plant_cfg.get("parameters", PLANT_DEFAULTS["parameters"]))
    path = config_path(name, Path(base_dir) if base_dir else None)
    if not is_identified(path):
        raise ConfigError(f"controller.do.b0 = 'from-plant-file': plant.parameters = {name!r} "
                         "was not written by `ehss-rt identify`; identify the rig's plant and "
                         "configure that file, or set controller.do.b0")
    b0 = identify_input_gain({"parameters": str(path),
                              "front_end": plant_cfg.get("front_end", "amplifier")})
    if not b0 > 0.0:
        raise ConfigError(f"controller.do.b0 = 'from-plant-file': the open-loop test on {name} "
                         f"gives {b0:.3g} m/s/V, no gain both ways; set controller.do.b0")
    return b0
