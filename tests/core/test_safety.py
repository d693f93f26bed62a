"""The supervisor: each check trips at its bound and not before; latching; start-up; stops."""

from __future__ import annotations

import math

import pytest
from ehss_rt.drivers.base import ESTOP_REASON, FAULT, OK, STALE, PositionSample
from hypothesis import given, settings
from hypothesis import strategies as st

from ehss_rt.config import SAFETY
from ehss_rt.core.safety import DONE, RUNNING, STARTING, STOPPING, TRIPPED, Supervisor

DT = 1e-3


class Valve:
    """A valve output that remembers what it was told."""

    def __init__(self) -> None:
        self.enabled = False
        self.safe_calls = 0
        self.log: list[str] = []

    def enable(self) -> None:
        self.enabled = True
        self.log.append("enable")

    def safe(self) -> None:
        self.enabled = False
        self.safe_calls += 1
        self.log.append("safe")


def safety(**over: float) -> dict:
    cfg = {name: key.default for name, key in SAFETY.items()}
    cfg.update(over)
    return cfg


def running(sup: Supervisor, sample: PositionSample, position: float = 0.1) -> int:
    """Feed healthy samples until the supervisor has enabled; returns the next cycle."""
    k = 0
    while sup.state == STARTING:
        sample.set(position + 1e-6 * k, k * 1_000_000, OK, "")
        sup.check(k, k * DT, sample, 0.0)
        k += 1
    assert sup.state == RUNNING
    return k


@settings(max_examples=60, deadline=None)
@given(limit=st.floats(0.05, 0.25), margin=st.floats(1e-6, 0.01))
def test_position_limit_trips_at_its_bound_and_not_before(limit: float, margin: float):
    valve = Valve()
    sup = Supervisor(safety(position_max_m=limit, velocity_max_mps=0.0), DT, valve)
    sample = PositionSample()
    k = running(sup, sample, position=limit - 0.04)
    sample.set(limit, k * 1_000_000, OK, "")  # on the bound: allowed
    sup.check(k, k * DT, sample, 1.0)
    assert sup.state == RUNNING
    sample.set(limit + margin, (k + 1) * 1_000_000, OK, "")
    assert sup.check(k + 1, (k + 1) * DT, sample, 1.0) == 0.0
    assert sup.state == TRIPPED and sup.trip.kind == "position_limit"
    assert valve.safe_calls == 1 and not valve.enabled


@settings(max_examples=60, deadline=None)
@given(vmax=st.floats(0.01, 2.0), frac=st.floats(0.5, 0.99))
def test_velocity_limit_trips_at_its_bound_and_not_before(vmax: float, frac: float):
    valve = Valve()
    sup = Supervisor(safety(velocity_max_mps=vmax), DT, valve)
    sample = PositionSample()
    k = running(sup, sample)
    x = sample.position_m
    x += vmax * frac * DT  # just under the limit
    sample.set(x, k * 1_000_000, OK, "")
    sup.check(k, k * DT, sample, 0.5)
    assert sup.state == RUNNING
    x += vmax * 1.02 * DT
    sample.set(x, (k + 1) * 1_000_000, OK, "")
    sup.check(k + 1, (k + 1) * DT, sample, 0.5)
    assert sup.state == TRIPPED and sup.trip.kind == "velocity_limit"


