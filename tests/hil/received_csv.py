"""The plant servers' log of what the valve side received: one CSV line per valve write,
``t_s,volts,enabled`` (no header; t_s on the plant's clock, enabled 0 or 1), as both the
Modbus and the pty servers write it with ``--received PATH``."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple


class Received(NamedTuple):
    t_s: float
    volts: float
    enabled: bool


def read_received(path: Path) -> list[Received]:
    """Every line of ``path``; a line that is not exactly ``float,float,0|1`` fails loudly
    (a test must not pass on a log it misread)."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split(",")
        if len(fields) != 3 or fields[2] not in ("0", "1"):
            raise ValueError(f"{path}:{n}: not t_s,volts,enabled: {line!r}")
        rows.append(Received(float(fields[0]), float(fields[1]), fields[2] == "1"))
    return rows
