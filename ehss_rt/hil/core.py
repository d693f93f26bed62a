"""The plant stepping in real time in a server process, behind a lock.

Protocol adapters call :meth:`RealTimePlant.position_m` when the controller reads and
:meth:`RealTimePlant.set_command` when it writes, from whatever thread their server runs in.

Each of those first advances the plant to the present: a reading is the position at the moment
the request is served, and a command acts from the moment it arrives, as on a rig (a
transmitter samples far faster than the loop; the valve has no clock). Stepping only on the
thread's grid would make a reading up to one plant step old and apply a command from the start
of the step in which it arrived, up to one step early: a timing error of +-1 ms the loop never
made, which the identification read as a current-loop lag (``tau``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from ehss_rt.drivers.sim import PlantSimulator


class RealTimePlant:
    def __init__(self, cfg: dict[str, Any], rate_hz: float | None = None) -> None:
        self.sim = PlantSimulator(cfg)
        self.period_ns = int(1e9 / (rate_hz or cfg["loop"]["rate_hz"]))
        self.lock = threading.Lock()
        self.commands_received: list[tuple[float, float, bool]] = []  # (t_s, volts, enabled)
        self._last_ns = time.monotonic_ns()  # the plant's state is at this time (the lock's)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="plant", daemon=True)

    def start(self) -> None:
        self.sim.reset()
        self._last_ns = time.monotonic_ns()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _advance_to_now(self) -> None:
        """Step the plant to the present with the command it holds (call with the lock)."""
        now = time.monotonic_ns()
        if now > self._last_ns:
            self.sim.advance((now - self._last_ns) * 1e-9)
            self._last_ns = now

    def _run(self) -> None:
        deadline = time.monotonic_ns() + self.period_ns
        while not self._stop.is_set():
            delay = deadline - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
            with self.lock:
                self._advance_to_now()
            now = time.monotonic_ns()
            deadline += self.period_ns
            if now - deadline > 10 * self.period_ns:  # fell far behind: rejoin the grid
                deadline = now + self.period_ns

    def position_m(self) -> float:
        with self.lock:
            self._advance_to_now()
            return self.sim.plant.position_m

    def read(self, accessor: Callable[[PlantSimulator], float]) -> float:
        """A value of the plant now, through ``accessor`` (which only reads it): the
        auxiliary channels' pressures, spool and temperature."""
        with self.lock:
            self._advance_to_now()
            return accessor(self.sim)

    def set_command(self, volts: float) -> None:
        with self.lock:
            self._advance_to_now()
            self.sim.command_v = volts
            self.commands_received.append((self.sim.t_s, volts, self.sim.enabled))

    def set_enabled(self, enabled: bool) -> None:
        with self.lock:
            self._advance_to_now()
            self.sim.enabled = enabled
            self.commands_received.append((self.sim.t_s, self.sim.command_v, enabled))
