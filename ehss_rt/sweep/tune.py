"""``ehss-rt tune``: gains for the worst point of a box, by differential evolution.

The spec's points (its sampling; corners are the usual choice, where the worst case sits)
are the training set. Every candidate of a generation is run on every training point as one
sweep (batches over the engine), so a generation costs one batch evaluation. The cost of a
candidate is its worst settling time over the training points, with every violated
constraint added as a penalty larger than any settling time:

- a trip or a refused point, or a point that does not settle: the run's length, plus the
  final error relative to the step (so that "closer" still ranks better);
- overshoot above ``overshoot_max_pct``, ||u||_inf above ``u_inf_max_v``, TV(u) above
  ``tv_max_v``: the run's length times the relative excess.

A held-out sample of points (Latin hypercube over the spec's dimensions, another seed)
then compares the base gains and the tuned ones: worst, median, distributions.

::

    [tune]
    controller = "sta_do"        # the spec's controller to tune (name)
    maxiter = 12                 # generations
    popsize = 5                  # candidates per generation = popsize x number of gains
    seed = 1
    holdout = 100                # held-out points for the before/after report
    overshoot_max_pct = 2.0
    u_inf_max_v = 10.0           # default: the base config's safety.u_max_v
    tv_max_v = 100.0             # TV(u) bound, V
    [tune.gains]                 # run-config keys and their search range
    "controller.sta.k1" = [2.0, 15.0]
    "controller.sta.k2" = [0.001, 0.2]
"""

from __future__ import annotations

import copy
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.config import ConfigError
from ehss_rt.sweep.spec import Spec, _probe, sample

TUNE_KEYS = ("controller", "maxiter", "popsize", "seed", "holdout", "overshoot_max_pct",
             "u_inf_max_v", "tv_max_v", "gains", "log_gains")
PENALTY_KEYS = ("overshoot_pct", "u_inf", "u_total_variation")


def _settings(spec: Spec) -> dict[str, Any]:
    t = spec.tune
    where = spec.path.name
    for k in t:
        if k not in TUNE_KEYS:
            raise ConfigError(f"{where}: tune: unknown key {k!r} (known: {', '.join(TUNE_KEYS)})")
    gains = t.get("gains")
    if not isinstance(gains, dict) or not gains:
        raise ConfigError(f"{where}: tune.gains: name the gains to tune and their ranges")
    names = [c.name for c in spec.controllers]
    ctrl = t.get("controller", names[0])
    if ctrl not in names:
        raise ConfigError(f"{where}: tune.controller {ctrl!r} is not one of the spec's "
                          f"controllers ({', '.join(names)})")
    bounds = []
    for key, rng in gains.items():
        if (not isinstance(rng, list) or len(rng) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in rng)):
            raise ConfigError(f"{where}: tune.gains.{key}: a range is [low, high]")
        if not rng[0] < rng[1]:
            raise ConfigError(f"{where}: tune.gains.{key}: empty or inverted range {rng}")
        bounds.append((float(rng[0]), float(rng[1])))
    base = spec.base_config()
    out = {
        "controller": ctrl, "keys": list(gains), "bounds": bounds,
        "log": set(t.get("log_gains", [])),
        "maxiter": int(t.get("maxiter", 10)), "popsize": int(t.get("popsize", 5)),
        "seed": int(t.get("seed", 0)), "holdout": int(t.get("holdout", 50)),
        "overshoot_max_pct": float(t.get("overshoot_max_pct", 2.0)),
        "u_inf_max_v": float(t.get("u_inf_max_v", base["safety"]["u_max_v"])),
        "tv_max_v": float(t.get("tv_max_v", 1e9)),
    }
    for k in ("maxiter", "popsize", "holdout"):
        if out[k] < 1:
            raise ConfigError(f"{where}: tune.{k} must be >= 1")
    unknown = out["log"] - set(out["keys"])
    if unknown:
        raise ConfigError(f"{where}: tune.log_gains: {sorted(unknown)} are not tuned gains")
    choice = next(c for c in spec.controllers if c.name == ctrl)
    for key, (lo, hi) in zip(out["keys"], bounds, strict=True):  # both ends through the schema
        for v in (lo, hi):
            _probe(spec, spec.base_path(), {**spec.fixed, "controller.kind": choice.kind,
                                            **choice.set, key: v})
    return out


