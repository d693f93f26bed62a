"""The safety supervisor: checked every cycle between control and write; trips are latched.

States: ``STARTING`` (valve at 0 V and disabled until the sensor has been healthy for
``startup_healthy_cycles`` and the position is inside the soft limits), ``RUNNING`` (enabled;
the command ramps in over ``startup_ramp_s``), ``STOPPING`` (operator stop: the command ramps
to 0 V over ``stop_ramp_s``, then the valve is disabled), ``TRIPPED`` (the valve's ``safe()``
was called in the cycle that tripped; it stays so until a new run) and ``DONE``.

Every check is plain float comparisons: ``not (-BIG < x < BIG)`` is true for NaN and for
infinities alike, so one test covers both without a function call.
"""

from __future__ import annotations

from typing import Any

from ehss_rt.drivers.base import ESTOP_REASON, FAULT, OK

STARTING = 0
RUNNING = 1
STOPPING = 2
TRIPPED = 3
DONE = 4
STATE_NAMES = ("starting", "running", "stopping", "tripped", "done")
STATUS_NAMES = ("OK", "STALE", "FAULT")  # a sample's status (ehss_rt.drivers.base)

BIG = 1e300

# Trip causes, grouped by what the operator has to look at; each group has its exit code.
EXIT_LIMIT = 3  # the process left its envelope: position, velocity, NaN
EXIT_SENSOR = 4  # the measurement failed: fault, stale, frozen
EXIT_VALVE = 5  # the valve output failed
EXIT_TIMING = 6  # the loop missed its deadlines
EXIT_STOP = 7  # e-stop input
# Not trips: they outrank the trip's own code (docs/safety-contract.md).
EXIT_VALVE_NOT_SAFE = 8  # a safe() of the valve was not confirmed: use the hardware e-stop
EXIT_DRIVER_ERROR = 9  # building or opening a driver failed, not because of its config

TRIP_EXIT_CODES = {
    "position_limit": EXIT_LIMIT,
    "velocity_limit": EXIT_LIMIT,
    "not_finite": EXIT_LIMIT,
    "sensor_fault": EXIT_SENSOR,
    "sensor_stale": EXIT_SENSOR,
    "sensor_frozen": EXIT_SENSOR,
    "valve_fault": EXIT_VALVE,
    "overrun": EXIT_TIMING,
    "estop": EXIT_STOP,
    # the auxiliary channels (ehss_rt.core.daq): a pressure or the oil beyond its limit is
    # the process leaving its envelope; a channel whose fault policy is "trip", a failed
    # measurement
    "over_pressure": EXIT_LIMIT,
    "oil_temp_limit": EXIT_LIMIT,
    "aux_fault": EXIT_SENSOR,
}


class Trip:
    """Why, when and with which values the supervisor tripped."""

    __slots__ = ("kind", "detail", "cycle", "t_s", "values", "valve_safe_confirmed",
                 "valve_safe_reason")

    def __init__(self, kind: str, detail: str, cycle: int, t_s: float,
                 values: dict[str, float]) -> None:
        self.kind = kind
        self.detail = detail
        self.cycle = cycle
        self.t_s = t_s
        self.values = values
        # What the valve's safe() in the trip's cycle answered (None: not called, dry run).
        self.valve_safe_confirmed: bool | None = None
        self.valve_safe_reason: str | None = None

    @property
    def exit_code(self) -> int:
        return TRIP_EXIT_CODES.get(self.kind, EXIT_LIMIT)

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "detail": self.detail, "cycle": self.cycle, "t_s": self.t_s,
                "values": self.values, "exit_code": self.exit_code,
                "valve_safe_confirmed": self.valve_safe_confirmed,
                "valve_safe_reason": self.valve_safe_reason}

    def __str__(self) -> str:
        return f"{self.kind}: {self.detail} (cycle {self.cycle}, t = {self.t_s:.3f} s)"


