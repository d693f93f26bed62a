"""The fixed-rate control loop: the DS1104 timer task, in CPython.

One cycle: wait for the deadline -> read -> control -> safety -> write -> record. The same
code runs on the real clock (absolute deadlines) and on the virtual clock (no sleeping,
deterministic), so a simulation is this loop, not a separate runner.

Timing per cycle: wake-up latency (woken - deadline), each phase's time, and the task
execution time TET. TET is the cost of one whole cycle: from wake-up to the end of the write,
plus the time the *previous* cycle took to record (a row cannot hold the time taken to store
itself, so the ``record_us`` column, and the record part of ``tet_us``, are the previous
cycle's). A cycle whose write ends after the next deadline is an overrun; when more than one
deadline has passed, the missed periods are skipped (counted) and the loop stays on its time
grid.

After ``run()``, ``periods_elapsed`` is the number of periods the run covered: the cycles run
plus the periods skipped (``n_cycles`` is the number planned; a trip or a stop ends a run
early).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from ehss_rt.core.safety import TRIPPED, Supervisor

FLAG_OVERRUN = 1
FLAG_SKIPPED = 2
FLAG_WRITE_FAILED = 4
FLAG_STOP_REQUESTED = 8

HIST_BINS = 20_000  # 1 us bins: up to 20 ms


class StopRequests:
    """Operator stops (SIGINT, SIGTERM) counted by the signal handler. The handler only counts;
    the loop acts on the count between phases, so a stop never lands inside a driver call."""

    def __init__(self) -> None:
        self.count = 0

    def __call__(self, signum: int, frame: Any) -> None:
        self.count += 1


@dataclass
class LoopStats:
    cycles: int = 0
    skipped: int = 0
    overruns: int = 0
    max_consecutive_overruns: int = 0
    tet_hist: list[int] = field(default_factory=lambda: [0] * HIST_BINS)
    wake_hist: list[int] = field(default_factory=lambda: [0] * HIST_BINS)
    tet_max_us: float = 0.0
    wake_max_us: float = 0.0
    wall_s: float = 0.0


class CycleTiming:
    """Per-cycle timing: histograms, maxima, overruns, skipped periods, the overrun policy.

    ``close`` is called once per cycle after the write. A cycle that ends after the next
    deadline is an overrun; the policy counts only those after the start-up window (their
    total is still reported). Skipping is decided at wake-up (``skip``), so a late cycle never
    runs on a stale deadline.
    """

    def __init__(self, stats: LoopStats, period_ns: int, supervisor: Supervisor,
                 startup_cycles: int, max_consecutive: int, max_total: int) -> None:
        self.stats = stats
        self.period_ns = period_ns
        self.supervisor = supervisor
        self.startup_cycles = startup_cycles
        self.max_consecutive = max_consecutive
        self.max_total = max_total
        self.overruns = 0  # all of them
        self.counted = 0  # those the policy counts
        self.consecutive = 0
        self.skipped = 0
        self.flags = 0

    def skip(self, periods: int) -> None:
        self.skipped += periods
        self.stats.skipped = self.skipped
        self.flags = FLAG_SKIPPED

    def close(self, k: int, t_s: float, deadline_ns: int, end_ns: int, tet_us: float,
              wake_us: float) -> int:
        """Account for the cycle; returns this cycle's timing flags."""
        stats = self.stats
        last_bin = HIST_BINS - 1
        tet_bin = int(tet_us)
        stats.tet_hist[last_bin if tet_bin > last_bin else tet_bin] += 1
        wake_bin = int(wake_us) if wake_us > 0.0 else 0
        stats.wake_hist[last_bin if wake_bin > last_bin else wake_bin] += 1
        if tet_us > stats.tet_max_us:
            stats.tet_max_us = tet_us
        if wake_us > stats.wake_max_us:
            stats.wake_max_us = wake_us
        stats.cycles += 1
        flags = self.flags  # FLAG_SKIPPED if this cycle's wake-up skipped periods
        self.flags = 0
        if end_ns - deadline_ns <= self.period_ns:
            self.consecutive = 0
            return flags
        # An overrun: this cycle ended after the next deadline.
        self.overruns += 1
        stats.overruns = self.overruns
        if k < self.startup_cycles:
            return flags | FLAG_OVERRUN
        self.counted += 1
        self.consecutive += 1
        if self.consecutive > stats.max_consecutive_overruns:
            stats.max_consecutive_overruns = self.consecutive
        sup = self.supervisor
        if sup.state < TRIPPED and (self.consecutive >= self.max_consecutive
                                    or self.counted >= self.max_total):
            sup.overrun(k, t_s, f"{self.consecutive} consecutive / {self.counted} total "
                        "overruns")
        return flags | FLAG_OVERRUN