def _cost(metrics: dict[str, np.ndarray], duration_s: float, s: dict[str, Any]) -> float:
    """Worst settling over the points, each violation a penalty above any settling time."""
    settled = metrics["settled"].astype(bool) & (metrics["trip"] == 0)
    ts = np.where(settled, metrics["settling_time_s"], duration_s)
    err = np.nan_to_num(metrics["final_error_m"] / 0.1, nan=10.0)  # relative to the step
    ts = ts + np.where(settled, 0.0, duration_s * (1.0 + np.minimum(err, 10.0)))
    over = np.nan_to_num(metrics["overshoot_pct"], nan=100.0)
    ts = ts + duration_s * np.maximum(0.0, over - s["overshoot_max_pct"]) / max(
        s["overshoot_max_pct"], 1e-9)
    u_inf = np.nan_to_num(metrics["u_inf"], nan=1e3)
    ts = ts + duration_s * np.maximum(0.0, u_inf - s["u_inf_max_v"]) / s["u_inf_max_v"]
    tv = np.nan_to_num(metrics["u_total_variation"], nan=1e9)
    ts = ts + duration_s * np.maximum(0.0, tv - s["tv_max_v"]) / s["tv_max_v"]
    return float(np.max(ts))


def tune(spec: Spec, engine: str = "local", workers: int | None = None,
         scheduler: str | None = None, out_dir: Path | None = None,
         maxiter: int | None = None, popsize: int | None = None, holdout: int | None = None,
         progress: bool | None = None, plots: bool = True) -> dict[str, Any]:
    from scipy.optimize import differential_evolution

    from ehss_rt.sweep import default_out_dir, engine_client, run_points

    s = _settings(spec)
    s["maxiter"] = maxiter or s["maxiter"]
    s["popsize"] = popsize or s["popsize"]
    s["holdout"] = holdout or s["holdout"]
    choice = next(c for c in spec.controllers if c.name == s["controller"])
    keys, bounds = s["keys"], s["bounds"]
    log = [k in s["log"] for k in keys]
    unit_bounds = [(np.log(lo), np.log(hi)) if lg else (lo, hi)
                   for (lo, hi), lg in zip(bounds, log, strict=True)]
    duration_s = (float(spec.fixed["loop.duration_s"]) if "loop.duration_s" in spec.fixed
                  else spec.base_config()["loop"]["duration_s"])
    train = spec.plant_points
    history: list[dict[str, Any]] = []
    t0 = time.monotonic()

    def gains_of(x: np.ndarray) -> dict[str, float]:
        return {k: float(np.exp(v) if lg else v) for k, v, lg in zip(keys, x, log, strict=True)}

    def points_for(gains: dict[str, float], plant_points: list[dict[str, Any]]
                   ) -> list[dict[str, Any]]:
        return [{"point": i, "controller": choice.name,
                 "overrides": {**spec.fixed, "controller.kind": choice.kind, **choice.set,
                               **p, **gains}} for i, p in enumerate(plant_points)]

    with engine_client(engine, scheduler, workers) as client:
        out_dir = out_dir or default_out_dir(spec, "tunes")
        out_dir.mkdir(parents=True, exist_ok=True)

        def evaluate(pop: np.ndarray) -> np.ndarray:
            """One generation (gains x candidates) as one sweep."""
            cands = [gains_of(pop[:, j]) for j in range(pop.shape[1])]
            pts = [p for g in cands for p in points_for(g, train)]
            run = run_points(spec, pts, engine, workers, None, scheduler, None, progress,
                             client=client, label=f"tune gen {len(history) + 1}")
            costs = []
            n = len(train)
            for j in range(len(cands)):
                rows = range(j * n, (j + 1) * n)
                if any(r not in run.results for r in rows):
                    costs.append(1e9)  # a lost batch: this candidate is not known
                    continue
                m = {k: np.array([run.results[r][k] for r in rows]) for k in (
                    "settled", "settling_time_s", "trip", "final_error_m", *PENALTY_KEYS)}
                costs.append(_cost(m, duration_s, s))
            best = int(np.argmin(costs))
            history.append({"generation": len(history) + 1, "best_cost": costs[best],
                            "best_gains": cands[best], "median_cost": float(np.median(costs)),
                            "candidates": len(cands),
                            "wall_s": time.monotonic() - t0})
            if progress is not False:  # one line per generation, terminal or not
                gains = ", ".join(f"{k.split('.')[-1]} {v:.4g}" for k, v in cands[best].items())
                print(f"tune: generation {len(history)}: best {costs[best]:.3f} s ({gains}), "
                      f"median {np.median(costs):.3f} s, {time.monotonic() - t0:.0f} s",
                      file=sys.stderr, flush=True)
            return np.array(costs)

        result = differential_evolution(
            evaluate, unit_bounds, seed=s["seed"], maxiter=s["maxiter"], popsize=s["popsize"],
            vectorized=True, updating="deferred", polish=False, tol=0.0, init="latinhypercube")
        tuned = gains_of(result.x)
        base_cfg = spec.base_config()
        from ehss_rt.sweep.engine import point_config

        before_cfg = point_config(str(spec.base_path()), {**spec.fixed,
                                                          "controller.kind": choice.kind,
                                                          **choice.set})
        before = {k: _lookup(before_cfg, k) for k in keys}
        # Held out: another sample of the spec's box, not the training points.
        held = copy.copy(spec)
        held.method, held.samples, held.seed = "lhs", s["holdout"], spec.seed + 1000
        held_points = sample(held) if spec.dims else list(train)
        report = {}
        tables = {}
        for label, gains in (("before", {}), ("after", tuned)):
            pts = points_for(gains, held_points)
            run = run_points(spec, pts, engine, workers, None, scheduler, None, progress,
                             client=client, label=f"held-out {label}")
            from ehss_rt.sweep import results as res

            dim_keys = [d.key for d in spec.dims]
            table = res.build_table(pts, dim_keys, run.results)
            tables[label] = table
            report[label] = res.summarise(table, dim_keys, duration_s)[choice.name]
    preset = out_dir / f"tuned-{choice.name}.toml"
    write_preset(preset, spec, choice.kind, tuned, result.fun, duration_s)
    files = {"preset": str(preset)}
    if plots:
        files["before_after"] = str(plot_before_after(tables, out_dir, duration_s))
        files["convergence"] = str(plot_convergence(history, out_dir))
    out = {
        "spec": str(spec.path), "controller": choice.name, "kind": choice.kind,
        "gains_before": before, "gains_after": tuned, "cost": float(result.fun),
        "training_points": len(train), "holdout_points": len(held_points),
        "generations": len(history),
        "evaluations": sum(h["candidates"] for h in history) * len(train),
        "wall_s": time.monotonic() - t0, "duration_s": duration_s, "constraints": {
            "overshoot_max_pct": s["overshoot_max_pct"], "u_inf_max_v": s["u_inf_max_v"],
            "tv_max_v": s["tv_max_v"]},
        "before": report["before"], "after": report["after"], "history": history,
        "out_dir": str(out_dir), "files": files, "base": str(base_cfg["_source"]),
    }
    from ehss_rt.sweep.results import write_summary

    write_summary(out, out_dir)
    return out


