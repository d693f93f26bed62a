"""The trigger engine on synthetic rows: level/edge, pre-trigger, normal re-arm, force."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from ehss_rt.console.capture import Capture, CaptureError, TriggerSpec
from ehss_rt.console.stream import RowRing

COLUMNS = ["t_s", "cycle", "x"]
RATE = 1000.0


def _rows(k0: int, n: int) -> np.ndarray:
    k = np.arange(k0, k0 + n, dtype=float)
    t = k / RATE
    return np.column_stack([t, k, np.sin(2 * math.pi * t)])  # 1 Hz


def _read(path):
    with open(path, "rb") as f:
        assert f.readline() == b"EHSSREC1\n"
        h = json.loads(f.readline())
    n = (os.path.getsize(path) - h["data_offset"]) // (8 * h["ncols"])
    return h, np.fromfile(path, "<f8", offset=h["data_offset"], count=n * h["ncols"]).reshape(
        n, h["ncols"])


def test_normal_mode_falling_edges_with_pre_trigger(tmp_path):
    ring = RowRing(5000, 3)
    cap = Capture(ring, COLUMNS, {"rate_hz": RATE}, RATE, tmp_path, "run")
    ring.append(_rows(0, 10))
    cap.arm(TriggerSpec.parse({"channel": "x", "level": 0.2, "edge": "falling",
                               "pre_fraction": 0.1, "length_s": 0.2, "mode": "normal"},
                              COLUMNS, RATE))
    saved = _feed_from(ring, cap, 10, 3000)
    # sin(2 pi t) falls through 0.2 at t = 1/2 - asin(0.2) / (2 pi) (+ 1 s, + 2 s): the
    # trigger is the first cycle at or below the level
    first = math.ceil(RATE * (0.5 - math.asin(0.2) / (2 * math.pi)))
    assert [s["trigger_cycle"] for s in saved] == [first, first + 1000, first + 2000]
    h, data = _read(saved[0]["path"])
    assert data.shape == (200, 3) and h["capture"]["edge"] == "falling"
    assert data[20, 1] == first and data[0, 1] == first - 20  # 10 % of 200 rows before it


def _feed_from(ring, cap, k_start, k_end, chunk=37):
    saved = []
    for k0 in range(k_start, k_end, chunk):
        ring.append(_rows(k0, min(chunk, k_end - k0)))
        got = cap.feed()
        if got:
            saved.append(got)
    return saved


def test_single_mode_and_force(tmp_path):
    ring = RowRing(5000, 3)
    cap = Capture(ring, COLUMNS, {}, RATE, tmp_path, "run")
    ring.append(_rows(0, 100))
    cap.arm(TriggerSpec("x", 0.5, "rising", 0.5, 0.1, "single"))
    saved = _feed_from(ring, cap, 100, 2500)
    # sin(2 pi t) reaches 0.5 at t = 1/12 s: cycle 84 (before arming: not taken), 1084
    assert [s["trigger_cycle"] for s in saved] == [math.ceil(RATE * (1 + 1 / 12))]
    assert cap.state == "idle"
    cap.force()
    saved = _feed_from(ring, cap, 2500, 2600)
    assert len(saved) == 1 and saved[0]["trigger_cycle"] == 2499


def test_bad_specs_are_refused():
    for bad, why in [({"channel": "nope", "level": 1}, "channel"),
                     ({"channel": "x", "level": float("nan")}, "level"),
                     ({"channel": "x", "level": 1, "length_s": 100}, "length_s"),
                     ({"channel": "x", "level": 1, "mode": "auto"}, "mode"),
                     ({"channel": "x", "level": 1, "extra": 1}, "unknown"),
                     ([1], "object")]:
        with pytest.raises(CaptureError, match=why):
            TriggerSpec.parse(bad, COLUMNS, RATE)