class Supervisor:
    def __init__(self, safety: dict[str, Any], dt_s: float, valve: Any,
                 hold_valve: bool = False, aux: Any = None) -> None:
        self.valve = valve
        self.aux = aux  # ehss_rt.core.daq.AuxBank, or None: no auxiliary channels
        temp_warn, temp_max = safety.get("oil_temp_warn_c"), safety.get("oil_temp_max_c")
        self.oil_warn_c = BIG if temp_warn is None else temp_warn
        self.oil_max_c = BIG if temp_max is None else temp_max
        self.dt_s = dt_s
        self.hold_valve = hold_valve  # dry run: never enable, never write
        self.u_max = safety["u_max_v"]
        self.pos_min = safety["position_min_m"]
        self.pos_max = safety["position_max_m"]
        self.vel_max = safety["velocity_max_mps"] or BIG
        self.slew_per_cycle = (safety["slew_v_per_s"] * dt_s) or BIG
        self.stale_cycles = safety["stale_cycles"]
        self.frozen_cycles = safety["frozen_cycles"] or (1 << 62)
        self.healthy_needed = safety["startup_healthy_cycles"]
        self.ramp_in_cycles = max(1, round(safety["startup_ramp_s"] / dt_s))
        self.ramp_out_cycles = max(1, round(safety["stop_ramp_s"] / dt_s))
        self.tail_cycles = round(safety["tail_s"] / dt_s)
        self.reset()

    def reset(self) -> None:
        self.state = STARTING
        self.trip: Trip | None = None
        self.would_trip: dict[str, Trip] = {}  # dry run: what would have tripped, first time
        self.would_trip_count: dict[str, int] = {}
        self.warnings: dict[str, Trip] = {}  # noted, not tripping: the first of each kind
        self.warning_count: dict[str, int] = {}
        for ch in self.aux.channels if self.aux is not None else ():
            ch.stale = 0
        self.healthy = 0
        self.stale = 0
        self.frozen = 0
        self.last_position = float("nan")
        self.last_stamp_ns = 0
        self.last_out = 0.0
        self.ramp = 0.0
        self.ramp_step = 1.0 / self.ramp_in_cycles
        self.enable_cycle = -1
        self.cycles_left = -1  # after a trip or a stop: cycles still to record
        self.stop_requested = False
        # The first safe() of the valve that was not confirmed, and why (None: all were).
        self.valve_unsafe_reason: str | None = None

    @property
    def live(self) -> bool:
        """Whether the valve is enabled and takes this cycle's command."""
        return self.state == RUNNING or self.state == STOPPING

    def check(self, cycle: int, t_s: float, sample: Any, u_cmd: float) -> float:
        """The command to write this cycle (0.0 unless live).

        Each check that fails calls :meth:`_trip`, which latches the trip and makes the valve
        safe, or, in a dry run, only notes it, so that every check is still evaluated and the
        command that would have been written is still computed.
        """
        state = self.state
        if state >= TRIPPED:
            if self.cycles_left > 0:  # the recording's tail after a trip
                self.cycles_left -= 1
            return 0.0
        position = sample.position_m
        status = sample.status
        bad = False
        if status == FAULT:
            bad = self._trip("sensor_fault", sample.reason, cycle, t_s, position, u_cmd)
        elif status != OK:
            self.stale += 1
            if self.stale >= self.stale_cycles:
                bad = self._trip("sensor_stale", f"no new sample for {self.stale} cycles "
                                 f"({sample.reason})", cycle, t_s, position, u_cmd)
        else:
            self.stale = 0
        if not -BIG < position < BIG:
            bad = self._trip("not_finite", "position is not finite", cycle, t_s, position,
                             u_cmd) or bad
        elif position < self.pos_min or position > self.pos_max:
            bad = self._trip("position_limit", f"position {position:.4f} m outside "
                             f"[{self.pos_min}, {self.pos_max}] m", cycle, t_s, position,
                             u_cmd) or bad
        last = self.last_position
        if -BIG < position < BIG:  # a dry run goes on past a NaN: keep the last finite one
            self.last_position = position
        if position == last:
            self.frozen += 1
            if self.frozen >= self.frozen_cycles:
                bad = self._trip("sensor_frozen", f"value unchanged for {self.frozen} cycles",
                                 cycle, t_s, position, u_cmd) or bad
        else:
            self.frozen = 0
        if self.aux is not None:
            bad = self._check_aux(cycle, t_s, position, u_cmd) or bad
        if bad:
            return 0.0
        if state == STARTING:
            self.last_stamp_ns = sample.stamp_ns
            self.healthy = self.healthy + 1 if status == OK else 0
            if self.healthy >= self.healthy_needed and not self.stop_requested:
                self.state = RUNNING
                self.enable_cycle = cycle
                if not self.hold_valve:
                    self.valve.enable()
                    # A refused or failed enable (the driver sent the valve safe): trip now,
                    # do not wait for a write that a driver might not refuse.
                    reason = getattr(self.valve, "fault", None)
                    if reason is not None:
                        self.valve_failed(cycle, t_s, reason)
            return 0.0
        # Over the time between the samples, not the nominal period: after a late cycle the
        # load has moved for longer, and that is not speed.
        stamp = sample.stamp_ns
        elapsed_ns = stamp - self.last_stamp_ns
        self.last_stamp_ns = stamp
        if elapsed_ns > 0:
            velocity = (position - last) * 1e9 / elapsed_ns
        else:  # the same stamp: the same sample, so a moved value is no physical motion
            velocity = 0.0 if position == last else BIG
        if velocity != velocity or not -BIG < position < BIG:
            # A non-finite position (or none finite yet), already noted in a dry run: no speed
            # from it (inf - x would read as one, NaN - x as none).
            velocity = 0.0
        if not -self.vel_max <= velocity <= self.vel_max:  # NaN fails too
            bad = self._trip("velocity_limit", f"velocity {velocity:.4f} m/s beyond "
                             f"{self.vel_max} m/s", cycle, t_s, position, u_cmd)
        if not -BIG < u_cmd < BIG:
            bad = self._trip("not_finite", "command is not finite", cycle, t_s, position,
                             u_cmd) or bad
            u_cmd = 0.0  # a dry run goes on: never carry NaN into the ramp and slew state
        if bad:
            return 0.0
        ramp = self.ramp + self.ramp_step
        ramp = 1.0 if ramp > 1.0 else (0.0 if ramp < 0.0 else ramp)
        self.ramp = ramp
        u = u_cmd * ramp
        u = self.u_max if u > self.u_max else (-self.u_max if u < -self.u_max else u)
        last_out = self.last_out
        if u > last_out + self.slew_per_cycle:
            u = last_out + self.slew_per_cycle
        elif u < last_out - self.slew_per_cycle:
            u = last_out - self.slew_per_cycle
        self.last_out = u
        if state == STOPPING and ramp == 0.0:
            self.state = DONE
            self.cycles_left = 0
            if not self.hold_valve:
                self.make_valve_safe()
            return 0.0
        return u

    def _check_aux(self, cycle: int, t_s: float, position: float, u_cmd: float) -> bool:
        """The auxiliary channels: health by each one's policy (a STALE one as the position's,
        after stale_cycles), over-pressure, oil temperature. Their values never touch the
        position's checks. True: tripped."""
        bad = False
        aux = self.aux
        for ch in aux.channels:
            status = ch.status
            if status == OK:
                ch.stale = 0
                continue
            if status != FAULT:
                ch.stale += 1
                if ch.stale < self.stale_cycles:
                    continue
            policy = ch.policy
            if policy == "ignore":
                continue
            if policy == "warn" and "aux_fault" in self.warnings:
                self.warning_count["aux_fault"] += 1
                continue
            detail = (f"{ch.name}: {ch.reason} ({STATUS_NAMES[status]}, age "
                      f"{ch.age_ns * 1e-6:.1f} ms)")
            if policy == "trip":
                bad = self._trip("aux_fault", detail, cycle, t_s, position, u_cmd) or bad
            else:
                self._warn("aux_fault", detail, cycle, t_s, position, u_cmd)
        for ch in aux.pressures:
            value = ch.value
            if ch.status == OK and value > ch.pressure_max:
                bad = self._trip("over_pressure", f"{ch.name} {value * 1e-5:.2f} bar above "
                                 f"{ch.pressure_max * 1e-5:.2f} bar", cycle, t_s, position,
                                 u_cmd) or bad
        oil = aux.oil_temp
        if oil is not None and oil.status == OK:
            temp = oil.value
            if temp > self.oil_max_c:
                bad = self._trip("oil_temp_limit", f"oil {temp:.1f} degC above "
                                 f"{self.oil_max_c} degC", cycle, t_s, position, u_cmd) or bad
            elif temp > self.oil_warn_c:
                if "oil_temp_high" in self.warnings:  # counted; its text built once
                    self.warning_count["oil_temp_high"] += 1
                else:
                    self._warn("oil_temp_high", f"oil {temp:.1f} degC above "
                               f"{self.oil_warn_c} degC", cycle, t_s, position, u_cmd)
        return bad

    def _warn(self, kind: str, detail: str, cycle: int, t_s: float, position: float,
              u_cmd: float) -> None:
        """Note the first warning of a kind with its values (the caller counts the next ones
        without building their text): the oil getting warm, a channel whose fault policy is
        "warn"."""
        self.warnings[kind] = self._make_trip(kind, detail, cycle, t_s, position, u_cmd)
        self.warning_count[kind] = 1

    def request_stop(self) -> None:
        """Operator stop: ramp the command to 0 V, then disable."""
        self.stop_requested = True
        if self.state == RUNNING:
            self.state = STOPPING
            self.ramp_step = -1.0 / self.ramp_out_cycles
        elif self.state == STARTING:
            self.state = DONE
            self.cycles_left = 0

    def stop_now(self, cycle: int, t_s: float) -> None:
        """A second operator stop: safe at once, no ramp."""
        if self.state < TRIPPED:
            self.state = DONE
            self.cycles_left = 0
            if not self.hold_valve:
                self.make_valve_safe()
            self.last_out = 0.0

    def valve_failed(self, cycle: int, t_s: float, reason: str | None) -> None:
        if reason == ESTOP_REASON:
            self.estop(cycle, t_s)
            return
        self._trip("valve_fault", reason or "write failed", cycle, t_s, self.last_position,
                   self.last_out)

    def overrun(self, cycle: int, t_s: float, detail: str) -> None:
        self._trip("overrun", detail, cycle, t_s, self.last_position, self.last_out)

    def estop(self, cycle: int, t_s: float) -> None:
        self._trip("estop", ESTOP_REASON, cycle, t_s, self.last_position, self.last_out)

    def _trip(self, kind: str, detail: str, cycle: int, t_s: float, position: float,
              u_cmd: float) -> bool:
        """Latch a trip and make the valve safe (True), or in a dry run note it (False)."""
        if self.hold_valve:
            # A dry run goes on to list every limit that would trip: the first time each
            # kind would have, and how often; the first one stays the headline.
            if kind in self.would_trip:
                self.would_trip_count[kind] += 1
                return False
            trip = self._make_trip(kind, detail, cycle, t_s, position, u_cmd)
            self.would_trip[kind] = trip
            self.would_trip_count[kind] = 1
            if self.trip is None:
                self.trip = trip
            return False
        if self.state >= TRIPPED:
            return True
        self.trip = self._make_trip(kind, detail, cycle, t_s, position, u_cmd)
        self.state = TRIPPED
        self.cycles_left = self.tail_cycles
        trip = self.trip
        trip.valve_safe_confirmed = self.make_valve_safe()
        if not trip.valve_safe_confirmed:
            trip.valve_safe_reason = self._refusal_reason()
        self.last_out = 0.0
        return True

    def make_valve_safe(self) -> bool:
        """The valve's safe(), and whether it was confirmed; the first refusal is kept in
        ``valve_unsafe_reason`` for the summary. The runner calls this too, at the end."""
        if self.valve.safe() is not False:  # None: a driver whose safe() cannot fail
            return True
        if self.valve_unsafe_reason is None:
            self.valve_unsafe_reason = self._refusal_reason()
        return False

    def _refusal_reason(self) -> str:
        valve = self.valve
        return (getattr(valve, "safe_reason", None) or getattr(valve, "fault", None)
                or "safe() not confirmed")

    def _make_trip(self, kind: str, detail: str, cycle: int, t_s: float, position: float,
                   u_cmd: float) -> Trip:
        # Off the fast path: this allocates, once per trip.
        return Trip(kind, detail, cycle, t_s, {"position_m": position, "u_cmd_v": u_cmd,
                                               "u_last_v": self.last_out})
