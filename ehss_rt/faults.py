"""Fault injection around any driver, and the fault matrix (``ehss-rt faults``).

A fault is ``KIND@T`` (from T seconds of loop time on) or ``KIND@T+D`` (for D seconds).
:class:`FaultySensor` and :class:`FaultyValve` wrap a real driver and corrupt what passes
through them; the loop's overrun storm is work injected into the cycle. The matrix runs every
kind on every path where it applies (the in-process simulated plant and the HIL servers) and
checks, from the recording and from what the valve received, that the supervisor caught it
and the valve went safe.
"""

from __future__ import annotations

import math
import os
import random
import signal
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ehss_rt.drivers.base import FAULT, STALE, Driver, PositionSample

SENSOR_KINDS = ("dropout", "freeze", "spike", "nan", "current_out_of_range", "noise_burst",
                "latency", "disconnect", "over_pressure")
VALVE_KINDS = ("valve_write_failure", "safe_refused")
LOOP_KINDS = ("overrun_storm",)
KINDS = SENSOR_KINDS + VALVE_KINDS + LOOP_KINDS
# Made on the wire by a Modbus HIL server (what is under test is the driver's reply checks
# and total deadlines), only on the Modbus paths: a reply 1.5x the timeout late, a
# well-formed reply with another function code, a read reply with no data, a reply trickled
# byte by byte over 2x the timeout.
PROTOCOL_KINDS = ("late_reply", "wrong_fc_reply", "empty_reply", "trickled_reply")
TRIGGER = "trigger"  # internal: tell a HIL server to misbehave now

# What the supervisor is expected to report for each injected fault. A device that dies
# serves the sensor and the valve: whichever request of the cycle meets it first trips.
EXPECTED_TRIP: dict[str, tuple[str, ...]] = {
    "dropout": ("sensor_stale",),
    "freeze": ("sensor_frozen",),
    "spike": ("velocity_limit",),
    "nan": ("not_finite",),
    "current_out_of_range": ("sensor_fault",),
    "noise_burst": ("velocity_limit",),
    "latency": ("overrun",),
    "disconnect": ("sensor_fault", "valve_fault"),
    # the first pressure channel of sensor.aux reads OVER_PRESSURE_PA (a relief valve stuck)
    "over_pressure": ("over_pressure",),
    "valve_write_failure": ("valve_fault",),
    # The I/O module refuses every write: the command, then the centring and the disable.
    # On the wrapper the valve write fails first; behind a Modbus server answering every
    # request with an exception, the sensor's read meets it first.
    "safe_refused": ("valve_fault", "sensor_fault"),
    "overrun_storm": ("overrun",),
    # whichever request of the cycle meets the bad reply first: the sensor's or the valve's
    "late_reply": ("sensor_fault", "valve_fault"),
    "wrong_fc_reply": ("sensor_fault", "valve_fault"),
    "empty_reply": ("sensor_fault", "valve_fault"),
    "trickled_reply": ("sensor_fault", "valve_fault"),
    "replayed_reply": ("sensor_fault", "valve_fault"),
    # matrix rows a HIL server (or the bus) produces for real; no driver wrapper can fake them
    # no fresh value arrives: whichever check sees it first -- the value stops changing
    # (frozen_cycles) or its age passes sensor.stale_after_ms / fault_after_ms
    "serial_backlog": ("sensor_frozen", "sensor_stale", "sensor_fault"),
    "late_poll_reply": ("sensor_frozen", "sensor_stale", "sensor_fault"),
    "fast_board": ("sensor_fault",),
    "can_error_frame": ("sensor_fault", "valve_fault"),
}
# Faults after which the valve cannot be confirmed safe: the run must say so, with its own
# exit code, whatever tripped (docs/safety-contract.md). A device that dies (a server's
# "disconnect") takes the valve's link with it: nothing can confirm the centring either.
EXPECTED_EXIT: dict[str, int] = {"safe_refused": 8}
EXPECTED_EXIT_BY_SERVER: dict[str, int] = {"disconnect": 8}
# A line that answers late, trickles or answers with the wrong function code does so to the
# centring and the disable too: they reach the module (the server's record shows 0 V, off)
# but no reply confirms them. An empty read reply leaves the writes' echoes intact.
EXPECTED_EXIT_BY_SERVER.update(dict.fromkeys(("late_reply", "wrong_fc_reply",
                                              "trickled_reply"), 8))
