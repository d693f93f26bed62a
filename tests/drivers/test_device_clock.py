"""Stamps on the device's own clock (drivers/device_clock.py), case by case from its docstring.

Period P = 1 ms, resync window R = 2 ms. The expected stamps are worked out by hand from the
rules: the stamp is the previous one plus the counted periods, pulled 1/64 of the way toward
the sighting (a right shift by 6 in integer ns); never later than the sighting, never earlier
than the earliest bound; an 8-bit counter's wrap resolved toward the oldest consistent time.
"""

from __future__ import annotations

from ehss_rt.drivers.device_clock import DeviceClock
from hypothesis import given
from hypothesis import strategies as st

P = 1_000_000
R = 2_000_000
L = 5_000_000_000  # the previous stamp


def clock_at(last_ns: int = L) -> DeviceClock:
    c = DeviceClock(P, R)
    assert c.stamp(last_ns, 1) == last_ns  # the first value: stamped when seen
    return c


def test_the_first_value_is_stamped_at_its_earliest_bound_or_when_seen():
    assert DeviceClock(P, R).stamp(L, 1) == L
    assert DeviceClock(P, R).stamp(L, 1, 0, L - 300) == L - 300
    assert DeviceClock(P, R).stamp(L, 1, 0, L + 300) == L  # a bound after the sighting: seen


def test_a_value_late_by_a_little_is_pulled_a_64th_toward_the_sighting():
    c = clock_at()
    assert c.stamp(L + P + 640, 1) == L + P + 10  # 640 ns late: 10 ns of it
    assert c.last_ns == L + P + 10
    assert c.stamp(L + P + 10 + 3 * P, 3) == L + P + 10 + 3 * P  # exactly on time


def test_a_sighting_beyond_the_resync_window_starts_over_from_it():
    c = clock_at()
    assert c.stamp(L + P + R, 1) == L + P + (R >> 6)  # at the window: still followed
    c = clock_at()
    assert c.stamp(L + P + R + 1, 1) == L + P + R + 1  # beyond it: lost track


def test_with_an_earliest_bound_a_late_sighting_is_followed_not_restarted():
    c = clock_at()
    seen = L + P + 5 * R
    assert c.stamp(seen, 1, 0, L + P // 2) == L + P + ((5 * R) >> 6)


def test_a_counter_ahead_of_the_sighting_gives_one_period_after_the_last():
    c = clock_at()
    assert c.stamp(L + 3 * P // 2, 3) == L + P  # 3 periods counted in 1.5: the minimum step
    c = clock_at()
    assert c.stamp(L + P // 2, 3) == L + P // 2  # but never after the sighting
    c = clock_at()
    assert c.stamp(L + 3 * P // 2, 3, 0, L + 1_200_000) == L + 1_200_000  # nor before earliest


def test_frames_lost_unseen_move_the_stamp_to_the_earliest_bound():
    c = clock_at()
    earliest = L + 10 * P  # drained empty at L + 10 P: this value was sent after that
    seen = earliest + 640
    assert c.stamp(seen, 1, 0, earliest) == earliest + 10


def test_a_wrapped_counter_with_a_bound_takes_the_fewest_turns_reaching_it():
    """Counter says 2 periods; the bound says at least 300 P + 5 ns have passed. One turn of
    256 gives 258 P (short of the bound), two give 514 P: the oldest stamp consistent with
    both."""
    c = clock_at()
    earliest = L + 300 * P + 5
    assert c.stamp(L + 600 * P, 2, 256, earliest) == L + 514 * P + ((86 * P) >> 6)
    c = clock_at()
    # The sighting comes before 514 P: no number of turns fits both bounds, the oldest allowed.
    assert c.stamp(L + 400 * P, 2, 256, earliest) == earliest
    c = clock_at()
    # Exactly one turn reaches the bound: 258 P >= 258 P.
    assert c.stamp(L + 260 * P, 2, 256, L + 258 * P) == L + 258 * P + ((2 * P) >> 6)


def test_a_wrapped_counter_without_a_bound_is_unwrapped_from_the_elapsed_time():
    c = clock_at()
    # 258 P + 100 ns seen, counter says 2 (mod 256): one turn; 100 ns late, pulled 1 ns.
    assert c.stamp(L + 258 * P + 100, 2, 256) == L + 258 * P + 1
    c = clock_at()
    # 128 P elapsed is half a turn, not more: no unwrap; the counter (130) is then ahead of
    # the sighting, so one period after the last.
    assert c.stamp(L + 128 * P, 130, 256) == L + P
    c = clock_at()
    assert c.stamp(L + 2 * P + 64, 2, 256) == L + 2 * P + 1  # well inside a turn


def test_reset_forgets_the_previous_stamp():
    c = clock_at()
    c.reset()
    assert c.last_ns == 0
    assert c.stamp(L + 50 * P, 1) == L + 50 * P  # a first value again: no resync arithmetic


@given(gaps=st.lists(st.tuples(st.integers(0, 40 * P), st.integers(1, 255),
                               st.integers(0, 40 * P)), min_size=1, max_size=30),
       wrap=st.sampled_from([0, 256]))
def test_a_stamp_is_never_after_the_sighting_nor_before_the_earliest_bound(gaps, wrap):
    c = DeviceClock(P, R)
    seen = L
    for gap_ns, periods, drained_ns in gaps:
        earliest = max(1, seen - drained_ns) if drained_ns else 0
        seen += gap_ns
        stamp = c.stamp(seen, periods, wrap, earliest)
        assert stamp <= seen
        assert stamp >= min(earliest, seen)


def test_an_earliest_bound_after_the_sighting_is_clamped_to_it():
    """A value cannot be taken after it was seen: the bound becomes the sighting, so the
    value is dated when seen (not followed from the previous stamp)."""
    c = clock_at()
    seen = L + P + 640
    assert c.stamp(seen, 1, 0, seen + 100) == seen


def test_a_wrap_is_counted_from_the_periods_the_counter_does_not_show():
    # Counter says 200 periods, 456 P have passed: one turn (456 = 256 + 200), on time.
    c = clock_at()
    assert c.stamp(L + 456 * P, 200, 256) == L + 456 * P
