"""``ehss-rt identify``: the rig's own plant from open-loop tests (the paper's Section 3).

Run a schedule of open-loop tests on whatever the config drives (:mod:`.session`), or take
existing recordings (``--from``, :mod:`.data`); fit the full model's uncertain parameters to
the recorded positions (:mod:`.fit`); write a plant parameter file in the format of
``config/plant-paper.toml``, a JSON report and a PNG of every test, measured against
simulated (:mod:`.report`). Everything that can be refused is refused before anything moves.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.identify.data import load_test
from ehss_rt.identify.fit import (
    DEFAULT_FIT,
    LINEAR_FIT,
    FitSpec,
    fit,
    nrmse,
    simulate,
    vaf,
)
from ehss_rt.identify.schedule import check_schedule, format_plan, load_schedule
from ehss_rt.plant.full import AMP_INPUT_LIMIT_V
from ehss_rt.plant.params import PlantParams, load_params
from ehss_rt.resources import config_path
from ehss_rt.schema import ConfigError

__all__ = ["identify_plant", "parse_bounds", "PAPER_FIGURES"]

#: Section 3 of the paper, measured on its rig.
PAPER_FIGURES = {"excitation_delay_s": 0.7751, "time_constant_s": 5.985}


def stderr_progress(text: str) -> None:
    print(f"ehss-rt identify: {text}", file=sys.stderr, flush=True)


def parse_bounds(items: Sequence[str]) -> dict[str, tuple[float, float]]:
    """``NAME=LO:HI`` (plant units) -> {name: (lo, hi)}; an empty or bad bound is refused."""
    out: dict[str, tuple[float, float]] = {}
    for item in items:
        name, sep, rng = item.partition("=")
        lo_s, sep2, hi_s = rng.partition(":")
        try:
            if not (sep and sep2):
                raise ValueError
            lo, hi = float(lo_s), float(hi_s)
        except ValueError:
            raise ConfigError(f"--bound {item!r}: expected NAME=LO:HI") from None
        name = name.strip()
        linear = name in LINEAR_FIT  # 0 is a value these may take
        if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi or (
                lo < 0.0 if linear else lo <= 0.0):
            need = "0 <= LO < HI" if linear else "0 < LO < HI"
            raise ConfigError(f"--bound {item!r}: the bound is empty (needs {need})")
        if name == "u_db" and hi >= AMP_INPUT_LIMIT_V:
            raise ConfigError(f"--bound {item!r}: a dead band is below the valve's "
                              f"{AMP_INPUT_LIMIT_V:g} V input range")
        out[name] = (lo, hi)
    return out


def _fit_spec(prior: PlantParams, names: Sequence[str] | None,
              bounds: dict[str, tuple[float, float]], front_end: str) -> FitSpec:
    known = prior.as_dict()
    chosen = tuple(names) if names else DEFAULT_FIT
    for n in (*chosen, *bounds):
        if n not in known:
            raise ConfigError(f"--fit/--bound: {n!r} is not a plant parameter "
                              f"(known: {', '.join(known)})")
    for n in bounds:
        if n not in chosen:
            raise ConfigError(f"--bound {n}: not a fitted parameter (--fit {','.join(chosen)})")
    if len(set(chosen)) != len(chosen):
        raise ConfigError("--fit: a parameter is named twice")
    return FitSpec(names=chosen, bounds=dict(bounds), front_end=front_end)


def identify_plant(cfg: dict[str, Any], *, schedule: str = "default",
                   recordings: Sequence[str] | None = None, out: str | Path | None = None,
                   prior_file: str | None = None, fit_names: Sequence[str] | None = None,
                   bounds: dict[str, tuple[float, float]] | None = None,
                   holdout: Sequence[str] | None = None, record_dir: str | Path | None = None,
                   dry_run: bool = False, plot: bool = True,
                   progress: Callable[[str], None] = stderr_progress) -> dict[str, Any]:
    t_start = time.perf_counter()
    base = Path(cfg["_base_dir"]) if cfg.get("_base_dir") else None
    prior_name = prior_file or cfg["plant"]["parameters"]
    try:
        prior_path = config_path(prior_name, base)
        prior = load_params(str(prior_path))
    except FileNotFoundError:
        raise ConfigError(f"--prior: file not found: {prior_name}") from None
    except ValueError as exc:
        raise ConfigError(str(exc).splitlines()[0]) from None
    front_end = cfg["plant"]["front_end"]
    spec = _fit_spec(prior, fit_names, bounds or {}, front_end)
    result: dict[str, Any] = {"prior": str(prior_path), "fit_names": list(spec.names)}
    runs = []
    dt = 1.0 / cfg["loop"]["rate_hz"]
    sched = None
    if recordings:
        tests = [load_test(r) for r in recordings]  # every file checked before fitting
        result["source"] = "recordings"
    else:
        sched = load_schedule(schedule, prior.stroke, cfg["safety"])
        predictions = check_schedule(sched, prior, dt, cfg["safety"], front_end)
        result["plan"] = [p.__dict__ for p in predictions]
        result["schedule"] = sched.name
        if dry_run:
            result["dry_run"] = True
            result["plan_text"] = format_plan(sched, predictions)
            return result
        progress(format_plan(sched, predictions))
        from ehss_rt.identify.session import run_schedule

        rec_dir = Path(record_dir) if record_dir else Path("runs") / (
            "identify-" + time.strftime("%Y%m%d-%H%M%S"))
        t_tests = time.perf_counter()
        runs = run_schedule(cfg, sched, prior, rec_dir, progress)
        result["tests_wall_s"] = time.perf_counter() - t_tests
        result["source"] = "session"
        result["record_dir"] = str(rec_dir)
        trips = [r for r in runs if r.trip is not None]
        result["runs"] = [{"test": r.spec.name, "recording": r.recording, "trip": r.trip,
                           "stopped_by_rule": r.stopped_by_rule} for r in runs]
        unsafe = [r for r in runs if not r.valve_safe_confirmed]
        result["valve_safe_confirmed"] = not unsafe
        result["valve_safe_reason"] = unsafe[0].valve_safe_reason if unsafe else None
        if trips or unsafe:
            result["trip"] = trips[0].trip if trips else None
            return result
        tests = []
        for r in runs:
            try:
                tests.append(load_test(r.recording))
            except ConfigError as exc:
                progress(f"  {r.spec.name}: not fitted: {exc}")
    if holdout is not None:
        for t in tests:
            t.use = "holdout" if t.name in set(holdout) else "fit"
    if not any(t.use == "fit" for t in tests):
        raise ConfigError("no test left to fit (all held out or refused)")
    progress(f"fitting {', '.join(spec.names)} to {sum(t.use == 'fit' for t in tests)} tests "
             f"({sum(t.n for t in tests if t.use == 'fit')} samples) ...")
    try:
        fr = fit(prior, tests, spec, progress)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    result["fit_wall_s"] = fr.wall_s
    # Each fitted test with its own fitted pressure level; a held-out one with their mean.
    used = [t for t in tests if t.use == "fit"]
    p2_of = {id(t): p for t, p in zip(used, fr.p2_fractions, strict=True)}
    # a held-out test's imbalance is not fitted: the creep its rest shows carries it
    f0_of = {id(t): f for t, f in zip(used, fr.imbalances_n, strict=True)}
    p2_mean = float(np.mean(fr.p2_fractions)) if fr.p2_fractions else 0.5
    sims, per_test = [], {}
    for t in tests:
        s = simulate(fr.params, t, p2_of.get(id(t), p2_mean), front_end, f0_of.get(id(t)))
        sims.append(s)
        per_test[t.name] = {"nrmse": nrmse(t, s), "vaf_pct": vaf(t, s), "used": t.use,
                            "samples": t.n, "recording": t.source,
                            "p2_fraction": p2_of.get(id(t), p2_mean),
                            "noise_m": t.noise_m,
                            "rms_m": float(np.sqrt(np.mean((s - t.position_m) ** 2)))}
    out_path = Path(out) if out else Path("runs") / (
        "identified-" + time.strftime("%Y%m%d-%H%M%S") + ".toml")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    from ehss_rt.identify.report import (
        excitation_figures,
        misfit,
        plant_file_text,
        plot_fit,
        today,
        units_of,
    )

    prior_text = Path(prior_path).read_text()
    units = units_of(prior_text)
    out_path.write_text(plant_file_text(prior_text, Path(prior_path).name, fr,
                                        [t.source for t in tests], today()))
    try:
        identified = load_params(str(out_path))  # the file as written loads as a plant
    except ValueError as exc:  # a --bound let the fit reach a value no plant may have
        raise ConfigError(f"{out_path}: the fitted values make no valid plant: "
                          f"{str(exc).splitlines()[0]}") from None
    params_out: dict[str, Any] = {}
    for name, value in identified.as_dict().items():
        fitted = name in fr.values
        params_out[name] = {"value": value, "stderr": fr.stderr[name] if fitted else None,
                            "unit": units.get(name, ""),
                            "source": "fitted" if fitted else "carried over",
                            **({"identifiable": fr.identifiable[name],
                                "kept_at_prior": name in fr.kept} if fitted else {})}
    from ehss_rt.plant import identify_input_gain

    b0 = identify_input_gain({"parameters": str(out_path), "front_end": front_end})
    result.update({
        "plant_file": str(out_path),
        "parameters": params_out,
        "fit": per_test,
        "held_out": misfit(per_test),
        "worst_pair": None if fr.worst_pair is None else {
            "a": fr.worst_pair[0], "b": fr.worst_pair[1], "correlation": fr.worst_pair[2]},
        "correlation": {"names": list(fr.names), "matrix": fr.correlation.tolist()},
        "combinations": fr.combinations,
        "reduced_chi2": fr.reduced_chi2, "nfev": fr.nfev, "status": fr.status,
        "message": fr.message, "b0_mps_per_v": b0,
    })
    paper_steps = [t for t in tests if t.meta.get("schedule") == "paper"
                   and t.meta.get("kind") == "step"]
    if paper_steps:
        result["paper_section3"] = {"paper": PAPER_FIGURES, "measured": [
            dict(excitation_figures(t), test=t.name) for t in paper_steps]}
    if plot:
        png = out_path.with_suffix(".png")
        result["plot"] = plot_fit(tests, sims, [per_test[t.name]["nrmse"] for t in tests], png,
                                  f"ehss-rt identify: {out_path.name}")
    result["total_wall_s"] = time.perf_counter() - t_start
    import json

    from ehss_rt.report import jsonable

    report_path = out_path.with_suffix(".json")
    result["report"] = str(report_path)
    report_path.write_text(json.dumps(jsonable(result), indent=1))
    return result


def format_result(result: dict[str, Any]) -> str:
    lines = [f"plant file: {result['plant_file']}   (prior: {result['prior']})"]
    lines.append(f"  {'parameter':<10} {'value':>12} {'stderr':>11} {'rel':>7}  source")
    for name, p in result["parameters"].items():
        if p["source"] != "fitted":
            continue
        rel = 100 * p["stderr"] / abs(p["value"]) if p["value"] else math.inf
        tag = "" if p["identifiable"] else "  (not identifiable)"
        if p.get("kept_at_prior"):
            tag = "  (not identifiable: the prior's value kept)"
        lines.append(f"  {name:<10} {p['value']:>12.5g} {p['stderr']:>11.3g} {rel:>6.2g}%  "
                     f"fitted [{p['unit']}]{tag}")
    for name, c in result.get("combinations", {}).items():
        lines.append(f"  {name:<10} {c['value']:>12.5g} {c['stderr']:>11.3g} "
                     f"{100 * c['stderr'] / c['value']:>6.2g}%  identifiable combination")
    wp = result.get("worst_pair")
    if wp:
        lines.append(f"  most correlated pair: {wp['a']} / {wp['b']}: {wp['correlation']:+.4f}")
    lines.append(f"  reduced chi^2 {result['reduced_chi2']:.3g}, {result['nfev']} model runs, "
                 f"fit {result['fit_wall_s']:.1f} s" + (
                     f", tests {result['tests_wall_s']:.1f} s" if "tests_wall_s" in result
                     else ""))
    lines.append(f"  {'test':<14} {'use':<8} {'NRMSE':>8} {'VAF':>8}")
    for name, f in result["fit"].items():
        lines.append(f"  {name:<14} {f['used']:<8} {100 * f['nrmse']:>7.2f}% "
                     f"{f['vaf_pct']:>7.2f}%")
    if "paper_section3" in result:
        ps = result["paper_section3"]
        for m in ps["measured"]:
            lines.append(f"  Section 3, {m['test']}: excitation delay {m['excitation_delay_s']:.4f}"
                         f" s (paper {ps['paper']['excitation_delay_s']} s), time constant "
                         f"{m['time_constant_s']:.4f} s (paper {ps['paper']['time_constant_s']} s)")
    lines.append(f"  b0 of the identified plant: {result['b0_mps_per_v']:.5f} m/s/V "
                 "(controller.do.b0)")
    lines.append(f"  report: {result['report']}" + (f", plot: {result['plot']}"
                                                    if result.get("plot") else ""))
    return "\n".join(lines)
