"""A sweep spec: the base run config, the dimensions, how to sample them, the controllers.

::

    base = "bench-sim.toml"            # the run config every point starts from
    duration_s = 30.0                  # loop.duration_s of every point (optional)
    controllers = ["sta", "sta_do"]    # every plant point runs with each; or tables:
    # [[controllers]]: name = "sta_do_wq3", kind = "sta_do",
    #                  set = { "controller.do.w_q_rad_s" = 3.0 }

    [set]                              # fixed overrides, as --set
    "plant.model" = "interval"

    [sampling]
    method = "lhs"                     # grid | corners | lhs | list
    samples = 200                      # lhs: number of points (--samples N)
    seed = 1                           # lhs
    levels = 3                         # grid: values per continuous dimension

    [dims]                             # dotted run-config keys
    "plant.a.a7" = [3.1555e8, 3.1555e9]            # a range: low, high
    "sensor.delay_cycles" = { values = [0, 1] }    # a set of values
    "plant.params.beta" = { low = 1e7, high = 3e7, log = true }

    [[points]]                         # method = "list": one table per point
    "plant.a.a7" = 1.0e9

Every dimension is a key of the run config (``ehss-rt run --set KEY=VALUE`` takes the same
point), checked against the schema at both ends of its range before any work starts.
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import qmc

from ehss_rt.config import ConfigError, load_config, read_toml

METHODS = ("grid", "corners", "lhs", "list")
SPEC_KEYS = ("base", "duration_s", "controllers", "set", "sampling", "dims", "points", "tune",
             "description")
SAMPLING_KEYS = ("method", "samples", "seed", "levels")
CONTROLLER_KEYS = ("name", "kind", "set")
# A point's row in memory (table + bookkeeping), with margin: used to refuse a count that
# would not fit before anything runs.
BYTES_PER_POINT = 4096
MAX_POINTS = 10_000_000

# Keys that only one plant model reads: a dimension over them on the other does nothing.
MODEL_ONLY = {"plant.a.": "interval", "plant.params.": "full"}
# Keys only some laws read.
LAW_ONLY = {
    "controller.sta.k1": ("sta", "sta_do"), "controller.sta.k2": ("sta", "sta_do"),
    "controller.do.": ("sta_do",), "controller.ntsm.": ("ntsm",),
    "controller.pid.": ("pid",), "controller.differentiator.": ("sta_do", "ntsm"),
}


@dataclass
class Dim:
    key: str
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    values: list[Any] | None = None  # a set of values instead of a range

    def scale(self, u: np.ndarray) -> list[Any]:
        """Unit-cube coordinates -> values (a set: the value whose slot u falls in)."""
        if self.values is not None:
            idx = np.minimum((u * len(self.values)).astype(int), len(self.values) - 1)
            return [self.values[i] for i in idx.tolist()]
        if self.log:
            lo, hi = math.log(self.low), math.log(self.high)
            return np.exp(lo + u * (hi - lo)).tolist()
        return (self.low + u * (self.high - self.low)).tolist()

    def levels(self, n: int) -> list[Any]:
        if self.values is not None:
            return list(self.values)
        if n == 1:
            return self.scale(np.array([0.5]))
        return self.scale(np.linspace(0.0, 1.0, n))

    def ends(self) -> list[Any]:
        return list(self.values) if self.values is not None else [self.low, self.high]


@dataclass
class ControllerChoice:
    name: str
    kind: str
    set: dict[str, Any] = field(default_factory=dict)


@dataclass
class Spec:
    path: Path
    base: str
    base_dir: Path
    fixed: dict[str, Any]
    controllers: list[ControllerChoice]
    dims: list[Dim]
    method: str
    samples: int
    seed: int
    levels: int
    listed: list[dict[str, Any]]
    tune: dict[str, Any]
    plant_points: list[dict[str, Any]] = field(default_factory=list)

    @property
    def n_points(self) -> int:
        return len(self.plant_points) * len(self.controllers)

    def points(self) -> list[dict[str, Any]]:
        """Every run of the sweep: plant point x controller, as dotted overrides."""
        out = []
        for i, plant_point in enumerate(self.plant_points):
            for c in self.controllers:
                out.append({"point": i, "controller": c.name,
                            "overrides": {**self.fixed, "controller.kind": c.kind, **c.set,
                                          **plant_point}})
        return out

    def base_config(self) -> dict[str, Any]:
        return load_config(self.base_path(), [])

    def base_path(self) -> Path:
        candidate = self.base_dir / self.base
        return candidate if candidate.is_file() else Path(self.base)


def _fail(path: Path, msg: str) -> ConfigError:
    return ConfigError(f"{path.name}: {msg}")


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _parse_dim(path: Path, key: str, raw: Any) -> Dim:
    if isinstance(raw, list):
        if len(raw) != 2 or not all(_number(v) for v in raw):
            raise _fail(path, f"dims.{key}: a range is [low, high], got {raw!r}")
        raw = {"low": raw[0], "high": raw[1]}
    if not isinstance(raw, dict):
        raise _fail(path, f"dims.{key}: expected [low, high] or a table, got {raw!r}")
    for k in raw:
        if k not in ("low", "high", "log", "values"):
            raise _fail(path, f"dims.{key}: unknown key {k!r} (known: low, high, log, values)")
    if "values" in raw:
        values = raw["values"]
        if not isinstance(values, list) or not values:
            raise _fail(path, f"dims.{key}: values must be a non-empty list")
        return Dim(key, values=list(values))
    if "low" not in raw or "high" not in raw:
        raise _fail(path, f"dims.{key}: a range needs low and high")
    lo, hi = raw["low"], raw["high"]
    if not (_number(lo) and _number(hi)):
        raise _fail(path, f"dims.{key}: low and high must be numbers")
    if not lo < hi:
        what = "empty" if lo == hi else "inverted"
        raise _fail(path, f"dims.{key}: {what} range [{lo}, {hi}] (low must be < high)")
    log = bool(raw.get("log", False))
    if log and lo <= 0.0:
        raise _fail(path, f"dims.{key}: a log range needs low > 0")
    # Integer keys (e.g. sensor.delay_cycles) keep integer ends; their points are rounded.
    return Dim(key, float(lo), float(hi), log)


def _parse_controllers(path: Path, raw: Any) -> list[ControllerChoice]:
    from ehss_rt.control import KINDS

    if raw is None:
        return []
    if not isinstance(raw, list) or not raw:
        raise _fail(path, "controllers must be a non-empty list")
    out = []
    for item in raw:
        if isinstance(item, str):
            item = {"name": item, "kind": item}
        if not isinstance(item, dict):
            raise _fail(path, f"controllers: expected a name or a table, got {item!r}")
        for k in item:
            if k not in CONTROLLER_KEYS:
                raise _fail(path, f"controllers: unknown key {k!r} (known: name, kind, set)")
        kind = item.get("kind", item.get("name"))
        if kind not in KINDS:
            raise _fail(path, f"controllers: unknown kind {kind!r} (known: {', '.join(KINDS)})")
        sets = item.get("set", {})
        if not isinstance(sets, dict):
            raise _fail(path, "controllers: set must be a table of KEY = value")
        out.append(ControllerChoice(str(item.get("name", kind)), kind, dict(sets)))
    names = [c.name for c in out]
    if len(set(names)) != len(names):
        raise _fail(path, f"controllers: names must be unique, got {names}")
    return out


def load_spec(path: str | Path, samples: int | None = None) -> Spec:
    """Read, check and sample a spec; every problem is a one-line ConfigError."""
    from ehss_rt.resources import config_path

    try:
        path = config_path(str(path))
    except FileNotFoundError:
        raise ConfigError(f"sweep spec not found: {path}") from None
    raw = read_toml(path)
    for k in raw:
        if k not in SPEC_KEYS:
            raise _fail(path, f"unknown key {k!r} (known: {', '.join(SPEC_KEYS)})")
    sampling = raw.get("sampling", {})
    if not isinstance(sampling, dict):
        raise _fail(path, "sampling must be a table")
    for k in sampling:
        if k not in SAMPLING_KEYS:
            raise _fail(path, f"sampling: unknown key {k!r} (known: {', '.join(SAMPLING_KEYS)})")
    method = sampling.get("method", "lhs")
    if method not in METHODS:
        raise _fail(path, f"sampling.method: {method!r} is not one of {', '.join(METHODS)}")
    n = sampling.get("samples", 100)
    if samples is not None:
        if method != "lhs":
            raise ConfigError(f"--samples: only an lhs spec can be resized ({path.name} is "
                              f"{method})")
        n = samples
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise _fail(path, f"samples must be an integer >= 1, got {n!r}")
    levels = sampling.get("levels", 3)
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
        raise _fail(path, f"sampling.levels must be an integer >= 1, got {levels!r}")
    seed = sampling.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _fail(path, f"sampling.seed must be an integer >= 0, got {seed!r}")
    fixed = dict(raw.get("set", {}))
    if "duration_s" in raw:
        fixed["loop.duration_s"] = raw["duration_s"]
    fixed.setdefault("loop.clock", "virtual")
    fixed.setdefault("record.enabled", False)
    dims_raw = raw.get("dims", {})
    if not isinstance(dims_raw, dict):
        raise _fail(path, "dims must be a table of KEY = range")
    dims = [_parse_dim(path, k, v) for k, v in dims_raw.items()]
    listed = raw.get("points", [])
    if method == "list":
        if not isinstance(listed, list) or not listed:
            raise _fail(path, "sampling.method = 'list' needs [[points]]")
    elif listed:
        raise _fail(path, "[[points]] is only for sampling.method = 'list'")
    elif not dims:
        raise _fail(path, "no dimensions: add [dims] (or use method = 'list')")
    tune = raw.get("tune", {})
    if not isinstance(tune, dict):
        raise _fail(path, "tune must be a table")
    base = raw.get("base", "bench-sim.toml")
    spec = Spec(path=path, base=str(base), base_dir=path.parent, fixed=fixed,
                controllers=_parse_controllers(path, raw.get("controllers")), dims=dims,
                method=method, samples=n, seed=seed, levels=levels, listed=list(listed),
                tune=tune)
    if not spec.controllers:  # the base config's own law
        kind = _probe(spec, spec.base_path(), fixed)["controller"]["kind"]
        spec.controllers = [ControllerChoice(kind, kind)]
    _count_check(spec)
    _check_against_schema(spec)
    spec.plant_points = sample(spec)
    return spec


def _count_check(spec: Spec) -> None:
    d_cont = [d for d in spec.dims if d.values is None]
    d_set = [d for d in spec.dims if d.values is not None]
    if spec.method == "lhs":
        count = spec.samples
    elif spec.method == "grid":
        count = spec.levels ** len(d_cont) * math.prod(len(d.values or []) for d in d_set)
    elif spec.method == "corners":
        count = 2 ** len(d_cont) * math.prod(len(d.values or []) for d in d_set)
    else:
        count = len(spec.listed)
    total = count * len(spec.controllers)
    if total < 1:
        raise _fail(spec.path, "the spec gives 0 points")
    avail = _available_bytes()
    if total > MAX_POINTS or total * BYTES_PER_POINT > avail // 2:
        raise _fail(spec.path, f"{total} points would exceed memory (about "
                    f"{total * BYTES_PER_POINT / 1e9:.1f} GB of results; "
                    f"{avail / 1e9:.1f} GB available)")


def _available_bytes() -> int:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _check_against_schema(spec: Spec) -> None:
    """Every key, at the ends of every range, through the run config's own checks."""
    from ehss_rt.sweep.batch import check_supported

    base = spec.base_path()
    kinds = {c.kind for c in spec.controllers}
    for c in spec.controllers:
        over = {**spec.fixed, "controller.kind": c.kind, **c.set}
        cfg = _probe(spec, base, over)
        check_supported(cfg)
        model = cfg["plant"]["model"]
        for d in spec.dims:
            for prefix, only in MODEL_ONLY.items():
                if d.key.startswith(prefix) and model != only:
                    raise _fail(spec.path, f"dims.{d.key}: the {model} model has no such "
                                f"dimension (only the {only} model reads {prefix}*)")
            for value in d.ends():
                check_supported(_probe(spec, base, {**over, d.key: _typed(d, value)}))
        for point in spec.listed:
            if not isinstance(point, dict):
                raise _fail(spec.path, "[[points]]: each point is a table of KEY = value")
            check_supported(_probe(spec, base, {**over, **point}))
    for d in spec.dims:
        for prefix, laws in LAW_ONLY.items():
            if d.key.startswith(prefix) and not kinds & set(laws):
                raise _fail(spec.path, f"dims.{d.key}: no controller of the spec uses it "
                            f"(only {', '.join(laws)})")