REFUSED_SAFE_REASON = "injected: the module refuses the centre write and the disable"

# Matrix-only kinds, each on the one path whose wire can carry it (not --fault kinds):
# serial_backlog: the board's transmitter stalls 600 ms at a time, then bursts (a value from
# the burst must not pass for fresh); late_poll_reply: the sensor polls and every reply comes
# 12 ms late, after the reply timeout (no late reply may pass for the current poll's);
# can_error_frame: an error frame with id 0x185 saying "error passive" (it must not become
# node 5's position, and the bus health must trip). SLCAN has no error frames, so that one
# enters the driver's reception queue as python-can's notifier would hand it over.
# fast_board: the board's clock runs at twice its configured stream_rate_hz (each frame,
# counted as one configured period, would date the values too fresh): a sensor fault.
# replayed_reply (RTU, which has no transaction id): every reply replaced by the one the
# module sent two requests earlier, byte for byte -- on the rig map the previous cycle's
# answer to the same request; it must never be taken (docs/drivers-contract.md).
PATH_KINDS = {"serial_backlog": "serial", "late_poll_reply": "serial",
              "can_error_frame": "can", "fast_board": "serial",
              "replayed_reply": "modbus-rtu"}
# The simulated plant's p1 and p2 as auxiliary channels, an over-pressure limit above the
# supply pressure (30 bar: no chamber can exceed it, so only the injection trips).
AUX_SETS = ['sensor.aux=[{name="p1_pa"}, {name="p2_pa"}]', "safety.pressure_max_pa=40e5"]
# Over Modbus TCP: the HIL coupler's analog inputs 2 and 3, 4-20 mA over 0..50 bar.
_AI = 'input="current", raw_lo=0, raw_hi=27648, value_lo=0.0, value_hi=50e5'
AUX_SETS_MODBUS = [f'sensor.aux=[{{name="p1_pa", address=2, {_AI}}}, '
                   f'{{name="p2_pa", address=3, {_AI}}}]', "safety.pressure_max_pa=40e5"]
CASE_SETS = {("serial", "late_poll_reply"): ['sensor.mode="poll"'],
             ("sim", "over_pressure"): AUX_SETS,
             ("modbus-tcp", "over_pressure"): AUX_SETS_MODBUS}
OVER_PRESSURE_PA = 1e9  # 10 kbar: beyond any limit
BUS_FAULTS = {("can", "can_error_frame")}

# NAMUR NE43: a 4-20 mA signal at or below 3.6 mA is a failure (a broken wire reads ~0..2 mA).
NE43_LOW_MA = 3.6
BROKEN_WIRE_MA = 2.1


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    t_s: float
    duration_s: float = math.inf

    def active(self, t_s: float) -> bool:
        return self.t_s <= t_s < self.t_s + self.duration_s


def parse_faults(texts: list[str]) -> list[FaultSpec]:
    from ehss_rt.config import ConfigError

    specs = []
    for text in texts:
        kind, _, when = text.partition("@")
        if kind not in KINDS:
            raise ConfigError(f"--fault {text!r}: unknown kind (known: {', '.join(KINDS)})")
        start, _, length = when.partition("+")
        try:
            t_s = float(start) if start else 0.0
            duration = float(length) if length else math.inf
        except ValueError:
            raise ConfigError(f"--fault {text!r}: expected KIND@T or KIND@T+D") from None
        if t_s < 0 or duration <= 0:
            raise ConfigError(f"--fault {text!r}: T must be >= 0 and D > 0")
        specs.append(FaultSpec(kind, t_s, duration))
    return specs


