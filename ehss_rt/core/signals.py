"""The signal table: every signal a cycle records, declared once.

Each entry names a signal, its unit, its kind and what it is. The recording's columns (and the
units in its header), the console's live channel list, the report's CSV and .mat units and the
channel list in ``docs/signals.md`` all come from this table; a new channel is one entry here
plus the value the loop hands the recorder in that position.

Kinds, as a data-acquisition system sorts them:

- ``measured``: read from the rig (or the simulated plant) through a driver;
- ``computed``: derived in the cycle from other signals (the error, the law's internal states);
- ``command``: what the controller asked for and what the valve got;
- ``timing``: the cycle's own clock and phase costs;
- ``status``: health, state and flag words (integers carried as floats).

``python -m ehss_rt.core.signals`` prints the table as Markdown (``docs/signals.md`` is that
output; a test keeps the two equal).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

KINDS = ("measured", "computed", "command", "timing", "status")


@dataclass(frozen=True)
class Signal:
    name: str
    unit: str  # SI or the unit in the name; "" for dimensionless words and counts
    kind: str  # one of KINDS
    description: str
    live: bool = False  # shown by the console and streamed to PlotJuggler


SIGNALS: tuple[Signal, ...] = (
    Signal("t_s", "s", "timing", "time of the cycle's deadline since the first cycle"),
    Signal("cycle", "", "timing", "cycle number k (skipped periods advance it)"),
    Signal("reference_m", "m", "computed", "the reference position, from the enable cycle",
           live=True),
    Signal("position_m", "m", "measured", "load position from the position sensor", live=True),
    Signal("error_m", "m", "computed", "position_m - reference_m", live=True),
    Signal("u_cmd_v", "V", "command", "the control law's command, before the supervisor",
           live=True),
    Signal("u_out_v", "V", "command",
           "the supervisor's output: clamped, slew-limited, ramped", live=True),
    Signal("u_applied_v", "V", "command",
           "what the valve was given (0 V while held or after a failed write)", live=True),
    Signal("s", "m", "computed",
           "the law's sliding variable (STA: s = e, Eq. 34; NTSM: Eq. 43; 0 without one)",
           live=True),
    Signal("velocity_est_mps", "m/s", "computed",
           "the law's velocity estimate (differentiator or observer)", live=True),
    Signal("rho_hat", "m/s", "computed",
           "the disturbance observer's estimate (Eq. 41; 0 without one)", live=True),
    Signal("read_us", "us", "timing", "time spent in the sensor read"),
    Signal("control_us", "us", "timing", "time spent in the control law"),
    Signal("safety_us", "us", "timing", "time spent in the supervisor"),
    Signal("write_us", "us", "timing", "time spent in the valve write"),
    Signal("record_us", "us", "timing", "the previous cycle's record time"),
    Signal("tet_us", "us", "timing", "task execution time: wake-up to end of write, plus record",
           live=True),
    Signal("wake_latency_us", "us", "timing", "wake-up minus deadline", live=True),
    Signal("sample_age_us", "us", "timing", "age of the position sample when it was read"),
    Signal("sensor_status", "", "status", "0 OK, 1 STALE, 2 FAULT", live=True),
    Signal("state", "", "status", "supervisor state (see ehss_rt.core.safety.STATE_NAMES)"),
    Signal("flags", "", "status", "bit 0 overrun, 1 skipped, 2 write failed, 3 stop requested"),
    Signal("overruns", "", "status", "overruns so far"),
    Signal("skipped", "", "status", "periods skipped so far"),
)

#: The recording's columns, in the order the loop hands them to the recorder.
COLUMNS: tuple[str, ...] = tuple(s.name for s in SIGNALS)
#: What the console's page and WebSocket show, and the UDP stream sends.
LIVE_CHANNELS: tuple[str, ...] = tuple(s.name for s in SIGNALS if s.live)
#: name -> unit, written into every recording's header.
UNITS: dict[str, str] = {s.name: s.unit for s in SIGNALS}


def unit_of(header_units: dict[str, str] | None, name: str) -> str:
    """A column's unit: from the recording's own header, else this table, else ""."""
    if header_units and name in header_units:
        return header_units[name]
    return UNITS.get(name, "")


def markdown() -> str:
    lines = ["# Signals", "",
             "Every signal a cycle records, generated from `ehss_rt/core/signals.py` "
             "(`python -m ehss_rt.core.signals > docs/signals.md`). Live: shown by the console "
             "and streamed. A run's auxiliary analog channels (`[[sensor.aux]]`, "
             "[daq.md](daq.md)) are appended after these.", "",
             "| name | unit | kind | live | what it is |", "|---|---|---|---|---|"]
    for s in SIGNALS:
        lines.append(f"| `{s.name}` | {s.unit or '-'} | {s.kind} | "
                     f"{'yes' if s.live else ''} | {s.description} |")
    return "\n".join(lines) + "\n"


def _check() -> None:
    names = [s.name for s in SIGNALS]
    if len(set(names)) != len(names):
        raise ValueError("duplicate signal name in SIGNALS")
    for s in SIGNALS:
        if s.kind not in KINDS:
            raise ValueError(f"signal {s.name}: kind {s.kind!r} is not one of {KINDS}")


_check()

if __name__ == "__main__":
    sys.stdout.write(markdown())
