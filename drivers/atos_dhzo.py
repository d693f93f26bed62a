"""Atos DHZO-AE proportional valve: the reference voltage through an analog-output transport.

The DHZO-AE's integral electronics close the spool loop themselves; the controller only sets a
+-10 V (or 0..10 V) reference. With no reference, no enable or no power the springs centre
the spool, so every path that gives up (close, exception, fault) ends in centre-then-disable.

The analog output itself is a *transport* chosen by ``[valve] transport``; each transport is
a small class satisfying :class:`AnalogOutputTransport`, configured by its own sub-table
``[valve.<transport>]`` and imported only when used.
"""

from __future__ import annotations

import importlib
import math
from typing import Any, ClassVar, Protocol, runtime_checkable

from ehss_rt.drivers.base import ESTOP_REASON, Driver, raised_reason

from ehss_rt.schema import ConfigError, Key

TRANSPORTS: dict[str, str] = {
    "modbus": "ehss_rt.drivers.modbus_io:ModbusAnalogOutput",
    "serial": "ehss_rt.drivers.serial_dac:SerialDacOutput",
    "can": "ehss_rt.drivers.can_aout:CanAnalogOutput",
}


@runtime_checkable
class AnalogOutputTransport(Protocol):
    """One analog output (plus optional enable / fault / monitor lines) on some bus.

    Constructed as ``cls(options, cfg)``: ``options`` is the validated ``[valve.<transport>]``
    sub-table (schema ``OPTIONS``), ``cfg`` the whole resolved run config.

    * ``open()`` connects; it may raise (OSError, ConnectionError, ...) -- it is not in the
      cycle. ``close()`` disconnects and never raises; it does NOT write anything (the valve
      driver writes centre and disables first, while the link is still up).
    * The rest is called in the cycle and never raises: on failure it returns False / None
      and sets ``fault`` to a one-line reason; a later success sets ``fault`` back to None
      (the valve driver, not the transport, latches faults).
    * ``write_volts(v)``: the physical reference at the valve terminals, in volts (the valve
      driver has already clamped and mapped it, e.g. 5 V is centre on a unipolar valve).
    * ``set_enable(on)``: drive the valve's enable input; True if done or if not wired.
    * ``read_fault()``: True when the valve's fault output is active, False when it is not,
      None when not wired or unreadable (then ``fault`` says which).
    * ``read_monitor_volts()``: the valve's spool monitor output in volts, None when not wired
      or unreadable.
    * Optional, found with ``getattr``: ``read_estop() -> bool | None``, an external e-stop
      input (True = stop pressed / loop open).
    """

    OPTIONS: ClassVar[dict[str, Any]]
    fault: str | None

    def open(self) -> None: ...
    def close(self) -> None: ...
    def write_volts(self, volts: float) -> bool: ...
    def set_enable(self, on: bool) -> bool: ...
    def read_fault(self) -> bool | None: ...
    def read_monitor_volts(self) -> float | None: ...


def load_transport(name: str) -> Any:
    """The transport class registered as ``name`` (imports its module only now)."""
    module_name, _, class_name = TRANSPORTS[name].partition(":")
    return getattr(importlib.import_module(module_name), class_name)


def _transport_tables() -> dict[str, Any]:
    """Each transport's sub-table schema, ``[valve.<name>]``.

    Reading them imports every transport module when a valve config is validated, so a
    transport should import its bus library in ``open()`` (modbus_io does; a module-level
    import costs every config load its import time). One not written yet (its module
    missing) simply has no sub-table.
    """
    tables: dict[str, Any] = {}
    for name, target in TRANSPORTS.items():
        module_name = target.partition(":")[0]
        try:
            tables[name] = load_transport(name).OPTIONS
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
    return tables