class Loop:
    def __init__(self, *, clock: Any, sensor: Any, valve: Any, controller: Any,
                 reference: Any, supervisor: Supervisor, recorder: Any, rate_hz: float,
                 duration_s: float, relative_reference: bool, overrun_startup_cycles: int,
                 overrun_max_consecutive: int, overrun_max_total: int,
                 work_injector: Any = None, stop: StopRequests | None = None,
                 stop_baseline: int = 0, mailbox: Any = None) -> None:
        self.clock = clock
        self.sensor = sensor
        self.valve = valve
        self.controller = controller
        self.reference = reference
        self.supervisor = supervisor
        self.recorder = recorder
        self.period_ns = round(1e9 / rate_hz)
        self.dt_s = self.period_ns * 1e-9
        self.n_cycles = round(duration_s * rate_hz)
        self.relative_reference = relative_reference
        self.overrun_startup = overrun_startup_cycles
        self.overrun_max_consecutive = overrun_max_consecutive
        self.overrun_max_total = overrun_max_total
        self.work_injector = work_injector  # fault injection: extra work inside the cycle
        self.stop = stop or StopRequests()
        self.stop_baseline = stop_baseline  # stops counted before this run are not its own
        # Live parameter changes (ehss_rt.core.mailbox): without a console, a byte that
        # never changes, so the cycle is the same code either way.
        if mailbox is None:
            from ehss_rt.core.mailbox import NullMailbox

            mailbox = NullMailbox()
        self.mailbox = mailbox
        self.stats = LoopStats()
        self.t_enable_s = 0.0
        self.periods_elapsed = 0  # set by run(): cycles run + periods skipped

    def run(self) -> LoopStats:
        clock, sensor, valve, ctrl = self.clock, self.sensor, self.valve, self.controller
        ref, sup, inject, stop = self.reference, self.supervisor, self.work_injector, self.stop
        record = self.recorder.appender()
        timing = CycleTiming(self.stats, self.period_ns, sup, self.overrun_startup,
                             self.overrun_max_consecutive, self.overrun_max_total)
        perf = time.perf_counter_ns
        period, dt, n_cycles = self.period_ns, self.dt_s, self.n_cycles
        signals_seen = self.stop_baseline
        record_us = 0.0  # the previous cycle's record time (see the module's docstring)
        wall0 = time.perf_counter()
        start = clock.now_ns() + period
        mailbox = self.mailbox
        request = mailbox.view  # byte 0: the console's request number
        request_seen, state_seen = request[0], sup.state
        mailbox.started(start, period)
        k = 0
        while k < n_cycles and sup.cycles_left != 0:
            deadline = start + k * period
            woke = clock.wait_until(deadline)
            wake_us = (woke - deadline) * 1e-3  # against the deadline it woke for: the truth
            periods = 1  # since the previous cycle: the law integrates over all of them
            if woke - deadline >= period:  # woken after the next deadline: skip, stay on grid
                missed = (woke - deadline) // period
                if k + missed >= n_cycles:
                    timing.skip(n_cycles - k)
                    k = n_cycles
                    break
                timing.skip(missed)
                k += missed
                deadline += missed * period
                periods = missed + 1
            t0 = perf()
            t_s = k * dt
            if request[0] != request_seen or sup.state != state_seen:  # cycle boundary
                request_seen, state_seen = mailbox.service(k, t_s, sup.state)
            sample = sensor.read()  # read
            t1 = perf()
            ref_m = ref.at(t_s - self.t_enable_s)  # control
            if sup.live:
                ctrl.reference_rate_mps = ref.rate_mps
                u_cmd = ctrl.step(ref_m, sample.position_m, sample.velocity_mps, periods)
            else:
                u_cmd = 0.0
            t2 = perf()
            if inject is not None:
                inject(k)
            flags = 0
            if stop.count != signals_seen:  # an operator stop counts before this cycle's check
                signals_seen = self._on_signal(k, t_s, signals_seen)
                flags = FLAG_STOP_REQUESTED
            u_out = sup.check(k, t_s, sample, u_cmd)  # safety
            t3 = perf()
            live = sup.live and not sup.hold_valve
            if live and not valve.write(u_out):  # write
                sup.valve_failed(k, t_s, valve.fault)
                flags |= FLAG_WRITE_FAILED
            u_applied = u_out if live else 0.0
            ctrl.u_applied_v = u_applied  # the observer's known input is what the valve got
            t4 = perf()
            if k == sup.enable_cycle:
                self._on_enable(t_s, sample.position_m)
            tet_us = (t4 - t0) * 1e-3 + record_us
            flags |= timing.close(k, t_s, deadline, clock.now_ns(), tet_us, wake_us)
            record(t_s, k, ref_m, sample.position_m, sample.position_m - ref_m, u_cmd, u_out,
                   u_applied, ctrl.s, ctrl.velocity_est_mps, ctrl.rho_hat, (t1 - t0) * 1e-3,
                   (t2 - t1) * 1e-3, (t3 - t2) * 1e-3, (t4 - t3) * 1e-3, record_us, tet_us,
                   wake_us, sample.age_ns * 1e-3, sample.status, sup.state, flags,
                   timing.overruns, timing.skipped)  # record
            record_us = (perf() - t4) * 1e-3
            k += 1
        mailbox.settle(k, k * dt)  # a change in hand is audited before the recording closes
        self.stats.wall_s = time.perf_counter() - wall0
        self.periods_elapsed = k
        return self.stats

    def _on_enable(self, t_s: float, position_m: float) -> None:
        self.t_enable_s = t_s
        self.reference.base_m = position_m if self.relative_reference else 0.0
        self.controller.reset()

    def _on_signal(self, k: int, t_s: float, seen: int) -> int:
        count = self.stop.count
        if count - self.stop_baseline >= 2:  # a second stop (even in the same cycle): safe now
            self.supervisor.stop_now(k, t_s)
        else:
            self.supervisor.request_stop()
        return count
