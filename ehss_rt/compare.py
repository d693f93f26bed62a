"""``ehss-rt compare``: the paper's metrics of several recordings side by side, an overlay
plot, and ``--paper table2`` (the paper's Table 2 beside STA and STA+DO run on the bench).

The metrics are those of :mod:`ehss_rt.metrics` over the cycles the valve was live
(:func:`ehss_rt.report.metrics_from_columns`); recordings of different lengths are cut to
their common span after enable, so that every figure covers the same stretch of time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.core.recorder import read_recording
from ehss_rt.report import live_mask, metrics_from_columns

# (key, label); every one of them is better when smaller (a run that did not settle has no
# settling time and is the worst).
METRICS: tuple[tuple[str, str], ...] = (
    ("settling_time_s", "settling time [s]"),
    ("overshoot_pct", "overshoot [%]"),
    ("steady_state_error_m", "steady-state error [m]"),
    ("u_l2_sum", "||u||_2 sum [V]"),
    ("u_l2_int", "||u||_2 integral [V s^0.5]"),
    ("u_inf", "||u||_inf [V]"),
    ("e_l1_sum", "||e||_1 sum [m]"),
    ("e_l1_int", "||e||_1 integral [m s]"),
    ("u_total_variation", "TV(u) [V]"),
)
# The config sections whose differences make two runs different experiments.
SCENARIO_SECTIONS = ("controller", "plant", "reference", "disturbance")

# The paper's Table 2 (experiment, Section 8): STA without and with the disturbance observer.
# Its Conclusion 4 says "control efforts 8 % less"; the table's own figures give -7.4 %.
# Kept as printed (2.680 and 2.90 carry different precision).
PAPER_TABLE2_TEXT: dict[str, dict[str, str]] = {
    "sta": {"u_l2": "359.67", "u_inf": "2.680", "e_l1": "791.03"},
    "sta_do": {"u_l2": "333.23", "u_inf": "2.90", "e_l1": "635.29"},
}
PAPER_TABLE2_CLAIMS = {"u_l2": "-8 % (Conclusion 4)", "u_inf": "", "e_l1": ""}
# Table 2's columns and the two ways this project computes each (the paper says neither).
TABLE2_COLUMNS = (("u_l2", "||u||_2", ("u_l2_sum", "u_l2_int")),
                  ("u_inf", "||u||_inf [V]", ("u_inf",)),
                  ("e_l1", "||e||_1", ("e_l1_sum", "e_l1_int")))


@dataclass
class Run:
    """One recording, cut to the compared span."""

    label: str
    path: str
    header: dict[str, Any]
    cols: dict[str, np.ndarray]
    rate_hz: float
    live_s: float  # seconds from enable to the last live cycle, before cutting


def change_pct(value: float | None, base: float | None) -> float | None:
    """(value - base) / |base| in %; None where either is missing or base is 0."""
    if value is None or base is None or base == 0.0 or not math.isfinite(base):
        return None
    return (value - base) / abs(base) * 100.0


def _load(path: str | Path, label: str) -> Run:
    header, data = read_recording(path)
    cols = {name: data[:, i] for i, name in enumerate(header["columns"])}
    rate = float(header.get("rate_hz", 1000.0))
    live = live_mask(cols)
    t_live = cols["t_s"][live]
    live_s = float(t_live[-1] - t_live[0]) if t_live.size >= 2 else 0.0
    return Run(label, str(path), header, cols, rate, live_s)


def _cut(run: Run, span_s: float) -> None:
    """Keep the rows up to ``span_s`` after the first live cycle (and every row before it)."""
    t = run.cols["t_s"]
    t0 = float(t[live_mask(run.cols)][0])
    # Half a period of slack: a row at exactly t0 + span must stay whatever the rounding.
    keep = t <= t0 + span_s + 0.5 / run.rate_hz
    run.cols = {k: v[keep] for k, v in run.cols.items()}


def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: obj}


def config_differences(headers: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every key of the scenario sections (controller, plant, reference, disturbance) whose
    value is not the same in all recordings: ``{"key", "values": [one per recording]}``."""
    flat = [_flatten({s: h["config"][s] for s in SCENARIO_SECTIONS if s in h.get("config", {})})
            for h in headers]
    keys = sorted(set().union(*flat))
    missing = object()
    diffs = []
    for key in keys:
        values = [f.get(key, missing) for f in flat]
        if any(v != values[0] for v in values[1:]):
            diffs.append({"key": key, "values": [None if v is missing else v for v in values]})
    return diffs


def _rank_value(key: str, m: dict[str, Any]) -> float:
    value = m.get(key)
    if value is None:  # not settled (or no live cycles): the worst
        return math.inf
    return float(value)


