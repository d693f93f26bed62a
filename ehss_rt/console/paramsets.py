"""Parameter sets: the live values as a TOML config ``ehss-rt run`` reads, load, diff.

A saved set is the run's whole resolved config with the live values written over it, so
``ehss-rt run saved.toml`` starts where the tuning left off. Loading a set takes only its
tunable keys (applied as one atomic change); everything else in it must match the running
config or is reported as not applicable live.
"""

from __future__ import annotations

import copy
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
