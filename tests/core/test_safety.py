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
    assert sup.trip.t_s == 2 * DT
    assert valve.safe_calls == 1 and not valve.enabled


# -- what each trip records, and what the supervisor does around it -----------------------------
# Values below are chosen exact in binary (powers of two, quarter steps) where a test compares
# a computed output with ==, so the reference is arithmetic, not the code's own output.

T_TRIP = 1.25  # a trip time no cycle index maps to: the record must carry the caller's t_s


def live_at_two_volts(**over: float) -> tuple[Supervisor, Valve, PositionSample, int, float]:
    """A running supervisor (no ramp-in) that has just written 2.0 V at cycle k - 1; returns
    (supervisor, valve, sample, k, position)."""
    valve = Valve()
    cfg = {"startup_ramp_s": 0.0, "u_max_v": 10.0, **over}
    sup = Supervisor(safety(**cfg), DT, valve)
    sample = PositionSample()
    k = running(sup, sample)
    x = sample.position_m + 1e-5
    sample.set(x, k * 1_000_000, OK, "")
    assert sup.check(k, k * DT, sample, 2.0) == 2.0
    return sup, valve, sample, k + 1, x


def _fault(sup, sample, k, x):
    sample.set(x + 1e-5, k * 1_000_000, FAULT, "NE43: 2.1 mA")
    return sup.check(k, T_TRIP, sample, 3.0), "NE43: 2.1 mA", x + 1e-5


def _stale(sup, sample, k, x):
    sample.set(x + 1e-5, k * 1_000_000, STALE, "poll timed out")
    return sup.check(k, T_TRIP, sample, 3.0), "no new sample for 1 cycles (poll timed out)", \
        x + 1e-5


def _position_nan(sup, sample, k, x):
    sample.set(math.nan, k * 1_000_000, OK, "")
    return sup.check(k, T_TRIP, sample, 3.0), "position is not finite", math.nan


def _position_limit(sup, sample, k, x):
    sample.set(0.3, k * 1_000_000, OK, "")
    return sup.check(k, T_TRIP, sample, 3.0), "position 0.3000 m outside [0.005, 0.295] m", 0.3


def _frozen(sup, sample, k, x):
    sample.set(x, k * 1_000_000, OK, "")  # the value of the cycle before, a new stamp
    return sup.check(k, T_TRIP, sample, 3.0), "value unchanged for 1 cycles", x


def _velocity(sup, sample, k, x):
    sample.set(x + 0.01, k * 1_000_000, OK, "")  # 10 mm in 1 ms: 10 m/s
    return sup.check(k, T_TRIP, sample, 3.0), "velocity 10.0000 m/s beyond 0.5 m/s", x + 0.01


def _command_nan(sup, sample, k, x):
    sample.set(x + 1e-5, k * 1_000_000, OK, "")
    return sup.check(k, T_TRIP, sample, math.nan), "command is not finite", x + 1e-5


TRIPS_FROM_A_SAMPLE = {
    "sensor_fault": (_fault, 4), "sensor_stale": (_stale, 4), "not_finite": (_position_nan, 3),
    "position_limit": (_position_limit, 3), "sensor_frozen": (_frozen, 4),
    "velocity_limit": (_velocity, 3), "command_not_finite": (_command_nan, 3),
}


@pytest.mark.parametrize("cause", list(TRIPS_FROM_A_SAMPLE))
def test_a_trip_from_a_sample_records_its_cycle_time_values_and_reason(cause: str):
    trigger, exit_code = TRIPS_FROM_A_SAMPLE[cause]
    sup, valve, sample, k, x = live_at_two_volts(stale_cycles=1, frozen_cycles=1)
    out, detail, position = trigger(sup, sample, k, x)
    assert out == 0.0 and sup.state == TRIPPED and valve.safe_calls == 1 and not valve.enabled
    record = sup.trip.as_dict()
    values = record.pop("values")
    kind = "not_finite" if cause == "command_not_finite" else cause
    assert record == {"kind": kind, "detail": detail, "cycle": k, "t_s": T_TRIP,
                      "exit_code": exit_code, "valve_safe_confirmed": True,
                      "valve_safe_reason": None}
    assert sorted(values) == ["position_m", "u_cmd_v", "u_last_v"]
    assert values["u_last_v"] == 2.0  # what the valve had before the trip
    assert (math.isnan(values["position_m"]) if math.isnan(position)
            else values["position_m"] == position)
    assert (math.isnan(values["u_cmd_v"]) if cause == "command_not_finite"
            else values["u_cmd_v"] == 3.0)
    assert str(sup.trip) == f"{kind}: {detail} (cycle {k}, t = 1.250 s)"


