"""Robust design: sweep a box of plants, sensors and disturbances, tune gains for its worst
point (``ehss-rt sweep``, ``ehss-rt tune``).

- :mod:`~ehss_rt.sweep.spec`: the spec file, its checks and its sampling;
- :mod:`~ehss_rt.sweep.batch`: the batch engine (many points as numpy arrays);
- :mod:`~ehss_rt.sweep.engine`: batches over local processes or dask.distributed;
- :mod:`~ehss_rt.sweep.results`: the table, the summary, files and plots;
- :mod:`~ehss_rt.sweep.tune`: differential evolution over batch evaluations.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ehss_rt.sweep.spec import Spec, load_spec

__all__ = ["Spec", "default_out_dir", "load_spec", "run_sweep"]


def default_out_dir(spec: Spec, what: str = "sweeps") -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(what) / f"{stamp}-{spec.path.stem}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


@contextmanager
def engine_client(engine: str, scheduler: str | None, workers: int | None) -> Iterator[Any]:
    """A dask client for the whole command (None for the local engine); closed at the end."""
    if engine != "dask":
        yield None
        return
    from ehss_rt.sweep.engine import connect_dask

    client, cluster = connect_dask(scheduler, workers or os.cpu_count() or 1)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_points(spec: Spec, points: list[dict[str, Any]], engine: str = "local",
               workers: int | None = None, batch_size: int | None = None,
               scheduler: str | None = None, out_dir: Path | None = None,
               progress: bool | None = None, client: Any = None, label: str = "sweep"
               ) -> Any:
    """Run ``points`` (from Spec.points) on an engine; returns the engine's SweepRun."""
    from ehss_rt.sweep.engine import (
        ProgressBar,
        connect_dask,
        default_batch_size,
        make_batches,
        run_dask,
        run_local,
    )

    workers = workers or os.cpu_count() or 1
    cluster = None
    if engine == "dask" and client is None:
        client, cluster = connect_dask(scheduler, workers)  # before any work: exit 2 if down
    try:
        if engine == "dask":
            workers = max(1, len(client.scheduler_info().get("workers", {})))
        size = batch_size or default_batch_size(len(points), workers)
        batches = make_batches(str(spec.base_path()), points, size)
        bar = ProgressBar(len(points), label, progress)
        try:
            if engine == "dask":
                run = run_dask(batches, client, out_dir, bar)
            else:
                run = run_local(batches, workers, out_dir, bar)
        finally:
            bar.close()
        run.batch_size = size
        run.batches = len(batches)
        return run
    finally:
        if cluster is not None:
            client.close()
            cluster.close()


def run_sweep(spec: Spec, engine: str = "local", workers: int | None = None,
              batch_size: int | None = None, scheduler: str | None = None,
              out_dir: Path | None = None, progress: bool | None = None, plots: bool = True
              ) -> dict[str, Any]:
    """The whole sweep: run, table, summary, files, plots. Returns what --json prints."""
    from ehss_rt.sweep import results as res

    with engine_client(engine, scheduler, workers) as client:  # exit 2 here if unreachable
        out_dir = out_dir or default_out_dir(spec)
        out_dir.mkdir(parents=True, exist_ok=True)
        points = spec.points()
        run = run_points(spec, points, engine, workers, batch_size, scheduler, out_dir,
                         progress, client=client)
    dim_keys = [d.key for d in spec.dims] or sorted({k for p in spec.plant_points for k in p})
    table = res.build_table(points, dim_keys, run.results)
    duration_s = spec.base_config()["loop"]["duration_s"] if "loop.duration_s" not in \
        spec.fixed else float(spec.fixed["loop.duration_s"])
    summary = res.summarise(table, dim_keys, duration_s)
    csv_path, npz_path = res.write_table(table, out_dir)
    files = {"csv": str(csv_path), "npz": str(npz_path)}
    if plots and len(table["row"]):
        files["distributions"] = str(res.plot_distributions(table, out_dir, duration_s))
        sens = res.plot_sensitivity(table, dim_keys, out_dir, duration_s)
        if sens:
            files["sensitivity"] = str(sens)
        worst = res.plot_worst(worst_traces(spec, points, summary), out_dir)
        if worst:
            files["worst_responses"] = str(worst)
    out = {
        "spec": str(spec.path), "points": len(table["row"]), "points_planned": len(points),
        "controllers": [c.name for c in spec.controllers], "dims": dim_keys,
        "method": spec.method, "seed": spec.seed, "engine": run.engine,
        "workers": run.workers, "batch_size": run.batch_size, "batches": run.batches,
        "wall_s": run.wall_s, "duration_s": duration_s,
        "points_per_s": len(table["row"]) / run.wall_s if run.wall_s > 0 else None,
        "summary": summary, "retried_batches": run.retried,
        "failed_batches": [{"batch": f.index, "rows": f.rows, "error": f.error}
                           for f in run.failed],
        "out_dir": str(out_dir), "files": files,
    }
    res.write_summary(out, out_dir)
    return out


def worst_traces(spec: Spec, points: list[dict[str, Any]], summary: dict[str, Any]
                 ) -> dict[str, dict[str, Any]]:
    """The worst point of each controller, run again on the scalar loop for its plot."""
    from ehss_rt.config import ConfigError
    from ehss_rt.runner import run
    from ehss_rt.sweep.engine import point_config

    out = {}
    for name, s in summary.items():
        row = s.get("worst_row")
        if row is None:
            continue
        cfg = point_config(str(spec.base_path()), points[row]["overrides"])
        try:
            result = run(cfg)
        except ConfigError:  # a refused point (STA+DO with b0 <= 0) has no response
            continue
        if result.trace is not None and len(result.trace["t_s"]):
            out[name] = result.trace
    return out
