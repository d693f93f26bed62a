"""The age rule: OK up to ``stale_after_ms``, STALE beyond it, FAULT beyond ``fault_after_ms``;
"beyond" is strict, the reasons are the ones built once, and a fresh value clears the reason.

Limits are chosen exact in binary (2.5 ms, 10 ms) so the boundaries in ns are known exactly:
2.5 ms = 2_500_000 ns, 10 ms = 10_000_000 ns (the rule in the module's docstring).
"""

from __future__ import annotations

import pytest
from ehss_rt.drivers.base import FAULT, OK, STALE, PositionSample
from ehss_rt.drivers.sample_age import AgeLimits
from hypothesis import given
from hypothesis import strategies as st

STALE_NS = 2_500_000
FAULT_NS = 10_000_000
STAMP = 7_000_000_000  # any nonzero stamp: 0 means "no value yet"


def limits() -> AgeLimits:
    return AgeLimits(2.5, 10.0, "PDO")


def sample_at(stamp_ns: int) -> PositionSample:
    s = PositionSample()
    s.set(0.1, stamp_ns, OK, "")
    return s


@pytest.mark.parametrize(("age_ns", "status", "reason"), [
    (0, OK, ""),
    (STALE_NS, OK, ""),  # at the stale limit: not beyond it
    (STALE_NS + 1, STALE, "newest PDO older than 2.5 ms"),
    (FAULT_NS, STALE, "newest PDO older than 2.5 ms"),  # at the fault limit: still stale
    (FAULT_NS + 1, FAULT, "no PDO for 10.0 ms"),
])
def test_a_value_is_classified_by_its_age_strictly_beyond_each_limit(age_ns, status, reason):
    s = sample_at(STAMP)
    limits().classify(s, STAMP + age_ns, waiting_since_ns=1)
    assert (s.status, s.reason, s.age_ns) == (status, reason, age_ns)


@given(age_ns=st.integers(0, 3 * FAULT_NS))
def test_the_status_follows_the_age_rule_for_any_age(age_ns: int):
    s = sample_at(STAMP)
    limits().classify(s, STAMP + age_ns, waiting_since_ns=STAMP)
    expected = FAULT if age_ns > FAULT_NS else STALE if age_ns > STALE_NS else OK
    assert s.status == expected and s.age_ns == age_ns


def test_a_driver_that_knows_why_gives_its_own_reasons_only_when_not_ok():
    ages = limits()
    s = sample_at(STAMP)
    ages.classify(s, STAMP + STALE_NS + 1, 1, r_fault="short PDO", r_stale="poll timed out")
    assert (s.status, s.reason) == (STALE, "poll timed out")
    ages.classify(s, STAMP + FAULT_NS + 1, 1, r_fault="short PDO", r_stale="poll timed out")
    assert (s.status, s.reason) == (FAULT, "short PDO")
    ages.classify(s, STAMP + 1, 1, r_fault="short PDO", r_stale="poll timed out")
    assert (s.status, s.reason) == (OK, "")


def test_a_fresh_value_clears_the_stale_reason():
    ages = limits()
    s = sample_at(STAMP)
    ages.classify(s, STAMP + FAULT_NS, 1)
    assert s.status == STALE and s.reason
    s.set(0.1, STAMP + FAULT_NS, OK, "newest PDO older than 2.5 ms")  # stamp moves, reason kept
    ages.classify(s, STAMP + FAULT_NS + 1, 1)
    assert (s.status, s.reason, s.age_ns) == (OK, "", 1)


def test_before_any_value_it_is_stale_until_the_wait_exceeds_the_fault_limit():
    ages = limits()
    s = PositionSample()  # stamp 0: no value yet
    s.age_ns = 123  # left over: no value has no age
    ages.classify(s, 5 * FAULT_NS, waiting_since_ns=0)  # not waiting yet: never a fault
    assert (s.status, s.reason, s.age_ns) == (STALE, "no PDO yet", 0)
    w = 1_000_000
    ages.classify(s, w + FAULT_NS, waiting_since_ns=w)  # exactly the limit: not beyond
    assert (s.status, s.reason) == (STALE, "no PDO yet")
    ages.classify(s, w + FAULT_NS + 1, waiting_since_ns=w)
    assert (s.status, s.reason, s.age_ns) == (FAULT, "no PDO for 10.0 ms", 0)
    ages.classify(s, w + FAULT_NS + 1, w, r_fault="no heartbeat", r_stale="no reply")
    assert (s.status, s.reason) == (FAULT, "no heartbeat")
    ages.classify(s, w + 1, w, r_fault="no heartbeat", r_stale="no reply")
    assert (s.status, s.reason) == (STALE, "no reply")


def test_limits_in_fractional_ms_become_exact_ns():
    ages = AgeLimits(0.5, 1.25, "value")
    assert (ages.stale_ns, ages.fault_ns) == (500_000, 1_250_000)
    assert (ages.r_stale, ages.r_fault, ages.r_none) == (
        "newest value older than 0.5 ms", "no value for 1.25 ms", "no value yet")


def test_the_reasons_are_built_once_not_per_cycle():
    ages = limits()
    s = sample_at(STAMP)
    ages.classify(s, STAMP + STALE_NS + 1, 1)
    first = s.reason
    ages.classify(s, STAMP + STALE_NS + 2, 1)
    assert s.reason is first is ages.r_stale


def test_a_limit_in_ms_is_exactly_that_many_ns():
    """1.001 ms * 1e6 is 1000999.9999999999 in binary floating point: truncated, the limit
    was 1 ns short of the configured one (1 491 of the limits 0.001..99.999 ms were)."""
    from ehss_rt.drivers.sample_age import AgeLimits

    short = [ms for ms in (k / 1000 for k in range(1, 100_000))
             if AgeLimits(ms, ms, "x").stale_ns != int(f"{ms:.3f}".replace(".", "")) * 1000]
    assert short == []