@pytest.mark.parametrize(("call", "reason", "kind", "detail", "exit_code"), [
    ("valve_failed", "write refused: modbus exception 4", "valve_fault",
     "write refused: modbus exception 4", 5),
    ("valve_failed", None, "valve_fault", "write failed", 5),
    ("valve_failed", ESTOP_REASON, "estop", ESTOP_REASON, 7),
    ("estop", None, "estop", ESTOP_REASON, 7),
    ("overrun", "3 consecutive / 3 total overruns", "overrun",
     "3 consecutive / 3 total overruns", 6),
])
def test_a_trip_from_outside_the_check_records_the_last_position_and_output(
        call: str, reason: str | None, kind: str, detail: str, exit_code: int):
    sup, valve, sample, k, x = live_at_two_volts()
    method = getattr(sup, call)
    method(k, T_TRIP) if call == "estop" else method(k, T_TRIP, reason)
    assert sup.state == TRIPPED and valve.safe_calls == 1
    assert sup.trip.as_dict() == {
        "kind": kind, "detail": detail, "cycle": k, "t_s": T_TRIP,
        "values": {"position_m": x, "u_cmd_v": 2.0, "u_last_v": 2.0},
        "exit_code": exit_code, "valve_safe_confirmed": True, "valve_safe_reason": None}
    sample.set(x, (k + 1) * 1_000_000, OK, "")
    assert sup.check(k + 1, 0.0, sample, 3.0) == 0.0  # latched


def test_a_second_cause_in_the_tripping_cycle_keeps_the_first_and_one_safe_call():
    sup, valve, sample, k, x = live_at_two_volts()
    sample.set(math.nan, k * 1_000_000, FAULT, "open loop")  # fault and a non-finite value
    assert sup.check(k, T_TRIP, sample, math.nan) == 0.0
    assert sup.trip.kind == "sensor_fault" and valve.safe_calls == 1
    sup.overrun(k, T_TRIP, "late")
    assert sup.trip.kind == "sensor_fault" and valve.safe_calls == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e300, -1e300])
def test_a_position_that_is_not_finite_trips_whatever_the_command(bad: float):
    """The sentinel ``not -1e300 < x < 1e300`` (docstring): NaN, both infinities and anything
    from 1e300 on count as not finite; the cycle's command is finite, so only the position
    check can catch it."""
    sup, valve, sample, k, _ = live_at_two_volts()
    sample.set(bad, k * 1_000_000, OK, "")
    assert sup.check(k, 0.0, sample, 1.0) == 0.0
    assert sup.trip.kind == "not_finite" and sup.trip.detail == "position is not finite"
    assert valve.safe_calls == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e300, -1e300])
def test_a_command_that_is_not_finite_trips(bad: float):
    sup, valve, sample, k, x = live_at_two_volts()
    sample.set(x + 1e-5, k * 1_000_000, OK, "")
    assert sup.check(k, 0.0, sample, bad) == 0.0
    assert sup.trip.kind == "not_finite" and sup.trip.detail == "command is not finite"


@settings(max_examples=60, deadline=None)
@given(limit=st.floats(0.01, 0.1), margin=st.floats(1e-6, 0.01))
def test_lower_position_limit_trips_at_its_bound_and_not_before(limit: float, margin: float):
    valve = Valve()
    sup = Supervisor(safety(position_min_m=limit, velocity_max_mps=0.0), DT, valve)
    sample = PositionSample()
    k = running(sup, sample, position=limit + 0.04)
    sample.set(limit, k * 1_000_000, OK, "")  # on the bound: allowed
    sup.check(k, k * DT, sample, -1.0)
    assert sup.state == RUNNING
    sample.set(limit - margin, (k + 1) * 1_000_000, OK, "")
    assert sup.check(k + 1, (k + 1) * DT, sample, -1.0) == 0.0
    assert sup.state == TRIPPED and sup.trip.kind == "position_limit"
    assert valve.safe_calls == 1 and not valve.enabled


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_a_speed_exactly_at_the_limit_is_allowed_either_way(direction: float):
    """2^-10 m in exactly 1 ms is 0.9765625 m/s, exact in binary: on the bound, not beyond;
    anything faster by the smallest step trips."""
    vmax = 0.9765625
    sup = Supervisor(safety(velocity_max_mps=vmax), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample, position=0.125)
    x, stamp = 0.125, k * 1_000_000
    for i in range(3):
        sample.set(x, stamp + i * 1_000_000, OK, "")
        sup.check(k + i, 0.0, sample, 0.0)
        assert sup.state == RUNNING, i
        x += direction * 2.0 ** -10
    sample.set(x + direction * 2.0 ** -20, stamp + 3 * 1_000_000, OK, "")
    sup.check(k + 3, 0.0, sample, 0.0)
    assert sup.state == TRIPPED and sup.trip.kind == "velocity_limit"


