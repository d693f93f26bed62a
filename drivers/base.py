"""What every driver shares: the position sample, the status codes, and the last line of
defence.

Drivers are constructed with their resolved config section (a dict validated against the
class's ``OPTIONS``), opened and closed as context managers, and called once per cycle from
the loop. Nothing here raises in the cycle: a failure shows up as a status and a reason.

The guarantee that no exception leaves ``read()``, ``write()``, ``enable()``, ``disable()``,
``safe()`` or ``close()`` is not left to each driver's care: :class:`Driver` wraps each of
those its subclasses define, when the subclass is created (``__init_subclass__``), so every
driver, including one written later, gets the same guard. An exception caught there becomes
a fault whose reason names it ("IndexError: list index out of range (in X.read)"); what the
driver then reports is documented on each ``_*_raised`` method below. The guard costs one
Python call per method call and nothing else while no exception is raised (CPython >= 3.11
try blocks are zero-cost); ``tools/bench_guard.py`` measures it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from types import TracebackType
from typing import Any, ClassVar, Self

OK = 0
STALE = 1
FAULT = 2

# A valve driver whose I/O has an e-stop input reports a pressed e-stop as this fault, so the
# supervisor can tell it from a failed write.
ESTOP_REASON = "external e-stop input"


class PositionSample:
    """The newest position reading. Drivers own one and update it in place (no allocation)."""

    __slots__ = ("position_m", "velocity_mps", "stamp_ns", "age_ns", "status", "reason")

    def __init__(self) -> None:
        self.position_m = float("nan")
        self.velocity_mps = float("nan")  # known only to a simulated plant
        self.stamp_ns = 0  # CLOCK_MONOTONIC time the value was taken (or received)
        self.age_ns = 0  # how old the value was when read() returned it
        self.status = STALE
        self.reason = "no sample yet"

    def set(self, position_m: float, stamp_ns: int, status: int = OK, reason: str = "") -> None:
        self.position_m = position_m
        self.stamp_ns = stamp_ns
        self.status = status
        self.reason = reason

    def fault(self, reason: str) -> None:
        self.status = FAULT
        self.reason = reason


def raised_reason(exc: BaseException, where: str) -> str:
    """The one-line reason for an exception caught by the guard: "TypeName: message (in
    where)"."""
    try:
        text = str(exc).splitlines()[0] if str(exc) else ""
    except Exception:  # noqa: BLE001 - an exception whose __str__ fails must not escape
        text = "<unprintable>"
    return f"{type(exc).__name__}: {text} (in {where})" if text else (
        f"{type(exc).__name__} (in {where})")


# -- the guards ---------------------------------------------------------------------------------
# One small wrapper per signature: no *args packing, so the cost is one Python frame.

def _guard_read(fn: Callable[[Any], PositionSample]) -> Callable[[Any], PositionSample]:
    @functools.wraps(fn)
    def read(self: Any) -> PositionSample:
        try:
            return fn(self)
        except Exception as exc:  # noqa: BLE001 - the last line of defence
            return self._read_raised(exc, fn)
    return read


def _guard_write(fn: Callable[[Any, float], bool]) -> Callable[[Any, float], bool]:
    @functools.wraps(fn)
    def write(self: Any, volts: float) -> bool:
        try:
            return fn(self, volts)
        except Exception as exc:  # noqa: BLE001
            return self._output_raised(exc, fn)
    return write


def _guard_output(fn: Callable[[Any], None]) -> Callable[[Any], None]:
    """enable() and disable()."""
    @functools.wraps(fn)
    def guarded(self: Any) -> None:
        try:
            fn(self)
        except Exception as exc:  # noqa: BLE001
            self._output_raised(exc, fn)
    return guarded


