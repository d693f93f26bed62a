"""What the loop feeds the laws: the reference's own derivative and the command the valve got.

Runs through the real loop on the virtual clock with the simulated plant, and checks each
recorded row against the law's equation written out here from the recorded columns.
"""

from __future__ import annotations

from math import exp
from pathlib import Path

import numpy as np
import pytest

from ehss_rt.config import load_config
from ehss_rt.core.recorder import read_recording
from ehss_rt.runner import run


def _run(tmp_path: Path, *sets: str, dry_run: bool = False) -> dict[str, np.ndarray]:
    cfg = load_config(None, ["loop.clock=virtual", "loop.duration_s=2.0", *sets])
    result = run(cfg, record_path=tmp_path / "r.ehrec", dry_run=dry_run)
    header, data = read_recording(result.recording)
    return {n: data[:, i] for i, n in enumerate(header["columns"])}


def test_ntsm_surface_uses_the_ramps_rate(tmp_path: Path) -> None:
    """s2 = e + beta1 sgn(e')|e'|^(5/3) with e' = xdot_hat - 0.01 m/s (Eq. 43), row by row."""
    cols = _run(tmp_path, "controller.kind=ntsm", "reference.kind=ramp",
                "reference.rate_mps=0.01", "reference.amplitude_m=0.1")
    live = np.isfinite(cols["reference_m"]) & np.isfinite(cols["velocity_est_mps"])
    e = cols["error_m"][live]
    edot = cols["velocity_est_mps"][live] - 0.01  # the ramp travels for 10 s: all of this run
    expected = e + np.sign(edot) * np.abs(edot) ** (5.0 / 3.0)
    assert live.sum() > 1900
    np.testing.assert_allclose(cols["s"][live], expected, rtol=1e-9, atol=1e-15)


def _observer_recursion(cols: dict[str, np.ndarray], b0: float, w_q: float) -> np.ndarray:
    """rho_f,k = rho_f,k-1 + a (xdot_hat,k - b0 u_applied,k-1 - rho_f,k-1), a = 1 - exp(-w_q h)
    (Eq. 41 with b0, low-passed), from the recorded columns; the residual per row."""
    a = 1.0 - exp(-w_q * 1e-3)
    rho = cols["rho_hat"]
    xdot = cols["velocity_est_mps"]
    u_applied = cols["u_applied_v"]
    live = np.flatnonzero(np.isfinite(cols["reference_m"]) & np.isfinite(xdot))
    k = live[2:]  # rows whose previous row was stepped after the enable's reset
    predicted = rho[k - 1] + a * (xdot[k] - b0 * u_applied[k - 1] - rho[k - 1])
    return rho[k] - predicted


def test_observer_known_input_is_the_applied_command_during_a_ramp_in(tmp_path: Path) -> None:
    # A 1 s start-up ramp: for 1000 cycles the valve gets a fraction of the law's command.
    b0, w_q = 0.008, 1.0
    cols = _run(tmp_path, "controller.kind=sta_do", f"controller.do.b0={b0}",
                f"controller.do.w_q_rad_s={w_q}", "safety.startup_ramp_s=1.0")
    live = np.isfinite(cols["reference_m"])
    assert np.max(np.abs(cols["u_out_v"][live] - cols["u_cmd_v"][live])) > 0.5  # ramp bites
    residual = _observer_recursion(cols, b0, w_q)
    assert np.max(np.abs(residual)) < 1e-12


def test_a_dry_run_does_not_wind_the_observer_up(tmp_path: Path) -> None:
    """Valve held: the plant does not move (xdot_hat = 0) and the valve got 0 V, so the
    observer has nothing to estimate: rho_hat stays 0 (physics: no input, no motion)."""
    cols = _run(tmp_path, "controller.kind=sta_do", "controller.do.b0=0.008", dry_run=True)
    live = np.isfinite(cols["reference_m"])
    assert live.sum() > 1900
    assert np.all(cols["u_applied_v"] == 0.0)
    assert np.max(np.abs(cols["u_cmd_v"][live])) > 1.0  # the law is commanding something
    assert np.max(np.abs(cols["rho_hat"][live])) == pytest.approx(0.0, abs=1e-12)
