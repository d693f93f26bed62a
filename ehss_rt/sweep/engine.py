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


def run_schema(sensor_driver: str = "sim", valve_driver: str = "sim") -> dict[str, Any]:
    """The schema of a run config with these drivers (their sections have their options)."""
    schema: dict[str, Any] = base_schema()
    schema["sensor"] = _driver_schema("sensor", sensor_driver)
    schema["valve"] = _driver_schema("valve", valve_driver)
    return schema


def schema_key(schema: dict[str, Any], dotted: str) -> Key | None:
    node: Any = schema
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node if isinstance(node, Key) else None


def point_config(base_path: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The base config with a point's overrides, each checked by its schema key (as
    ``--set`` would check it)."""
    cfg = copy.deepcopy(_base(base_path))
    drivers = {role: overrides.get(f"{role}.driver", cfg[role]["driver"])
               for role in ("sensor", "valve")}
    schema = run_schema(drivers["sensor"], drivers["valve"])
    for role, name in drivers.items():
        if name != cfg[role]["driver"]:
            cfg[role] = {k: v.default for k, v in schema[role].items()}
    for dotted, value in overrides.items():
        key = schema_key(schema, dotted)
        if key is None:
            raise ConfigError(f"unknown key {dotted!r}")
        *path, last = dotted.split(".")
        node = cfg
        for part in path:
            node = node[part]
        node[last] = key.check(dotted, value)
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

def _child(batch: Batch, conn: Any, shared: Any) -> None:
    """A worker process: one batch, its result (or its error) back through the pipe."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    def note(frac: float) -> None:
        shared[batch.index] = frac

    try:
        conn.send(("ok", run_batch(batch, note)))
    except BaseException as exc:  # reported to the parent, which decides
        conn.send(("error", f"{exc.__class__.__name__}: {exc}"))
    finally:
        conn.close()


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
    """Each batch in its own worker process, ``workers`` at a time. A process that dies
    without an answer lost its batch: it is run once more, then reported."""
    import multiprocessing as mp
    from multiprocessing.connection import wait as mp_wait

    run = SweepRun(workers=workers, engine="local")
    t0 = time.monotonic()
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    shared = ctx.Array("d", max(1, len(batches)), lock=False)
    queue = [(b, 1) for b in batches]
    running: dict[Any, tuple[Batch, int, Any]] = {}  # sentinel -> (batch, attempt, conn)
    done_points = 0
    try:
        while queue or running:
            while queue and len(running) < workers:
                b, attempt = queue.pop(0)
                parent, child = ctx.Pipe(duplex=False)
                shared[b.index] = 0.0
                proc = ctx.Process(target=_child, args=(b, child, shared), daemon=True)
                proc.start()
                child.close()
                running[proc.sentinel] = (b, attempt, parent, proc)
            ready = mp_wait([r[2] for r in running.values()] + list(running), timeout=0.25)
            for sentinel, (b, attempt, conn, proc) in list(running.items()):
                if conn not in ready and sentinel not in ready:
                    continue
                try:
                    status, payload = conn.recv()
                except (EOFError, OSError):  # died without an answer: the worker was lost
                    status, payload = "lost", f"worker lost (exit code {proc.exitcode})"
                proc.join()
                conn.close()
                del running[sentinel]
                if status == "ok":
                    _save(out_dir, payload)
                    _collect(run, payload)
                    done_points += len(b.points)
                elif status == "lost" and attempt < ATTEMPTS:
                    run.retried.append(b.index)
                    queue.append((b, attempt + 1))
                else:
                    run.failed.append(BatchFailure(b.index, _rows(b), payload))
            if bar is not None:
                partial = sum(shared[r[0].index] * len(r[0].points) for r in running.values())
                bar.update(done_points + partial)
    finally:
        for _, _, conn, proc in running.values():  # interrupted: leave no worker behind
            proc.terminate()
            proc.join()
            conn.close()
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
    import dask

    # A task whose worker died is not rescheduled by the scheduler itself (its default is
    # 3 times): run_dask retries it once and then reports it. An external scheduler keeps
    # its own setting.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address="127.0.0.1:0", host="127.0.0.1")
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
