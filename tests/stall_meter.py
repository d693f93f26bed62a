"""A stall meter in a process of its own: the evidence a test needs before it may excuse a
timing failure as the machine's and not the code's.

The meter is a separate Python process (standard library only) that asks to wake every
millisecond and notes every wake-up that came late by more than ``MIN_GAP_S``, with its
CLOCK_MONOTONIC times (the clock is system-wide: the test process can compare them with its
own), and samples the host's steal time from /proc/stat every ``STEAL_EVERY_S``. Nothing
the process under test does (a driver holding the GIL, a loop spinning, a fault's own
timeouts) can make this process late, except by taking the whole machine, which is the
stall the test wants to know about. Run directly, this file is that process.

    with StallMeter() as meter:
        ...  # the run under test
        meter.longest_between(t0_s, t1_s)  # while it runs: its longest late wake-up [s]
    meter.stall_in(t0_s, t1_s, at_least_s=STALL_S)  # a description, or None: no stall
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from dataclasses import dataclass, field

TICK_S = 0.001
MIN_GAP_S = 0.002  # lateness noted (smaller ones are ordinary scheduling on a loaded VM)
STEAL_EVERY_S = 0.1
# The least stall that excuses a timing failure of a HIL run: the shortest check a stall of
# the machine can trip by itself, the staleness check, 5 periods at 1 kHz
# (config/hil-*.toml: safety.stale_cycles = 5, loop.rate_hz = 1000). A separate process that
# was not scheduled for this long is evidence that the loop may not have been either.
STALL_S = 5e-3


def _steal_s() -> float:
    """The host's steal time so far, all CPUs together (/proc/stat's 8th column, in ticks)."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):  # not Linux, or no steal column: none measured
        return 0.0


def _late_within(gaps: list[tuple[float, float]], t0_s: float, t1_s: float) -> float:
    """The longest lateness of the wake-ups in ``gaps`` that overlap [t0_s, t1_s]."""
    return max([b - a - TICK_S for a, b in gaps if b >= t0_s and a <= t1_s], default=0.0)


def _meter() -> None:
    """The meter process: wake every TICK_S; a line "T0 T1" on stdin is answered with the
    longest lateness overlapping that window (its gaps noted before the line is read), a
    line "stop" with everything seen, as one JSON line, and the end."""
    gaps: list[tuple[float, float]] = []
    steal: list[tuple[float, float, float]] = []
    longest_s = 0.0
    last = t_steal = time.monotonic()
    steal_last = _steal_s()
    pending = b""
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    while True:
        ready, _, _ = select.select([0], [], [], TICK_S)
        now = time.monotonic()
        late_s = now - last - TICK_S
        if late_s > MIN_GAP_S:
            gaps.append((last, now))
        longest_s = max(longest_s, late_s)
        last = now
        stop = False
        if ready:
            chunk = os.read(0, 4096)
            stop = not chunk
            pending += chunk
            while b"\n" in pending:
                line, _, pending = pending.partition(b"\n")
                if line == b"stop":
                    stop = True
                    break
                t0_s, t1_s = map(float, line.split())
                sys.stdout.write(f"{_late_within(gaps, t0_s, t1_s)!r}\n")
                sys.stdout.flush()
        if now - t_steal >= STEAL_EVERY_S or stop:
            s = _steal_s()
            if s > steal_last:
                steal.append((t_steal, now, s - steal_last))
            steal_last, t_steal = s, now
        if stop:
            break
    sys.stdout.write(json.dumps({"gaps": gaps, "steal": steal, "longest_s": longest_s}) + "\n")
    sys.stdout.flush()


class StallRetry(UserWarning):
    """A test ran something again on a stall the meter measured (shown by pytest -ra even
    when the test then passes)."""


@dataclass
class StallMeter:
    """Starts the meter process on entry (returns once it runs), collects on exit; asked
    while it runs with longest_between()."""

    longest_s: float = 0.0
    gaps: list[tuple[float, float]] = field(default_factory=list)  # (from, to), monotonic s
    steal: list[tuple[float, float, float]] = field(default_factory=list)  # (from, to, s)
    _proc: subprocess.Popen[str] | None = None

    def __enter__(self) -> StallMeter:
        # -I: isolated (no site, no PYTHONPATH): the meter imports nothing of the project's
        self._proc = subprocess.Popen([sys.executable, "-I", os.path.abspath(__file__)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self._proc.stdout is not None
        if self._proc.stdout.readline() != "ready\n":
            raise RuntimeError("the stall meter did not start")
        return self

    def __exit__(self, *exc: object) -> None:
        proc = self._proc
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        proc.stdin.write("stop\n")
        proc.stdin.flush()
        seen = json.loads(proc.stdout.readline())
        proc.wait(timeout=10)
        self.gaps = [tuple(g) for g in seen["gaps"]]
        self.steal = [tuple(s) for s in seen["steal"]]
        self.longest_s = max(0.0, seen["longest_s"])

    def longest_between(self, t0_s: float, t1_s: float) -> float:
        """While the meter runs: the longest its wake-ups came late between t0_s and t1_s
        (time.monotonic() of this process; the clock is system-wide)."""
        proc = self._proc
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(f"{t0_s!r} {t1_s!r}\n")
        proc.stdin.flush()
        return max(0.0, float(proc.stdout.readline()))

    def stall_in(self, t0_s: float, t1_s: float, at_least_s: float) -> str | None:
        """What the meter measured between t0_s and t1_s (time.monotonic()) that lasted
        ``at_least_s`` or more: its own longest late wake-up, or the host's steal time; None
        when nothing did (then a failure there is the code's)."""
        late_s = _late_within(self.gaps, t0_s, t1_s)
        stolen = sum(s for a, b, s in self.steal if b >= t0_s and a <= t1_s)
        found = []
        if late_s >= at_least_s:
            found.append(f"a separate process woke {late_s * 1e3:.1f} ms late")
        if stolen >= at_least_s:
            found.append(f"the host stole {stolen * 1e3:.0f} ms of CPU")
        return "; ".join(found) or None


if __name__ == "__main__":
    _meter()
