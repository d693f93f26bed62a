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


def test_this_process_busy_is_not_a_stall_of_the_meter() -> None:
    """The test process spinning with the GIL held (the excuse an in-process meter gave a
    driver that blocks) does not make the separate meter late by the 150 ms it spins."""
    with StallMeter() as meter:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.15:
            pass
        t1 = time.monotonic()
        assert meter.longest_between(t0, t1) < 0.15
