"""Start a HIL config's plant server as a child process and wire its endpoint in.

The server prints one JSON line when it answers; every string "@hil" in the [sensor] and
[valve] sections (a port, a channel, a host:port) is replaced by the endpoint it reports.
The server is stopped at the end of the run and on any error.
"""

from __future__ import annotations

import copy
import json
import select
import signal
import subprocess
import sys
import time
from typing import Any

from ehss_rt.config import ConfigError
from ehss_rt.core import sidecar
from ehss_rt.log import get_logger

PLACEHOLDER = "@hil"


class ServerProcess:
    def __init__(self, proc: subprocess.Popen[str], endpoint: str) -> None:
        self.proc = proc
        self.endpoint = endpoint

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _substitute(node: Any, endpoint: str) -> Any:
    if isinstance(node, dict):
        return {k: _substitute(v, endpoint) for k, v in node.items()}
    if isinstance(node, list):
        return [_substitute(v, endpoint) for v in node]
    if isinstance(node, str) and PLACEHOLDER in node:
        return node.replace(PLACEHOLDER, endpoint)
    return node


def _aux_set(cfg: dict[str, Any]) -> list[str]:
    """The run's auxiliary channels for the server (they may come from --set, which the
    server, reading the file, would not see): the map is the client's own."""
    entries = cfg["sensor"].get("aux") or []
    if not entries:
        return []

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return json.dumps(v)  # str, int, finite float: TOML reads JSON's spelling

    tables = ["{" + ", ".join(f"{k} = {value(v)}" for k, v in e.items() if v is not None) + "}"
              for e in entries]
    return ["--set", "sensor.aux=[" + ", ".join(tables) + "]"]


def start_server(cfg: dict[str, Any], extra: list[str] | None = None
                 ) -> tuple[ServerProcess, dict[str, Any]]:
    hil = cfg["hil"]
    cmd = [sys.executable, "-m", "ehss_rt.cli", "plant-server", "--protocol", hil["server"],
           cfg["_source"], *[str(a) for a in hil["args"]], *_aux_set(cfg), *(extra or [])]
    # Started before the loop pins itself: off the loop's CPU; the server may then raise its
    # own priority (it stands in for an I/O module).
    proc = sidecar.start(cmd, loop_cpu=cfg["loop"]["cpu"], stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + hil["ready_timeout_s"]
    assert proc.stdout is not None
    line = ""
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.1)
        if ready:
            line = proc.stdout.readline()
            if line.strip():
                break
        if proc.poll() is not None:
            break
    try:
        info = json.loads(line)
        endpoint = str(info["endpoint"])
    except (ValueError, KeyError, TypeError):
        ServerProcess(proc, "").stop()
        raise ConfigError(f"hil.server {hil['server']!r} did not get ready "
                          f"within {hil['ready_timeout_s']} s") from None
    get_logger("ehss_rt.hil").info("hil.server.ready", protocol=hil["server"],
                                   endpoint=endpoint, pid=proc.pid)
    live = copy.deepcopy(cfg)
    live["sensor"] = _substitute(cfg["sensor"], endpoint)
    live["valve"] = _substitute(cfg["valve"], endpoint)
    live["hil"] = {**cfg["hil"], "endpoint": endpoint}
    return ServerProcess(proc, endpoint), live
