"""ASAM MDF 4 export (ControlDesk's native format) with asammdf, the optional extra ``mdf``.

A recording (a run's, or a console capture's: both are EHSSREC1 files) becomes one channel
group whose master channel is the recording's own time base (``t_s``, s) and whose channels
are every other column, float64 as recorded (so a read-back is bit for bit), each with its
unit. The header comment holds the recording's header (config, versions, real-time status)
as JSON; the recording's events (live changes, state changes) become MDF events at their
time, the event as JSON in the event's comment.

A sweep's table (``results.npz``) becomes one channel group too, one sample per row: the
master axis is the row number (not a time), numbers stay float64 / int64, flags uint8,
names fixed-width UTF-8 bytes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ehss_rt.core.recorder import read_events, read_recording

INSTALL_HINT = ('MF4 export needs asammdf: pip install "ehss-rt[mdf]" (from a checkout: '
                'pip install "./ehss-rt[mdf]")')
# A column's unit from its name's suffix (the project's naming rule: names carry units).
SUFFIX_UNITS = (("_mps", "m/s"), ("_us", "us"), ("_s", "s"), ("_m", "m"), ("_v", "V"),
                ("_pct", "%"))


class MdfUnavailable(RuntimeError):
    """asammdf is not installed."""


def require() -> Any:
    """The asammdf module; MdfUnavailable (with how to get it) when it is not installed."""
    try:
        import asammdf
    except ImportError:
        raise MdfUnavailable(INSTALL_HINT) from None
    return asammdf


def unit_of(column: str) -> str:
    for suffix, unit in SUFFIX_UNITS:
        if column.endswith(suffix):
            return unit
    return ""


def _state_comment() -> str:
    from ehss_rt.core import safety

    names = ("STARTING", "RUNNING", "STOPPING", "TRIPPED", "DONE")
    return "supervisor state: " + ", ".join(f"{getattr(safety, n)} {n.lower()}" for n in names)


def export_mf4(path: str | Path, mf4_path: str | Path) -> str:
    """Write the recording at ``path`` as MDF 4.10 to ``mf4_path``; returns its path."""
    asammdf = require()
    from asammdf.blocks import v4_constants as v4c
    from asammdf.blocks.v4_blocks import EventBlock

    header, data = read_recording(path)
    columns = list(header["columns"])
    t = np.ascontiguousarray(data[:, columns.index("t_s")])
    comments = {"state": _state_comment(), "cycle": "cycle index",
                "s": "sliding variable of the law", "rho_hat": "observer's disturbance estimate"}
    signals = [asammdf.Signal(np.ascontiguousarray(data[:, i]), t, name=name,
                              unit=unit_of(name), comment=comments.get(name, ""))
               for i, name in enumerate(columns) if name != "t_s"]
    mdf = asammdf.MDF(version="4.10")
    try:
        if signals:
            mdf.append(signals, acq_name="ehss-rt", comment=f"recording {Path(path).name}")
        meta = {k: v for k, v in header.items()
                if k not in ("columns", "ncols", "dtype", "row_bytes", "data_offset")}
        mdf.header.description = json.dumps(meta, default=str, allow_nan=True)
        mdf.header.author = "ehss-rt"
        for event in read_events(path):
            t_s = event.get("t_s")
            if not isinstance(t_s, int | float) or not math.isfinite(t_s):
                continue
            block = EventBlock(event_type=v4c.EVENT_TYPE_MARKER,
                               cause=v4c.EVENT_CAUSE_USER if event.get("kind") != "state"
                               else v4c.EVENT_CAUSE_TOOL,
                               sync_type=v4c.EVENT_SYNC_TYPE_S, sync_base=1,
                               sync_factor=float(t_s))
            # What a viewer shows on the time axis; the whole event is in the comment.
            block.name = (f"{event.get('name') or event.get('kind') or 'event'} "
                          f"{event.get('old')} -> {event.get('new')}")
            block.comment = json.dumps(event)
            mdf.events.append(block)
        saved = mdf.save(mf4_path, overwrite=True)
    finally:
        mdf.close()
    return str(saved)


def export_table_mf4(npz_path: str | Path, mf4_path: str | Path) -> str:
    """Write a sweep's table (``results.npz``: one array per column) as MDF 4.10."""
    asammdf = require()
    with np.load(npz_path, allow_pickle=False) as npz:
        table = {name: npz[name] for name in npz.files}
    if "row" not in table:
        raise ValueError(f"{npz_path}: not a sweep table (no 'row' column)")
    rows = np.arange(len(table["row"]), dtype=np.float64)
    signals = []
    for name, col in table.items():
        encoding = None
        if col.dtype.kind == "U":
            col, encoding = np.char.encode(col, "utf-8"), "utf-8"
        elif col.dtype.kind == "b":
            col = col.astype(np.uint8)
        signals.append(asammdf.Signal(np.ascontiguousarray(col), rows, name=name,
                                      unit=unit_of(name), encoding=encoding))
    mdf = asammdf.MDF(version="4.10")
    try:
        mdf.append(signals, acq_name="ehss-rt sweep",
                   comment=f"sweep table {Path(npz_path).name}: the master axis is the row "
                           "number, not a time")
        mdf.header.author = "ehss-rt"
        saved = mdf.save(mf4_path, overwrite=True)
    finally:
        mdf.close()
    return str(saved)
