"""The stall meter (tests/stall_meter.py) sees a stall of its own process, and only then."""

from __future__ import annotations

import os
import signal
import time

from stall_meter import STALL_S, StallMeter


def test_a_stopped_meter_reports_the_stall_and_its_window() -> None:
    with StallMeter() as meter:
        time.sleep(0.05)
        t0 = time.monotonic()
        assert meter._proc is not None
        os.kill(meter._proc.pid, signal.SIGSTOP)  # what a host that stops the VM does
        time.sleep(0.15)
        os.kill(meter._proc.pid, signal.SIGCONT)
        t1 = time.monotonic()
        assert meter.longest_between(t0, t1) >= 0.1
    assert meter.longest_s >= 0.1
    assert "ms late" in (meter.stall_in(t0, t1, at_least_s=STALL_S) or "")
    # a window that ended before the stall began sees nothing of it
    before = [a for a, _ in meter.gaps if a < t0 - 0.01]
    assert meter.stall_in(t0 - 10.0, t0 - 9.0, at_least_s=STALL_S) is None, before


def _hold_the_gil_s(seconds: float) -> None:
    """One C call that keeps the GIL for about ``seconds`` (a driver blocked in a call that
    does not release it): builtin sum over a range, sized from a short trial."""
    t0 = time.perf_counter()
    sum(range(1_000_000))
    n = int(1_000_000 * seconds / max(time.perf_counter() - t0, 1e-6))
    sum(range(n))


def test_this_process_holding_the_gil_is_not_a_stall_of_the_meter() -> None:
    """The excuse an in-process meter thread gave a driver that blocks holding the GIL: the
    thread cannot run, sees a gap and adds it to the bound. The separate meter keeps
    ticking (it would have to be descheduled for the whole half second to see it)."""
    with StallMeter() as meter:
        t0 = time.monotonic()
        _hold_the_gil_s(0.5)
        t1 = time.monotonic()
        assert meter.longest_between(t0, t1) < 0.5 * (t1 - t0), t1 - t0
