"""The schema's building blocks: one typed key and the one-line error.

A leaf module: :mod:`ehss_rt.config` (the schema of a run) and the drivers (their own
``OPTIONS``) both import it, and it imports neither, so there is no circle between them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


class ConfigError(ValueError):
    """A configuration problem, described in one line."""


@dataclass(frozen=True)
class Key:
    """One configuration key: its type, default, unit and allowed values."""

    type: type
    default: Any
    doc: str = ""
    unit: str = ""
    min: float | None = None
    max: float | None = None
    choices: tuple[Any, ...] | None = None
    optional: bool = False  # None (absent) is a valid value: "derive it"
    min_exclusive: bool = False

    def check(self, dotted: str, value: Any) -> Any:
        if value is None:
            if self.optional:
                return None
            raise ConfigError(f"{dotted}: a value is required")
        value = _coerce(dotted, self.type, value)
        if self.choices is not None and value not in self.choices:
            allowed = ", ".join(repr(c) for c in self.choices)
            raise ConfigError(f"{dotted}: {value!r} is not one of {allowed}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{dotted}: {value!r} is not a finite number")
        unit = f" {self.unit}" if self.unit else ""
        if self.min is not None:
            if value < self.min or (self.min_exclusive and value == self.min):
                op = ">" if self.min_exclusive else ">="
                raise ConfigError(f"{dotted}: {value!r} must be {op} {self.min}{unit}")
        if self.max is not None and value > self.max:
            raise ConfigError(f"{dotted}: {value!r} must be <= {self.max}{unit}")
        return value


def _coerce(dotted: str, kind: type, value: Any) -> Any:
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif kind is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
    elif kind is str:
        if isinstance(value, str):
            return value
    elif kind is list:
        if isinstance(value, list):
            return value
    raise ConfigError(f"{dotted}: expected {kind.__name__}, got {type(value).__name__} {value!r}")