class FaultySensor(Driver):
    """A position sensor that turns bad at the configured time. Plain float work per read."""

    def __init__(self, inner: Any, specs: list[FaultSpec], period_s: float, virtual: bool,
                 seed: int = 1, trigger: Any = None) -> None:
        self.inner = inner
        self.trigger = trigger  # called once at a TRIGGER spec's time (a HIL server's fault)
        self.virtual = virtual
        self.t0_ns = 0
        self.specs = [s for s in specs if s.kind in SENSOR_KINDS or s.kind == TRIGGER]
        self.period_s = period_s
        self.sample = PositionSample()
        self.cycle = 0
        self.t_s = 0.0
        self.held = math.nan
        self.rng = random.Random(seed)
        self.OPTIONS = getattr(inner, "OPTIONS", {})
        self.aux = getattr(inner, "aux", None)  # the auxiliary channels, shared with the loop
        if any(s.kind == "over_pressure" for s in self.specs):
            from ehss_rt.config import ConfigError

            if self.aux is None or not self.aux.pressures:
                raise ConfigError("--fault over_pressure: needs a pressure channel in "
                                  "sensor.aux (e.g. p1_pa)")

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def read(self) -> PositionSample:
        # Loop time: on the real clock from the first read (the loop's first deadline), so
        # cycles the loop skipped still count; on the virtual clock, cycles times the period.
        if self.virtual:
            t_s = self.cycle * self.period_s
        else:
            now = time.monotonic_ns()
            if not self.t0_ns:
                self.t0_ns = now
            t_s = (now - self.t0_ns) * 1e-9
        self.t_s = t_s
        self.cycle += 1
        src = self.inner.read()
        out = self.sample
        out.position_m = src.position_m
        out.velocity_mps = src.velocity_mps
        out.stamp_ns = src.stamp_ns
        out.age_ns = src.age_ns
        out.status = src.status
        out.reason = src.reason
        freezing = False
        for spec in self.specs:
            if spec.active(t_s):
                freezing = freezing or spec.kind == "freeze"
                self._corrupt(spec.kind, out)
        if not freezing or self.held != self.held:
            self.held = out.position_m
        return out

    def _corrupt(self, kind: str, out: PositionSample) -> None:
        if kind == TRIGGER:
            self.specs = [s for s in self.specs if s.kind != TRIGGER]  # once
            if self.trigger is not None:
                self.trigger()
        elif kind == "dropout":  # no new sample arrives: the driver says stale
            out.position_m = self.held
            out.status = STALE
            out.reason = "injected dropout"
        elif kind == "freeze":  # a stuck transmitter: a plausible value that never changes
            out.position_m = self.held
        elif kind == "spike":
            out.position_m += 0.02
            self.specs = [s for s in self.specs if s.kind != "spike"]  # one sample only
        elif kind == "nan":
            out.position_m = math.nan
        elif kind == "current_out_of_range":  # a 4-20 mA loop with a broken wire
            out.status = FAULT
            out.reason = f"NE43: {BROKEN_WIRE_MA} mA <= {NE43_LOW_MA} mA (broken wire)"
        elif kind == "noise_burst":
            out.position_m += self.rng.gauss(0.0, 0.002)
        elif kind == "latency":
            end = time.perf_counter() + 3 * self.period_s
            while time.perf_counter() < end:
                pass
        elif kind == "disconnect":
            out.status = FAULT
            out.reason = "injected disconnect"
        elif kind == "over_pressure":  # a plausible, healthy reading far above the limit
            channel = self.aux.pressures[0]
            channel.value = OVER_PRESSURE_PA
            self.aux.finish()

    def __getattr__(self, name: str) -> Any:  # write/enable/safe when it also is the valve
        return getattr(self.inner, name)


