"""The Modbus HIL plant server as a real child process, for the Modbus driver tests."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from ehss_rt.config import load_config
from ehss_rt.hil.launch import _substitute

REPO = Path(__file__).resolve().parents[2]

CONFIGS = {"tcp": REPO / "config" / "hil-modbus-tcp.toml",
           "rtu": REPO / "config" / "hil-modbus-rtu.toml"}
PROTOCOLS = {"tcp": "modbus-tcp", "rtu": "modbus-rtu"}


class PlantServer:
    """``ehss-rt plant-server --protocol modbus-{tcp,rtu}`` on a HIL config, as a context
    manager; ``endpoint`` is what it reported, ``received`` its CSV of valve writes."""

    def __init__(self, mode: str, tmp: Path, *, fault: str | None = None,
                 sets: tuple[str, ...] = (), config: Path | None = None) -> None:
        self.mode = mode
        self.config = config or CONFIGS[mode]
        self.received = tmp / f"received-{mode}-{time.monotonic_ns()}.csv"
        self.cmd = [sys.executable, "-m", "ehss_rt.cli", "plant-server", "--protocol",
                    PROTOCOLS[mode], str(self.config), "--received", str(self.received)]
        if fault:
            self.cmd += ["--fault", fault]
        for s in sets:
            self.cmd += ["--set", s]
        self.proc: subprocess.Popen[str] | None = None
        self.endpoint = ""
        self.started = 0.0

    def __enter__(self) -> PlantServer:
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 30.0)
        line = self.proc.stdout.readline() if ready else ""
        if not line:
            self.stop()
            raise AssertionError(f"plant server did not get ready: {' '.join(self.cmd)}")
        info = json.loads(line)
        assert info["ready"] is True and info["protocol"] == PROTOCOLS[self.mode]
        self.endpoint = info["endpoint"]
        self.started = time.monotonic()  # about when the server's fault clock started
        return self

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def client_cfg(self, *sets: str) -> dict[str, Any]:
        """The run config a controller would use against this server (``@hil`` filled in)."""
        cfg = load_config(self.config, list(sets))
        cfg["sensor"] = _substitute(cfg["sensor"], self.endpoint)
        cfg["valve"] = _substitute(cfg["valve"], self.endpoint)
        return cfg

    def rows(self) -> list[tuple[float, float, bool]]:
        """What the server received: (t_s, volts relative to centre, enabled) per write."""
        if not self.received.exists():
            return []
        out = []
        for line in self.received.read_text().splitlines():
            t, v, en = line.split(",")
            out.append((float(t), float(v), en.strip() == "1"))
        return out
