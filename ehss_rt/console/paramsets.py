"""Parameter sets: the live values as a TOML config ``ehss-rt run`` reads, load, diff.

A saved set is the run's whole resolved config with the live values written over it, so
``ehss-rt run saved.toml`` starts where the tuning left off. Loading a set takes only its
tunable keys (applied as one atomic change); everything else in it must match the running
config or is reported as not applicable live.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from typing import Any

from ehss_rt.console.tunables import ChangeError, Tunable


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def dumps(tree: dict[str, Any], comment: str = "") -> str:
    """Nested dicts of TOML values as TOML text; None values (\"derive it\") are left out."""
    lines = [f"# {line}" for line in comment.splitlines()]

    def table(prefix: str, node: dict[str, Any]) -> None:
        scalars = [(k, v) for k, v in node.items() if not isinstance(v, dict) and v is not None]
        subs = [(k, v) for k, v in node.items() if isinstance(v, dict)]
        if prefix and (scalars or not subs):
            lines.append("")
            lines.append(f"[{prefix}]")
        for k, v in scalars:
            lines.append(f"{_key(k)} = {_value(v)}")
        for k, v in subs:
            table(f"{prefix}.{_key(k)}" if prefix else _key(k), v)

    table("", {k: v for k, v in tree.items() if not k.startswith("_")})
    return "\n".join(lines).lstrip("\n") + "\n"


def live_config(config: dict[str, Any], live: dict[str, float]) -> dict[str, Any]:
    """The resolved config with the live values written in (frequency as period_s)."""
    out = copy.deepcopy(config)
    for name, value in live.items():
        if name == "reference.frequency_hz":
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
        if name == "reference.frequency_hz":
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


def parse(text: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ChangeError(f"not valid TOML: {exc}") from None


def changes_from(text: str, tunables: dict[str, Tunable],
                 live: dict[str, float]) -> dict[str, float]:
    """What loading a set changes: its tunable values that differ from the live ones."""
    given = values_of(parse(text), tunables)
    return {k: v for k, v in given.items() if v != live.get(k)}


def diff(text_a: str, text_b: str) -> list[dict[str, Any]]:
    """Every key whose value differs between two sets (tunable or not), sorted by name."""
    a, b = _flatten(parse(text_a)), _flatten(parse(text_b))
    return [{"name": k, "a": a.get(k), "b": b.get(k)} for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)]


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, name))
        else:
            out[name] = v
    return out