def compare(paths: list[str | Path], plot_path: str | Path | None = None) -> dict[str, Any]:
    """Metrics of each recording on the common span, differences against the first one, the
    best of each metric, the scenario keys that differ, and notes on what was adjusted."""
    if not paths:
        raise ValueError("compare needs at least one recording")
    labels = [chr(ord("A") + i) if i < 26 else f"R{i + 1}" for i in range(len(paths))]
    runs = [_load(p, lab) for p, lab in zip(paths, labels, strict=True)]
    notes: list[str] = []
    for run in runs:
        if run.live_s <= 0.0:
            raise ValueError(f"{run.path}: fewer than two live cycles (the valve never ran)")
    span_s = min(r.live_s for r in runs)
    if any(abs(r.live_s - span_s) > 0.5 / r.rate_hz for r in runs):
        notes.append(
            f"lengths differ ({', '.join(f'{r.label} {r.live_s:.3f} s' for r in runs)} live): "
            f"all compared on their common span, the first {span_s:.3f} s after enable")
        for run in runs:
            _cut(run, span_s)
    rates = {r.rate_hz for r in runs}
    if len(rates) > 1:
        notes.append(
            f"rates differ ({', '.join(f'{r.label} {r.rate_hz:g} Hz' for r in runs)}): the "
            "sums over samples (||u||_2 sum, ||e||_1 sum, TV(u)) grow with the rate; compare "
            "the integrals")
    metrics = [metrics_from_columns(r.cols, r.rate_hz) for r in runs]
    rows = []
    for key, label in METRICS:
        values = [m.get(key) for m in metrics]
        ranks = [_rank_value(key, m) for m in metrics]
        best_rank = min(ranks)
        best = [lab for lab, rk in zip(labels, ranks, strict=True)
                if rk == best_rank and math.isfinite(rk)] if len(runs) > 1 else []
        rows.append({"metric": key, "label": label, "values": values,
                     "change_pct": [change_pct(v, values[0]) for v in values],
                     "best": best})
    out: dict[str, Any] = {
        "recordings": [{"label": r.label, "path": r.path, "rate_hz": r.rate_hz,
                        "live_s": r.live_s,
                        "controller": r.header.get("config", {}).get("controller", {})
                        .get("kind")} for r in runs],
        "span_s": span_s, "metrics": rows, "per_recording": metrics,
        "config_differences": config_differences([r.header for r in runs]),
        "notes": notes, "plot": None,
    }
    if plot_path is not None:
        out["plot"] = overlay_plot(runs, plot_path)
    return out


