"""What identification leaves behind: the plant file, the JSON report, the PNG, the paper's
two Section 3 figures measured from a step recording."""

from __future__ import annotations

import math
import re
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ehss_rt.identify.fit import FitResult, TestData
from ehss_rt.plant.params import IDENTIFIED_MARK
from ehss_rt.resources import config_path

# A held-out test whose residual RMS exceeds its noise at rest by more than this is a misfit:
# the model does not explain data it was not fitted to. The factor is the fit's own rule
# for a residual that is more than noise (fit.py's second pass reweights a test whose
# residual scale exceeds twice its noise); a correct model's held-out residual is its noise
# (ratio 1; the RMS of n white samples scatters by 1/sqrt(2n), 2 % for 1000 samples) plus
# what the parameters' standard errors move.
MISFIT_RATIO = 2.0


def misfit(per_test: dict[str, dict]) -> dict[str, object]:
    """The held-out verdict from each test's ``used``, ``rms_m`` (residual RMS) and
    ``noise_m`` (its noise at rest): flagged when the worst held-out residual is more than
    MISFIT_RATIO times its noise."""
    held = {n: f["rms_m"] / f["noise_m"] for n, f in per_test.items() if f["used"] == "holdout"}
    if not held:
        return {"misfit": None, "why": "no test held out: the fit was not checked"}
    worst = max(held, key=held.__getitem__)
    flagged = held[worst] > MISFIT_RATIO
    return {"misfit": flagged, "worst_test": worst, "worst_residual_to_noise": held[worst],
            "threshold": MISFIT_RATIO, "residual_to_noise": held,
            "why": (f"held-out {worst}: residual {held[worst]:.1f}x its noise at rest (more "
                    f"than {MISFIT_RATIO:g}x): the model lacks something the plant has"
                    if flagged else "every held-out test within its noise")}


_LINE = re.compile(r"^(?P<key>[A-Za-z_][A-Za-z0-9_]*)\s*=\s*(?P<value>[^#]*?)\s*"
                   r"(?:#\s*(?P<comment>.*))?$")
_UNIT = re.compile(r"^\[(?P<unit>[^\]]*)\]\s*(?P<rest>.*)$")


def units_of(prior_text: str) -> dict[str, str]:
    out = {}
    for line in prior_text.splitlines():
        m = _LINE.match(line)
        if m and m.group("comment"):
            u = _UNIT.match(m.group("comment"))
            if u:
                out[m.group("key")] = u.group("unit")
    return out


def plant_file_text(prior_text: str, prior_name: str, fit: FitResult,
                    recordings: Sequence[str], date: str) -> str:
    """The prior parameter file, line for line, with the fitted values replaced and every
    value's source said: ``fitted: v +- se`` or ``carried over from <prior>``."""
    lines = [
        f"# Physical parameters of the EHSS rig, {IDENTIFIED_MARK}",
        f"# `ehss-rt identify` on {date} from {len(recordings)} open-loop test recordings:",
        *[f"#   {Path(r).name}" for r in recordings],
        "# Fitted values carry their standard error (from the Jacobian); the others are carried",
        f"# over from {prior_name}. A fitted value marked 'not identifiable' was not determined",
        "# by these tests (see the report's correlations); it stays near the prior.",
        "#",
        "# Every key is required but f_c and u_db, and no other key is accepted",
        "# (ehss_rt.plant.params).",
    ]
    body_started = False
    body = prior_text.splitlines()
    present = {m.group("key") for m in map(_LINE.match, body) if m}
    absent = [k for k in fit.values if k not in present]
    if absent:  # fitted, but the prior file leaves it out (an optional key)
        shipped = units_of(config_path("plant-paper.toml").read_text())
        body += ["", "# --- fitted here, absent from the prior file ---"]
        body += [f"{k} = 0.0  # [{shipped.get(k, '-')}]" for k in absent]
    for line in body:
        m = _LINE.match(line)
        if not m:
            if body_started:
                lines.append(line)
            continue
        body_started = True
        key = m.group("key")
        comment = m.group("comment") or ""
        u = _UNIT.match(comment)
        unit = f"[{u.group('unit')}] " if u else ""
        if key in fit.values:
            v, se = fit.values[key], fit.stderr[key]
            rel = 100.0 * se / abs(v) if v else math.inf
            tag = "" if fit.identifiable[key] else ", not identifiable"
            if key in fit.kept:
                new = (_pad(f"{key} = {v!r}") + f"# {unit}not identifiable from these "
                       f"tests (only i_fs^2*omega is): {prior_name}'s value kept")
            elif key == "omega" and fit.kept:
                new = (_pad(f"{key} = {v!r}") + f"# {unit}fitted as i_fs^2*omega / i_fs^2: "
                       f"{v:.5g} +- {se:.3g} ({rel:.2g} %) given i_fs")
            else:
                new = (_pad(f"{key} = {v!r}") + f"# {unit}fitted: {v:.5g} +- {se:.3g} "
                       f"({rel:.2g} %){tag}")
        else:
            new = _pad(line.split("#")[0].rstrip()) + f"# {unit}carried over from {prior_name}"
        lines.append(new)
    return "\n".join(lines) + "\n"


