"""The software plant as a driver: one object serving as position sensor and valve output.

The plant advances in ``read()``, from the previous read to now, with the command written in
between held (zero-order hold, as a DAC holds it). On the virtual clock "now" is exactly one
period later; on the real clock it is the measured elapsed time. The configured input-channel
disturbance (the paper's 0.1 sin(4 pi t) V) is added to whatever the valve receives while it
is enabled; disabled, the amplifier is off and the spool springs centre.

The position it reports can be made worse than the model's, as a real transmitter is
(``[sensor]`` options, all off by default): ``delay_cycles`` samples of extra transport
delay, Gaussian noise of ``noise_m`` standard deviation (a fixed, seeded stream, so a run is
repeatable), then quantisation to ``quantum_m``. The noise is drawn before the run, so the
read stays plain float arithmetic.
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

from ehss_rt.drivers.base import OK, Driver, PositionSample

from ehss_rt.core.daq import AuxBank, plant_value
from ehss_rt.plant import make_plant
from ehss_rt.schema import ConfigError, Key

MAX_DELAY_CYCLES = 100


def noise_stream(noise_m: float, seed: int, n: int) -> list[float]:
    """The sensor noise of reads 0..n-1: noise_m * N(0, 1) from numpy's PCG64 with ``seed``
    (the batch engine of ``ehss-rt sweep`` draws the same stream)."""
    import numpy as np

    if noise_m <= 0.0:
        return [0.0]
    return (np.random.default_rng(seed).standard_normal(n) * noise_m).tolist()


def quantise(x: float, quantum_m: float) -> float:
    """Round to the nearest multiple of quantum_m (halves up); quantum_m 0 = off."""
    if quantum_m <= 0.0:
        return x
    return math.floor(x / quantum_m + 0.5) * quantum_m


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
        "noise_seed": Key(int, 0, "seed of the noise stream", min=0),
        "quantum_m": Key(float, 0.0, "sensor quantisation step (0 = none)", "m", min=0.0,
                         max=0.01),
        "delay_cycles": Key(int, 0, "extra transport delay of the measurement", "cycles",
                            min=0, max=MAX_DELAY_CYCLES),
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        self.sim = PlantSimulator(cfg)
        self.virtual = cfg["loop"]["clock"] == "virtual"
        self.period_s = 1.0 / cfg["loop"]["rate_hz"]
        self.sample = PositionSample()
        self.fault: str | None = None
        self._last_ns = 0
        self._opened = False
        sensor = cfg.get("sensor", {})  # the valve role gets its own section as options
        self.noise_m = float(sensor.get("noise_m", 0.0))
        self.noise_seed = int(sensor.get("noise_seed", 0))
        self.quantum_m = float(sensor.get("quantum_m", 0.0))
        self.delay_cycles = int(sensor.get("delay_cycles", 0))
        n_reads = round(cfg["loop"]["duration_s"] * cfg["loop"]["rate_hz"]) + 1
        self._noise = noise_stream(self.noise_m, self.noise_seed, n_reads)
        self._reads = 0
        # The last delay_cycles true (position, velocity) pairs, oldest first.
        self._history: list[tuple[float, float]] = []
        # Auxiliary channels (ehss_rt.core.daq): the plant's own states, read as they are.
        self.aux = AuxBank.from_config(cfg)
        for entry in cfg.get("sensor", {}).get("aux", []):
            if plant_value(self.sim, entry) != plant_value(self.sim, entry):
                raise ConfigError(f"sensor.aux {entry['name']!r}: the simulated plant "
                                  f"({cfg['plant']['model']} model) has no such state; give "
                                  "sim_value")

    def open(self) -> None:
        if self._opened:  # one object, two roles: opened once by each
            return
        self._opened = True
        self.sim.reset()
        self._last_ns = 0
        self._reads = 0
        plant = self.sim.plant
        self._history = [(plant.position_m, plant.velocity_mps)] * self.delay_cycles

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
        plant = self.sim.plant
        position, velocity = plant.position_m, plant.velocity_mps
        if self.delay_cycles:
            history = self._history
            history.append((position, velocity))
            position, velocity = history.pop(0)
        noise = self._noise
        position = quantise(position + noise[self._reads % len(noise)], self.quantum_m)
        self._reads += 1
        sample.set(position, stamp_ns, OK, "")
        sample.velocity_mps = velocity
        aux = self.aux
        if aux is not None:
            sim = self.sim
            for ch in aux.channels:
                ch.take_value(plant_value(sim, ch.entry), stamp_ns)
            aux.finish()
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
