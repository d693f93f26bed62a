"""The live status line, printed by a separate process that tails the recording.

The loop does nothing for it: the recorder's writer process already puts every cycle in the
file, so a second process reads the newest rows about twice a second and prints
t, reference, position, error, command, TET p99, overruns and the supervisor state to stderr.
Nothing in the real-time process waits on a terminal.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np


def start_status_process(args: Any, cfg: dict[str, Any]) -> subprocess.Popen[bytes] | None:
    """Started before the loop pins itself: told the loop's CPU, it keeps off it."""
    from ehss_rt.core import sidecar

    path = args.record or cfg["record"]["path"]
    if not path:
        return None
    return sidecar.start([sys.executable, "-m", "ehss_rt.status", str(path),
                          "--hz", str(cfg["loop"]["status_hz"]), "--parent", str(os.getpid())],
                         loop_cpu=cfg["loop"]["cpu"])


def _header(path: str) -> dict[str, Any] | None:
    from ehss_rt.core.recorder import read_header

    try:
        return read_header(path)
    except (OSError, ValueError):
        return None


def main(argv: list[str] | None = None) -> int:
    from ehss_rt.core.safety import STATE_NAMES

    p = argparse.ArgumentParser()
    p.add_argument("path")
    p.add_argument("--hz", type=float, default=2.0)
    p.add_argument("--parent", type=int, default=0)
    a = p.parse_args(argv)
    period = 1.0 / a.hz
    tty = sys.stderr.isatty()
    header = None
    while header is None:
        time.sleep(0.05)
        header = _header(a.path)
        if a.parent and not _alive(a.parent):
            return 0
    offset = header["data_offset"]
    cols = header["columns"]
    ncol = len(cols)
    idx = {name: i for i, name in enumerate(cols)}
    row_bytes = 8 * ncol
    try:
        while not a.parent or _alive(a.parent):
            time.sleep(period)
            size = os.path.getsize(a.path)
            rows = (size - offset) // row_bytes
            if rows <= 0:
                continue
            take = min(rows, 500)  # the last half second at 1 kHz
            with open(a.path, "rb") as fh:
                fh.seek(offset + (rows - take) * row_bytes)
                data = np.frombuffer(fh.read(take * row_bytes), dtype="<f8").reshape(-1, ncol)
            last = data[-1]
            tet_p99 = float(np.percentile(data[:, idx["tet_us"]], 99))
            line = (f"t {last[idx['t_s']]:7.2f} s  ref {last[idx['reference_m']]:.4f} m  "
                    f"x {last[idx['position_m']]:.4f} m  e {last[idx['error_m']]:+.5f} m  "
                    f"u {last[idx['u_applied_v']]:+6.3f} V  TET p99 {tet_p99:6.1f} us  "
                    f"overruns {int(last[idx['overruns']])}  "
                    f"{STATE_NAMES[int(last[idx['state']])]}")
            sys.stderr.write(("\r" + line) if tty else (line + "\n"))
            sys.stderr.flush()
    except (KeyboardInterrupt, BrokenPipeError):
        pass
    if tty:
        sys.stderr.write("\n")
    return 0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


if __name__ == "__main__":
    sys.exit(main())
