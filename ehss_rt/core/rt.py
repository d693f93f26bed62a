"""Real-time process setup (best effort) and the two loop clocks.

The steps: hold /dev/cpu_dma_latency at 0 (no deep C-states while the run lasts), SCHED_FIFO,
CPU affinity, mlockall, gc freeze. Each step reports whether it was obtained, and why not: on
a lab PC without an RT kernel or without CAP_SYS_NICE / root the loop still runs, and the
recording header says what it ran with. :func:`restore` undoes every step.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
import re
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

EINTR = errno.EINTR
CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT = 1
MCL_FUTURE = 2
# Writing a 32-bit 0 here asks the kernel's PM QoS to keep every CPU out of deep C-states
# (no exit latency on a wake-up) for as long as the file stays open; closing it releases the
# request. cyclictest and LinuxCNC's latency test do the same.
CPU_DMA_LATENCY_PATH = "/dev/cpu_dma_latency"

REALTIME_PATH = "/sys/kernel/realtime"  # "1" on a PREEMPT_RT kernel
VERSION_PATH = "/proc/version"  # "... SMP PREEMPT_DYNAMIC ..." names the preemption model


def _read_text(path: str) -> str | None:
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read().strip()
    except OSError:
        return None


def preemption_model(read: Callable[[str], str | None] = _read_text) -> str:
    """The kernel's preemption model: PREEMPT_RT, PREEMPT_DYNAMIC, PREEMPT, "none
    (voluntary)", or "unknown"; ``read(path)`` gives a kernel file's text (None: absent)."""
    version = read(VERSION_PATH) or ""
    if read(REALTIME_PATH) == "1" or "PREEMPT_RT" in version:
        return "PREEMPT_RT"
    for model in ("PREEMPT_DYNAMIC", "PREEMPT"):
        if re.search(rf"\b{model}\b", version):
            return model
    return "none (voluntary)" if version else "unknown"


_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_clock_nanosleep = _libc.clock_nanosleep
_clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
_clock_nanosleep.restype = ctypes.c_int


@dataclass
class RtStatus:
    """What the real-time setup obtained: step name -> "ok" or the reason it was not."""

    steps: dict[str, str] = field(default_factory=dict)
    _saved: dict[str, Any] = field(default_factory=dict, repr=False)

    def as_dict(self) -> dict[str, str]:
        return dict(self.steps)


def setup(priority: int, cpu: int, lock_memory: bool, gc_freeze: bool,
          dma_latency: bool = False) -> RtStatus:
    status = RtStatus()
    # Not a step: what the kernel offers, in every run's header beside what was obtained.
    status.steps["kernel_preemption"] = preemption_model()
    if dma_latency:
        try:
            fd = os.open(CPU_DMA_LATENCY_PATH, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            status.steps["cpu_dma_latency"] = f"not obtained: {exc.strerror or exc}"
        else:
            try:
                os.write(fd, struct.pack("=i", 0))
            except OSError as exc:
                os.close(fd)
                status.steps["cpu_dma_latency"] = f"not obtained: {exc.strerror or exc}"
            else:
                status._saved["dma_fd"] = fd  # held open for the run: closing releases it
                status.steps["cpu_dma_latency"] = "ok (0 us, held)"
    else:
        status.steps["cpu_dma_latency"] = "not requested"
    if priority > 0:
        try:
            status._saved["policy"] = (os.sched_getscheduler(0), os.sched_getparam(0))
            # Reset on fork: a side process is never born real-time (core.sidecar).
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                                  os.sched_param(priority))
            status.steps["sched_fifo"] = f"ok (priority {priority})"
        except (OSError, AttributeError) as exc:
            status.steps["sched_fifo"] = f"not obtained: {exc}"
    else:
        status.steps["sched_fifo"] = "not requested"
    if cpu >= 0:
        try:
            status._saved["affinity"] = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            status.steps["affinity"] = f"ok (cpu {cpu})"
        except (OSError, AttributeError) as exc:
            status.steps["affinity"] = f"not obtained: {exc}"
    else:
        status.steps["affinity"] = "not requested"
    if lock_memory:
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            status._saved["mlockall"] = True
            status.steps["mlockall"] = "ok"
        else:
            status.steps["mlockall"] = f"not obtained: {os.strerror(ctypes.get_errno())}"
    else:
        status.steps["mlockall"] = "not requested"
    if gc_freeze:
        gc.collect()
        gc.freeze()
        status._saved["gc"] = gc.isenabled()
        gc.disable()
        status.steps["gc"] = "ok (frozen, disabled)"
    else:
        status.steps["gc"] = "not requested"
    return status


def restore(status: RtStatus) -> None:
    saved = status._saved
    if "gc" in saved:
        gc.unfreeze()
        if saved.pop("gc"):
            gc.enable()
    if saved.pop("mlockall", False):
        _libc.munlockall()
    if "affinity" in saved:
        try:
            os.sched_setaffinity(0, saved.pop("affinity"))
        except OSError:
            pass
    if "policy" in saved:
        policy, param = saved.pop("policy")
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError:
            pass
    if "dma_fd" in saved:
        os.close(saved.pop("dma_fd"))


class RealClock:
    """Absolute deadlines on CLOCK_MONOTONIC: clock_nanosleep(TIMER_ABSTIME) to ``spin_ns``
    before the deadline, then a spin on the clock, since the kernel's wake-up jitter on a
    non-RT kernel is tens of microseconds."""

    virtual = False

    def __init__(self, spin_ns: int) -> None:
        self.spin_ns = spin_ns
        # Wake-ups that came at or after their deadline (the sleep overshot into it, or the
        # cycle began late): the spin had nothing left to absorb there.
        self.past_deadline = 0
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)

    @staticmethod
    def now_ns() -> int:
        return time.monotonic_ns()

    def wait_until(self, deadline_ns: int) -> int:
        """Sleep until ``deadline_ns``; return the wake-up time."""
        sleep_to = deadline_ns - self.spin_ns
        if sleep_to > time.monotonic_ns():
            ts = self._ts
            ts.tv_sec = sleep_to // 1_000_000_000
            ts.tv_nsec = sleep_to % 1_000_000_000
            # An absolute deadline makes a restart after EINTR (a signal) exact; without it
            # the loop would spin at SCHED_FIFO for the rest of the period.
            while _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ts_ref, None) == EINTR:
                pass
        now = time.monotonic_ns()
        if now >= deadline_ns:
            self.past_deadline += 1
        while now < deadline_ns:
            now = time.monotonic_ns()
        return now


class VirtualClock:
    """No sleeping: every deadline is met the moment it is asked for, so a run is
    deterministic and as fast as the CPU allows, on the same loop code as real time."""

    virtual = True

    def __init__(self) -> None:
        self._now_ns = 0

    def now_ns(self) -> int:
        return self._now_ns

    def wait_until(self, deadline_ns: int) -> int:
        if deadline_ns > self._now_ns:
            self._now_ns = deadline_ns
        return self._now_ns
