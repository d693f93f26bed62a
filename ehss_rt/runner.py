"""Build a run from its config, run the loop, and summarise it.

Everything that allocates, imports or may fail happens here, before the first cycle or after
the last one, never inside the loop.
"""

from __future__ import annotations

import platform
import signal
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from ehss_rt import drivers
from ehss_rt.config import B0_FROM_PLANT_FILE, ConfigError, public
from ehss_rt.core import rt
from ehss_rt.core.daq import run_columns, signals
from ehss_rt.core.loop import Loop, LoopStats, StopRequests
from ehss_rt.core.safety import Supervisor
from ehss_rt.core.signals import LIVE_CHANNELS
from ehss_rt.drivers.base import Driver
from ehss_rt.log import get_logger
from ehss_rt.reference import make_reference

log = get_logger("ehss_rt.run")

# One per process: signals are process-wide.
STOP = StopRequests()


class DriverSetupError(RuntimeError):
    """Building or opening a driver failed for a reason that is not its configuration (a
    driver bug, a device that does not answer): exit code 9, the traceback in the log."""


def install_stop_handlers() -> dict[int, Any]:
    """SIGINT and SIGTERM count operator stops; returns the handlers they replace."""
    return {s: signal.signal(s, STOP) for s in (signal.SIGINT, signal.SIGTERM)}


