"""Sweep specs: sampling, and every bad spec refused in one line with exit code 2."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from ehss_rt.cli import main
from ehss_rt.sweep.spec import load_spec

GOOD = """
base = "bench-sim.toml"
duration_s = 1.0
controllers = ["sta", "ntsm"]
[set]
"plant.model" = "interval"
[sampling]
method = "{method}"
samples = 8
seed = 5
levels = 3
[dims]
"plant.a.a7" = [3.1555e8, 3.1555e9]
"plant.a.a8" = {{ low = 2.296e6, high = 4.756e6, log = true }}
"sensor.delay_cycles" = {{ values = [0, 1] }}
"""


def _write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(("method", "plant_points"), [
    ("lhs", 8), ("grid", 3 * 3 * 2), ("corners", 2 * 2 * 2)])
def test_sampling_counts(tmp_path: Path, method: str, plant_points: int) -> None:
    spec = load_spec(_write(tmp_path, GOOD.format(method=method)))
    assert len(spec.plant_points) == plant_points
    assert spec.n_points == 2 * plant_points
    a7 = np.array([p["plant.a.a7"] for p in spec.plant_points])
    assert a7.min() >= 3.1555e8 and a7.max() <= 3.1555e9
    assert {p["sensor.delay_cycles"] for p in spec.plant_points} <= {0, 1}
    assert all(isinstance(p["sensor.delay_cycles"], int) for p in spec.plant_points)


def test_lhs_is_seeded_and_stratified(tmp_path: Path) -> None:
    path = _write(tmp_path, GOOD.format(method="lhs"))
    a, b = load_spec(path, samples=50), load_spec(path, samples=50)
    assert a.plant_points == b.plant_points
    a7 = np.array([p["plant.a.a7"] for p in a.plant_points])
    # one point in each of the 50 strata of the range
    strata = np.floor((a7 - 3.1555e8) / (3.1555e9 - 3.1555e8) * 50).astype(int)
    assert sorted(strata.tolist()) == list(range(50))
    other = load_spec(_write(tmp_path, GOOD.format(method="lhs").replace("seed = 5",
                                                                         "seed = 6"), "b.toml"))
    assert other.plant_points != load_spec(path).plant_points



# The documented table (docs/robust-design.md, "Sampling"): scipy.stats.qmc.LatinHypercube,
# d = 3, fed numpy's default_rng(5), four points in the unit cube. It was the hand-written
# sampler's table that this one replaced (its points differ; its properties are the same).
UNIT_SEED_5 = np.array([
    [0.6492203810938896, 0.06160205463129942, 0.9920405858620924],
    [0.2448121623919037, 0.7191779016321118, 0.35875171077278023],
    [0.4667562378113548, 0.9240339218648643, 0.12685081183767785],
    [0.9684754346966935, 0.3993633616536505, 0.5329521950092981]])


def test_lhs_gives_the_documented_table(tmp_path: Path) -> None:
    spec = load_spec(_write(tmp_path, GOOD.format(method="lhs")), samples=4)
    u = UNIT_SEED_5  # columns in the spec's order: a7 (linear), a8 (log), delay (a set)
    a7 = 3.1555e8 + u[:, 0] * (3.1555e9 - 3.1555e8)
    a8 = 2.296e6 * (4.756e6 / 2.296e6) ** u[:, 1]
    delay = np.floor(u[:, 2] * 2).astype(int)
    got = spec.plant_points
    # 1e-13: the log scale is exp(log lo + u (log hi - log lo)) there and a power here,
    # a few ulps apart; a different sample differs in the first digit.
    assert np.allclose([p["plant.a.a7"] for p in got], a7, rtol=1e-13, atol=0)
    assert np.allclose([p["plant.a.a8"] for p in got], a8, rtol=1e-13, atol=0)
    assert [p["sensor.delay_cycles"] for p in got] == delay.tolist()


BAD = {
    "unknown top key": ("colour = 1\n", "unknown key 'colour'"),
    "unknown sampling key": ('[sampling]\nmethd = "lhs"\n', "unknown key 'methd'"),
    "empty range": ('[dims]\n"plant.a.a7" = [1.0, 1.0]\n', "empty range"),
    "inverted range": ('[dims]\n"plant.a.a7" = [2.0, 1.0]\n', "inverted range"),
    "unknown dimension": ('[dims]\n"plant.a.a77" = [1.0, 2.0]\n', "plant.a.a77"),
    "not in this model": ('[set]\n"plant.model" = "full"\n[dims]\n"plant.a.a7" = [1.0, 2.0]\n',
                          "has no such dimension"),
    "out of the schema's range": ('[dims]\n"sensor.noise_m" = [-1.0, 1e-6]\n', "noise_m"),
    "zero samples": ('[sampling]\nsamples = 0\n[dims]\n"plant.a.a7" = [1.0, 2.0]\n',
                     "samples must be an integer >= 1"),
    "memory": ('[sampling]\nmethod = "grid"\nlevels = 1000\n[dims]\n"plant.a.a1" = [1.0, 2.0]\n'
               '"plant.a.a2" = [1.0, 2.0]\n"plant.a.a3" = [1.0, 2.0]\n', "exceed memory"),
    "no dims": ("[sampling]\nsamples = 3\n", "no dimensions"),
    "unknown controller": ('controllers = ["lqr"]\n[dims]\n'
                           '"disturbance.amplitude_v" = [0.0, 0.2]\n', "unknown kind 'lqr'"),
    "unused gain": ('controllers = ["pid"]\n[dims]\n"controller.sta.k1" = [1.0, 2.0]\n',
                    "no controller of the spec uses it"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_spec_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                  case: str) -> None:
    body, needle = BAD[case]
    if "[set]" not in body and "plant.a" in body:
        body = '[set]\n"plant.model" = "interval"\n' + body
    path = _write(tmp_path, "duration_s = 1.0\n" + body)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not (tmp_path / "o").exists()  # refused before any work


def test_samples_zero_and_missing_spec(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                       ) -> None:
    path = _write(tmp_path, GOOD.format(method="lhs"))
    assert main(["sweep", str(path), "--samples", "0"]) == 2
    assert main(["sweep", str(tmp_path / "nope.toml")]) == 2
    assert main(["sweep", str(_write(tmp_path, GOOD.format(method="grid"), "g.toml")),
                 "--samples", "5"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and "only an lhs spec" in lines[2]


def test_unreachable_scheduler_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                      ) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = _write(tmp_path, GOOD.format(method="lhs"))
    out = tmp_path / "o"
    code = main(["sweep", str(path), "--engine", "dask", "--scheduler",
                 f"tcp://127.0.0.1:{port}", "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no answer" in err
    assert not out.exists()