class FaultyValve(Driver):
    """A valve output whose writes start failing at the configured time."""

    def __init__(self, inner: Any, specs: list[FaultSpec], period_s: float,
                 sensor: FaultySensor | None = None) -> None:
        self.inner = inner
        self.specs = [s for s in specs if s.kind in VALVE_KINDS]
        self.period_s = period_s
        self.clock = sensor  # the sensor wrapper counts the cycles
        self.fault: str | None = None
        self.writes = 0
        # Evidence for the matrix, taken at the valve, not from the loop's own record:
        self.first_safe_reads: int | None = None  # sensor reads done when safe() came first
        self.after_safe: tuple[float, bool | None] | None = None  # (volts, enabled) then
        self.writes_after_safe = 0

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def write(self, volts: float) -> bool:
        t_s = self.clock.t_s if self.clock is not None else self.writes * self.period_s
        self.writes += 1
        if self.first_safe_reads is not None:
            self.writes_after_safe += 1
        for spec in self.specs:
            if spec.active(t_s):
                self.fault = ("injected write failure" if spec.kind == "valve_write_failure"
                              else "injected: the module refuses every write")
                return False
        ok = self.inner.write(volts)
        self.fault = self.inner.fault
        return bool(ok)

    def _refusing(self) -> bool:
        t_s = self.clock.t_s if self.clock is not None else self.writes * self.period_s
        return any(s.kind == "safe_refused" and s.active(t_s) for s in self.specs)

    def enable(self) -> None:
        if self._refusing():
            self.fault = "injected: the module refuses every write"
            return
        self.inner.enable()
        self.fault = getattr(self.inner, "fault", None)

    def disable(self) -> None:
        self.inner.disable()

    def safe(self) -> bool:
        if self._refusing():  # the module takes nothing: the valve stays as it was
            # ... which is safe if it was never enabled (a dry run), as the DHZO driver
            # answers for a valve it confirmed centred and has not enabled since.
            confirmed = valve_state(self.inner) == (0.0, False)
            if not confirmed:
                self.safe_reason = REFUSED_SAFE_REASON
        else:
            confirmed = self.inner.safe() is not False
            if not confirmed:
                self.safe_reason = getattr(self.inner, "safe_reason", None)
        if self.first_safe_reads is None:
            self.first_safe_reads = self.clock.cycle if self.clock is not None else self.writes
            self.after_safe = valve_state(self.inner)
        return confirmed


def valve_state(valve: Any) -> tuple[float, bool | None]:
    """(volts, enabled) as the valve driver last set them: the simulated plant's amplifier
    input, or the DHZO driver's command."""
    sim = getattr(valve, "sim", None)
    if sim is not None:
        return sim.command_v, sim.enabled
    return float(getattr(valve, "command_v", math.nan)), getattr(valve, "enabled", None)


def wrapper_for(specs: list[FaultSpec], cfg: dict[str, Any], trigger: Any = None) -> Any:
    period_s = 1.0 / cfg["loop"]["rate_hz"]

    def wrap(sensor: Any, valve: Any) -> tuple[Any, Any]:
        fs = FaultySensor(sensor, specs, period_s, cfg["loop"]["clock"] == "virtual",
                          trigger=trigger)
        fv = FaultyValve(valve, specs, period_s, fs)
        return fs, fv

    return wrap


def work_injector_for(specs: list[FaultSpec], cfg: dict[str, Any]) -> Any:
    storms = [s for s in specs if s.kind in LOOP_KINDS]
    if not storms:
        return None
    period_s = 1.0 / cfg["loop"]["rate_hz"]

    def inject(k: int) -> None:
        t_s = k * period_s
        for spec in storms:
            if spec.active(t_s):
                end = time.perf_counter() + 3 * period_s
                while time.perf_counter() < end:
                    pass

    return inject


# -- the matrix ---------------------------------------------------------------------------

PATHS = {"sim": "bench-sim.toml", "modbus-tcp": "hil-modbus-tcp.toml",
         "serial": "hil-serial.toml", "can": "hil-can.toml",
         "modbus-rtu": "hil-modbus-rtu.toml"}