def _lookup(cfg: dict[str, Any], dotted: str) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        node = node[part]
    if node is None and dotted.startswith("controller."):
        from ehss_rt.control import PRESETS

        return PRESETS[cfg["controller"]["preset"]].get(dotted.split(".")[-1])
    return node


def write_preset(path: Path, spec: Spec, kind: str, gains: dict[str, float], cost: float,
                 duration_s: float) -> None:
    """A run config with the tuned gains (and the spec's fixed settings) that ``ehss-rt run``
    takes as it is."""
    from ehss_rt.sweep.spec import _toml

    tables: dict[str, dict[str, Any]] = {}
    merged = {k: v for k, v in spec.fixed.items()
              if not k.startswith(("loop.clock", "record.", "loop.duration_s"))}
    merged.update({"controller.kind": kind, **gains})
    for dotted, value in merged.items():
        section, _, key = dotted.rpartition(".")
        tables.setdefault(section, {})[key] = value
    lines = [f"# Tuned by `ehss-rt tune {spec.path.name}`: worst-case cost {cost:.3f} s over "
             f"the spec's points ({duration_s:g} s runs).",
             "# Run it: ehss-rt run THIS_FILE --clock virtual", ""]
    for section in sorted(tables, key=lambda s: (s.count("."), s)):
        lines.append(f"[{section}]")
        for key, value in tables[section].items():
            lines.append(f"{key} = {_toml(value)}")
        lines.append("")
    path.write_text("\n".join(lines))


