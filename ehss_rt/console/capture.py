"""Triggered capture, as an oscilloscope (halscope) takes one: level and edge on a channel,
a pre-trigger share of the window, single / normal / force. It works on every cycle (the
full-rate rows the console tails), not on the decimated view, and saves each capture as an
EHSSREC1 file (the recording's own format and header, plus ``capture``), so
``ehss-rt report`` reads it like any recording.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.console.stream import RowRing
from ehss_rt.core.recorder import RESERVED_KEYS, encode_header

EDGES = ("rising", "falling", "either")
MODES = ("single", "normal")
MAX_LENGTH_S = 10.0


class CaptureError(ValueError):
    pass


@dataclass
class TriggerSpec:
    channel: str
    level: float
    edge: str = "rising"
    pre_fraction: float = 0.2
    length_s: float = 1.0
    mode: str = "single"

    @classmethod
    def parse(cls, obj: Any, columns: list[str], rate_hz: float) -> TriggerSpec:
        if not isinstance(obj, dict):
            raise CaptureError("expected a JSON object")
        unknown = set(obj) - {"channel", "level", "edge", "pre_fraction", "length_s", "mode"}
        if unknown:
            raise CaptureError(f"unknown capture keys: {', '.join(sorted(map(str, unknown)))}")
        ch = obj.get("channel")
        if ch not in columns:
            raise CaptureError(f"channel: {str(ch)[:40]!r} is not a column of the recording")

        def num(key: str, default: float | None, lo: float, hi: float) -> float:
            v = obj.get(key, default)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise CaptureError(f"{key}: expected a number")
            v = float(v)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise CaptureError(f"{key}: {v!r} out of range [{lo}, {hi}]")
            return v

        level = num("level", None, -1e12, 1e12)
        pre = num("pre_fraction", 0.2, 0.0, 1.0)
        length = num("length_s", 1.0, 2.0 / rate_hz, MAX_LENGTH_S)
        edge = obj.get("edge", "rising")
        mode = obj.get("mode", "single")
        if edge not in EDGES:
            raise CaptureError(f"edge: one of {', '.join(EDGES)}")
        if mode not in MODES:
            raise CaptureError(f"mode: one of {', '.join(MODES)}")
        return cls(ch, level, edge, pre, length, mode)


class Capture:
    """The trigger engine; ``feed`` is called with each batch of new rows, after they are in
    ``ring``."""

    def __init__(self, ring: RowRing, columns: list[str], header: dict[str, Any],
                 rate_hz: float, out_dir: Path, stem: str) -> None:
        self.ring = ring
        self.columns = columns
        self.header = {k: v for k, v in header.items() if k not in RESERVED_KEYS}
        self.rate_hz = rate_hz
        self.out_dir = out_dir
        self.stem = stem
        self.spec: TriggerSpec | None = None
        self.state = "idle"  # idle | armed | triggered
        self.trigger_row = -1
        self.scan_from = 0  # global row where the search resumes
        self.files: list[dict[str, Any]] = []
        self.count = 0

    def arm(self, spec: TriggerSpec) -> None:
        self.spec = spec
        self.state = "armed"
        self.scan_from = self.ring.total  # only edges from now on
        self.trigger_row = -1

    def disarm(self) -> None:
        self.state = "idle"

    def force(self) -> None:
        """Trigger now, armed or not (with the last spec's window, else 1 s at 20 %)."""
        if self.spec is None:
            self.spec = TriggerSpec(self.columns[0], 0.0)
        self.state = "triggered"
        self.trigger_row = max(0, self.ring.total - 1)

    def _window(self) -> tuple[int, int]:
        assert self.spec is not None
        n = max(2, round(self.spec.length_s * self.rate_hz))
        pre = round(self.spec.pre_fraction * n)
        return self.trigger_row - pre, self.trigger_row - pre + n

    def feed(self) -> dict[str, Any] | None:
        """Look for the trigger in the new rows; save a capture once its window is full."""
        spec = self.spec
        if spec is None or self.state == "idle":
            return None
        if self.state == "armed":
            g0 = max(self.scan_from - 1, self.ring.oldest)
            rows = self.ring.get(g0, self.ring.total)
            if len(rows) >= 2:
                x = rows[:, self.columns.index(spec.channel)]
                prev, cur = x[:-1], x[1:]
                rising = (prev < spec.level) & (cur >= spec.level)
                falling = (prev > spec.level) & (cur <= spec.level)
                hit = rising if spec.edge == "rising" else falling if (
                    spec.edge == "falling") else rising | falling
                where = np.flatnonzero(hit)
                if len(where):
                    self.trigger_row = g0 + 1 + int(where[0])
                    self.state = "triggered"
            self.scan_from = self.ring.total
        if self.state == "triggered":
            start, end = self._window()
            if self.ring.total >= end:
                return self._save(max(start, self.ring.oldest), end)
        return None

    def _save(self, start: int, end: int) -> dict[str, Any]:
        assert self.spec is not None
        rows = self.ring.get(start, end)
        self.count += 1
        path = self.out_dir / f"{self.stem}.capture-{self.count}.ehrec"
        idx = self.columns.index
        info = {**asdict(self.spec), "trigger_row": self.trigger_row,
                "trigger_cycle": int(self.ring.get(self.trigger_row, self.trigger_row + 1)[
                    0, idx("cycle")]) if self.trigger_row >= self.ring.oldest else None,
                "first_cycle": int(rows[0, idx("cycle")]) if len(rows) else None,
                "rows": len(rows), "saved_unix": time.time()}
        head = encode_header(self.columns, {**self.header, "capture": info})
        tmp = path.with_name(path.name + ".part")
        with open(tmp, "wb") as f:
            f.write(head)
            f.write(np.ascontiguousarray(rows, dtype="<f8").tobytes())
        os.replace(tmp, path)
        entry = {"path": str(path), **info}
        self.files.append(entry)
        self.state = "armed" if self.spec.mode == "normal" else "idle"
        self.scan_from = end  # normal mode: the next trigger comes after this window
        return entry

    def status(self) -> dict[str, Any]:
        return {"state": self.state, "spec": asdict(self.spec) if self.spec else None,
                "files": self.files[-20:]}