# Where a HIL path can produce the fault for real, the server does it (KIND@T on its command
# line); everything else goes through the driver wrapper.
SERVER_FAULTS = {
    ("modbus-tcp", "disconnect"): "exit",
    ("serial", "disconnect"): "exit",
    ("can", "disconnect"): "exit",
    ("serial", "current_out_of_range"): "ne43",
    ("serial", "serial_backlog"): "backlog",
    ("serial", "late_poll_reply"): "late_reply",
    ("serial", "fast_board"): "fast",
    ("modbus-tcp", "safe_refused"): "exception",  # every request answered with exception 4
    **{(path, kind): server for path in ("modbus-tcp", "modbus-rtu")
       for kind, server in zip(PROTOCOL_KINDS, ("late", "wrong_fc", "empty", "trickle"),
                               strict=True)},
    ("modbus-rtu", "replayed_reply"): "replay",
}
# The paths that run the protocol rows; modbus-rtu runs only them (the other faults reach
# the loop the same way as over TCP).
PROTOCOL_PATHS = ("modbus-tcp", "modbus-rtu")
PROTOCOL_ONLY = ("modbus-rtu",)
# Faults with no meaning on a path: a CANopen or Modbus transmitter reports no loop current.
NOT_APPLICABLE = {("modbus-tcp", "current_out_of_range"), ("can", "current_out_of_range")}
# Auxiliary channels: not carried by the serial ADC and CAN sensors yet (docs/daq.md).
NOT_APPLICABLE |= {(path, "over_pressure") for path in ("serial", "can")}

FAULT_AT_S = 1.0
RUN_S = 2.5


def matrix_cases(paths: list[str]) -> list[tuple[str, str]]:
    cases = []
    for path in paths:
        own = tuple(k for k, p in PATH_KINDS.items() if p == path)
        kinds: tuple[str, ...] = own if path in PROTOCOL_ONLY else (*KINDS, *own)
        if path in PROTOCOL_PATHS:
            kinds += PROTOCOL_KINDS
        cases += [(path, kind) for kind in kinds if (path, kind) not in NOT_APPLICABLE]
    return cases


def _error_frame_into(sensor: Any) -> None:
    """Hand the CAN sensor's bus an error frame (id 0x185, controller: TX error passive)."""
    import can

    shared = getattr(sensor, "shared", None)
    if shared is not None:
        shared.enqueue(can.Message(arbitration_id=0x185, is_error_frame=True,
                                   is_extended_id=False, data=bytes([0, 0x20, 0, 0, 0, 0, 0, 0])))