def _pad(assignment: str) -> str:
    """The value column as plant-paper.toml has it: comments from column 23, two spaces at least."""
    return assignment.ljust(20) + "  "


def excitation_figures(test: TestData) -> dict[str, float]:
    """Section 3's two figures from a step recording.

    excitation delay: from the step until the position leaves its rest band (4 noise standard
    deviations, at least 0.1 % of the test's travel); time constant: from the step
    until the load speed (a 20 ms central difference) reaches 63.2 % of its peak over the step.
    """
    x, dt = test.position_m, test.dt_s
    on = np.flatnonzero(test.u_v != 0.0)
    if len(on) < 5:
        return {"excitation_delay_s": math.nan, "time_constant_s": math.nan}
    k_end = int(on[-1]) + 1
    band = max(4.0 * test.noise_m, 1e-3 * float(np.ptp(x)))
    moved = np.flatnonzero(np.abs(x[:k_end] - test.x0_m) > band)
    delay = float(moved[0] * dt) if len(moved) else math.nan
    w = max(1, round(0.01 / dt))
    v = np.full(len(x), np.nan)
    v[w:-w] = (x[2 * w:] - x[:-2 * w]) / (2 * w * dt)
    seg = v[:k_end]
    sign = math.copysign(1.0, float(test.u_v[on[0]]))
    peak = float(np.nanmax(sign * seg)) if np.any(np.isfinite(seg)) else math.nan
    reach = np.flatnonzero(sign * seg >= 0.632 * peak) if math.isfinite(peak) else []
    tc = float(reach[0] * dt) if len(reach) else math.nan
    return {"excitation_delay_s": delay, "time_constant_s": tc, "peak_speed_mps": sign * peak}


def plot_fit(tests: Sequence[TestData], sims: Sequence[np.ndarray], nrmses: Sequence[float],
             png: Path, title: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(tests)
    cols = 3 if n > 4 else max(1, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, t, s, e in zip(axes.flat, tests, sims, nrmses, strict=False):
        tt = t.t_s
        ax.plot(tt, t.position_m * 1000, ".", ms=1.5, color="k", label="measured")
        ax.plot(tt, s * 1000, "-", lw=1.2, color="tab:red", label="model")
        ax.set_title(f"{t.name} ({t.use}) NRMSE {100 * e:.2f} %", fontsize=9)
        ax.set_xlabel("t [s]", fontsize=8)
        ax.set_ylabel("x_l [mm]", fontsize=8)
        ax2 = ax.twinx()
        ax2.plot(tt, t.u_v, lw=0.6, color="tab:blue", alpha=0.5)
        ax2.set_ylabel("u [V]", fontsize=8, color="tab:blue")
        ax.tick_params(labelsize=7)
        ax2.tick_params(labelsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return str(png)


def today() -> str:
    return time.strftime("%Y-%m-%d")
