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
drained empty at the previous cycle: whatever arrives now was sent after that), an 8-bit
counter's wrap is resolved toward the oldest time that is consistent with both bounds, never
toward the sighting: a value whose age cannot be known is dated as old as it may be, so a
backlog is never reported fresh. Without that bound (CAN through a notifier thread) a sighting
far later than predicted starts the estimate over from it.
"""

from __future__ import annotations


class DeviceClock:
    __slots__ = ("period_ns", "resync_ns", "last_ns")

    def __init__(self, period_ns: int, resync_ns: int) -> None:
        self.period_ns = period_ns
        self.resync_ns = resync_ns
        self.last_ns = 0

    def reset(self) -> None:
        self.last_ns = 0

    def stamp(self, seen_ns: int, periods: int, wrap: int = 0, earliest_ns: int = 0) -> int:
        """The stamp of a value seen at ``seen_ns``, ``periods`` device periods after the
        previous one; ``wrap`` is the modulus of a sequence counter (0: ``periods`` is exact);
        ``earliest_ns`` the earliest time the value can have been taken (0: unknown)."""
        if earliest_ns > seen_ns:
            earliest_ns = seen_ns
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
                if earliest_ns or seen_ns - predicted <= self.resync_ns:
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