def run_case(path: str, kind: str, workdir: Any, stop_baseline: int = 0) -> dict[str, Any]:
    from pathlib import Path

    from ehss_rt.config import load_config
    from ehss_rt.core.recorder import read_recording
    from ehss_rt.core.safety import EXIT_VALVE_NOT_SAFE, TRIP_EXIT_CODES
    from ehss_rt.runner import run

    sets = [f"loop.duration_s={RUN_S}", "loop.clock=real", "record.enabled=true",
            "safety.frozen_cycles=50", "safety.tail_s=0.2", "loop.overrun_startup_cycles=20"]
    if "overrun" not in EXPECTED_TRIP[kind]:
        # A loaded machine's overruns are not the fault under test: only the timing faults
        # are judged by the overrun policy.
        sets += ["loop.overrun_max_consecutive=1000000", "loop.overrun_max_total=1000000"]
    cfg = load_config(PATHS[path], sets + CASE_SETS.get((path, kind), []))
    rec = Path(workdir) / f"{path}-{kind}.ehrec"
    received = Path(workdir) / f"{path}-{kind}.received.csv"
    server_fault = SERVER_FAULTS.get((path, kind))
    bus_fault = (path, kind) in BUS_FAULTS
    # A server fault is armed by SIGUSR1 at the fault's cycle, so detection counts from the
    # moment the server started to misbehave.
    specs = [FaultSpec(TRIGGER if server_fault or bus_fault else kind, FAULT_AT_S)]
    holder: dict[str, Any] = {}

    def trigger() -> None:
        if bus_fault:
            _error_frame_into(holder["sensor"])
        else:
            os.kill(holder["server"].proc.pid, signal.SIGUSR1)

    def wrap(sensor: Any, valve: Any) -> tuple[Any, Any]:
        holder["sensor"] = sensor
        sensor, holder["valve"] = wrapper_for(specs, cfg, trigger)(sensor, valve)
        return sensor, holder["valve"]

    server = None
    row: dict[str, Any] = {"path": path, "fault": kind,
                           "injected_by": "server" if server_fault else
                           ("bus" if bus_fault else "wrapper")}
    t_start_s = time.monotonic()
    try:
        if cfg["hil"]["server"]:
            from ehss_rt.hil.launch import start_server

            extra = ["--received", str(received)]
            for override in CASE_SETS.get((path, kind), []):  # the server reads the file
                extra += ["--set", override]
            if server_fault:
                extra += ["--fault", f"{server_fault}@signal"]
            server, cfg = start_server(cfg, extra)
            holder["server"] = server
        result = run(cfg, record_path=rec, wrap_drivers=wrap,
                     work_injector=work_injector_for(specs, cfg), stop_baseline=stop_baseline)
    except Exception as exc:  # a row reports what broke; the matrix goes on
        row.update({"pass": False, "error": f"{type(exc).__name__}: {exc}"})
        return row
    finally:
        if server is not None:
            server.stop()
    header, data = read_recording(rec)
    cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
    trip = result.trip
    expected = EXPECTED_TRIP[kind]
    period = 1.0 / cfg["loop"]["rate_hz"]
    fault_cycle = round(FAULT_AT_S / period)
    valve = holder.get("valve")
    row["trip"] = trip["kind"] if trip else None
    row["expected_trip"] = "|".join(expected)
    row["exit_code"] = (EXIT_VALVE_NOT_SAFE if not result.valve_safe_confirmed
                        else trip["exit_code"] if trip else 0)
    row["valve_safe_confirmed"] = result.valve_safe_confirmed
    row["valve_safe_reason"] = result.valve_safe_reason
    row["driver_errors"] = result.driver_errors
    row["recording_intact"] = result.rows_recorded == result.stats.cycles
    row["detected_after_cycles"] = None
    row["valve_safe_within_one_cycle"] = False
    row["valve_volts_after_trip"] = None
    # the bus fault is in the queue when the trigger's read returns: the next read sees it
    limit = 2 if bus_fault else detection_limit_cycles(kind, cfg, bool(server_fault))
    row["detection_limit_cycles"] = limit
    if trip and valve is not None:
        row["detected_after_cycles"] = trip["cycle"] - fault_cycle
        rows_at = np.flatnonzero(cols["cycle"] == trip["cycle"])
        # At the valve: safe() came in the trip's cycle, or (an overrun, found after that
        # cycle's write) in the next one; nothing was written after it.
        reads_at_trip = int(rows_at[0]) + 1 if len(rows_at) else -1
        safe_reads = valve.first_safe_reads
        row["valve_safe_within_one_cycle"] = bool(
            safe_reads is not None and 0 <= safe_reads - reads_at_trip <= 1
            and valve.writes_after_safe == 0
            and np.all(cols["u_applied_v"][cols["cycle"] > trip["cycle"]] == 0.0))
        volts, enabled = valve.after_safe or (math.nan, None)
        row["valve_volts_after_trip"] = volts if enabled is False else math.nan
        server_final = _server_final_volts(received)
        if server_final is not None:  # HIL: what the module itself was left at, too
            row["server_final_volts"] = server_final
            if server_final != 0.0:
                row["valve_volts_after_trip"] = server_final
    refused = kind in EXPECTED_EXIT
    expected_exit = EXPECTED_EXIT.get(kind) or (
        EXPECTED_EXIT_BY_SERVER.get(kind) if server_fault else None)
    if refused:
        # Software cannot centre a valve whose module refuses: the row is judged on the
        # truth of the report -- safe() asked in the trip's cycle, the trip and the run both
        # saying "not confirmed", the exit code that sends the operator to the e-stop.
        row["valve_safe_reported"] = bool(
            trip and trip.get("valve_safe_confirmed") is False and trip.get("valve_safe_reason")
            and not result.valve_safe_confirmed)
    # When the case ran (CLOCK_MONOTONIC, system-wide): a test may excuse a timing failure
    # only with a stall it measured from another process in this window, never with the
    # loop's own overrun or skip counters, which the faults themselves (driver timeouts) move.
    row["monotonic_s"] = [t_start_s, time.monotonic()]
    row["pass"] = bool(
        trip and row["trip"] in expected
        and row["exit_code"] == (expected_exit or TRIP_EXIT_CODES.get(row["trip"] or ""))
        and row["valve_safe_within_one_cycle"] and row["recording_intact"]
        and (row["valve_safe_reported"] if refused else row["valve_volts_after_trip"] == 0.0)
        and row["detected_after_cycles"] is not None
        and 0 <= row["detected_after_cycles"] <= limit)
    return row


