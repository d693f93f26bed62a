"""The open-loop identification test as a law: its durations are periods, skipped ones too."""

from __future__ import annotations

import math

import pytest

from ehss_rt.control.open_loop import COAST, EXCITE, REST, OpenLoopTest


def _law() -> OpenLoopTest:
    # settle 10, rest 20, coast 10 periods at 1 ms; a profile whose sample j is j volts
    return OpenLoopTest([float(j) for j in range(100)], 0.1, 1e-3, stop_lo_m=0.0,
                        stop_hi_m=0.3, settle_s=0.01, rest_s=0.02, coast_s=0.01,
                        lookahead_s=0.0)


def test_a_gap_counts_its_periods_in_every_phase() -> None:
    law = _law()
    law.step(0.0, 0.1)
    law.step(0.0, 0.1, math.nan, 9)  # settled for 10 periods: rest
    assert law.phase == REST
    law.step(0.0, 0.1, math.nan, 19)
    assert law.phase == REST
    assert law.step(0.0, 0.1) == 0.0 and law.phase == EXCITE  # 20 periods of rest
    assert law.step(0.0, 0.1) == 1.0
    # after a stall the profile plays the sample for the time it is now
    assert law.step(0.0, 0.1, math.nan, 5) == 6.0
    assert law.step(0.0, 0.1, math.nan, 94) == 0.0 and law.phase == COAST  # past its end


def test_the_velocity_divides_by_the_periods_its_window_spans() -> None:
    law = _law()
    slope, x, k = 0.02, 0.1, 0
    for _ in range(law.window + 2):
        periods = 7 if k == 10 else 1
        k += periods
        law.step(0.0, x + slope * k * 1e-3, math.nan, periods)
    assert law.velocity_est_mps == pytest.approx(slope, rel=1e-9)
