"""ehss_rt.drivers.base: the last line of defence. Any Driver subclass, written now or later,
never lets an exception out of read/write/enable/disable/safe/close; each becomes a fault
whose reason names the exception."""

from __future__ import annotations

import math
from typing import Any

import pytest
from ehss_rt.drivers.base import FAULT, GUARDED_METHODS, OK, Driver, PositionSample


class Flaky(Driver):
    """A driver written without any care: every method raises when told to."""

    def __init__(self) -> None:
        self.sample = PositionSample()
        self.fault: str | None = None
        self.raise_in: set[str] = set()
        self.safe_calls = 0
        self.enabled = False

    def open(self) -> None:
        pass

    def _maybe(self, name: str) -> None:
        if name in self.raise_in:
            {"read": lambda: [][0], "write": lambda: {}["volts"],
             "enable": lambda: 1 / 0, "disable": lambda: None.x,  # type: ignore[attr-defined]
             "safe": lambda: int("centre"), "close": lambda: (_ for _ in ()).throw(
                 OSError("link gone"))}[name]()

    def read(self) -> PositionSample:
        self.sample.set(0.1, 1, OK, "")  # half-updated when it raises: must still say FAULT
        self._maybe("read")
        return self.sample

    def write(self, volts: float) -> bool:
        self._maybe("write")
        return True

    def enable(self) -> None:
        self._maybe("enable")
        self.enabled = True

    def disable(self) -> None:
        self._maybe("disable")
        self.enabled = False

    def safe(self) -> bool:
        self.safe_calls += 1
        self.enabled = False
        self._maybe("safe")
        return True

    def close(self) -> None:
        self._maybe("close")


def test_every_public_method_of_a_subclass_is_guarded():
    for name in GUARDED_METHODS:
        assert getattr(Flaky.__dict__[name], "_driver_guard", False), name
        assert Flaky.__dict__[name].__wrapped__.__qualname__ == f"Flaky.{name}"


def test_nothing_raised_means_nothing_changed():
    d = Flaky()
    assert d.read().status == OK and d.write(1.0) is True
    d.enable()
    assert d.enabled and d.fault is None and d.last_exception is None
    assert d.safe() is True and d.safe_confirmed and d.safe_reason is None


def test_read_that_raises_returns_its_own_sample_as_a_fault_with_the_reason():
    d = Flaky()
    d.raise_in = {"read"}
    sample = d.read()
    assert sample is d.sample and sample.status == FAULT
    assert sample.reason.startswith("IndexError: list index out of range (in Flaky.read")
    assert isinstance(d.last_exception, IndexError)
    assert d.last_exception.__traceback__ is not None  # kept for the run's log


def test_a_driver_without_a_sample_still_reports_a_fault():
    class NoSample(Driver):
        def read(self) -> PositionSample:
            raise RuntimeError("no sample attribute at all")

    sample = NoSample().read()
    assert sample.status == FAULT and "RuntimeError: no sample attribute" in sample.reason
    assert math.isnan(sample.position_m)


@pytest.mark.parametrize(("method", "exc_name"), [("write", "KeyError"),
                                                  ("enable", "ZeroDivisionError"),
                                                  ("disable", "AttributeError")])
def test_an_output_call_that_raises_sets_the_fault_and_sends_the_valve_safe(method: str,
                                                                            exc_name: str):
    d = Flaky()
    d.enabled = True
    d.raise_in = {method}
    result = d.write(2.0) if method == "write" else getattr(d, method)()
    assert result is (False if method == "write" else None)
    assert d.fault is not None and d.fault.startswith(f"{exc_name}:"), d.fault
    assert d.safe_calls == 1 and not d.enabled


def test_a_safe_that_raises_is_not_confirmed_and_says_why():
    d = Flaky()
    d.raise_in = {"safe"}
    assert d.safe() is False
    assert d.safe_confirmed is False
    assert d.safe_reason is not None and d.safe_reason.startswith("ValueError:")
    assert d.fault is not None and "safe() not confirmed" in d.fault
    d.raise_in = set()
    assert d.safe() is True and d.safe_confirmed and d.safe_reason is None


def test_a_safe_that_returns_false_keeps_the_drivers_own_reason():
    class Refusing(Flaky):
        def safe(self) -> bool:
            self.safe_reason = "centre write refused: modbus exception 4"
            return False

    d = Refusing()
    assert d.safe() is False and d.safe_reason == "centre write refused: modbus exception 4"
    assert d.fault == "safe() not confirmed: centre write refused: modbus exception 4"
    d.fault = "write failed: x"  # an earlier fault stays first; the refusal is added once
    d.safe()
    d.safe()
    assert d.fault == "write failed: x; safe() not confirmed: centre write refused: " \
        "modbus exception 4"


def test_close_never_raises_and_the_context_manager_ends_cleanly():
    d = Flaky()
    d.raise_in = {"close"}
    with d:
        pass
    assert d.last_exception_reason is not None
    assert d.last_exception_reason.startswith("OSError: link gone (in Flaky.close")


def test_a_subclass_of_a_subclass_is_guarded_and_super_calls_still_work():
    class Later(Flaky):  # a driver added later, overriding and calling up
        def read(self) -> PositionSample:
            sample = super().read()
            if sample.status == OK:
                raise TypeError("bug added later")
            return sample

    d = Later()
    assert "TypeError: bug added later" in d.read().reason
    d.raise_in = {"read"}
    assert "IndexError" in d.read().reason  # the inner guard caught it first


def test_keyboard_interrupt_is_not_swallowed():
    class Interrupted(Driver):
        def read(self) -> Any:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Interrupted().read()


def test_an_exception_that_cannot_even_be_printed_is_still_a_fault():
    class Unprintable(Exception):
        def __str__(self) -> str:
            raise RuntimeError("no")

    class Bad(Driver):
        def read(self) -> PositionSample:
            raise Unprintable

    assert Bad().read().reason == "Unprintable: <unprintable> (in test_an_exception_that_" \
        "cannot_even_be_printed_is_still_a_fault.<locals>.Bad.read)"