def test_a_sample_one_nanosecond_after_the_last_is_timed_by_its_stamp():
    """1e-12 m in 1 ns is 1 mm/s: slow, though the stamps are as close as they can be."""
    sup = Supervisor(safety(velocity_max_mps=0.5), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    sample.set(sample.position_m + 1e-12, sample.stamp_ns + 1, OK, "")
    sup.check(k, 0.0, sample, 0.0)
    assert sup.state == RUNNING


@settings(max_examples=100, deadline=None)
@given(u=st.floats(-1e6, 1e6), u_max=st.floats(0.1, 10.0))
def test_command_is_clamped_to_its_bound_on_both_sides(u: float, u_max: float):
    sup = Supervisor(safety(u_max_v=u_max, startup_ramp_s=0.0), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    assert sup.check(k, 0.0, sample, u) == min(u_max, max(-u_max, u))


@given(slew=st.floats(1.0, 1000.0))
def test_slew_limit_holds_down_as_well_as_up(slew: float):
    sup = Supervisor(safety(slew_v_per_s=slew, startup_ramp_s=0.0, u_max_v=10.0), DT, Valve())
    sample = PositionSample()
    k = running(sup, sample)
    step = slew * DT
    expected, outs = [], []
    u = 0.0
    for i, cmd in enumerate([10.0, 10.0, -10.0, -10.0, -10.0]):
        u = max(-10.0, min(10.0, cmd, u + step), u - step)  # the slew, then the clamp
        expected.append(u)
        outs.append(sup.check(k + i, 0.0, sample, cmd))
        sample.set(sample.position_m + 1e-6, sample.stamp_ns + 1_000_000, OK, "")
    assert outs == pytest.approx(expected, rel=1e-12, abs=1e-12)
    assert outs[3] < outs[2] < outs[1]  # it came down, by the slew and not at once


def test_startup_ramp_takes_its_length_and_then_holds_the_command():
    """startup_ramp_s = 4 ms at 1 kHz: the command comes in as 1/4, 2/4, 3/4, 4/4, then stays;
    the valve gets 0 V before it is enabled, whatever the law asks."""
    valve = Valve()
    sup = Supervisor(safety(startup_ramp_s=0.004, startup_healthy_cycles=3), DT, valve)
    sample = PositionSample()
    outs = []
    for k in range(10):
        sample.set(0.1 + 1e-6 * k, k * 1_000_000, OK, "")
        outs.append(sup.check(k, k * DT, sample, 2.0))
    assert sup.enable_cycle == 2
    assert outs == [0.0, 0.0, 0.0, 0.5, 1.0, 1.5, 2.0, 2.0, 2.0, 2.0]


def test_no_enable_cycle_is_named_before_the_supervisor_enables():
    """The loop compares ``enable_cycle`` with its cycle index: before the enable it must
    match none (an early match re-zeroes the reference and resets the law)."""
    sup = Supervisor(safety(), DT, Valve())
    sample = PositionSample()
    for k in range(5):
        assert sup.enable_cycle < 0
        sample.set(0.1, k * 1_000_000, OK, "")
        sup.check(k, 0.0, sample, 0.0)
    assert sup.enable_cycle < 0 and sup.state == STARTING


@pytest.mark.parametrize(("stop_ramp_s", "outs"), [(0.004, [1.5, 1.0, 0.5, 0.0]),
                                                   (0.0, [0.0])])
def test_operator_stop_ramp_has_its_length(stop_ramp_s: float, outs: list[float]):
    """stop_ramp_s = 4 ms from 2 V: 1.5, 1.0, 0.5, then 0 V and the valve safe in the 4th
    cycle; no ramp at all (0 s): safe in the first."""
    sup, valve, sample, k, x = live_at_two_volts(stop_ramp_s=stop_ramp_s)
    sup.request_stop()
    got = []
    while sup.state == STOPPING and len(got) < 10:
        sample.set(x + 1e-6 * len(got), (k + len(got)) * 1_000_000, OK, "")
        got.append(sup.check(k + len(got), 0.0, sample, 2.0))
        assert valve.log[-1] == ("safe" if sup.state == DONE else "enable")
    assert got == outs and sup.state == DONE and valve.safe_calls == 1
    assert sup.cycles_left == 0  # the loop ends here: no tail after a stop


def test_a_stop_before_the_enable_ends_the_run_and_never_enables():
    valve = Valve()
    sup = Supervisor(safety(startup_healthy_cycles=2), DT, valve)
    sample = PositionSample()
    sample.set(0.1, 0, OK, "")
    sup.check(0, 0.0, sample, 1.0)
    sup.request_stop()
    assert sup.state == DONE and sup.cycles_left == 0
    for k in range(1, 5):
        sample.set(0.1 + 1e-6 * k, k * 1_000_000, OK, "")
        assert sup.check(k, 0.0, sample, 1.0) == 0.0
    assert valve.log == [] and sup.state == DONE


def test_a_stop_after_a_trip_leaves_the_trip_standing():
    sup, valve, sample, k, x = live_at_two_volts()
    sup.overrun(k, T_TRIP, "late")
    sup.request_stop()
    sup.stop_now(k, T_TRIP)
    assert sup.state == TRIPPED and sup.trip.kind == "overrun" and valve.safe_calls == 1


def test_a_second_stop_makes_the_valve_safe_at_once():
    sup, valve, sample, k, x = live_at_two_volts()
    sup.request_stop()
    sup.stop_now(k, 0.0)
    assert sup.state == DONE and sup.cycles_left == 0
    assert valve.log[-1] == "safe" and valve.safe_calls == 1
    sample.set(x, k * 1_000_000, OK, "")
    assert sup.check(k, 0.0, sample, 2.0) == 0.0
    dry = Supervisor(safety(), DT, valve, hold_valve=True)
    dry.stop_now(0, 0.0)
    assert dry.state == DONE and valve.safe_calls == 1  # a dry run never touches the valve


@pytest.mark.parametrize("tail_s", [0.003, 0.0])
def test_after_a_trip_the_recording_runs_its_tail_then_ends(tail_s: float):
    """The loop runs while ``cycles_left != 0``: after a trip that is exactly tail_s / dt more
    cycles, each returning 0 V; once 0 it stays 0 (a further cycle must not restart the run)."""
    sup, valve, sample, k, x = live_at_two_volts(tail_s=tail_s)
    sup.overrun(k, 0.0, "late")
    left = [sup.cycles_left]
    while sup.cycles_left != 0 and len(left) < 10:
        assert sup.check(k + len(left), 0.0, sample, 2.0) == 0.0
        left.append(sup.cycles_left)
    assert left == list(range(round(tail_s / DT), -1, -1))
    sup.check(k + 10, 0.0, sample, 2.0)
    assert sup.cycles_left == 0


def test_a_sensor_stale_from_the_first_cycle_trips_after_exactly_n():
    sup = Supervisor(safety(stale_cycles=3), DT, Valve())
    sample = PositionSample()
    for k in range(2):
        sample.set(0.1 + 1e-6 * k, 0, STALE, "no sample yet")
        sup.check(k, 0.0, sample, 0.0)
        assert sup.state == STARTING, k
    sample.set(0.1 + 2e-6, 0, STALE, "no sample yet")
    sup.check(2, 0.0, sample, 0.0)
    assert sup.trip.kind == "sensor_stale" and sup.trip.cycle == 2
    assert sup.trip.detail == "no new sample for 3 cycles (no sample yet)"


@pytest.mark.parametrize("bad", [math.nan, math.inf, 1e300, -1e300])
def test_a_dry_run_goes_on_past_a_non_finite_position_without_a_false_speed(bad: float):
    """The last finite position is kept, so the value after the bad one is no jump, and the
    command that would have been written is still computed."""
    sup = Supervisor(safety(startup_ramp_s=0.0), DT, Valve(), hold_valve=True)
    sample = PositionSample()
    k = running(sup, sample)
    x = sample.position_m
    sample.set(bad, k * 1_000_000, OK, "")
    assert sup.check(k, 0.0, sample, 2.0) == 2.0
    for i in range(1, 4):
        sample.set(x + 1e-6 * i, (k + i) * 1_000_000, OK, "")
        assert sup.check(k + i, 0.0, sample, 2.0) == 2.0
    assert list(sup.would_trip) == ["not_finite"] and sup.would_trip_count["not_finite"] == 1


def test_a_dry_run_that_starts_on_nan_positions_notes_no_speed():
    sup = Supervisor(safety(startup_ramp_s=0.0, startup_healthy_cycles=3), DT, Valve(),
                     hold_valve=True)
    sample = PositionSample()
    for k in range(8):
        sample.set(math.nan if k < 4 else 0.1 + 1e-6 * k, k * 1_000_000, OK, "")
        sup.check(k, 0.0, sample, 1.0)
    assert list(sup.would_trip) == ["not_finite"] and sup.would_trip_count["not_finite"] == 4


def test_a_dry_run_puts_a_non_finite_command_into_neither_the_ramp_nor_the_slew():
    sup = Supervisor(safety(startup_ramp_s=0.0), DT, Valve(), hold_valve=True)
    sample = PositionSample()
    k = running(sup, sample)
    outs = []
    for i, u in enumerate([2.0, math.nan, 2.0]):
        sample.set(sample.position_m + 1e-6, (k + i) * 1_000_000, OK, "")
        outs.append(sup.check(k + i, 0.0, sample, u))
    assert outs == [2.0, 0.0, 2.0]
    assert list(sup.would_trip) == ["not_finite"]


def test_a_dry_run_notes_the_first_time_of_each_limit_and_keeps_computing():
    sup = Supervisor(safety(position_max_m=0.05, startup_ramp_s=0.0, startup_healthy_cycles=2),
                     DT, Valve(), hold_valve=True)
    sample = PositionSample()
    outs = []
    for k in range(6):
        sample.set(0.1 + 1e-6 * k, k * 1_000_000, OK, "")
        outs.append(sup.check(k, k * 0.5, sample, 1.5))
    assert outs == [0.0, 0.0, 1.5, 1.5, 1.5, 1.5]  # over the limit, the would-be command
    first = sup.would_trip["position_limit"]
    assert sup.trip is first and sup.state == RUNNING
    assert (first.kind, first.cycle, first.t_s, first.values) == (
        "position_limit", 0, 0.0, {"position_m": 0.1, "u_cmd_v": 1.5, "u_last_v": 0.0})
    assert first.detail == "position 0.1000 m outside [0.005, 0.05] m"
    assert first.valve_safe_confirmed is None


class _BareValve:
    """A valve that has neither ``safe_reason`` nor ``fault``, and whose safe() is refused."""

    def enable(self) -> None:
        pass

    def safe(self) -> bool:
        return False


def test_an_unconfirmed_safe_says_why_from_what_the_driver_offers():
    bare = Supervisor(safety(), DT, _BareValve())
    assert bare.make_valve_safe() is False
    assert bare.valve_unsafe_reason == "safe() not confirmed"
    faulted = RefusingValve()
    faulted.refuse_safe, faulted.fault = True, "link down"
    sup = Supervisor(safety(), DT, faulted)
    faulted.safe = lambda: False  # refused without a safe_reason: the fault is the reason
    sup.overrun(0, 0.0, "late")
    assert sup.trip.valve_safe_confirmed is False and sup.trip.valve_safe_reason == "link down"


def test_a_non_finite_command_in_the_last_cycle_of_a_stop_ramp_is_still_a_trip():
    """The trip, not the stop's end, is what that cycle leaves: state TRIPPED and the
    recording's tail still to run (a stop would end the run with no tail)."""
    sup, valve, sample, k, x = live_at_two_volts(stop_ramp_s=0.0, tail_s=0.003)
    sup.request_stop()
    sample.set(x + 1e-6, k * 1_000_000, OK, "")
    assert sup.check(k, 0.0, sample, math.nan) == 0.0
    assert sup.state == TRIPPED and sup.trip.kind == "not_finite" and sup.cycles_left == 3
    assert valve.safe_calls == 1
