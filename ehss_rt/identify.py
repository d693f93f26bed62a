"""``ehss-rt identify``: the input gain b0 from an open-loop test, on the rig or a plant.

The loop runs :class:`~ehss_rt.control.open_loop.OpenLoopSteps` (+u, rest, -u, rest) with the
supervisor live, then takes the load's steady velocity over the last half of each hold from
the recording: b0 = mean(v / u) over both directions, the value for ``controller.do.b0``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.control.open_loop import OpenLoopSteps
from ehss_rt.recorder import read_recording
from ehss_rt.runner import run


def identify(cfg: dict[str, Any], u_v: float, hold_s: float, record_path: Path) -> dict[str, Any]:
    dt = 1.0 / cfg["loop"]["rate_hz"]
    law = OpenLoopSteps(u_v, hold_s, rest_s=1.0, dt_s=dt)
    startup_s = (cfg["safety"]["startup_healthy_cycles"] + 2) * dt
    cfg = {**cfg, "loop": {**cfg["loop"], "duration_s": law.duration_s(dt) + startup_s + 0.5},
           "reference": {**cfg["reference"], "kind": "step", "amplitude_m": 0.0}}
    result = run(cfg, record_path=record_path, controller=law)
    out: dict[str, Any] = {"u_v": u_v, "hold_s": hold_s, "recording": str(record_path),
                           "trip": result.trip,
                           "valve_safe_confirmed": result.valve_safe_confirmed,
                           "valve_safe_reason": result.valve_safe_reason}
    if result.trip is not None:
        out["b0_mps_per_v"] = None
        return out
    header, data = read_recording(record_path)
    cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
    gains = []
    for sign in (1.0, -1.0):
        on = np.isclose(cols["u_applied_v"], sign * u_v)
        idx = np.flatnonzero(on)
        if len(idx) < 10:
            continue
        tail = idx[len(idx) // 2:]  # the steady half of the hold
        t, x = cols["t_s"][tail], cols["position_m"][tail]
        velocity = np.polyfit(t, x, 1)[0]  # a line through the positions: robust to noise
        gains.append(float(velocity / (sign * u_v)))
        out["velocity_plus_mps" if sign > 0 else "velocity_minus_mps"] = float(velocity)
    out["b0_mps_per_v"] = float(np.mean(gains)) if gains else None
    return out