class AtosDhzoValve(Driver):
    """The DHZO-AE reference: clamp, slew limit, centre-before-enable, monitor and fault checks.

    Commands are the controller's volts, always signed and centred on 0 (+-10 V full scale).
    With ``reference = "unipolar"`` they are mapped to the valve's 0..10 V input, centre 5 V
    (u -> 5 + u / 2). Until ``enable()`` -- and after ``disable()`` / ``safe()`` -- every write
    sends centre, whatever is asked: the valve never sees a non-zero reference while it is
    not enabled.

    A fault (a failed write, the valve's fault output, the e-stop, a monitor mismatch, a
    non-finite command) latches in ``fault``, sends the valve safe at once and makes
    ``write()`` return False until the driver is opened again.
    """

    OPTIONS: ClassVar[dict[str, Any]] = {
        "transport": Key(str, "modbus", "how the reference reaches the valve",
                         choices=tuple(TRANSPORTS)),
        "reference": Key(str, "bipolar", "bipolar: -10..+10 V, centre 0 V; unipolar: 0..10 V, "
                         "centre 5 V", choices=("bipolar", "unipolar")),
        "limit_v": Key(float, 10.0, "clamp on the command, either side of centre", "V",
                       min=0.0, max=10.0, min_exclusive=True),
        "slew_v_per_s": Key(float, 0.0, "command slew limit (0 = none)", "V/s", min=0.0),
        "fault_every": Key(int, 0, "read the valve's fault output every N cycles (0 = never)",
                           min=0),
        "estop_every": Key(int, 0, "read the external e-stop every N cycles (0 = never)",
                           min=0),
        "monitor_every": Key(int, 0, "read the spool monitor every N cycles (0 = never)",
                             min=0),
        "monitor_gain": Key(float, 1.0, "monitor volts per reference volt"),
        "monitor_tolerance_v": Key(float, 1.0, "allowed |command - monitor|", "V", min=0.0),
        "monitor_samples": Key(int, 20, "mismatching monitor readings ahead of agreeing ones "
                               "that are a fault (a leaky count: +1 per mismatch, -1 per "
                               "agreement; the spool may lag the command for fewer)", min=1),
        **_transport_tables(),
    }

    def __init__(self, options: dict[str, Any], cfg: dict[str, Any]) -> None:
        name = options["transport"]
        if name not in options:
            raise ConfigError(f"valve.transport: {name!r} has no transport module yet "
                              f"({TRANSPORTS[name]})")
        self.transport: AnalogOutputTransport = load_transport(name)(options[name], cfg)
        self.transport_name = name
        unipolar = options["reference"] == "unipolar"
        self.centre_v = 5.0 if unipolar else 0.0
        self.volts_per_command = 0.5 if unipolar else 1.0
        self.limit_v: float = options["limit_v"]
        slew = options["slew_v_per_s"]
        self.slew_step = slew / cfg["loop"]["rate_hz"] if slew > 0.0 else math.inf
        self.fault_every: int = options["fault_every"]
        self.estop_every: int = options["estop_every"]
        self.monitor_every: int = options["monitor_every"]
        self.monitor_gain: float = options["monitor_gain"]
        if self.monitor_every and self.monitor_gain == 0.0:
            raise ConfigError("valve.monitor_gain: must not be 0 when the monitor is read")
        self.monitor_tol: float = options["monitor_tolerance_v"]
        self.monitor_samples: int = options["monitor_samples"]
        self._read_estop = getattr(self.transport, "read_estop", None)
        if self.estop_every and self._read_estop is None:
            raise ConfigError(f"valve.estop_every: the {name} transport has no e-stop input")
        self.fault: str | None = None
        self.enabled = False
        self.command_v = 0.0  # the command last sent, relative to centre
        self.monitor_v = math.nan  # the last monitor reading, relative to centre
        self._mismatch = 0
        self._cycle = 0
        self._opened = False
        self._last_safe_confirmed = True  # nothing energised yet
        self._safe_held = False  # confirmed centred + disabled, and not enabled since

    # -- life cycle ---------------------------------------------------------------------------

    def open(self) -> None:
        if self._opened:
            return
        self.fault = None
        self.enabled = False
        self.command_v = 0.0
        self._mismatch = 0
        self._cycle = 0
        self._last_safe_confirmed = True
        self.transport.open()
        self._opened = True
        try:
            # Centre first, then explicitly disabled: the valve is in a known state before the
            # loop ever enables it, whatever a previous run left behind.
            if not self.transport.write_volts(self.centre_v):
                raise ConnectionError(f"valve: cannot write centre: {self.transport.fault}")
            if not self.transport.set_enable(False):
                raise ConnectionError(f"valve: cannot disable: {self.transport.fault}")
            self._safe_held = True
            if self.fault_every and self.transport.read_fault():
                raise RuntimeError("valve: the valve's fault output is active")
            if self.estop_every and self._read_estop is not None and self._read_estop():
                raise RuntimeError("valve: the external e-stop is active")
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if not self._opened:
            return
        try:
            self.safe()
        finally:
            self._opened = False
            try:
                self.transport.close()
            except Exception:  # noqa: BLE001 - closing must not raise
                pass

    def safe(self) -> bool:
        """Centre, then disable -- each attempted even if the other fails; never raises.

        True when the transport confirmed both. Otherwise False, with ``safe_reason`` saying
        which was refused and why (the driver's guard adds it to ``fault``): the valve may
        still be live, and only the hardware e-stop is certain. Once closed, the answer of
        the last attempt stands (close() makes one before it lets go of the link).
        """
        self.enabled = False
        self.command_v = 0.0
        if not self._opened:
            return self._last_safe_confirmed
        transport = self.transport
        refused: list[str] = []
        for what, action in (("centre write", lambda: transport.write_volts(self.centre_v)),
                             ("disable", lambda: transport.set_enable(False))):
            try:
                if not action():
                    refused.append(f"{what} refused: {transport.fault or 'no reason given'}")
            except Exception as exc:  # noqa: BLE001 - a transport bug must not stop the other
                refused.append(f"{what} failed: {raised_reason(exc, type(transport).__name__)}")
        if refused and self._safe_held:
            # Confirmed centred and disabled before, and not enabled since (every write
            # while disabled sends centre): the valve is as we last confirmed it, so the
            # refusal (a link lost after the trip, say) does not make it unconfirmed.
            return True
        self._last_safe_confirmed = self._safe_held = not refused
        if refused:
            self.safe_reason = "; ".join(refused)
            return False
        return True

    def enable(self) -> None:
        if self.fault is not None or not self._opened:
            return
        # Never enable into an active fault output or a pressed e-stop, nor into one that
        # cannot be read (a module answering exception 4, a timeout): write() only polls
        # them every N cycles, and the valve would be live until then. The rule is
        # write()'s: no answer with a transport fault is unreadable. A transport whose
        # inputs come only in answer to its writes (INPUTS_FOLLOW_WRITES: the serial DAC's
        # STATUS) may not have a fresh one yet after the pause before the loop: write()
        # trips on it if it stays so.
        transport = self.transport
        wait_for_writes = getattr(transport, "INPUTS_FOLLOW_WRITES", False)
        if self.fault_every:
            active = transport.read_fault()
            if active:
                self._trip("the valve's fault output is active")
                return
            if active is None and transport.fault is not None and not wait_for_writes:
                self._trip(f"fault input unreadable: {transport.fault}")
                return
        if self.estop_every and self._read_estop is not None:
            pressed = self._read_estop()
            if pressed:
                self._trip(ESTOP_REASON)
                return
            if pressed is None and transport.fault is not None and not wait_for_writes:
                self._trip(f"e-stop input unreadable: {transport.fault}")
                return
        # Centre again first: after a disable the output may still hold the last command,
        # and the valve would jump to it the moment it is enabled.
        self.command_v = 0.0
        if not self.transport.write_volts(self.centre_v):
            self._trip(f"write failed: {self.transport.fault}")
            return
        self._safe_held = False  # from the enable request on, the valve may be live
        if not self.transport.set_enable(True):
            self._trip(f"enable failed: {self.transport.fault}")
            return
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False
        self.command_v = 0.0
        if not self._opened:
            return
        if not self.transport.set_enable(False):
            self._trip(f"disable failed: {self.transport.fault}")
            return
        if not self.transport.write_volts(self.centre_v):  # do not leave a stale command
            self._trip(f"write failed: {self.transport.fault}")

    def _trip(self, reason: str) -> None:
        self.fault = reason
        self.safe()

    # -- the cycle ----------------------------------------------------------------------------

    def write(self, volts: float) -> bool:
        if self.fault is not None:
            return False
        if not self._opened:
            self.fault = "valve not open"
            return False
        if not -1e300 < volts < 1e300:  # NaN and inf fail both comparisons
            self._trip(f"non-finite command {volts!r}")
            return False
        if self.enabled:
            lim = self.limit_v
            target = lim if volts > lim else (-lim if volts < -lim else volts)
        else:
            target = 0.0
        last = self.command_v
        step = self.slew_step
        if target > last + step:
            target = last + step
        elif target < last - step:
            target = last - step
        if not self.enabled:
            target = 0.0  # disabled: centre at once, never a slewed non-zero value
        transport = self.transport
        if not transport.write_volts(self.centre_v + target * self.volts_per_command):
            self._trip(f"write failed: {transport.fault}")
            return False
        self.command_v = target
        self._cycle += 1
        cycle = self._cycle
        if self.fault_every and cycle % self.fault_every == 0:
            active = transport.read_fault()
            if active:
                self._trip("the valve's fault output is active")
                return False
            if active is None and transport.fault is not None:
                self._trip(f"fault input unreadable: {transport.fault}")
                return False
        if self.estop_every and cycle % self.estop_every == 0:
            read_estop = self._read_estop
            pressed = read_estop() if read_estop is not None else None
            if pressed:
                self._trip(ESTOP_REASON)  # the supervisor trips this as "estop"
                return False
            if pressed is None and transport.fault is not None:
                self._trip(f"e-stop input unreadable: {transport.fault}")
                return False
        if self.monitor_every and cycle % self.monitor_every == 0:
            return self._check_monitor()
        return True

    def _check_monitor(self) -> bool:
        transport = self.transport
        monitor = transport.read_monitor_volts()
        if monitor is None:
            if transport.fault is not None:
                self._trip(f"monitor unreadable: {transport.fault}")
                return False
            return True  # not wired
        m = (monitor - self.centre_v) / self.volts_per_command / self.monitor_gain
        self.monitor_v = m
        # A leaky count, not a consecutive one: +1 for a reading off by more than the
        # tolerance, -1 (down to 0) for one that agrees. A spool stuck at centre under a
        # sine agrees near every zero crossing; a consecutive count restarted there and
        # never tripped. A run of monitor_samples mismatches trips as before, and so does
        # any stretch where mismatches outnumber agreements by monitor_samples; a healthy
        # spool's rare noisy reading drains away.
        if not self.enabled:
            self._mismatch = 0
        elif not abs(m - self.command_v) <= self.monitor_tol:  # NaN: mismatch
            self._mismatch += 1
            if self._mismatch >= self.monitor_samples:
                self._trip(f"monitor mismatch: command {self.command_v:+.3f} V, monitor "
                           f"{m:+.3f} V (mismatches ahead of agreements by "
                           f"{self._mismatch} readings)")
                return False
        elif self._mismatch:
            self._mismatch -= 1
        return True
