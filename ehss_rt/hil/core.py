"""The plant stepping in real time in a server process, behind a lock.

Protocol adapters call :meth:`RealTimePlant.position_m` when the controller reads and
:meth:`RealTimePlant.set_command` when it writes, from whatever thread their server runs in.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from ehss_rt.drivers.sim import PlantSimulator


class RealTimePlant:
    def __init__(self, cfg: dict[str, Any], rate_hz: float | None = None) -> None:
        self.sim = PlantSimulator(cfg)
        self.period_ns = int(1e9 / (rate_hz or cfg["loop"]["rate_hz"]))
        self.lock = threading.Lock()
        self.commands_received: list[tuple[float, float, bool]] = []  # (t_s, volts, enabled)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="plant", daemon=True)

    def start(self) -> None:
        self.sim.reset()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        last = time.monotonic_ns()
        deadline = last + self.period_ns
        while not self._stop.is_set():
            delay = deadline - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
            now = time.monotonic_ns()
            with self.lock:
                self.sim.advance((now - last) * 1e-9)
            last = now
            deadline += self.period_ns
            if now - deadline > 10 * self.period_ns:  # fell far behind: rejoin the grid
                deadline = now + self.period_ns

    def position_m(self) -> float:
        with self.lock:
            return self.sim.plant.position_m

    def set_command(self, volts: float) -> None:
        with self.lock:
            self.sim.command_v = volts
            self.commands_received.append((self.sim.t_s, volts, self.sim.enabled))

    def set_enabled(self, enabled: bool) -> None:
        with self.lock:
            self.sim.enabled = enabled
            self.commands_received.append((self.sim.t_s, self.sim.command_v, enabled))
