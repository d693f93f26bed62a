"""Running the schedule's tests on whatever the config drives (simulated plant, HIL, rig).

One run of the loop per test, each with its own recording: closed-loop return to the start
position, rest, excitation, coast; the law ends its run with the supervisor's controlled stop.
Every supervisor limit is live throughout. A trip ends the session at once (the valve is safe;
nothing further moves); the recordings made so far are kept.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ehss_rt.identify.schedule import Schedule, TestSpec
from ehss_rt.plant.full import FullPlant
from ehss_rt.plant.params import PlantParams


@dataclass
class TestRun:
    spec: TestSpec
    recording: str
    trip: dict[str, Any] | None
    stopped_by_rule: bool
    wall_s: float
    valve_safe_confirmed: bool = True
    valve_safe_reason: str | None = None


def return_speed_mps(params: PlantParams, u_v: float, front_end: str = "amplifier") -> float:
    """The model's steady load speed at u_v: sizes the return phase's time budget."""
    p = FullPlant(params, front_end=front_end, substeps=1, initial_position_m=params.stroke / 2,
                  i_fs_a=params.i_fs, tau_s=params.tau)
    for _ in range(1000):
        p.step(u_v, 1e-3)
    return abs(p.velocity_mps)


def run_schedule(cfg: dict[str, Any], schedule: Schedule, prior: PlantParams, record_dir: Path,
                 progress: Callable[[str], None] = lambda s: None) -> list[TestRun]:
    from ehss_rt.runner import run

    dt = 1.0 / cfg["loop"]["rate_hz"]
    # A slower rig than the model still gets there: 3x the model's time for a full stroke.
    v_ret = max(return_speed_mps(prior, schedule.return_u_max_v), 1e-4)
    timeout_s = schedule.settle_s + 2.0 + 3.0 * prior.stroke / v_ret
    startup_s = (cfg["safety"]["startup_healthy_cycles"] + 5) * dt + cfg["safety"]["stop_ramp_s"]
    record_dir.mkdir(parents=True, exist_ok=True)
    runs: list[TestRun] = []
    for i, test in enumerate(schedule.tests):
        law = schedule.law(test, dt, return_timeout_s=timeout_s)
        duration = law.max_cycles() * dt + startup_s + 1.0
        run_cfg = {**cfg, "loop": {**cfg["loop"], "duration_s": math.ceil(duration)},
                   "reference": {**cfg["reference"], "kind": "step", "amplitude_m": 0.0},
                   "record": {**cfg["record"], "enabled": True}}
        path = record_dir / f"{i + 1:02d}-{test.name}.ehrec"
        progress(f"test {i + 1}/{len(schedule.tests)} {test.name}: {test.kind} "
                 f"{test.amplitude_v:+g} V, from {schedule.start_of(test):.3f} m ...")
        extra = {"controller_resolved": law.describe(),
                 "identify_test": {**_spec_dict(test), "schedule": schedule.name,
                                   "index": i + 1}}
        result = run(run_cfg, record_path=path, controller=law, header_extra=extra)
        stopped = law.stop_index >= 0
        runs.append(TestRun(test, str(path), result.trip, stopped, result.stats.wall_s,
                            result.valve_safe_confirmed, result.valve_safe_reason))
        note = (f"stopped by the rule at {law.stop_index * dt:.2f} s" if stopped
                else "ran its profile")
        if result.trip is not None:
            progress(f"  TRIP {result.trip['kind']}: {result.trip['detail']}; session ends")
            break
        if not result.valve_safe_confirmed:  # never start another test on a doubtful valve
            progress(f"  the valve was NOT confirmed safe ({result.valve_safe_reason}); "
                     "session ends")
            break
        progress(f"  done in {result.stats.wall_s:.1f} s wall, {note}")
        if result.stopped_by_operator:
            progress("  operator stop; session ends")
            break
    return runs


def _spec_dict(test: TestSpec) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(test)