def test_velocity_uses_the_samples_own_time():
    sup = Supervisor(safety(velocity_max_mps=0.1), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    # 0.5 mm in 10 ms is 0.05 m/s, under the limit, though it came in one cycle.
    sample.set(sample.position_m + 5e-4, (k + 9) * 1_000_000, OK, "")
    sup.check(k, k * DT, sample, 0.0)
    assert sup.state == RUNNING


def test_a_value_that_moves_under_an_unchanged_stamp_trips():
    """One stamp is one sample: a value that changed without time passing is no motion a load
    can make (a spike injected into a repeated sample read 0 m/s and went unseen), while the
    same value repeated under its stamp is no motion at all."""
    sup = Supervisor(safety(velocity_max_mps=0.5), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    stamp = sample.stamp_ns
    sup.check(k, k * DT, sample, 0.0)  # repeated: same value, same stamp
    assert sup.state == RUNNING
    sample.set(sample.position_m + 0.02, stamp, OK, "")
    sup.check(k + 1, (k + 1) * DT, sample, 0.0)
    assert sup.state == TRIPPED and sup.trip.kind == "velocity_limit"


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 50))
def test_stale_trips_after_exactly_n_cycles(n: int):
    sup = Supervisor(safety(stale_cycles=n), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    sample.status = STALE
    for i in range(n - 1):
        sup.check(k + i, 0.0, sample, 0.0)
        assert sup.state == RUNNING
    sup.check(k + n, 0.0, sample, 0.0)
    assert sup.state == TRIPPED and sup.trip.kind == "sensor_stale"


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 100))
def test_frozen_value_trips_after_n_unchanged_cycles(n: int):
    sup = Supervisor(safety(frozen_cycles=n), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    for i in range(n - 1):  # the value repeats: n - 1 repeats are still allowed
        sample.stamp_ns += 1_000_000
        sup.check(k + i, 0.0, sample, 0.0)
        assert sup.state == RUNNING, i
    sample.stamp_ns += 1_000_000
    sup.check(k + n, 0.0, sample, 0.0)
    assert sup.state == TRIPPED and sup.trip.kind == "sensor_frozen"


@given(u=st.floats(-1e6, 1e6), u_max=st.floats(0.1, 10.0))
def test_command_never_exceeds_the_clamp(u: float, u_max: float):
    sup = Supervisor(safety(u_max_v=u_max, startup_ramp_s=0.0), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    out = sup.check(k, 0.0, sample, u)
    assert abs(out) <= u_max


@given(slew=st.floats(1.0, 1000.0))
def test_slew_limit(slew: float):
    sup = Supervisor(safety(slew_v_per_s=slew, startup_ramp_s=0.0), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    out = sup.check(k, 0.0, sample, 10.0)
    assert math.isclose(out, min(10.0, slew * DT), rel_tol=1e-9)


def test_nan_and_inf_trip_and_fault_status_trips():
    for bad in (math.nan, math.inf, -math.inf):
        sup = Supervisor(safety(), DT, Valve())
        sample = PositionSample()
        k = running(sup, sample)
        sup.check(k, 0.0, sample, bad)
        assert sup.state == TRIPPED and sup.trip.kind == "not_finite"
    sup = Supervisor(safety(), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    sample.fault("NE43: 2.1 mA")
    sup.check(k, 0.0, sample, 0.0)
    assert sup.trip.kind == "sensor_fault" and "NE43" in sup.trip.detail


def test_a_trip_is_latched_and_later_healthy_samples_do_not_re_enable():
    valve = Valve()
    sup = Supervisor(safety(), DT, valve)
    sample = PositionSample()
    k = running(sup, sample)
    sample.status = FAULT
    sup.check(k, 0.0, sample, 1.0)
    for i in range(100):
        sample.set(0.1, (k + i + 1) * 1_000_000, OK, "")
        assert sup.check(k + i + 1, 0.0, sample, 1.0) == 0.0
    assert sup.state == TRIPPED and valve.log == ["enable", "safe"]


def test_startup_waits_for_healthy_samples_inside_the_limits():
    valve = Valve()
    sup = Supervisor(safety(startup_healthy_cycles=10), DT, valve)
    sample = PositionSample()
    for k in range(30):  # stale samples: never enabled
        sample.status = STALE if k < 3 else OK
        sample.position_m = 0.1
        sample.stamp_ns = k
        if k < 3:
            sup.stale = 0  # isolate the start-up gate from the stale trip
        sup.check(k, 0.0, sample, 5.0)
        if k < 12:
            assert not valve.enabled, k
    assert valve.enabled and sup.enable_cycle == 12


def test_operator_stop_ramps_to_zero_then_disables():
    valve = Valve()
    sup = Supervisor(safety(stop_ramp_s=0.01, startup_ramp_s=0.0), DT, valve)
    sample = PositionSample()
    k = running(sup, sample)
    assert sup.check(k, 0.0, sample, 4.0) == 4.0
    sup.request_stop()
    assert sup.state == STOPPING
    outs = []
    for i in range(1, 20):
        sample.stamp_ns += 1_000_000
        outs.append(sup.check(k + i, 0.0, sample, 4.0))
        if sup.state == DONE:
            break
    assert sup.state == DONE and valve.log[-1] == "safe"
    assert all(a >= b for a, b in zip(outs, outs[1:], strict=False)) and outs[-1] == 0.0


def test_dry_run_never_enables_and_lists_each_limit_once():
    valve = Valve()
    sup = Supervisor(safety(position_max_m=0.05), DT, valve, hold_valve=True)
    sample = PositionSample()
    for k in range(50):
        sample.set(0.1, k * 1_000_000, OK, "")
        sup.check(k, 0.0, sample, 1.0)
    assert valve.log == []
    assert list(sup.would_trip) == ["position_limit"]
    assert sup.would_trip_count["position_limit"] == 50


def test_an_estop_reported_by_the_valve_is_an_estop_trip():
    from ehss_rt.drivers.base import ESTOP_REASON

    sup = Supervisor(safety(), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    sup.valve_failed(k, 0.0, ESTOP_REASON)
    assert sup.trip.kind == "estop" and sup.trip.exit_code == 7


class RefusingValve(Valve):
    """A valve whose module refuses: enable() may be refused (fault), safe() not confirmed."""

    def __init__(self, refuse_enable: str | None = None) -> None:
        super().__init__()
        self.fault: str | None = None
        self.refuse_enable = refuse_enable
        self.refuse_safe = False
        self.safe_reason: str | None = None

    def enable(self) -> None:
        if self.refuse_enable:
            self.fault = self.refuse_enable
            return
        super().enable()

    def safe(self) -> bool:  # type: ignore[override]
        super().safe()
        if self.refuse_safe:
            self.safe_reason = "centre write refused: modbus exception 4"
            return False
        return True


def test_a_trip_records_whether_the_valves_safe_was_confirmed():
    valve = RefusingValve()
    sup = Supervisor(safety(), DT, valve)
    sample = PositionSample()
    k = running(sup, sample)
    valve.refuse_safe = True
    sample.fault("timeout")
    sup.check(k, 0.0, sample, 0.0)
    trip = sup.trip.as_dict()
    assert trip["kind"] == "sensor_fault" and trip["exit_code"] == 4  # the trip keeps its code
    assert trip["valve_safe_confirmed"] is False
    assert trip["valve_safe_reason"] == "centre write refused: modbus exception 4"
    assert sup.valve_unsafe_reason == trip["valve_safe_reason"]
    valve.refuse_safe = False
    assert sup.make_valve_safe() is True
    assert sup.valve_unsafe_reason is not None  # the first refusal is what the run reports


def test_a_confirmed_trip_says_so_and_a_dry_run_trip_calls_no_safe():
    sup = Supervisor(safety(), DT, RefusingValve())
    sample = PositionSample()
    k = running(sup, sample)
    sample.fault("timeout")
    sup.check(k, 0.0, sample, 0.0)
    assert sup.trip.valve_safe_confirmed is True and sup.trip.valve_safe_reason is None
    dry = Supervisor(safety(position_max_m=0.05), DT, RefusingValve(), hold_valve=True)
    sample.set(0.1, 0, OK, "")
    dry.check(0, 0.0, sample, 0.0)
    assert dry.trip.valve_safe_confirmed is None  # not asked: the valve was never enabled


@pytest.mark.parametrize(("reason", "kind"), [("enable failed: modbus exception 4", "valve_fault"),
                                              (ESTOP_REASON, "estop")])
def test_an_enable_the_valve_refuses_trips_in_the_same_cycle(reason: str, kind: str):
    valve = RefusingValve(refuse_enable=reason)
    sup = Supervisor(safety(startup_healthy_cycles=3), DT, valve)
    sample = PositionSample()
    for k in range(3):
        sample.set(0.1, k * 1_000_000, OK, "")
        sup.check(k, k * DT, sample, 0.0)
    assert sup.state == TRIPPED and sup.trip.kind == kind and sup.trip.cycle == 2
    assert valve.safe_calls == 1 and not valve.enabled