def _guard_safe(fn: Callable[[Any], bool | None]) -> Callable[[Any], bool]:
    @functools.wraps(fn)
    def safe(self: Any) -> bool:
        self.safe_reason = None  # set by the driver when it cannot confirm
        try:
            confirmed = fn(self) is not False  # None: a safe() that cannot fail
        except Exception as exc:  # noqa: BLE001
            self._note_raised(exc, fn)
            confirmed = False
            reason = self.last_exception_reason
        else:
            reason = None if confirmed else (self.safe_reason or getattr(self, "fault", None)
                                             or "no reason given")
        self.safe_confirmed = confirmed
        if not confirmed:
            self.safe_reason = reason
            fault = getattr(self, "fault", None)
            if fault is None:
                self.fault = f"safe() not confirmed: {reason}"
            elif reason not in fault:
                self.fault = f"{fault}; safe() not confirmed: {reason}"
        return confirmed
    return safe


def _guard_close(fn: Callable[[Any], None]) -> Callable[[Any], None]:
    @functools.wraps(fn)
    def close(self: Any) -> None:
        try:
            fn(self)
        except Exception as exc:  # noqa: BLE001
            self._note_raised(exc, fn)
    return close


_GUARDS: dict[str, Callable[[Any], Any]] = {
    "read": _guard_read, "write": _guard_write, "enable": _guard_output,
    "disable": _guard_output, "safe": _guard_safe, "close": _guard_close,
}
GUARDED_METHODS = tuple(_GUARDS)


class Driver:
    """Context-manager plumbing and the exception guard shared by every driver.

    ``with`` opens, leaving closes. ``open()`` may raise (it is not in the cycle); the
    methods in :data:`GUARDED_METHODS` never do. After a guard has caught an exception,
    ``last_exception`` holds it (with its traceback, for the run's log) and
    ``last_exception_reason`` its one-line reason. After every ``safe()``,
    ``safe_confirmed`` says whether it was confirmed and ``safe_reason`` why not.
    """

    OPTIONS: ClassVar[dict[str, Any]] = {}
    # Class-level defaults, so that a driver that never failed answers without having set them.
    last_exception: BaseException | None = None
    last_exception_reason: str | None = None
    safe_confirmed: bool = True
    safe_reason: str | None = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for name, guard in _GUARDS.items():
            fn = cls.__dict__.get(name)
            if callable(fn) and not getattr(fn, "_driver_guard", False):
                wrapped = guard(fn)
                wrapped._driver_guard = True  # type: ignore[attr-defined]
                setattr(cls, name, wrapped)

    def open(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Release what ``open()`` took; nothing by default. Never raises."""

    # -- what the guards do with an exception (off the fast path: they may allocate) ----------

    def _note_raised(self, exc: BaseException, fn: Callable[..., Any]) -> str:
        reason = raised_reason(exc, fn.__qualname__)
        if self.last_exception is None:  # the first one is the cause; keep it for the log
            self.last_exception = exc
        self.last_exception_reason = reason
        return reason

    def _read_raised(self, exc: BaseException, fn: Callable[..., Any]) -> PositionSample:
        """read(): the driver's own sample (or one of the guard's) marked FAULT with the
        reason; the supervisor trips ``sensor_fault``."""
        reason = self._note_raised(exc, fn)
        sample = getattr(self, "sample", None)
        if not isinstance(sample, PositionSample):
            sample = vars(self).setdefault("_guard_sample", PositionSample())
        sample.fault(reason)
        aux = vars(self).get("aux")  # auxiliary channels (ehss_rt.core.daq): none read either
        if aux is not None:
            aux.fail_all(reason)
            aux.finish()
        return sample

    def _output_raised(self, exc: BaseException, fn: Callable[..., Any]) -> bool:
        """write(), enable(), disable(): ``fault`` set to the reason (kept if one is already
        latched), the valve sent safe, False returned (write) -- the supervisor trips
        ``valve_fault``."""
        reason = self._note_raised(exc, fn)
        if getattr(self, "fault", None) is None:
            self.fault = reason
        safe = getattr(self, "safe", None)
        if safe is not None:
            safe()  # guarded: never raises
        return False