def _typed(d: Dim, value: Any) -> Any:
    if d.key in _int_keys() and isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def _int_keys() -> frozenset[str]:
    """The run config's integer-typed keys: a range over one gives whole numbers."""
    from ehss_rt.sweep.engine import run_schema

    out = set()

    def walk(node: Any, where: str) -> None:
        for name, sub in node.items():
            dotted = f"{where}.{name}" if where else name
            if isinstance(sub, dict):
                walk(sub, dotted)
            elif sub.type is int:
                out.add(dotted)

    walk(run_schema(), "")
    return frozenset(out)


def _probe(spec: Spec, base: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    try:
        return load_config(base, [f"{k}={_toml(v)}" for k, v in overrides.items()])
    except ConfigError as exc:
        raise _fail(spec.path, str(exc)) from None


def _toml(v: Any) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else "nan"
    return json.dumps(v)


def sample(spec: Spec) -> list[dict[str, Any]]:
    """The plant points (dotted key -> value), in a fixed order from the seed."""
    dims = spec.dims
    if spec.method == "list":
        return [dict(p) for p in spec.listed]
    if spec.method == "lhs":
        # One stratum per point in every dimension, a random offset inside it (scramble).
        # The generator is passed, not the integer: that is read the same by every SciPy
        # the pins admit (1.15 renamed ``seed`` to ``rng``). The table for a seed is in
        # docs/robust-design.md and tests/sweep/test_spec.py.
        engine = qmc.LatinHypercube(d=len(dims), seed=np.random.default_rng(spec.seed))
        u = engine.random(spec.samples)
        columns = [d.scale(u[:, j]) for j, d in enumerate(dims)]
        rows = [dict(zip([d.key for d in dims], vals, strict=True))
                for vals in zip(*columns, strict=True)]
    else:
        per_dim = [d.levels(spec.levels) if spec.method == "grid" else d.ends() for d in dims]
        rows = [dict(zip([d.key for d in dims], combo, strict=True))
                for combo in itertools.product(*per_dim)]
    return [_integral(spec, row) for row in rows]


def _integral(spec: Spec, row: dict[str, Any]) -> dict[str, Any]:
    """Integer-typed keys get integers (a range over sensor.delay_cycles)."""
    ints = _int_keys()
    return {k: (round(v) if k in ints and isinstance(v, float) else v) for k, v in row.items()}

