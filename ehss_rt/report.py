"""Metrics, plots and exports from a recording (``ehss-rt report``; also the end of a run)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.core.recorder import read_events, read_recording
from ehss_rt.core.safety import RUNNING, STOPPING
from ehss_rt.core.signals import unit_of


def _columns(header: dict[str, Any], data: np.ndarray) -> dict[str, np.ndarray]:
    return {name: data[:, i] for i, name in enumerate(header["columns"])}


def control_metrics(path: str | Path) -> dict[str, Any]:
    """The paper's figures over the cycles the valve was live (enabled, taking commands)."""
    header, data = read_recording(path)
    return metrics_from_columns(_columns(header, data), float(header.get("rate_hz", 1000.0)))


def live_mask(cols: dict[str, np.ndarray]) -> np.ndarray:
    """The cycles the valve was live: it took commands. The enable cycle itself still has no
    reference."""
    return ((cols["state"] == RUNNING) | (cols["state"] == STOPPING)) & np.isfinite(
        cols["reference_m"])


def metrics_from_columns(cols: dict[str, np.ndarray], rate_hz: float) -> dict[str, Any]:
    """control_metrics() on the columns themselves (a recording, or a run kept in memory)."""
    from ehss_rt.metrics import compute_metrics

    live = live_mask(cols)
    out: dict[str, Any] = {"cycles_live": int(live.sum())}
    if live.sum() < 2:
        return out
    t = cols["t_s"][live]
    t = t - t[0]
    dt = 1.0 / rate_hz
    metrics = compute_metrics(t, cols["reference_m"][live], cols["position_m"][live],
                              cols["u_out_v"][live], dt,
                              step_from_m=float(cols["position_m"][live][0]),
                              step_to_m=float(cols["reference_m"][live][-1]))
    out.update(metrics)
    out["final_error_m"] = float(abs(cols["error_m"][live][-1]))
    return out


def jsonable(obj: Any) -> Any:
    """NaN and infinities are not JSON: report them as null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    return obj


def plot(path: str | Path, png: str | Path, title: str = "") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    header, data = read_recording(path)
    cols = _columns(header, data)
    t = cols["t_s"]
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    axes[0].plot(t, cols["reference_m"], "k--", lw=1, label="reference")
    axes[0].plot(t, cols["position_m"], lw=1.2, label="position")
    axes[0].set_ylabel("load position [m]")
    axes[0].legend(loc="lower right")
    axes[1].plot(t, cols["u_cmd_v"], lw=0.6, alpha=0.6, label="controller")
    axes[1].plot(t, cols["u_applied_v"], lw=0.8, label="applied")
    axes[1].set_ylabel("valve command [V]")
    axes[1].legend(loc="upper right")
    # Log scale from 1 us: a spun wake-up is late by nanoseconds, which says nothing.
    axes[2].plot(t, np.maximum(cols["wake_latency_us"], 1.0), lw=0.5, alpha=0.6, color="C1",
                 label="wake latency")
    axes[2].plot(t, np.maximum(cols["tet_us"], 1.0), lw=0.5, color="C0", label="TET")
    axes[2].set_ylabel("[us]")
    axes[2].set_xlabel("t [s]")
    axes[2].set_yscale("log")
    axes[2].set_ylim(bottom=1.0)
    axes[2].legend(loc="upper right")
    _mark_events(axes, read_events(path))
    cfg = header.get("config", {})
    ctrl = cfg.get("controller", {}).get("kind", "")
    axes[0].set_title(title or f"ehss-rt: {ctrl}, {header.get('clock', '')} clock, "
                      f"{header.get('rate_hz', '')} Hz")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return str(png)


def _mark_events(axes: Any, events: list[dict[str, Any]]) -> None:
    """A vertical line on every panel at each live change (and trip), labelled on the top one."""
    for e in events:
        if (e.get("kind") == "state" and e.get("new") != "tripped"
                or e.get("kind") == "param_refused"):  # nothing changed there
            continue
        t = e.get("t_s")
        if not isinstance(t, int | float):
            continue
        color = "C3" if e.get("kind") == "state" else "C2"
        for ax in axes:
            ax.axvline(t, color=color, lw=0.8, ls=":", alpha=0.9)
        name = str(e.get("name", "")).removeprefix("controller.")
        label = "trip" if e.get("kind") == "state" else f"{name} {e.get('old')}->{e.get('new')}"
        axes[0].annotate(label, (t, 1.0), xycoords=("data", "axes fraction"), rotation=90,
                         fontsize=7, va="top", ha="right", color=color)


def export_csv(path: str | Path, csv_path: str | Path) -> str:
    header, data = read_recording(path)
    np.savetxt(csv_path, data, delimiter=",", header=",".join(header["columns"]), comments="",
               fmt="%.9g")
    return str(csv_path)


def export_mat(path: str | Path, mat_path: str | Path) -> str:
    import json

    from scipy.io import savemat

    header, data = read_recording(path)
    # MATLAB variable names: one column vector each, plus the header as JSON text.
    variables: dict[str, Any] = {name: data[:, i].reshape(-1, 1)
                                 for i, name in enumerate(header["columns"])}
    variables["header_json"] = json.dumps(header, default=str)
    # One struct field per column: its unit (from the recording's header; a recording of an
    # earlier release has none, and gets the signal table's).
    variables["units"] = {name: unit_of(header.get("units"), name) for name in header["columns"]}
    savemat(mat_path, variables, do_compression=True)
    return str(mat_path)
