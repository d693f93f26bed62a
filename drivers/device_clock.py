"""Sample time stamps on the device's own clock, for periodic sensors read without a request.

A driver that drains a serial port or a CAN queue learns *when it saw* a value, which is only
an upper bound on when the device took it: the kernel hands received bytes on from a worker
thread, python-can's notifier thread parses them when it gets the GIL, so after a busy moment
old values arrive late and in bursts. Stamped when seen, an old value and the next fresh one
look microseconds apart, and the loop -- which takes speed over the samples' own stamps --
sees a spike that was never there; worse, a backlog read after a stall looks fresh.

A periodic device converts on its own clock: the time between two of its values is the
number of its periods between them (from a sequence counter, or by counting frames). So the
stamp follows that, is never later than the sighting, and is pulled 1/64 of the way toward the
sighting each time so that a device clock a little slower than nominal does not make the
stamps drift early.

Where the driver also knows the *earliest* time a value can have been taken (a serial port
drained empty at the previous cycle, or a CAN receive thread's last empty read: whatever
arrives now was sent after that), the pull
toward the sighting is made only while that bound lies within ``pull_within_ns`` of the
sighting (the driver's stale limit): a value seen long after the bound -- a backlog drained
after a stall, over one cycle or several -- may be as old as the bound, and a sighting says
nothing about it, so it is dated by counting alone, never pulled fresh. And an 8-bit
counter's wrap is resolved toward the oldest time that is consistent with both bounds, never
toward the sighting: a value whose age cannot be known is dated as old as it may be, so a
backlog is never reported fresh. Without that bound (before the bus was first seen empty) a
sighting far later than predicted starts the estimate over from it.

The same two bounds catch a device that converts faster than its configured period (a board
streaming at 2 kHz read as 1 kHz): counted from the first bounded value on, the periods that
lie between two values can take no less time than ``RATE_TOLERANCE`` short of nominal, and
no more time than passed between the first one's earliest bound and the latest one's
sighting. More periods than that is ``too_fast`` (latched until ``reset``): such a device's
values cannot be dated by counting (each frame of a drained batch would advance one period
from one sighting and look fresh), so the drivers report it as a fault.
"""

from __future__ import annotations

# A device's own period may be this much shorter than nominal (an RC oscillator's 1-2 %, with
# margin), plus this many periods of jitter in when it sends, before it counts as too fast.
RATE_TOLERANCE = 0.03
JITTER_PERIODS = 2


class DeviceClock:
    __slots__ = ("period_ns", "resync_ns", "pull_within_ns", "last_ns", "anchor_ns",
                 "counted", "too_fast", "_min_period_ns", "_jitter_ns")

    def __init__(self, period_ns: int, resync_ns: int, pull_within_ns: int | None = None
                 ) -> None:
        self.period_ns = period_ns
        self.resync_ns = resync_ns
        # the drivers give their stale limit; without one a bounded stamp is always pulled
        self.pull_within_ns = (1 << 62) if pull_within_ns is None else pull_within_ns
        self._min_period_ns = int(period_ns * (1.0 - RATE_TOLERANCE))
        self._jitter_ns = JITTER_PERIODS * period_ns
        self.too_fast = False
        self.restart()

    def reset(self) -> None:
        """A new start: no previous value, no rate finding."""
        self.too_fast = False
        self.restart()

    def restart(self) -> None:
        """The values stopped for a known reason (nobody asked): count from the next one;
        a rate finding stands."""
        self.last_ns = 0
        self.anchor_ns = 0  # the earliest bound of the first value counted from (0: none)
        self.counted = 0  # device periods since that value, as few as the counter allows

    def stamp(self, seen_ns: int, periods: int, wrap: int = 0, earliest_ns: int = 0) -> int:
        """The stamp of a value seen at ``seen_ns``, ``periods`` device periods after the
        previous one; ``wrap`` is the modulus of a sequence counter (0: ``periods`` is exact);
        ``earliest_ns`` the earliest time the value can have been taken (0: unknown)."""
        if earliest_ns > seen_ns:
            earliest_ns = seen_ns
        if earliest_ns:
            if not self.anchor_ns:
                self.anchor_ns = earliest_ns
            elif periods > 0:
                self.counted += periods
                if self.counted * self._min_period_ns > \
                        seen_ns - self.anchor_ns + self._jitter_ns:
                    self.too_fast = True
        last = self.last_ns
        stamp = earliest_ns or seen_ns
        if last and periods > 0:
            period = self.period_ns
            predicted = last + periods * period
            stepped = False
            if earliest_ns:
                if predicted < earliest_ns:
                    stepped = True
                    if wrap:
                        # the counter wrapped an unknown number of times: the fewest turns
                        # reaching the earliest possible time give the oldest consistent stamp
                        turn = wrap * period
                        predicted += -((predicted - earliest_ns) // turn) * turn
                    else:
                        predicted = earliest_ns  # frames were lost unseen: the bound holds
            elif wrap:
                elapsed = seen_ns - last
                if elapsed > (wrap // 2) * period:
                    turns = round((elapsed / period - periods) / wrap)  # the counter wrapped
                    if turns > 0:
                        predicted += wrap * turns * period
            if predicted <= seen_ns:
                if earliest_ns:
                    # pulled toward the sighting only while the bound is close to it
                    stamp = predicted + ((seen_ns - predicted) >> 6) \
                        if seen_ns - earliest_ns <= self.pull_within_ns else predicted
                elif seen_ns - predicted <= self.resync_ns:
                    stamp = predicted + ((seen_ns - predicted) >> 6)
                else:
                    stamp = seen_ns  # lost track (no lower bound): start over at the sighting
            elif stepped:
                # no time between the bounds fits the counter: the oldest the bounds allow
                # (later than the previous stamp, since the fewest turns fell short of it)
                stamp = earliest_ns
            else:
                # the counter says later than seen: the device clock runs a little fast, or
                # the previous value was held upstream and dated too late. At least one
                # period after the previous stamp (the speed taken over stamps stays sane:
                # no two values microseconds apart), within the bounds, never after seen.
                stamp = min(seen_ns, max(earliest_ns, last + period))
        self.last_ns = stamp
        return stamp