def overlay_plot(runs: list[Run], png: str | Path) -> str:
    """Position (and reference), error and command of every run on one time axis, t = 0 at
    each run's enable."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for i, run in enumerate(runs):
        live = live_mask(run.cols)
        t = run.cols["t_s"][live]
        t = t - t[0]
        name = f"{run.label}: {Path(run.path).name}"
        color = f"C{i % 10}"
        axes[0].plot(t, run.cols["position_m"][live], lw=1.1, color=color, label=name)
        axes[0].plot(t, run.cols["reference_m"][live], lw=0.8, ls="--", color=color, alpha=0.6)
        axes[1].plot(t, run.cols["error_m"][live], lw=0.9, color=color)
        axes[2].plot(t, run.cols["u_out_v"][live], lw=0.6, color=color, alpha=0.8)
    axes[0].set_ylabel("load position [m]\n(dashed: reference)")
    axes[0].legend(loc="lower right", fontsize=8)
    axes[1].set_ylabel("error [m]")
    axes[2].set_ylabel("valve command [V]")
    axes[2].set_xlabel("t after enable [s]")
    axes[0].set_title("ehss-rt compare")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return str(png)


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _fmt_pct(value: float | None) -> str:
    return "" if value is None else f"{value:+.1f} %"


def format_compare(out: dict[str, Any]) -> str:
    recs = out["recordings"]
    lines = [f"ehss-rt compare: {len(recs)} recording(s), differences against "
             f"{recs[0]['label']}; * = the better (smaller)"]
    for r in recs:
        lines.append(f"  {r['label']}  {r['path']}  ({r['controller']}, {r['rate_hz']:g} Hz, "
                     f"{r['live_s']:.3f} s live)")
    width = max(len(row["label"]) for row in out["metrics"])
    head = f"  {'':<{width}}" + "".join(
        f"  {r['label']:>11}" + (f" {'vs ' + recs[0]['label']:>9}" if i else "")
        for i, r in enumerate(recs))
    lines.append(head)
    for row in out["metrics"]:
        cells = []
        for i, (lab, value, pct) in enumerate(zip([r["label"] for r in recs], row["values"],
                                                  row["change_pct"], strict=True)):
            mark = "*" if lab in row["best"] else " "
            cell = f"  {_fmt(value):>10}{mark}"
            if i:
                cell += f" {_fmt_pct(pct):>9}"
            cells.append(cell)
        lines.append(f"  {row['label']:<{width}}" + "".join(cells))
    for note in out["notes"]:
        lines.append(f"  note: {note}")
    if out["config_differences"]:
        lines.append("  the scenarios differ (controller, plant, reference, disturbance):")
        for d in out["config_differences"]:
            values = ", ".join(f"{r['label']} {_fmt(v)}"
                               for r, v in zip(recs, d["values"], strict=True))
            lines.append(f"    {d['key']}: {values}")
    else:
        lines.append("  same scenario (controller, plant, reference, disturbance)")
    if out.get("plot"):
        lines.append(f"  plot: {out['plot']}")
    return "\n".join(lines)


# -- the paper's Table 2 --------------------------------------------------------------------

def paper_table2(config: str | None = None, overrides: list[str] | None = None
                 ) -> dict[str, Any]:
    """Run the bench's paper scenario (virtual clock) with STA and with STA+DO and set both
    beside the paper's Table 2, with the observer's change in % next to the paper's."""
    from ehss_rt.config import load_config
    from ehss_rt.runner import run

    runs: dict[str, dict[str, Any]] = {}
    scenario: dict[str, Any] = {}
    for kind in ("sta", "sta_do"):
        cfg = load_config(config, ["loop.clock=\"virtual\"", "record.enabled=false",
                                   *(overrides or []), f"controller.kind=\"{kind}\""])
        result = run(cfg)
        metrics = dict(result.metrics or {})
        metrics["trip"] = result.trip["kind"] if result.trip else None
        runs[kind] = metrics
        scenario = {"source": cfg["_source"], "duration_s": cfg["loop"]["duration_s"],
                    "rate_hz": cfg["loop"]["rate_hz"], "preset": cfg["controller"]["preset"],
                    "plant": f"{cfg['plant']['model']}, {cfg['plant']['front_end']}",
                    "reference": cfg["reference"], "disturbance": cfg["disturbance"]}
    rows = []
    for col, label, keys in TABLE2_COLUMNS:
        text_sta, text_do = PAPER_TABLE2_TEXT["sta"][col], PAPER_TABLE2_TEXT["sta_do"][col]
        paper_sta, paper_do = float(text_sta), float(text_do)
        rows.append({
            "column": col, "label": label,
            "paper": {"sta": paper_sta, "sta_do": paper_do, "printed": [text_sta, text_do],
                      "change_pct": change_pct(paper_do, paper_sta),
                      "claim": PAPER_TABLE2_CLAIMS[col]},
            "bench": [{"metric": k, "sta": runs["sta"].get(k), "sta_do": runs["sta_do"].get(k),
                       "change_pct": change_pct(runs["sta_do"].get(k), runs["sta"].get(k))}
                      for k in keys],
        })
    return {"scenario": scenario, "table2": rows, "runs": runs}


def format_table2(out: dict[str, Any]) -> str:
    sc = out["scenario"]
    lines = [
        "ehss-rt compare --paper table2: the paper's Table 2 (experiment) beside STA and STA+DO "
        "on the bench",
        f"  bench: {Path(sc['source']).name}, {sc['plant']} plant, gains preset "
        f"{sc['preset']!r}, {sc['rate_hz']:g} Hz, {sc['duration_s']:g} s, virtual clock",
        "  the paper's Table 2 is from its rig with the Section 8 gains; the bench runs the same "
        "scenario on the model (the Section 8 gains: --set controller.preset=\"experiment\")",
        "  the paper states neither its sample time nor whether a norm is a sum over samples "
        "or an integral: both are shown",
        f"  {'':<22}{'STA':>10}{'STA+DO':>10}{'DO change':>12}",
    ]
    for row in out["table2"]:
        p = row["paper"]
        claim = f"  (text: {p['claim']})" if p["claim"] else ""
        lines.append(f"  {'paper ' + row['label']:<22}{p['printed'][0]:>10}{p['printed'][1]:>10}"
                     f"{_fmt_pct(p['change_pct']):>12}{claim}")
        for b in row["bench"]:
            lines.append(f"  {'  bench ' + b['metric']:<22}{_fmt(b['sta']):>10}"
                         f"{_fmt(b['sta_do']):>10}{_fmt_pct(b['change_pct']):>12}")
    for kind, label in (("sta", "STA"), ("sta_do", "STA+DO")):
        m = out["runs"][kind]
        lines.append(f"  {label}: settling {_fmt(m.get('settling_time_s'))} s (paper: 17 s), "
                     f"overshoot {_fmt(m.get('overshoot_pct'))} %, trip {m.get('trip') or 'none'}")
    return "\n".join(lines)
