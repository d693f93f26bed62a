"""Open-loop test recordings -> the segments the fit uses; bad recordings refused.

A recording of ``ehss-rt identify`` carries ``identify_test`` in its header and the law's
phase in the ``s`` column (see :mod:`ehss_rt.control.open_loop`). The segment runs from the
first excitation cycle to the end of the coast; the start position is the mean over the last
0.1 s of the rest before it, the noise level the scatter over that rest.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ehss_rt.control.open_loop import COAST, EXCITE, FAILED, REST, STOPPED
from ehss_rt.core.loop import FLAG_OVERRUN, FLAG_SKIPPED
from ehss_rt.core.recorder import read_recording
from ehss_rt.core.safety import RUNNING, STOPPING, TRIPPED
from ehss_rt.identify.fit import TestData
from ehss_rt.schema import ConfigError

MIN_SEGMENT_S = 0.3  # shorter than the slowest lag it should show, and nothing is learnt
MIN_TRAVEL_M = 0.5e-3
NOISE_FLOOR_M = 1e-7


def load_test(path: str | Path, use: str | None = None) -> TestData:
    """Raises ConfigError (one line, naming the file) for a recording that cannot be fitted."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: recording not found")
    try:
        header, data = read_recording(path)
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"{path}: not a recording ({exc})") from None
    info = header.get("identify_test")
    kind = (header.get("controller_resolved") or {}).get("kind")
    if not isinstance(info, dict) or kind != "open_loop":
        raise ConfigError(f"{path}: not an open-loop identification recording (controller "
                          f"{kind!r}); record one with `ehss-rt identify CONFIG`")
    cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
    if len(data) == 0:
        raise ConfigError(f"{path}: too short (no rows)")
    state = cols["state"]
    if np.any(state == TRIPPED):
        k = int(np.flatnonzero(state == TRIPPED)[0])
        raise ConfigError(f"{path}: the run tripped at t = {cols['t_s'][k]:.3f} s (a limit was "
                          f"hit, position {cols['position_m'][k]:.4f} m); not fitted")
    phase = cols["s"]
    live = (state == RUNNING) | (state == STOPPING)
    if np.any(live & (phase == FAILED)):
        raise ConfigError(f"{path}: the load never reached the test's start position")
    seg = np.flatnonzero(live & ((phase == EXCITE) | (phase == COAST) | (phase == STOPPED)))
    rest = np.flatnonzero(live & (phase == REST))
    rate = float(header.get("rate_hz", 1000.0))
    dt = 1.0 / rate
    if len(seg) * dt < MIN_SEGMENT_S or len(rest) < 5:
        raise ConfigError(f"{path}: too short ({len(seg) * dt:.3f} s of excitation and coast, "
                          f"at least {MIN_SEGMENT_S} s and a rest before it needed)")
    k0, k1 = int(seg[0]), int(seg[-1]) + 1
    if np.any(np.diff(seg) != 1):
        raise ConfigError(f"{path}: the excitation is not one contiguous segment")
    t = cols["t_s"][k0:k1] - cols["t_s"][k0]
    gaps = np.diff(t)
    time_s = t.copy() if np.any(gaps > 1.5 * dt) else None  # skipped periods: real times
    cfg = header.get("config", {})
    safety = cfg.get("safety", {})
    u_max = float(safety.get("u_max_v", 10.0))
    u_cmd, u_out = cols["u_cmd_v"][k0:k1], cols["u_out_v"][k0:k1]
    clamped = np.abs(u_cmd) > u_max + 1e-12
    if np.any(clamped) or np.any(np.abs(u_cmd - u_out) > 1e-9):
        raise ConfigError(f"{path}: saturated: the command was clamped or slew-limited "
                          f"({int(np.count_nonzero(np.abs(u_cmd - u_out) > 1e-9))} samples)")
    x = cols["position_m"][k0:k1].copy()
    status = cols["sensor_status"][k0:k1]
    if np.any(status != 0) or not np.all(np.isfinite(x)):
        raise ConfigError(f"{path}: the sensor was not healthy through the test")
    lo = float(safety.get("position_min_m", 0.0))
    hi = float(safety.get("position_max_m", math.inf))
    if np.any(x <= lo) or np.any(x >= hi):
        raise ConfigError(f"{path}: the load reached a soft limit ({lo}..{hi} m); not fitted")
    span = float(np.ptp(x))
    if span < MIN_TRAVEL_M:
        raise ConfigError(f"{path}: the load hardly moved ({span * 1000:.3f} mm); the sensor "
                          "saturated or the valve did not respond")
    delay: float | np.ndarray = 0.0
    if (cfg.get("sensor") or {}).get("driver", "sim") != "sim":
        time_s, delay = _io_timing(cols, k0, k1, dt, t)
    weight = _doubtful_samples(x, cols["flags"][k0:k1], quantum_of(cols["position_m"][live]))
    tail = rest[-max(5, round(0.1 * rate)):]
    xr = cols["position_m"][tail]
    x0 = float(np.mean(xr))
    quantum = quantum_of(cols["position_m"][live])
    trend = np.polyfit(tail - k0, xr, 1)  # position against samples before the excitation
    resid = xr - np.polyval(trend, tail - k0)
    noise = max(float(np.std(resid)), quantum / math.sqrt(12.0), NOISE_FLOOR_M)
    return TestData(name=str(info.get("name", path.stem)), dt_s=dt,
                    u_v=cols["u_applied_v"][k0:k1].copy(), position_m=x, x0_m=x0,
                    noise_m=noise, use=use or str(info.get("use", "fit")), source=str(path),
                    meta=dict(info), time_s=time_s, weight=weight, delay_s=delay,
                    x0_trend_m=float(np.polyval(trend, 0.0)), v0_trend_mps=float(trend[0]) / dt)


