"""Shared by the identification tests: perturbed plant files written from the shipped one."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from ehss_rt.resources import config_path

#: The sensor of the simulated plant, read like a 4-20 mA transmitter on a 16-bit input:
#: 0.3 m over 27648 counts, with 20 um of noise.
TRANSMITTER = ["--set", "sensor.noise_m=2e-5", "--set", "sensor.quantum_m=1.085e-5"]

FITTED = ("beta", "omega", "b_l", "i_fs", "tau")


def run_cli(*args: str, cwd: Path, timeout: float = 400.0,
            check: bool = False) -> subprocess.CompletedProcess[str]:
    """``ehss-rt ARGS`` as a new process, the way a user runs it (here, not imported from a
    conftest: another folder's conftest module shares the name)."""
    proc = subprocess.run([sys.executable, "-m", "ehss_rt.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"ehss-rt {' '.join(args)} -> {proc.returncode}\n{proc.stderr}")
    return proc


def shipped_values() -> dict[str, float]:
    out = {}
    for line in config_path("plant-paper.toml").read_text().splitlines():
        m = re.match(r"^(\w+)\s*=\s*([0-9.eE+-]+)", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def write_perturbed(path: Path, factors: dict[str, float]) -> dict[str, float]:
    """The shipped file with some values scaled; returns the true values."""
    text = config_path("plant-paper.toml").read_text()
    for name, f in factors.items():
        text, n = re.subn(rf"^{name} = ([0-9.eE+-]+)",
                          lambda m, f=f, name=name: f"{name} = {float(m.group(1)) * f!r}",
                          text, flags=re.M)
        assert n == 1, name
    path.write_text(text)
    truth = shipped_values()
    return {k: v * factors.get(k, 1.0) for k, v in truth.items()}


def check_recovered(out: dict, truth: dict[str, float], tol: float = 0.05) -> None:
    """Every parameter the report calls identifiable within tol of the truth, the three the
    tests must determine among them, and the flow gain i_fs^2 omega (what the data fix of the
    pair they cannot split) within tol too."""
    params = out["parameters"]
    for name in FITTED:
        p = params[name]
        assert p["source"] == "fitted" and p["stderr"] is not None
        if p["identifiable"]:
            assert abs(p["value"] / truth[name] - 1.0) < tol, (name, p, truth[name])
    for name in ("beta", "b_l", "tau"):
        assert params[name]["identifiable"], name
    flow = out["combinations"]["i_fs^2*omega"]["value"]
    assert abs(flow / (truth["i_fs"] ** 2 * truth["omega"]) - 1.0) < tol
    pair = out["worst_pair"]
    assert {pair["a"], pair["b"]} == {"i_fs", "omega"} and abs(pair["correlation"]) > 0.95
