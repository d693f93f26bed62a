"""A sweep's table, its summary per controller, its files and its plots."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.sweep.batch import TRIP_NAMES

METRICS = ("settled", "settling_time_s", "overshoot_pct", "steady_state_error_m", "u_l2_sum",
           "u_l2_int", "u_inf", "e_l1_sum", "e_l1_int", "u_total_variation", "final_error_m",
           "cycles_live", "trip", "trip_t_s")


def build_table(points: list[dict[str, Any]], dim_keys: list[str],
                results: dict[int, dict[str, Any]]) -> dict[str, np.ndarray]:
    """Columns of the table, one row per computed point, in the spec's point order."""
    rows = sorted(results)
    table: dict[str, np.ndarray] = {
        "row": np.array(rows, dtype=int),
        "point": np.array([points[r]["point"] for r in rows], dtype=int),
        "controller": np.array([points[r]["controller"] for r in rows], dtype=str),
    }
    for key in dim_keys:
        vals = [points[r]["overrides"].get(key) for r in rows]
        try:
            table[key] = np.array(vals, dtype=float)
        except (TypeError, ValueError):
            table[key] = np.array([str(v) for v in vals], dtype=str)
    for m in METRICS:
        col = [results[r][m] for r in rows]
        if m == "trip":
            table[m] = np.array([TRIP_NAMES[int(c)] or "none" for c in col], dtype=str)
        elif m == "settled":
            table[m] = np.array(col, dtype=bool)
        else:
            table[m] = np.array(col, dtype=float)
    return table


