"""Running a sweep's points: batches, engines (local processes or dask.distributed), retries.

A batch is a list of points that share their structure (ehss_rt.sweep.batch.structure),
run by one call of :func:`run_batch` in one process. Every point's result depends on that
point alone (the arrays are element-wise), so the table is the same whatever the engine,
the number of workers or the batch size.

Each finished batch is written to ``<out>/batches/`` at once: a worker lost later does not
lose it. A batch whose worker died is run once more; if it fails again it is reported
(``failed`` in the result) and its points are left out of the table.
"""

from __future__ import annotations

import copy
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.config import ConfigError, _driver_schema, base_schema, load_config
from ehss_rt.schema import Key

ENGINES = ("local", "dask")
DEFAULT_BATCH = 500
ATTEMPTS = 2  # the first run and one retry


@dataclass
class Batch:
    index: int
    base: str
    points: list[dict[str, Any]]  # {"row": int, "overrides": {...}}


@dataclass
class BatchFailure:
    index: int
    rows: list[int]
    error: str


@dataclass
class SweepRun:
    results: dict[int, dict[str, Any]] = field(default_factory=dict)  # row -> metrics
    failed: list[BatchFailure] = field(default_factory=list)
    retried: list[int] = field(default_factory=list)
    wall_s: float = 0.0
    workers: int = 0
    engine: str = "local"
    batch_size: int = 0
    batches: int = 0


# ---- configs of points --------------------------------------------------------------

_BASE_CACHE: dict[str, dict[str, Any]] = {}


def _base(path: str) -> dict[str, Any]:
    if path not in _BASE_CACHE:
        _BASE_CACHE[path] = load_config(path, [])
    return _BASE_CACHE[path]


def point_config(base_path: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The base config with a point's overrides, each checked by its schema key (as
    ``--set`` would check it)."""
    cfg = copy.deepcopy(_base(base_path))
    schema: dict[str, Any] = base_schema()
    # The driver sections' keys depend on the driver named.
    drivers = {role: overrides.get(f"{role}.driver", cfg[role]["driver"])
               for role in ("sensor", "valve")}
    for role, name in drivers.items():
        schema[role] = _driver_schema(role, name)
        if name != cfg[role]["driver"]:
            cfg[role] = {k: v.default for k, v in schema[role].items()}
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        node, spec = cfg, schema
        for part in parts[:-1]:
            if part not in node or not isinstance(node[part], dict):
                raise ConfigError(f"unknown key {dotted!r}")
            node, spec = node[part], spec.get(part, {})
        key = spec.get(parts[-1]) if isinstance(spec, dict) else None
        if not isinstance(key, Key):
            raise ConfigError(f"unknown key {dotted!r}")
        node[parts[-1]] = key.check(dotted, value)
    return cfg


def run_batch(batch: Batch, progress: Callable[[float], None] | None = None
              ) -> dict[str, Any]:
    """One batch in this process: {"index", "rows", metric arrays...}."""
    from ehss_rt.sweep.batch import simulate

    cfgs = [point_config(batch.base, p["overrides"]) for p in batch.points]
    out = simulate(cfgs, progress=progress)
    out = {k: np.asarray(v) for k, v in out.items()}
    out["rows"] = np.array([p["row"] for p in batch.points])
    out["index"] = batch.index
    return out


def make_batches(base: str, points: Sequence[dict[str, Any]], batch_size: int
                 ) -> list[Batch]:
    """Points grouped by structure (first appearance), each group cut into batch_size."""
    from ehss_rt.sweep.batch import structure

    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row, p in enumerate(points):
        key = structure(point_config(base, p["overrides"]))
        groups.setdefault(key, []).append({"row": row, "overrides": p["overrides"]})
    batches = []
    for members in groups.values():
        for i in range(0, len(members), batch_size):
            batches.append(Batch(len(batches), base, members[i:i + batch_size]))
    return batches


def default_batch_size(n_points: int, workers: int) -> int:
    """Big batches amortise numpy's per-call cost; enough of them keep every worker busy."""
    return max(1, min(DEFAULT_BATCH, math.ceil(n_points / max(1, workers))))


# ---- the progress bar ---------------------------------------------------------------


class ProgressBar:
    """One line on stderr, redrawn at most 4 times a second; silent when not a terminal
    (unless forced)."""

    def __init__(self, total: int, label: str = "sweep", enabled: bool | None = None) -> None:
        self.total = total
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.t0 = time.monotonic()
        self.last = 0.0

    def update(self, done: float, note: str = "", force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < 0.25:
            return
        self.last = now
        frac = 0.0 if self.total <= 0 else min(1.0, done / self.total)
        width = 30
        fill = int(frac * width)
        elapsed = now - self.t0
        eta = elapsed / frac - elapsed if frac > 0.01 else float("nan")
        eta_s = f"{eta:5.0f} s left" if math.isfinite(eta) else "   ... s left"
        sys.stderr.write(f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] "
                         f"{100 * frac:5.1f} % {done:.0f}/{self.total} points, "
                         f"{elapsed:5.0f} s, {eta_s} {note}")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


# ---- engines ------------------------------------------------------------------------

