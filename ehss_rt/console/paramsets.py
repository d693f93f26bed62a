"""Parameter sets: the live values as a TOML config ``ehss-rt run`` reads, load, diff.

A saved set is the run's whole resolved config with the live values written over it, so
``ehss-rt run saved.toml`` starts where the tuning left off. Loading a set takes only its
tunable keys (applied as one atomic change); every other key it gives must match the running
config, or the load is refused with the keys that differ (:func:`not_live`): they cannot
change in a running loop, and dropping them silently would leave the operator believing the
run is the set.
"""

from __future__ import annotations

import copy
import datetime
import math
import tomllib
from typing import Any

import tomli_w

from ehss_rt.console.tunables import ChangeError, Tunable


def dumps(tree: dict[str, Any], comment: str = "") -> str:
    """Nested dicts of TOML values as TOML text (tomli-w); None values ("derive it") and the
    loader's own top-level keys (``_source``, ``_base_dir``) are left out."""

    def present(node: dict[str, Any]) -> dict[str, Any]:
        return {k: present(v) if isinstance(v, dict) else v for k, v in node.items()
                if v is not None}

    head = "".join(f"# {line}\n" for line in comment.splitlines())
    body = tomli_w.dumps(present({k: v for k, v in tree.items() if not k.startswith("_")}))
    return head + ("\n" if head and body else "") + body


def live_config(config: dict[str, Any], live: dict[str, float]) -> dict[str, Any]:
    """The resolved config with the live values written in (frequency as period_s)."""
    out = copy.deepcopy(config)
    for name, value in live.items():
        if name == FREQUENCY:
            out["reference"]["period_s"] = 1.0 / value
            continue
        parts = name.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def values_of(tree: dict[str, Any], tunables: dict[str, Tunable]) -> dict[str, float]:
    """The tunable values a config tree gives (keys it leaves out are left out)."""
    out: dict[str, float] = {}
    for name in tunables:
        if name == FREQUENCY:
            period = tree.get("reference", {}).get("period_s")
            if isinstance(period, int | float) and not isinstance(period, bool) and period > 0:
                out[name] = 1.0 / float(period)
            continue
        node: Any = tree
        for p in name.split("."):
            node = node.get(p) if isinstance(node, dict) else None
        if node is not None:
            out[name] = node
    return out


MAX_DEPTH = 16  # a config nests 4 deep (controller.do.b0 in its table); a set may not go far
FREQUENCY, PERIOD = "reference.frequency_hz", "reference.period_s"  # the one tunable renamed


def nesting_depth(node: Any) -> int:
    """How deep dicts and lists nest in ``node``, counted without recursion (so a hostile
    document cannot make the counting itself recurse)."""
    deepest, stack = 0, [(node, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            depth += 1
            deepest = max(deepest, depth)
            stack.extend((v, depth) for v in (item.values() if isinstance(item, dict) else item))
    return deepest


def parse(text: str) -> dict[str, Any]:
    try:
        tree = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ChangeError(f"not valid TOML: {exc}") from None
    except RecursionError:
        raise ChangeError(f"not a parameter set: nested deeper than {MAX_DEPTH} levels") from None
    if nesting_depth(tree) > MAX_DEPTH:
        raise ChangeError(f"not a parameter set: nested deeper than {MAX_DEPTH} levels")
    return tree


def _set_key(name: str) -> str:
    """The key a tunable has in a set (a sine's frequency is saved as its period)."""
    return PERIOD if name == FREQUENCY else name


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b) and isinstance(a, bool) == isinstance(b, bool)


def not_live(text: str, config: dict[str, Any], tunables: dict[str, Tunable]
             ) -> list[dict[str, Any]]:
    """The keys a set gives that no running loop can change (not tunable in this run) and
    whose value differs from the running config's, sorted by name. A key the set leaves out
    is not a difference: a set may be partial."""
    given = _flatten(parse(text))
    running = _flatten({k: v for k, v in config.items() if not k.startswith("_")})
    live_keys = {_set_key(name) for name in tunables}
    return [{"name": k, "set": _jsonable(v), "running": _jsonable(running.get(k))}
            for k, v in sorted(given.items())
            if k not in live_keys and not _same(v, running.get(k))]


def changes_from(text: str, tunables: dict[str, Tunable],
                 live: dict[str, float]) -> dict[str, float]:
    """What loading a set changes: its tunable values that differ from the live ones."""
    given = values_of(parse(text), tunables)
    return {k: v for k, v in given.items() if v != live.get(k)}


def diff(text_a: str, text_b: str, tunables: dict[str, Tunable]) -> list[dict[str, Any]]:
    """Every key whose value differs between two sets, sorted by name; ``live`` says whether
    a running loop can take it (a tunable of this run) or only a new run can."""
    a, b = _flatten(parse(text_a)), _flatten(parse(text_b))
    live_keys = {_set_key(name) for name in tunables}
    return [{"name": k, "a": _jsonable(a.get(k)), "b": _jsonable(b.get(k)),
             "live": k in live_keys}
            for k in sorted(set(a) | set(b)) if not _same(a.get(k), b.get(k))]


def _jsonable(v: Any) -> Any:
    """TOML values as JSON can carry them: dates and times as their TOML text, a non-finite
    float as its TOML word."""
    if isinstance(v, datetime.date | datetime.time):
        return v.isoformat()
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")  # TOML's words
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    return v


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, name))
        else:
            out[name] = v
    return out