@dataclass
class RunResult:
    stats: LoopStats
    trip: dict[str, Any] | None
    would_trip: list[dict[str, Any]]
    rt_status: dict[str, str]
    recording: str | None
    cycles_planned: int  # duration x rate
    periods_elapsed: int  # cycles run + periods skipped, up to where the run ended
    rows_recorded: int
    header: dict[str, Any] = field(default_factory=dict)
    dry_run: bool = False
    stopped_by_operator: bool = False
    valve_safe_confirmed: bool = True  # every safe() of the valve in the run was confirmed
    valve_safe_reason: str | None = None  # why the first one was not
    driver_errors: list[str] = field(default_factory=list)  # exceptions the guards caught
    metrics: dict[str, Any] | None = None  # recording off: from the run kept in memory
    trace: dict[str, Any] | None = None  # recording off: the columns the metrics came from
    warnings: list[dict[str, Any]] = field(default_factory=list)  # the supervisor's, noted


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("ehss-rt", "numpy", "scipy", "python-can", "pyserial", "pymodbus", "structlog"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def default_recording_path(cfg: dict[str, Any]) -> Path:
    """runs/<date>-<time>-<controller>.ehrec, with -2, -3 ... if that name is taken."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{stamp}-{cfg['controller']['kind']}"
    path, n = base.with_suffix(".ehrec"), 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}").with_suffix(".ehrec")
    return path


@dataclass(frozen=True)
class CommandLimit:
    """The one command limit of a run, resolved from the keys that each set a part of it."""

    u_max_v: float  # the smallest clamp: safety.u_max_v, valve.limit_v
    slew_v_per_s: float  # the tightest slew limit (0 = none): safety.slew_v_per_s, valve's
    u_max_from: str
    slew_from: str

    def as_dict(self) -> dict[str, Any]:
        return {"u_max_v": self.u_max_v, "slew_v_per_s": self.slew_v_per_s,
                "u_max_from": self.u_max_from, "slew_from": self.slew_from}


def command_limit(cfg: dict[str, Any]) -> CommandLimit:
    """One clamp and one slew limit for the law's anti-windup and the supervisor.

    ``safety.u_max_v`` and ``safety.slew_v_per_s`` are the supervisor's; a valve driver may
    have its own (the DHZO driver's ``valve.limit_v``, ``valve.slew_v_per_s``). The valve
    gets the tightest of them, so that one is the limit: a law that integrated against a
    wider one would wind up while the valve sits at its own clamp.
    """
    safety, valve = cfg["safety"], cfg["valve"]
    u_max, u_from = float(safety["u_max_v"]), "safety.u_max_v"
    valve_limit = valve.get("limit_v")
    if valve_limit is not None and float(valve_limit) < u_max:
        u_max, u_from = float(valve_limit), "valve.limit_v"
    slews = [(float(v), key) for v, key in ((safety["slew_v_per_s"], "safety.slew_v_per_s"),
                                             (valve.get("slew_v_per_s"), "valve.slew_v_per_s"))
             if v]
    slew, slew_from = min(slews) if slews else (0.0, "")
    return CommandLimit(u_max, slew, u_from, slew_from)


def make_drivers(cfg: dict[str, Any]) -> tuple[Any, Any]:
    """The sensor and the valve; the simulated plant is one object serving both roles."""
    s_name, v_name = cfg["sensor"]["driver"], cfg["valve"]["driver"]
    sensor = _driver_class("sensor", s_name)(cfg["sensor"], cfg)
    if s_name == "sim" and v_name == "sim":
        return sensor, sensor
    if v_name == "sim":
        raise ConfigError("valve.driver: 'sim' needs sensor.driver = 'sim' (one simulated plant)")
    return sensor, _driver_class("valve", v_name)(cfg["valve"], cfg)


def _driver_class(role: str, name: str) -> type[Driver]:
    cls = drivers.load(role, name)
    if not issubclass(cls, Driver):  # no exception guard: it could end a run in a traceback
        raise TypeError(f"{role} driver {name!r}: {cls.__qualname__} does not derive from "
                        "ehss_rt.drivers.base.Driver")
    return cls


def _setup_failed(what: str, exc: Exception) -> DriverSetupError:
    """Log a driver's failure to build or open with its traceback; the error to raise."""
    reason = f"{what}: {type(exc).__name__}: {exc}".splitlines()[0]
    log.error("driver.setup_failed", reason=reason, exc_info=exc)
    return DriverSetupError(reason)


def _guarded_drivers(*objs: Any) -> list[Any]:
    """Every distinct driver object behind the loop's two: fault wrappers' ``inner``, the
    valve's ``transport``."""
    seen: list[Any] = []
    todo = list(objs)
    while todo:
        obj = todo.pop()
        if obj is None or any(obj is s for s in seen):
            continue
        seen.append(obj)
        attrs = getattr(obj, "__dict__", {})  # not getattr: a wrapper forwards what it lacks
        todo += [attrs.get("inner"), attrs.get("transport")]
    return seen


@dataclass
class RunOptions:
    """What a caller adds to the config (see :func:`run`)."""

    record_path: str | Path | None = None
    dry_run: bool = False
    work_injector: Any = None
    wrap_drivers: Any = None
    controller: Any = None
    stop_baseline: int = 0
    console: Any = None
    header_extra: dict[str, Any] | None = None


class Run:
    """One run as lifecycle stages, in the spirit of ros2_control's: :meth:`configure`
    builds and validates everything and opens nothing; :meth:`activate` opens the drivers,
    starts the side processes and takes the real-time resources (releasing what it took if
    it fails); :meth:`execute` runs the loop; :meth:`deactivate` makes the valve safe,
    flushes the recording and releases everything (idempotent); :meth:`summarise` says what
    happened. The valve ends safe on every path out of :meth:`activate` and
    :meth:`deactivate`."""

    stats: LoopStats
    rows: int

    def __init__(self, cfg: dict[str, Any], options: RunOptions) -> None:
        self.cfg, self.options = cfg, options
        self.rt_status = rt.RtStatus()
        self.recorder: Any = None
        self.live: Any = None
        self._stack: ExitStack | None = None

    @classmethod
    def configure(cls, cfg: dict[str, Any], options: RunOptions | None = None) -> Run:
        """Every object of the run, validated; a bad config raises ConfigError here, before
        anything is opened (drivers are built, not entered)."""
        self = cls(cfg, options or RunOptions())
        opts, loop_cfg = self.options, cfg["loop"]
        dt_s = 1.0 / loop_cfg["rate_hz"]
        self.limit = command_limit(cfg)
        self.controller_cfg = _resolve_controller_cfg(cfg, opts.controller)
        b0_refused = self.controller_cfg is None
        controller_cfg = self.controller_cfg or cfg["controller"]
        from ehss_rt.control import make_controller

        try:
            controller = opts.controller
            if controller is None:
                controller = make_controller(controller_cfg, dt_s, self.limit.u_max_v)
            self.reference = make_reference(cfg["reference"], cfg.get("_base_dir", ""))
        except ValueError as exc:  # a value the schema admits but the law or profile refuses
            raise ConfigError(str(exc).splitlines()[0]) from None
        self.controller = controller
        # Only a driver's validation (ConfigError) is the user's mistake; anything else is a
        # bug or a device problem and must not look like one (docs/safety-contract.md).
        try:
            sensor, valve = make_drivers(cfg)
        except ConfigError:
            raise
        except Exception as exc:
            raise _setup_failed("building the drivers", exc) from exc
        if b0_refused:
            raise ConfigError(
                f"controller.do.b0 is not set and sensor.driver = {cfg['sensor']['driver']!r} "
                "is hardware: run `ehss-rt identify CONFIG` on the rig and set "
                f"controller.do.b0 from its result (or {B0_FROM_PLANT_FILE!r} with "
                "plant.parameters = the file it wrote)")
        if opts.wrap_drivers is not None:
            sensor, valve = opts.wrap_drivers(sensor, valve)
        self.sensor, self.valve = sensor, valve
        # The auxiliary channels' bank, owned by the sensor that reads them (ehss_rt.core.daq)
        self.aux = getattr(sensor, "aux", None)
        self.columns, units = run_columns(cfg["sensor"]["aux"])
        live_channels = LIVE_CHANNELS + tuple(s.name for s in signals(cfg["sensor"]["aux"])
                                              if s.live)
        self.supervisor = Supervisor({**cfg["safety"], "u_max_v": self.limit.u_max_v,
                                      "slew_v_per_s": self.limit.slew_v_per_s}, dt_s, valve,
                                     hold_valve=opts.dry_run, aux=self.aux)
        bind = getattr(controller, "bind_supervisor", None)
        if bind is not None:
            bind(self.supervisor)
        clock = rt.VirtualClock() if loop_cfg["clock"] == "virtual" else rt.RealClock(
            int(loop_cfg["spin_us"] * 1000))
        self.path: Path | None = None
        if cfg["record"]["enabled"]:
            self.path = Path(opts.record_path or cfg["record"]["path"]
                             or default_recording_path(cfg))
            self.path.parent.mkdir(parents=True, exist_ok=True)  # a directory, not a resource
        self.loop = Loop(
            clock=clock, sensor=sensor, valve=valve, controller=controller,
            reference=self.reference, supervisor=self.supervisor, recorder=None,
            rate_hz=loop_cfg["rate_hz"], duration_s=loop_cfg["duration_s"],
            relative_reference=cfg["reference"]["relative"],
            overrun_startup_cycles=loop_cfg["overrun_startup_cycles"],
            overrun_max_consecutive=loop_cfg["overrun_max_consecutive"],
            overrun_max_total=loop_cfg["overrun_max_total"],
            work_injector=opts.work_injector, stop=STOP, stop_baseline=opts.stop_baseline)
        if opts.console is not None and self.path is None:
            raise ConfigError("--console/--stream need the recording (record.enabled = true): "
                              "the console watches the loop through it")
        self.controller_cfg = controller_cfg
        self.header: dict[str, Any] = {
            "config": public(cfg), "versions": package_versions(), "dry_run": opts.dry_run,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": platform.node(),
            "rate_hz": loop_cfg["rate_hz"], "clock": loop_cfg["clock"],
            "controller_resolved": controller_cfg, "command_limit": self.limit.as_dict(),
            "units": units, "live_channels": live_channels, **(opts.header_extra or {}),
        }
        return self

    def activate(self) -> None:
        """Open the drivers, take the real-time resources, open the recording and start the
        console. If any step fails, everything taken so far is released (the valve made safe
        first) and the error propagates."""
        with ExitStack() as stack:
            self._take(stack)
            self._stack = stack.pop_all()  # held until deactivate()

    def _take(self, stack: ExitStack) -> None:
        cfg, loop_cfg, opts = self.cfg, self.cfg["loop"], self.options
        try:
            stack.enter_context(self.sensor)
            if self.valve is not self.sensor:
                stack.enter_context(self.valve)
        except ConfigError:  # a setting only the opened hardware can refuse
            raise
        except Exception as exc:
            raise _setup_failed("opening the drivers", exc) from exc
        # Whatever happens from here on, the valve ends safe (registered last: runs first);
        # through the supervisor, so that a refusal is noted for the summary.
        stack.callback(self.supervisor.make_valve_safe)
        # SIGINT and SIGTERM become operator stops (the CLI installs STOP at its start) unless
        # the process running the loop handles SIGTERM itself: a test runner's SIGTERM is a
        # cut suite (a timeout), not an operator stop to be judged by the cycles it ran.
        if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            old_handlers = install_stop_handlers()
            stack.callback(lambda: [signal.signal(s, h) for s, h in old_handlers.items()])
        if loop_cfg["clock"] == "real":
            self.rt_status = rt.setup(loop_cfg["priority"], loop_cfg["cpu"],
                                      loop_cfg["mlockall"], loop_cfg["gc_freeze"],
                                      loop_cfg["cpu_dma_latency"])
        else:
            self.rt_status = rt.setup(0, -1, False, loop_cfg["gc_freeze"])
        stack.callback(rt.restore, self.rt_status)
        self.header["rt_status"] = self.rt_status.as_dict()
        log.info("run.start", config=cfg.get("_source"), clock=loop_cfg["clock"],
                 rate_hz=loop_cfg["rate_hz"], controller=self.controller_cfg["kind"],
                 sensor=cfg["sensor"]["driver"], valve=cfg["valve"]["driver"],
                 dry_run=opts.dry_run, recording=str(self.path) if self.path else None,
                 **self.rt_status.as_dict())
        if self.path is not None:
            from ehss_rt.core.recorder import Recorder

            self.recorder = Recorder(self.path, self.columns, self.header,
                                     rate_hz=loop_cfg["rate_hz"], overwrite=True,
                                     extra_values=self.aux.values if self.aux else None)
        else:  # no file, but the metrics still need the run
            from ehss_rt.metrics import MetricsTrace

            self.recorder = MetricsTrace(self.loop.n_cycles)
        self.recorder.open()
        self.loop.recorder = self.recorder
        if opts.console is not None:
            from ehss_rt.console.live import LiveTuning

            try:
                self.live = LiveTuning(cfg, self.controller_cfg, self.controller,
                                       self.reference, self.supervisor, self.loop)
                stack.callback(self.live.stop)
                self.live.start(opts.console, self.path, opts.dry_run)
            except BaseException:
                self.recorder.close()  # nothing ran: the recording is only its header
                raise

    def execute(self) -> LoopStats:
        """The loop, from its first cycle to its last."""
        self.stats = self.loop.run()
        return self.stats

    def deactivate(self) -> int:
        """Valve safe, recording flushed and closed, console stopped, real-time resources
        and drivers released, in that order; the rows recorded. Idempotent."""
        stack, self._stack = self._stack, None
        if stack is None:
            return getattr(self, "rows", 0)
        with stack:
            try:
                self.supervisor.make_valve_safe()
            finally:  # nothing recorded is lost, whatever safe() did
                self.rows = self.recorder.close()
                if self.live is not None:
                    self.live.autosave(self.path)
        return self.rows

    def summarise(self) -> RunResult:
        """What happened, logged and returned: trips, driver errors, the valve's last word,
        the metrics of a run kept in memory."""
        sup, valve, stats, dry_run = self.supervisor, self.valve, self.stats, self.options.dry_run
        if sup.valve_unsafe_reason is None and not getattr(valve, "safe_confirmed", True):
            # The safe() that close() made, after the supervisor's last one.
            sup.valve_unsafe_reason = getattr(valve, "safe_reason", None) or "safe() in close()"
        driver_errors = []
        for obj in _guarded_drivers(self.sensor, valve):
            exc = getattr(obj, "last_exception", None)
            if exc is not None:
                reason = obj.last_exception_reason
                driver_errors.append(reason)
                log.error("driver.raised", driver=type(obj).__qualname__, reason=reason,
                          exc_info=exc)
        if sup.trip is not None and not dry_run:
            log.warning("trip", kind=sup.trip.kind, detail=sup.trip.detail,
                        cycle=sup.trip.cycle, t_s=sup.trip.t_s,
                        valve_safe_confirmed=sup.trip.valve_safe_confirmed, **sup.trip.values)
        if sup.valve_unsafe_reason is not None:
            log.warning("valve.not_confirmed_safe", reason=sup.valve_unsafe_reason,
                        action="use the hardware e-stop")
        metrics = trace = None
        if self.path is None:
            from ehss_rt.report import metrics_from_columns

            trace = self.recorder.columns()
            metrics = metrics_from_columns(trace, self.cfg["loop"]["rate_hz"])
        log.info("run.end", cycles=stats.cycles, skipped=stats.skipped,
                 overruns=stats.overruns, rows_recorded=self.rows, wall_s=round(stats.wall_s, 3))
        return RunResult(
            stats=stats, trip=sup.trip.as_dict() if sup.trip and not dry_run else None,
            would_trip=[dict(t.as_dict(), count=sup.would_trip_count[k])
                        for k, t in sup.would_trip.items()],
            rt_status=self.rt_status.as_dict(),
            recording=str(self.path) if self.path else None,
            cycles_planned=self.loop.n_cycles, periods_elapsed=self.loop.periods_elapsed,
            rows_recorded=self.rows, header=self.header, dry_run=dry_run,
            stopped_by_operator=STOP.count > self.options.stop_baseline,
            valve_safe_confirmed=sup.valve_unsafe_reason is None,
            valve_safe_reason=sup.valve_unsafe_reason, driver_errors=driver_errors,
            metrics=metrics, trace=trace,
            warnings=[dict(t.as_dict(), count=sup.warning_count[k])
                      for k, t in sup.warnings.items()])


def _resolve_controller_cfg(cfg: dict[str, Any], controller: Any) -> dict[str, Any] | None:
    """The controller section with b0 filled in where the config leaves it to the plant
    model; None when it would have to come from the model but the sensor is hardware (the
    configured plant model is not the rig: refused once the drivers have checked their own
    settings, before anything opens)."""
    controller_cfg = cfg["controller"]
    if controller is not None or controller_cfg["kind"] != "sta_do":
        return controller_cfg
    plant_cfg = {**cfg["plant"], "_base_dir": cfg.get("_base_dir", "")}
    b0 = controller_cfg["do"]["b0"]
    if b0 == B0_FROM_PLANT_FILE:
        from ehss_rt.plant import b0_from_plant_file

        b0 = b0_from_plant_file(plant_cfg)
    elif b0 is None:
        if cfg["sensor"]["driver"] != "sim" and not cfg["hil"]["server"]:
            return None
        from ehss_rt.plant import identify_input_gain

        try:
            b0 = identify_input_gain(plant_cfg)
        except ValueError as exc:
            raise ConfigError(str(exc).splitlines()[0]) from None
        if not b0 > 0.0:  # e.g. the one-way force of Eq. 9: both steps move the load out
            raise ConfigError(f"controller.do.b0: the open-loop test on the configured plant "
                              f"gives {b0:.3g} m/s/V, no gain both ways; set controller.do.b0")
    else:
        return controller_cfg
    return {**controller_cfg, "do": {**controller_cfg["do"], "b0": b0}}


def run(cfg: dict[str, Any], *, record_path: str | Path | None = None, dry_run: bool = False,
        work_injector: Any = None, wrap_drivers: Any = None,
        controller: Any = None, stop_baseline: int = 0, console: Any = None,
        header_extra: dict[str, Any] | None = None) -> RunResult:
    """Run one configured experiment. ``wrap_drivers(sensor, valve) -> (sensor, valve)`` lets
    fault injection sit between the loop and the drivers; ``controller`` replaces the
    configured law (identification runs an open-loop profile; a law with
    ``bind_supervisor`` gets the supervisor, to end its run with a controlled stop), and
    ``header_extra`` goes into the recording's header. Operator stops counted before
    ``stop_baseline`` belong to an earlier run in this process (the fault matrix).
    ``console`` (:class:`ehss_rt.console.ConsoleOptions`) starts the live console beside it."""
    stages = Run.configure(cfg, RunOptions(
        record_path=record_path, dry_run=dry_run, work_injector=work_injector,
        wrap_drivers=wrap_drivers, controller=controller, stop_baseline=stop_baseline,
        console=console, header_extra=header_extra))
    stages.activate()
    try:
        stages.execute()
    finally:
        stages.deactivate()
    return stages.summarise()


def percentile_from_hist(hist: list[int], q: float, max_value: float | None = None) -> float:
    """The q-quantile of a 1 us histogram, as the upper edge of its bin (a bound, never an
    understatement), capped at the largest value seen."""
    total = sum(hist)
    if total == 0:
        return float("nan")
    target = q * total
    running = 0
    for i, count in enumerate(hist):
        running += count
        if running >= target:
            edge = float(i + 1)
            return min(edge, max_value) if max_value is not None else edge
    return float(len(hist))


def timing_summary(stats: LoopStats) -> dict[str, Any]:
    def p(hist: list[int], q: float, top: float) -> float:
        return percentile_from_hist(hist, q, top)

    tet, wake, t_max, w_max = stats.tet_hist, stats.wake_hist, stats.tet_max_us, stats.wake_max_us
    return {
        "tet_us": {"p50": p(tet, 0.5, t_max), "p99": p(tet, 0.99, t_max), "max": t_max},
        "wake_latency_us": {"p50": p(wake, 0.5, w_max), "p99": p(wake, 0.99, w_max),
                            "p999": p(wake, 0.999, w_max), "max": w_max},
    }


def summarise(result: RunResult, cfg: dict[str, Any], plot: str | None) -> dict[str, Any]:
    from ehss_rt.report import control_metrics

    stats = result.stats
    out: dict[str, Any] = {}
    if result.recording:
        out.update(control_metrics(result.recording))
    elif result.metrics is not None:
        out.update(result.metrics)
    out.update(timing_summary(stats))
    out.update({
        "cycles": stats.cycles, "cycles_planned": result.cycles_planned,
        "periods_elapsed": result.periods_elapsed,
        "skipped": stats.skipped, "overruns": stats.overruns,
        "trip": result.trip, "clock": cfg["loop"]["clock"], "wall_s": stats.wall_s,
        "valve_safe_confirmed": result.valve_safe_confirmed,
        "valve_safe_reason": result.valve_safe_reason,
        "driver_errors": result.driver_errors,
        "simulated_s": result.periods_elapsed / cfg["loop"]["rate_hz"],
        "realtime_factor": (result.periods_elapsed / cfg["loop"]["rate_hz"]) / stats.wall_s
        if stats.wall_s > 0 else None,
        "rows_recorded": result.rows_recorded, "recording": result.recording, "plot": plot,
        "rt_status": result.rt_status, "controller": cfg["controller"]["kind"],
        "stopped_by_operator": result.stopped_by_operator,
    })
    if result.warnings:
        out["warnings"] = result.warnings
    if result.dry_run:
        out["dry_run"] = True
        out["would_trip"] = result.would_trip
    return out


def format_summary(summary: dict[str, Any]) -> str:
    def f(v: Any, fmt: str = "{:.4g}") -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return fmt.format(v)
        return str(v)

    rows = [
        ("controller", summary.get("controller")),
        ("clock", summary.get("clock")),
        ("cycles run / planned", f"{summary['cycles']} / {summary['cycles_planned']}"),
        ("skipped / overruns", f"{summary['skipped']} / {summary['overruns']}"),
        ("settled (2 % band)", summary.get("settled")),
        ("settling time [s]", summary.get("settling_time_s")),
        ("overshoot [%]", summary.get("overshoot_pct")),
        ("steady-state error [m]", summary.get("steady_state_error_m")),
        ("||u||_2 sum / integral", f"{f(summary.get('u_l2_sum'))} / {f(summary.get('u_l2_int'))}"),
        ("||u||_inf [V]", summary.get("u_inf")),
        ("||e||_1 sum / integral", f"{f(summary.get('e_l1_sum'))} / {f(summary.get('e_l1_int'))}"),
        ("TV(u) [V]", summary.get("u_total_variation")),
        ("TET p50 / p99 / max [us]", "{p50:.1f} / {p99:.1f} / {max:.1f}".format(
            **summary["tet_us"])),
        ("wake p50 / p99 / p99.9 / max [us]", "{p50:.1f} / {p99:.1f} / {p999:.1f} / {max:.1f}"
         .format(**summary["wake_latency_us"])),
        ("wall time [s]", summary.get("wall_s")),
        ("trip", summary["trip"]["kind"] + ": " + summary["trip"]["detail"]
         if summary.get("trip") else "none"),
        ("valve safe", "confirmed" if summary.get("valve_safe_confirmed", True) else
         f"NOT CONFIRMED ({summary.get('valve_safe_reason')}): use the hardware e-stop"),
        ("recording", summary.get("recording")),
        ("plot", summary.get("plot")),
    ]
    for t in summary.get("warnings", []):
        rows.append(("warning", f"{t['kind']} at t = {t['t_s']:.3f} s (cycle {t['cycle']}, "
                     f"x{t['count']}): {t['detail']}"))
    if summary.get("dry_run"):
        for t in summary.get("would_trip", []):
            rows.append(("would trip", f"{t['kind']} at t = {t['t_s']:.3f} s (cycle {t['cycle']},"
                         f" x{t['count']}): {t['detail']}"))
        if not summary.get("would_trip"):
            rows.append(("would trip", "nothing"))
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"  {name:<{width}}  {f(value)}" for name, value in rows)
