"""One rule for how old a position may be: OK, then STALE, then FAULT, by the sample's age.

Every periodic sensor (serial ADC, CAN transmitter) ends ``read()`` the same way once its own
checks (port, heartbeat, converter) have passed: the age of the newest value decides. Kept in
one place so the two drivers cannot drift apart in what "stale" means.
"""

from __future__ import annotations

from ehss_rt.drivers.base import FAULT, OK, STALE, PositionSample


class AgeLimits:
    """STALE beyond ``stale_after_ms``, FAULT beyond ``fault_after_ms`` (or with no value at
    all that long after the driver started waiting). Reasons are built once: a stale run
    allocates nothing per cycle."""

    __slots__ = ("stale_ns", "fault_ns", "r_stale", "r_fault", "r_none")

    def __init__(self, stale_after_ms: float, fault_after_ms: float, what: str) -> None:
        # round, not int: 1.001 ms * 1e6 is 1000999.9999999999 in binary floating point,
        # and truncating it would make the limit 1 ns short of what was configured.
        self.stale_ns = round(stale_after_ms * 1e6)
        self.fault_ns = round(fault_after_ms * 1e6)
        self.r_stale = f"newest {what} older than {stale_after_ms} ms"
        self.r_fault = f"no {what} for {fault_after_ms} ms"
        self.r_none = f"no {what} yet"

    def classify(self, sample: PositionSample, now_ns: int, waiting_since_ns: int,
                 r_fault: str | None = None, r_stale: str | None = None) -> None:
        """Set ``sample.age_ns``, ``status`` and ``reason`` from its stamp at ``now_ns``.

        ``waiting_since_ns``: when the driver started to wait for a first value (0: not yet
        started, never a fault). ``r_fault`` / ``r_stale`` replace the default reasons when
        the driver knows why no fresh value came (a short PDO, a timed-out poll).
        """
        stamp = sample.stamp_ns
        if not stamp:
            sample.age_ns = 0
            if waiting_since_ns and now_ns - waiting_since_ns > self.fault_ns:
                sample.status = FAULT
                sample.reason = r_fault or self.r_fault
            else:
                sample.status = STALE
                sample.reason = r_stale or self.r_none
            return
        age = now_ns - stamp
        sample.age_ns = age
        if age > self.fault_ns:
            sample.status = FAULT
            sample.reason = r_fault or self.r_fault
        elif age > self.stale_ns:
            sample.status = STALE
            sample.reason = r_stale or self.r_stale
        else:
            sample.status = OK
            sample.reason = ""
