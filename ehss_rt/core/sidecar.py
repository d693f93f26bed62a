"""The one way a side process is started: the recorder's writer, the console server, the
status line and a HIL plant server all come from :func:`start`.

One policy, applied by the parent to the child's pid (so it is the same for every child and
can be read back from /proc, whatever the child does later):

- scheduling: never real-time. A child inherits SCHED_FIFO/RR from a real-time loop; it is
  put back to SCHED_OTHER (priority 0), so the loop always preempts it and it still competes
  fairly with background work. Any other class (OTHER, BATCH, IDLE) is kept as inherited.
  :func:`ehss_rt.core.rt.setup` also sets SCHED_RESET_ON_FORK with FIFO, so even the few
  instructions between fork and this call never run real-time.
- CPUs: never the loop's. When the loop is pinned to a CPU, the child gets every CPU the
  process may use but that one (and, when the loop has already pinned itself, every online
  CPU that is not isolated); when there is no such CPU, or the loop is not pinned, the child
  keeps the inherited mask.
- environment: the parent's, without the secrets in :data:`SECRET_ENV` unless the caller
  names them in ``keep_env``; a checkout that is not installed gets itself on PYTHONPATH so
  that ``python -m ehss_rt...`` finds it.

A child may still raise its own priority for a role of its own (a HIL plant server stands in
for an I/O module, see :mod:`ehss_rt.hil.modbus_server`); the starting policy is this one.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

CONSOLE_TOKEN_ENV = "EHSS_RT_CONSOLE_TOKEN"
# Variables no child sees unless it asks for them by name (a secret in the environment of a
# process can be read from /proc/PID/environ by the same user).
SECRET_ENV: tuple[str, ...] = (CONSOLE_TOKEN_ENV,)
ISOLATED_CPUS_PATH = "/sys/devices/system/cpu/isolated"
_REALTIME_POLICIES = (os.SCHED_FIFO, os.SCHED_RR)
_CHECKOUT_ROOT = Path(__file__).resolve().parent.parent.parent


def parse_cpulist(text: str) -> set[int]:
    """A kernel CPU list ("0-2,5") as a set."""
    cpus: set[int] = set()
    for part in text.strip().split(","):
        if part:
            lo, _, hi = part.partition("-")
            cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def _isolated_cpus() -> set[int]:
    try:
        with open(ISOLATED_CPUS_PATH) as f:
            return parse_cpulist(f.read())
    except (OSError, ValueError):
        return set()


def loop_cpu_of_this_process() -> int:
    """The CPU this process is pinned to, if it is pinned to exactly one of several (the
    loop, once :func:`ehss_rt.core.rt.setup` has run); -1 otherwise."""
    mine = os.sched_getaffinity(0)
    if len(mine) == 1 and (os.cpu_count() or 1) > 1:
        return next(iter(mine))
    return -1


def side_cpus(loop_cpu: int) -> set[int] | None:
    """The CPUs a side process runs on when the loop is pinned to ``loop_cpu``; None when
    there is no such set (the loop is not pinned, or there is no other CPU)."""
    if loop_cpu < 0:
        return None
    try:
        mine = set(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        return None
    if not mine - {loop_cpu}:  # the loop has pinned itself already: every other online CPU
        mine = set(range(os.cpu_count() or 1)) - _isolated_cpus()
    return (mine - {loop_cpu}) or None


def child_env(keep_env: Sequence[str] = ()) -> dict[str, str]:
    """The environment of a side process: this one's, without the secrets not asked for."""
    env = dict(os.environ)
    for name in SECRET_ENV:
        if name not in keep_env:
            env.pop(name, None)
    if not {"site-packages", "dist-packages"}.intersection(_CHECKOUT_ROOT.parts):
        # A checkout that may not be installed: make -m find it. Never for an installed
        # package: PYTHONPATH goes before the stdlib, and site-packages there could shadow
        # stdlib modules with old backports.
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(_CHECKOUT_ROOT), env.get("PYTHONPATH")) if p)
    return env


def apply_policy(pid: int, loop_cpu: int) -> None:
    """Put process ``pid`` under the side-process policy (see the module's doc). A step the
    system refuses (a cpuset, a child already gone) is skipped: staying put is still safe."""
    try:
        if os.sched_getscheduler(pid) & ~os.SCHED_RESET_ON_FORK in _REALTIME_POLICIES:
            os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    cpus = side_cpus(loop_cpu)
    if cpus is not None:
        try:
            os.sched_setaffinity(pid, cpus)
        except OSError:
            pass


def start(argv: Sequence[str], *, loop_cpu: int | None = None, keep_env: Sequence[str] = (),
          **popen: Any) -> subprocess.Popen[Any]:
    """Start a side process under the one policy. ``loop_cpu``: the loop's CPU (-1: not
    pinned); None when the caller is the loop process itself, already set up (then the CPU
    it is pinned to). ``keep_env``: secrets from :data:`SECRET_ENV` the child needs.
    ``popen``: the rest of :class:`subprocess.Popen`'s arguments (pipes, session)."""
    if "env" in popen:
        raise TypeError("sidecar.start builds the environment itself (see keep_env)")
    cpu = loop_cpu_of_this_process() if loop_cpu is None else loop_cpu
    proc = subprocess.Popen(list(argv), env=child_env(keep_env), **popen)
    apply_policy(proc.pid, cpu)
    return proc
