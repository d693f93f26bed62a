"""The server's plant answers at the moment it is asked: a reading is the position then, and a
command acts from the moment it arrives (not from the plant thread's next step, and not from
the start of the step in which it arrived)."""

from __future__ import annotations

import time
from pathlib import Path

from ehss_rt.config import load_config
from ehss_rt.hil.core import RealTimePlant

CONFIG = Path(__file__).resolve().parents[2] / "config"


def _plant() -> RealTimePlant:
    cfg = load_config(CONFIG / "hil-modbus-tcp.toml", ["disturbance.kind=none"])
    plant = RealTimePlant(cfg)  # its thread is not started: only the calls step it
    plant.sim.reset()
    plant.set_enabled(True)
    return plant


def test_a_reading_is_the_position_when_it_is_served() -> None:
    plant = _plant()
    plant.set_command(5.0)
    t0 = plant.sim.t_s
    first = plant.position_m()
    time.sleep(0.05)
    second = plant.position_m()
    assert second > first  # the load moved between the two readings with no thread stepping
    assert plant.sim.t_s > t0


def test_a_command_acts_from_its_arrival() -> None:
    """The plant's clock at each call lies between the caller's clock before and after it: a
    command set now is not applied to time that has already passed."""
    plant = _plant()
    start_ns = plant._last_ns
    plant_t0 = plant.sim.t_s
    for volts in (1.0, -1.0, 2.0):
        before = (time.monotonic_ns() - start_ns) * 1e-9
        plant.set_command(volts)
        after = (time.monotonic_ns() - start_ns) * 1e-9
        t_cmd, v_cmd, _ = plant.commands_received[-1]
        assert v_cmd == volts
        assert before - 1e-6 <= t_cmd - plant_t0 <= after + 1e-6  # a sum of steps: rounding
        time.sleep(0.01)