def _io_timing(cols: dict[str, np.ndarray], k0: int, k1: int, dt: float,
               t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """When each sample was taken and when its command reached the valve, for a driver that
    talks to the plant over a link. The loop woke ``wake_latency_us`` after its deadline (less
    the periods it skipped); the read ended ``read_us`` later, and the driver's
    ``sample_age_us`` says how old the value was then (a polled request: half its round trip;
    a streamed frame or a position read during the previous cycle's write, FC 23: older). No
    age (0): half the read. The command arrived half-way through the write, after the read,
    control and safety. Returns the sample times from the first one and each command's
    arrival after its own sample (it may come after the next sample, FC 23)."""
    sl = slice(k0, k1)
    wake = np.clip(cols["wake_latency_us"][sl] * 1e-6, 0.0, None)
    wake = np.where(wake >= dt, np.mod(wake, dt), wake)  # woken late: on the grid it kept
    read = np.clip(cols["read_us"][sl] * 1e-6, 0.0, None)
    age = cols["sample_age_us"][sl] * 1e-6
    age = np.where(np.isfinite(age) & (age > 0.0), age, 0.5 * read)
    read_end = t + wake + read
    sampled = read_end - age
    arrival = read_end + (cols["control_us"][sl] + cols["safety_us"][sl]
                          + 0.5 * cols["write_us"][sl]) * 1e-6
    time_s = sampled - sampled[0]
    return time_s, np.clip(arrival - sampled, 0.0, None)


def quantum_of(positions: np.ndarray) -> float:
    """The sensor's step: the smallest change seen anywhere in the run (a quantised
    transmitter shows it; a resting load on one code shows no scatter at all)."""
    steps = np.diff(np.unique(positions))
    return float(np.min(steps)) if len(steps) else 0.0


def _doubtful_samples(x: np.ndarray, flags: np.ndarray, quantum: float) -> np.ndarray | None:
    """0 for the samples not to fit: a cycle that overran or skipped periods and the one
    after it, and a repeat of the previous value while the load moves by several sensor steps
    a sample (a stale answer: the I/O module or the HIL server had not updated)."""
    bad = (flags.astype(np.int64) & (FLAG_OVERRUN | FLAG_SKIPPED)) != 0
    bad[1:] |= bad[:-1].copy()
    if len(x) > 7:
        speed = np.zeros(len(x))
        speed[3:-3] = np.abs(x[6:] - x[:-6]) / 6.0  # per sample
        repeat = np.zeros(len(x), dtype=bool)
        repeat[1:] = x[1:] == x[:-1]
        bad |= repeat & (speed > 6.0 * max(quantum, NOISE_FLOOR_M))
    if not bad.any():
        return None
    return (~bad).astype(float)
