"""Engines: the same table whatever the engine, workers or batch size; lost workers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from ehss_rt.cli import main
from ehss_rt.sweep import engine, load_spec, run_sweep

SPEC = """
base = "bench-sim.toml"
duration_s = 1.0
controllers = ["sta", "pid"]
[set]
"plant.model" = "interval"
[sampling]
method = "lhs"
samples = 5
seed = 11
[dims]
"plant.a.a7" = [3.1555e8, 3.1555e9]
"disturbance.amplitude_v" = [0.0, 0.3]
"sensor.noise_m" = [0.0, 5e-6]
"""


@pytest.fixture
def spec_path(tmp_path: Path) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(SPEC)
    return path


def _table(out_dir: Path) -> dict[str, np.ndarray]:
    with np.load(out_dir / "results.npz") as data:
        return {k: data[k] for k in data.files}


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k


def test_same_table_whatever_the_engine(spec_path: Path, tmp_path: Path) -> None:
    """Local with 1 and 2 workers and two batch sizes, and a real dask LocalCluster of two
    worker processes: bit for bit the same table (each point depends on itself alone)."""
    spec = load_spec(spec_path)
    runs = {
        "local-1x3": dict(engine="local", workers=1, batch_size=3),
        "local-2x4": dict(engine="local", workers=2, batch_size=4),
        "dask-2x2": dict(engine="dask", workers=2, batch_size=2),
    }
    tables = {}
    for name, kw in runs.items():
        out = run_sweep(spec, out_dir=tmp_path / name, progress=False, plots=False, **kw)
        assert out["points"] == 10 and not out["failed_batches"]
        assert out["engine"] == kw["engine"] and out["workers"] == kw["workers"]
        tables[name] = _table(tmp_path / name)
    _same(tables["local-1x3"], tables["local-2x4"])
    _same(tables["local-1x3"], tables["dask-2x2"])
    # two controllers (two structures) of 5 points each, in batches of 2: 3 + 3 batches
    assert len(list((tmp_path / "dask-2x2" / "batches").glob("batch-*.npz"))) == 6


def test_cli_json_and_files(spec_path: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "cli"
    assert main(["sweep", str(spec_path), "--json", "--workers", "2", "--out", str(out_dir),
                 "--samples", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["points"] == 6 and out["duration_s"] == 1.0 and out["wall_s"] > 0
    assert set(out["summary"]) == {"sta", "pid"}
    for s in out["summary"].values():
        assert {"worst_settling_s", "median_settling_s", "settled_fraction", "trips"} <= set(s)
    for name in ("results.csv", "results.npz", "summary.json", "distributions.png",
                 "sensitivity.png", "worst_responses.png"):
        assert (out_dir / name).is_file(), name
    header = (out_dir / "results.csv").read_text().splitlines()[0].split(",")
    assert {"controller", "plant.a.a7", "settling_time_s", "u_inf", "e_l1_sum", "trip"} <= set(
        header)


def _dying_run_batch(marker_dir: Path, always: bool):
    original = engine.run_batch

    def run_batch(batch, progress=None):  # noqa: ANN001, ANN202 - a stand-in
        marker = marker_dir / f"died-{batch.index}"
        if batch.index == 1 and (always or not marker.exists()):
            marker.touch()
            os._exit(9)  # the worker process vanishes, as one killed by the OOM killer
        return original(batch, progress)

    return run_batch


def test_lost_worker_retried_once(spec_path: Path, tmp_path: Path,
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(engine, "run_batch", _dying_run_batch(tmp_path, always=False))
    out = run_sweep(load_spec(spec_path), workers=2, batch_size=3, out_dir=tmp_path / "o",
                    progress=False, plots=False)
    assert out["retried_batches"] == [1] and not out["failed_batches"]
    assert out["points"] == 10


def test_lost_twice_reported_rest_kept(spec_path: Path, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(engine, "run_batch", _dying_run_batch(tmp_path, always=True))
    out_dir = tmp_path / "o"
    code = main(["sweep", str(spec_path), "--workers", "2", "--batch-size", "3", "--out",
                 str(out_dir), "--no-plots"])
    assert code == 1
    text = capsys.readouterr().out
    assert "batch 1 failed (2 points): worker lost" in text  # sta: batches of 3 + 2
    kept = sorted(p.name for p in (out_dir / "batches").glob("batch-*.npz"))
    assert kept == ["batch-00000.npz", "batch-00002.npz", "batch-00003.npz"]
    assert len(_table(out_dir)["row"]) == 8


def test_dask_lost_worker_retried_once(spec_path: Path, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """A dask worker process that dies mid-batch (the nanny starts a new one): the batch is
    run once more and the table is whole."""
    monkeypatch.setattr(engine, "run_batch", _dying_run_batch(tmp_path, always=False))
    out = run_sweep(load_spec(spec_path), engine="dask", workers=2, batch_size=3,
                    out_dir=tmp_path / "o", progress=False, plots=False)
    # a batch the scheduler had already given the dead worker is lost with it (retried too)
    assert 1 in out["retried_batches"] and not out["failed_batches"]
    assert out["points"] == 10


def test_progress_bar_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    bar = engine.ProgressBar(10, "sweep", enabled=True)
    bar.update(5, force=True)
    bar.close()
    err = capsys.readouterr().err
    assert err.startswith("\rsweep [") and " 50.0 % 5/10 points" in err and err.endswith("\n")
    quiet = engine.ProgressBar(10, enabled=False)
    quiet.update(5, force=True)
    assert capsys.readouterr().err == ""
