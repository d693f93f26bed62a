"""The software plant as a driver: one object serving as position sensor and valve output.

The plant advances in ``read()``, from the previous read to now, with the command written in
between held (zero-order hold, as a DAC holds it). On the virtual clock "now" is exactly one
period later; on the real clock it is the measured elapsed time. The configured input-channel
disturbance (the paper's 0.1 sin(4 pi t) V) is added to whatever the valve receives while it
is enabled; disabled, the amplifier is off and the spool springs centre.

As a sensor it can read like a real transmitter (``[sensor]`` options, off by default):
white noise of ``noise_m`` standard deviation, then rounding to steps of ``quantum_m`` (a
4-20 mA transmitter behind a 16-bit input reads in steps of ~11 um over 0.3 m).
"""

from __future__ import annotations

import math
import random
import time
from typing import Any, ClassVar

from ehss_rt.drivers.base import OK, Driver, PositionSample

from ehss_rt.plant import make_plant
from ehss_rt.schema import Key


class PlantSimulator:
    """A plant, its input disturbance and its own time base; shared with the HIL servers."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        self.plant = make_plant({**cfg["plant"], "_base_dir": cfg.get("_base_dir", "")})
        dist = cfg["disturbance"]
        self.dist_amplitude_v = dist["amplitude_v"] if dist["kind"] == "sine" else 0.0
        self.dist_omega = 2.0 * math.pi * dist["frequency_hz"]
        self.t_s = 0.0
        self.command_v = 0.0  # what the valve was last told
        self.enabled = False

    def reset(self) -> None:
        self.plant.reset()
        self.t_s = 0.0
        self.command_v = 0.0
        self.enabled = False

    def advance(self, dt_s: float) -> None:
        if dt_s <= 0.0:
            return
        if self.enabled:
            u = self.command_v + self.dist_amplitude_v * math.sin(self.dist_omega * self.t_s)
        else:
            u = 0.0
        self.plant.step(u, dt_s)
        self.t_s += dt_s


class SimPlant(Driver):
    OPTIONS: ClassVar[dict[str, Any]] = {
        "noise_m": Key(float, 0.0, "sensor noise, standard deviation (0 = none)", "m", min=0.0,
                       max=0.01),
        "quantum_m": Key(float, 0.0, "sensor resolution: readings round to this step (0 = none)",
                         "m", min=0.0, max=0.01),
        "noise_seed": Key(int, 0, "seed of the sensor noise"),
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.sim = PlantSimulator(cfg)
        self.noise_m = float(options.get("noise_m", 0.0))
        self.quantum_m = float(options.get("quantum_m", 0.0))
        self._gauss = random.Random(int(options.get("noise_seed", 0))).gauss
        self.virtual = cfg["loop"]["clock"] == "virtual"
        self.period_s = 1.0 / cfg["loop"]["rate_hz"]
        self.sample = PositionSample()
        self.fault: str | None = None
        self._last_ns = 0
        self._opened = False

    def open(self) -> None:
        if self._opened:  # one object, two roles: opened once by each
            return
        self._opened = True
        self.sim.reset()
        self._last_ns = 0

    def close(self) -> None:
        self.safe()
        self._opened = False

    def read(self) -> PositionSample:
        now_ns = time.monotonic_ns()
        if self._last_ns:
            self.sim.advance(self.period_s if self.virtual else (now_ns - self._last_ns) * 1e-9)
        self._last_ns = now_ns
        sample = self.sample
        # On the virtual clock the sample is stamped with simulated time, like the loop's.
        stamp_ns = round(self.sim.t_s * 1e9) if self.virtual else now_ns
        position = self.sim.plant.position_m
        if self.noise_m > 0.0:
            position += self._gauss(0.0, self.noise_m)
        if self.quantum_m > 0.0:
            position = round(position / self.quantum_m) * self.quantum_m
        sample.set(position, stamp_ns, OK, "")
        sample.velocity_mps = self.sim.plant.velocity_mps
        return sample

    def write(self, volts: float) -> bool:
        self.sim.command_v = volts
        return True

    def enable(self) -> None:
        self.sim.enabled = True

    def disable(self) -> None:
        self.sim.enabled = False
        self.sim.command_v = 0.0  # an amplifier switched off forgets its reference

    def safe(self) -> bool:
        self.sim.command_v = 0.0
        self.sim.enabled = False
        return True  # in-process: always done