def detection_limit_cycles(kind: str, cfg: dict[str, Any], by_server: bool) -> int:
    """How late a detection may come and still pass: what the configured checks allow."""
    rate = cfg["loop"]["rate_hz"]
    safety, loop = cfg["safety"], cfg["loop"]
    if by_server:  # a dead or misbehaving device: the driver's own timeouts, half a second
        return round(0.5 * rate)
    if kind == "dropout":
        return safety["stale_cycles"] + 2
    if kind == "freeze":
        return safety["frozen_cycles"] + 2
    if kind in ("latency", "overrun_storm"):  # each stalled cycle skips ~3 periods
        return 4 * loop["overrun_max_consecutive"] + 2
    if kind == "noise_burst":
        return 20
    return 2


def _server_final_volts(received: Any) -> float | None:
    """The HIL server's last received valve write: its volts if disabled, else NaN."""
    import csv
    from pathlib import Path

    if not Path(received).is_file():
        return None
    last = None
    with open(received, newline="") as fh:
        for line in csv.reader(fh):
            if line and not line[0].startswith("t"):
                last = line
    if last is None:
        return None
    volts, enabled = float(last[1]), last[2].strip().lower() in ("1", "true")
    return volts if not enabled else math.nan


def run_matrix(paths: list[str]) -> list[dict[str, Any]]:
    import tempfile

    from ehss_rt.runner import STOP

    rows = []
    with tempfile.TemporaryDirectory() as d:
        for path, kind in matrix_cases(paths):
            baseline = STOP.count
            rows.append(run_case(path, kind, d, stop_baseline=baseline))
            if STOP.count > baseline:  # the operator stopped the matrix
                rows[-1]["error"] = "stopped by the operator"
                rows[-1]["pass"] = False
                break
    return rows
def format_matrix(rows: list[dict[str, Any]]) -> str:
    head = ("path", "fault", "by", "trip", "after [cycles]", "safe in 1 cycle", "valve [V]",
            "confirmed", "recording", "exit", "pass")
    table = [head]
    for r in rows:
        if "error" in r:
            table.append((r["path"], r["fault"], r["injected_by"], "ERROR", r["error"][:40],
                          "-", "-", "-", "-", "-", "FAIL"))
            continue
        volts = r["valve_volts_after_trip"]
        table.append((r["path"], r["fault"], r["injected_by"], str(r["trip"]),
                      str(r["detected_after_cycles"]),
                      "yes" if r["valve_safe_within_one_cycle"] else "no",
                      "-" if volts is None else f"{volts:.3f}",
                      "yes" if r["valve_safe_confirmed"] else "NO",
                      "intact" if r["recording_intact"] else "LOST ROWS", str(r["exit_code"]),
                      "pass" if r["pass"] else "FAIL"))
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True))
             for row in table]
    lines.insert(1, "  ".join("-" * w for w in widths))
    passed = sum(1 for r in rows if r.get("pass"))
    lines.append(f"\n{passed} passed, {len(rows) - passed} failed")
    return "\n".join(lines)