def write_table(table: dict[str, np.ndarray], out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, npz_path = out_dir / "results.csv", out_dir / "results.npz"
    names = list(table)
    n = len(table["row"])
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for i in range(n):
            w.writerow([_cell(table[k][i]) for k in names])
    np.savez(npz_path, **table)
    return csv_path, npz_path


def _cell(v: Any) -> Any:
    if isinstance(v, np.bool_ | bool):
        return int(bool(v))
    if isinstance(v, np.floating | float):
        f = float(v)
        return "" if math.isnan(f) else repr(f)
    if isinstance(v, np.integer):
        return int(v)
    return str(v)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def summarise(table: dict[str, np.ndarray], dim_keys: list[str], duration_s: float
              ) -> dict[str, dict[str, Any]]:
    """Per controller: worst and median settling (a point that does not settle counts as
    infinitely slow: worst is then None), fraction settled, trips, ||e||_1, peaks, the worst
    point's parameters, and the rank correlation of settling with each dimension."""
    out: dict[str, dict[str, Any]] = {}
    for name in dict.fromkeys(table["controller"].tolist()):
        sel = table["controller"] == name
        settled = table["settled"][sel]
        tripped = table["trip"][sel] != "none"
        refused = table["trip"][sel] == "refused"
        ts = np.where(settled, table["settling_time_s"][sel], np.inf)
        n = int(sel.sum())
        e1 = table["e_l1_sum"][sel]
        worst = int(np.argmax(np.where(np.isfinite(ts), ts, 1e300) +
                              np.nan_to_num(e1, nan=0.0) * 1e-12))
        rows = table["row"][sel]
        settled_ts = ts[np.isfinite(ts)]
        summary = {
            "points": n,
            "worst_settling_s": _finite_or_none(float(np.max(ts))) if n else None,
            "median_settling_s": _finite_or_none(float(np.median(ts))) if n else None,
            "worst_settling_of_settled_s": float(settled_ts.max()) if settled_ts.size else None,
            "settled_fraction": float(settled.mean()) if n else 0.0,
            "trips": int((tripped & ~refused).sum()),
            "refused": int(refused.sum()),
            "trip_kinds": {k: int(v) for k, v in zip(*np.unique(
                table["trip"][sel][tripped], return_counts=True), strict=True)},
            "worst_e_l1_sum": _nanmax(e1),
            "median_e_l1_sum": _nanmedian(e1),
            "worst_e_l1_int": _nanmax(table["e_l1_int"][sel]),
            "median_e_l1_int": _nanmedian(table["e_l1_int"][sel]),
            "max_overshoot_pct": _nanmax(table["overshoot_pct"][sel]),
            "max_u_inf": _nanmax(table["u_inf"][sel]),
            "max_u_total_variation": _nanmax(table["u_total_variation"][sel]),
            "worst_row": int(rows[worst]) if n else None,
            "worst_point": {k: _plain(table[k][sel][worst]) for k in dim_keys} if n else {},
            "sensitivity": {},
        }
        slow = np.where(np.isfinite(ts), ts, duration_s)  # unsettled: at least the run
        for k in dim_keys:
            col = table[k][sel]
            if col.dtype.kind == "f" and n > 2 and np.ptp(col) > 0 and np.ptp(slow) > 0:
                summary["sensitivity"][k] = _spearman(col, slow)
        out[name] = summary
    return out


def _plain(v: Any) -> Any:
    return v.item() if hasattr(v, "item") else v


def _nanmax(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def _nanmedian(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else None


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    from scipy.stats import spearmanr

    r = spearmanr(x, y).statistic
    return float(r) if math.isfinite(r) else 0.0


def write_summary(summary: dict[str, Any], out_dir: Path) -> Path:
    from ehss_rt.report import jsonable

    path = out_dir / "summary.json"
    path.write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    return path


def format_summary(summary: dict[str, dict[str, Any]]) -> str:
    def f(v: Any, fmt: str = "{:.3g}") -> str:
        return "-" if v is None else fmt.format(v)

    head = ("controller", "points", "settled", "worst [s]", "median [s]", "trips",
            "refused", "||e||_1 med / worst (sum)", "max OS [%]", "max |u| [V]")
    rows = [head]
    for name, s in summary.items():
        rows.append((name, str(s["points"]), f"{100 * s['settled_fraction']:.0f} %",
                     f(s["worst_settling_s"]) if s["worst_settling_s"] is not None else
                     f"> run ({f(s['worst_settling_of_settled_s'])} of settled)",
                     f(s["median_settling_s"]), str(s["trips"]), str(s["refused"]),
                     f"{f(s['median_e_l1_sum'], '{:.4g}')} / {f(s['worst_e_l1_sum'], '{:.4g}')}",
                     f(s["max_overshoot_pct"]), f(s["max_u_inf"])))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
             for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


# ---- plots --------------------------------------------------------------------------


def plot_distributions(table: dict[str, np.ndarray], out_dir: Path, duration_s: float) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    names = list(dict.fromkeys(table["controller"].tolist()))
    for name in names:
        sel = table["controller"] == name
        ts = np.where(table["settled"][sel], table["settling_time_s"][sel], duration_s)
        axes[0].hist(ts, bins=30, range=(0, duration_s), histtype="step", lw=1.5, label=name)
        e1 = table["e_l1_sum"][sel]
        e1 = e1[np.isfinite(e1) & (e1 > 0)]
        if e1.size:
            axes[1].hist(np.log10(e1), bins=30, histtype="step", lw=1.5, label=name)
        tv = table["u_total_variation"][sel]
        tv = tv[np.isfinite(tv) & (tv > 0)]
        if tv.size:
            axes[2].hist(np.log10(tv), bins=30, histtype="step", lw=1.5, label=name)
    axes[0].set_xlabel(f"settling time [s] (not settled: {duration_s:g})")
    axes[1].set_xlabel("log10 ||e||_1 (sum)")
    axes[2].set_xlabel("log10 TV(u) [V]")
    axes[0].set_ylabel("points")
    axes[0].legend()
    fig.tight_layout()
    path = out_dir / "distributions.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_sensitivity(table: dict[str, np.ndarray], dim_keys: list[str], out_dir: Path,
                     duration_s: float) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in dim_keys if table[k].dtype.kind == "f"]
    if not keys:
        return None
    cols = min(3, len(keys))
    nrows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.3 * cols, 3.3 * nrows), squeeze=False)
    names = list(dict.fromkeys(table["controller"].tolist()))
    for ax, key in zip(axes.flat, keys, strict=False):
        for name in names:
            sel = table["controller"] == name
            ts = np.where(table["settled"][sel], table["settling_time_s"][sel], duration_s)
            ax.plot(table[key][sel], ts, ".", ms=3, alpha=0.6, label=name)
        ax.set_xlabel(key)
        ax.set_ylabel("settling [s]")
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    path = out_dir / "sensitivity.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_worst(traces: dict[str, dict[str, np.ndarray]], out_dir: Path) -> Path | None:
    """The worst point of each controller, re-run on the scalar loop (the reference)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not traces:
        return None
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for name, tr in traces.items():
        t = tr["t_s"] - tr["t_s"][0]
        line, = axes[0].plot(t, tr["position_m"], lw=1.1, label=f"{name} (worst point)")
        axes[0].plot(t, tr["reference_m"], "--", lw=0.7, color=line.get_color())
        axes[1].plot(t, tr["u_out_v"], lw=0.6, color=line.get_color(), label=name)
    axes[0].set_ylabel("load position [m]")
    axes[0].legend(fontsize=8, loc="lower right")
    axes[1].set_ylabel("valve command [V]")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title("worst-case step responses (scalar loop, same points)")
    fig.tight_layout()
    path = out_dir / "worst_responses.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