def plot_before_after(tables: dict[str, dict[str, np.ndarray]], out_dir: Path,
                      duration_s: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for label, t in tables.items():
        ts = np.where(t["settled"], t["settling_time_s"], duration_s)
        axes[0].hist(ts, bins=30, range=(0, duration_s), histtype="step", lw=1.5, label=label)
        axes[1].hist(np.nan_to_num(t["overshoot_pct"]), bins=30, histtype="step", lw=1.5,
                     label=label)
        axes[2].hist(np.nan_to_num(t["u_inf"]), bins=30, histtype="step", lw=1.5, label=label)
    axes[0].set_xlabel(f"settling time [s] (not settled: {duration_s:g})")
    axes[1].set_xlabel("overshoot [%]")
    axes[2].set_xlabel("||u||_inf [V]")
    axes[0].set_ylabel("held-out points")
    axes[0].legend()
    fig.tight_layout()
    path = out_dir / "before_after.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_convergence(history: list[dict[str, Any]], out_dir: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    gen = [h["generation"] for h in history]
    ax.plot(gen, [h["best_cost"] for h in history], "o-", label="best")
    ax.plot(gen, [h["median_cost"] for h in history], ".--", label="median")
    ax.set_yscale("log")
    ax.set_xlabel("generation")
    ax.set_ylabel("worst-case cost [s]")
    ax.legend()
    fig.tight_layout()
    path = out_dir / "convergence.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def format_tune(out: dict[str, Any]) -> str:
    def f(v: Any) -> str:
        return "-" if v is None else f"{v:.3g}"

    lines = [f"ehss-rt tune: {Path(out['spec']).name}: {out['controller']} over "
             f"{out['training_points']} training points, {out['generations']} generations, "
             f"{out['evaluations']} runs in {out['wall_s']:.0f} s",
             "  gains: " + ", ".join(f"{k.split('.')[-1]} {f(out['gains_before'][k])} -> "
                                     f"{f(v)}" for k, v in out["gains_after"].items()),
             f"  held-out ({out['holdout_points']} points)   before   after"]
    for key, name in (("worst_settling_s", "worst settling [s]"),
                      ("median_settling_s", "median settling [s]"),
                      ("settled_fraction", "settled fraction"), ("trips", "trips"),
                      ("max_overshoot_pct", "max overshoot [%]"), ("max_u_inf", "max |u| [V]"),
                      ("max_u_total_variation", "max TV(u) [V]")):
        b, a = out["before"].get(key), out["after"].get(key)
        lines.append(f"  {name:<26}{f(b):>8} {f(a):>7}")
    lines.append(f"  preset: {out['files']['preset']}")
    return "\n".join(lines)