_PROGRESS: Any = None  # shared array of per-batch fractions (local engine's workers)


def _init_worker(shared: Any) -> None:
    global _PROGRESS
    _PROGRESS = shared
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def _run_batch_local(batch: Batch) -> dict[str, Any]:
    shared = _PROGRESS

    def note(frac: float) -> None:
        if shared is not None:
            shared[batch.index] = frac

    return run_batch(batch, note)


def _save(out_dir: Path | None, result: dict[str, Any]) -> None:
    if out_dir is None:
        return
    d = out_dir / "batches"
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f"batch-{result['index']:05d}.tmp.npz"
    np.savez(tmp, **{k: v for k, v in result.items() if k != "index"})
    tmp.replace(d / f"batch-{result['index']:05d}.npz")


def _collect(run: SweepRun, result: dict[str, Any]) -> None:
    rows = result["rows"].tolist()
    for j, row in enumerate(rows):
        run.results[row] = {k: v[j] for k, v in result.items()
                            if k not in ("rows", "index") and isinstance(v, np.ndarray)
                            and v.ndim == 1}


def run_local(batches: list[Batch], workers: int, out_dir: Path | None,
              bar: ProgressBar | None = None) -> SweepRun:
    """Batches over a pool of worker processes; a pool broken by a dying worker is
    rebuilt and the batches it had not finished are run again (each at most ATTEMPTS)."""
    import multiprocessing as mp

    run = SweepRun(workers=workers, engine="local")
    t0 = time.monotonic()
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    shared = ctx.Array("d", max(1, len(batches)), lock=False)
    sizes = {b.index: len(b.points) for b in batches}
    attempts = {b.index: 0 for b in batches}
    pending = {b.index: b for b in batches}
    done_points = 0
    while pending:
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(shared,)) as pool:
            futures = {}
            for b in pending.values():
                attempts[b.index] += 1
                shared[b.index] = 0.0
                futures[pool.submit(_run_batch_local, b)] = b
            broken = False
            while futures:
                finished, _ = wait(list(futures), timeout=0.25, return_when=FIRST_COMPLETED)
                for fut in finished:
                    b = futures.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    except Exception as exc:  # a bug or a bad point: report, keep going
                        run.failed.append(BatchFailure(b.index, _rows(b), repr(exc)))
                        pending.pop(b.index, None)
                        continue
                    _save(out_dir, result)
                    _collect(run, result)
                    pending.pop(b.index, None)
                    done_points += sizes[b.index]
                if bar is not None:
                    partial = sum(shared[i] * sizes[i] for i in pending if i in sizes)
                    bar.update(done_points + partial)
                if broken:
                    break
        if broken:
            for index in list(pending):
                if attempts[index] >= ATTEMPTS:
                    b = pending.pop(index)
                    run.failed.append(BatchFailure(index, _rows(b), "worker lost twice"))
                elif index not in run.retried:
                    run.retried.append(index)
    run.wall_s = time.monotonic() - t0
    return run


def _rows(b: Batch) -> list[int]:
    return [p["row"] for p in b.points]


def connect_dask(scheduler: str | None, workers: int) -> tuple[Any, Any]:
    """A dask.distributed client: to ``scheduler`` (tcp://HOST:PORT) or to a LocalCluster of
    ``workers`` single-threaded processes. Unreachable scheduler, or dask missing: ConfigError."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError("--engine dask needs dask.distributed: pip install "
                          "'ehss-rt[dask]'") from None
    if scheduler:
        try:
            return Client(scheduler, timeout="5s"), None
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {scheduler}: no answer ({exc.__class__.__name__})"
                              ) from None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=None, host="127.0.0.1")
    return Client(cluster), cluster


def run_dask(batches: list[Batch], client: Any, out_dir: Path | None,
             bar: ProgressBar | None = None) -> SweepRun:
    """Batches as dask tasks. A task lost with its worker (KilledWorker, or any failure)
    is submitted once more, then reported."""
    from dask.distributed import as_completed

    n_workers = len(client.scheduler_info().get("workers", {}))
    run = SweepRun(workers=n_workers, engine="dask")
    t0 = time.monotonic()
    by_key: dict[str, tuple[Batch, int]] = {}
    futures = []
    for b in batches:
        fut = client.submit(run_batch, b, pure=False, key=f"ehss-batch-{b.index}-{time.time_ns()}")
        by_key[fut.key] = (b, 1)
        futures.append(fut)
    done_points = 0
    ac = as_completed(futures)
    for fut in ac:
        b, attempt = by_key.pop(fut.key)
        try:
            result = fut.result()
        except Exception as exc:
            if attempt < ATTEMPTS:
                run.retried.append(b.index)
                again = client.submit(run_batch, b, pure=False,
                                      key=f"ehss-batch-{b.index}-retry-{time.time_ns()}")
                by_key[again.key] = (b, attempt + 1)
                ac.add(again)
            else:
                run.failed.append(BatchFailure(b.index, _rows(b), repr(exc)))
            continue
        _save(out_dir, result)
        _collect(run, result)
        done_points += len(b.points)
        if bar is not None:
            bar.update(done_points, force=True)
    run.wall_s = time.monotonic() - t0
    return run
