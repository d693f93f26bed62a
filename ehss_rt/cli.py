"""``ehss-rt``: run, dry-run, report, latency, model, plant-server, identify, faults, sweep,
tune."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ehss_rt.config import ConfigError, load_config
from ehss_rt.core.safety import EXIT_DRIVER_ERROR, EXIT_VALVE_NOT_SAFE

EXIT_CONFIG = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line and exit 2, like a bad config
        raise ConfigError(f"{self.prog}: {message}")


def _print_json(obj: Any) -> None:
    """One JSON object on stdout; NaN and infinities (not JSON) as null."""
    from ehss_rt.report import jsonable

    print(json.dumps(jsonable(obj)))


def _add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", help="run config (default: bench-sim.toml)")
    p.add_argument("--duration", type=float, metavar="S", help="run length in seconds")
    p.add_argument("--controller", metavar="KIND", help="sta | sta_do | ntsm | pid")
    p.add_argument("--clock", choices=("real", "virtual"))
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override any config value (repeatable)")
    p.add_argument("--record", metavar="PATH", help="recording file")
    p.add_argument("--plot", metavar="PATH", help="PNG file (default: beside the recording)")
    p.add_argument("--no-plot", action="store_true", help="do not write a PNG")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--quiet", action="store_true", help="no status line")
    p.add_argument("--console", metavar="[HOST:]PORT",
                   help="live console (web page + API) on HOST:PORT (default host 127.0.0.1)")
    p.add_argument("--console-token-file", metavar="PATH",
                   help="operator token ([NAME:]SECRET, first line) for every write, from a "
                        "file of mode 0600 (default: $EHSS_RT_CONSOLE_TOKEN, else one is "
                        "generated and printed)")
    # refused with its reason: a secret in argv is in /proc/PID/cmdline for every local user
    p.add_argument("--console-token", help=argparse.SUPPRESS)
    p.add_argument("--console-allow-host", action="append", default=[], metavar="NAME",
                   help="a Host name a browser may reach the console by, beyond loopback "
                        "names and the bind address (repeatable)")
    p.add_argument("--stream", metavar="udp://HOST:PORT",
                   help="stream channels as PlotJuggler UDP JSON")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ehss-rt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_run_args(sub.add_parser("run", help="run the loop (default: bench run on the "
                                             "simulated plant)"))
    dry = sub.add_parser("dry-run", help="everything live but the valve, held safe")
    _add_run_args(dry)
    dry.add_argument("--fault", action="append", default=[], metavar="KIND@T",
                     help="inject a fault at time T s (simulated plant or any driver)")
    rep = sub.add_parser("report", help="metrics, plot and exports from a recording")
    rep.add_argument("recording")
    rep.add_argument("--plot", metavar="PNG")
    rep.add_argument("--csv", metavar="PATH")
    rep.add_argument("--mat", metavar="PATH")
    rep.add_argument("--mf4", metavar="PATH", help="ASAM MDF 4 (needs the mdf extra)")
    rep.add_argument("--json", action="store_true")
    lat = sub.add_parser("latency", help="the loop's timing alone (like latency-test)")
    lat.add_argument("--rate", type=float, default=1000.0, metavar="HZ")
    lat.add_argument("--seconds", type=float, default=10.0, metavar="S")
    lat.add_argument("--priority", type=int, default=80)
    lat.add_argument("--spin-us", type=float, default=150.0)
    lat.add_argument("--no-cpu-dma-latency", action="store_true",
                     help="do not hold /dev/cpu_dma_latency at 0 (cyclictest still does)")
    lat.add_argument("--json", action="store_true")
    mod = sub.add_parser("model", help="a1..a10 of the configured plant beside the paper's")
    mod.add_argument("config", nargs="?")
    mod.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    mod.add_argument("--json", action="store_true")
    srv = sub.add_parser("plant-server", help="the plant in its own process, speaking a "
                                              "protocol (HIL)")
    srv.add_argument("config", nargs="?")
    srv.add_argument("--protocol", required=True,
                     choices=("modbus-tcp", "modbus-rtu", "serial", "can"))
    srv.add_argument("--host", default="127.0.0.1")
    srv.add_argument("--port", type=int, default=0, help="TCP port (0 = any free one)")
    srv.add_argument("--unit", type=int, default=1, help="Modbus device id")
    srv.add_argument("--received", metavar="CSV", help="log every valve write received")
    srv.add_argument("--fault", metavar="KIND@T", help="misbehave from time T s")
    srv.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    idn = sub.add_parser("identify", help="the rig's own plant from open-loop tests, limits "
                                          "live: a plant parameter file")
    idn.add_argument("config", nargs="?", help="what to run the tests on (default: the bench)")
    idn.add_argument("--schedule", default="default", metavar="NAME|FILE",
                     help="default | paper | a schedule TOML file")
    idn.add_argument("--dry-run", action="store_true",
                     help="show the plan and the predicted travel; move nothing")
    idn.add_argument("--from", dest="recordings", nargs="+", metavar="REC",
                     help="fit these open-loop recordings; run nothing")
    idn.add_argument("--out", metavar="FILE", help="the identified plant file (TOML)")
    idn.add_argument("--prior", metavar="FILE",
                     help="parameter file to start from (default: the config's plant.parameters)")
    idn.add_argument("--fit", metavar="NAMES", help="comma-separated parameters to fit "
                     "(default: beta,omega,b_l,i_fs,tau; add u_db, f_c for the valve's dead "
                     "band and Coulomb friction)")
    idn.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI",
                     help="search box of a fitted parameter, plant units (repeatable)")
    idn.add_argument("--holdout", metavar="NAMES",
                     help="comma-separated tests to predict, not fit (default: the schedule's)")
    idn.add_argument("--record-dir", metavar="DIR", help="where the test recordings go")
    idn.add_argument("--no-plot", action="store_true")
    idn.add_argument("--clock", choices=("real", "virtual"))
    idn.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    idn.add_argument("--json", action="store_true")
    for name, text in (("sweep", "run a spec's box of points (plants, sensors, disturbances, "
                                 "controllers) and summarise them"),
                       ("tune", "find gains for the worst point of a spec's box")):
        sw = sub.add_parser(name, help=text)
        sw.add_argument("spec", help="sweep spec (TOML)")
        sw.add_argument("--samples", type=int, metavar="N", help="resize an lhs spec")
        sw.add_argument("--engine", choices=("local", "dask"), default="local")
        sw.add_argument("--scheduler", metavar="tcp://HOST:8786",
                        help="dask scheduler (default: a LocalCluster on this machine)")
        sw.add_argument("--workers", type=int, metavar="N", help="processes (default: all "
                        "cores)")
        sw.add_argument("--batch-size", type=int, metavar="N", help="points per batch")
        sw.add_argument("--out", metavar="DIR", help=f"output directory (default: {name}s/"
                        "<time>-<spec>)")
        sw.add_argument("--no-plots", action="store_true")
        sw.add_argument("--no-progress", action="store_true", help="no progress bar")
        sw.add_argument("--json", action="store_true", help="one JSON object on stdout")
        if name == "tune":
            sw.add_argument("--maxiter", type=int, metavar="N", help="generations")
            sw.add_argument("--popsize", type=int, metavar="N", help="population factor")
            sw.add_argument("--holdout", type=int, metavar="N",
                            help="held-out points for the before/after report")
    cmp_ = sub.add_parser("compare", help="the paper's metrics of recordings side by side; "
                                          "--paper table2: the paper's Table 2 on the bench")
    cmp_.add_argument("recordings", nargs="*", metavar="REC")
    cmp_.add_argument("--paper", choices=("table2",),
                      help="run the paper's scenario with STA and STA+DO beside its table")
    cmp_.add_argument("--config", help="--paper: the run config (default: bench-sim.toml)")
    cmp_.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                      help="--paper: override a config value (repeatable)")
    cmp_.add_argument("--plot", metavar="PNG", help="overlay of position, error and command")
    cmp_.add_argument("--json", action="store_true")
    doc = sub.add_parser("doctor", help="check the rig PC and the configured I/O before "
                                        "anything moves (reads only)")
    doc.add_argument("config", nargs="?", help="run config (default: bench-sim.toml)")
    doc.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    doc.add_argument("--root", default="/", metavar="DIR",
                     help="read the kernel's files under DIR (a captured tree)")
    doc.add_argument("--latency-s", type=float, default=2.0, metavar="S",
                     help="length of the latency test (0 = skip)")
    doc.add_argument("--json", action="store_true")
    flt = sub.add_parser("faults", help="run the fault-injection matrix")
    flt.add_argument("--json", action="store_true")
    flt.add_argument("--paths", default="sim,modbus-tcp,modbus-rtu,serial,can",
                     help="comma-separated: sim, modbus-tcp, modbus-rtu, serial, can")
    return parser


def _run_overrides(args: argparse.Namespace) -> list[str]:
    """The shorthand flags, then every --set (so an explicit --set has the last word)."""
    sets: list[str] = []
    if args.duration is not None:
        sets.append(f"loop.duration_s={args.duration!r}")
    if args.controller is not None:
        sets.append(f"controller.kind={json.dumps(args.controller)}")
    if args.clock is not None:
        sets.append(f"loop.clock={json.dumps(args.clock)}")
    return sets + list(args.set)


def cmd_run(args: argparse.Namespace, dry_run: bool = False) -> int:
    cfg = load_config(args.config, _run_overrides(args))
    from ehss_rt.report import plot
    from ehss_rt.runner import format_summary, run, summarise

    if cfg["record"]["enabled"] and not args.record:
        from ehss_rt.runner import default_recording_path

        args.record = str(cfg["record"]["path"] or default_recording_path(cfg))
    if args.console_token is not None:
        raise ConfigError("--console-token: a secret on the command line is readable by every "
                          "local user (/proc/PID/cmdline); put it in EHSS_RT_CONSOLE_TOKEN or "
                          "in a file of mode 0600 given with --console-token-file")
    console = None
    if args.console is not None or args.stream is not None:
        from ehss_rt.console import make_options

        console = make_options(args.console, args.stream, args.console_token_file,
                               args.console_allow_host)
    wrap = work = None
    if dry_run and args.fault:
        from ehss_rt.faults import parse_faults, work_injector_for, wrapper_for

        specs = parse_faults(args.fault)
        wrap, work = wrapper_for(specs, cfg), work_injector_for(specs, cfg)
    with _hil_server(cfg) as cfg_live:
        status = _start_status(args, cfg_live)
        try:
            result = run(cfg_live, record_path=args.record, dry_run=dry_run, wrap_drivers=wrap,
                         work_injector=work, console=console)
        finally:
            if status is not None:
                status.terminate()
                status.wait()
    png = None
    if result.recording and cfg["record"]["plot"] and not args.no_plot:
        png = plot(result.recording, args.plot or Path(result.recording).with_suffix(".png"))
    summary = summarise(result, cfg, png)
    if args.json:
        _print_json(summary)
    else:
        title = "dry run (valve held safe)" if dry_run else "run"
        print(f"ehss-rt {title}: {cfg['_source']}")
        print(format_summary(summary))
    return _exit_code(result.valve_safe_confirmed, result.valve_safe_reason, result.trip)


def _exit_code(valve_safe_confirmed: bool, valve_safe_reason: str | None,
               trip: dict[str, Any] | None) -> int:
    """A valve not confirmed safe outranks everything: the operator must act on it."""
    if not valve_safe_confirmed:
        print(f"ehss-rt: WARNING: the valve was NOT confirmed safe ({valve_safe_reason}): it "
              "may still be live. Use the hardware e-stop.", file=sys.stderr)
        return EXIT_VALVE_NOT_SAFE
    if trip:
        return int(trip["exit_code"])
    return 0


class _hil_server:  # noqa: N801 - used as a context manager, reads like a function
    def __init__(self, cfg: dict[str, Any], extra: list[str] | None = None) -> None:
        self.cfg = cfg
        self.extra = extra  # more plant-server arguments
        self.server: Any = None

    def __enter__(self) -> dict[str, Any]:
        if not self.cfg["hil"]["server"]:
            return self.cfg
        from ehss_rt.hil.launch import start_server

        self.server, cfg = start_server(self.cfg, self.extra)
        return cfg

    def __exit__(self, *exc: object) -> None:
        if self.server is not None:
            self.server.stop()


def _start_status(args: argparse.Namespace, cfg: dict[str, Any]) -> Any:
    if args.quiet or args.json or not cfg["record"]["enabled"] or cfg["loop"]["status_hz"] <= 0:
        return None
    if cfg["loop"]["clock"] == "virtual":
        return None  # over in a moment; the summary says it all
    from ehss_rt.status import start_status_process

    return start_status_process(args, cfg)


def cmd_report(args: argparse.Namespace) -> int:
    from ehss_rt.core.recorder import read_events
    from ehss_rt.report import control_metrics, export_csv, export_mat, plot

    path = Path(args.recording)
    if not path.is_file():
        raise ConfigError(f"recording not found: {path}")
    if args.mf4:  # before any other output: without asammdf, one line and nothing else
        from ehss_rt.mf4 import MdfUnavailable, require

        try:
            require()
        except MdfUnavailable as exc:
            raise ConfigError(str(exc)) from None
    if path.suffix == ".npz":  # a sweep's table (results.npz): MF4 is its one export here
        if not args.mf4 or args.plot or args.csv or args.mat:
            raise ConfigError(f"{path}: a sweep table takes --mf4 only")
        from ehss_rt.mf4 import export_table_mf4

        try:
            saved = export_table_mf4(path, args.mf4)
        except ValueError as exc:
            raise ConfigError(str(exc).splitlines()[0]) from None
        if args.json:
            _print_json({"mf4": saved})
        else:
            print(f"  mf4  {saved}")
        return 0
    out: dict[str, Any] = control_metrics(path)
    out["events"] = read_events(path)
    if args.plot:
        out["plot"] = plot(path, args.plot)
    if args.csv:
        out["csv"] = export_csv(path, args.csv)
    if args.mat:
        out["mat"] = export_mat(path, args.mat)
    if args.mf4:
        from ehss_rt.mf4 import export_mf4

        out["mf4"] = export_mf4(path, args.mf4)
    if args.json:
        _print_json(out)
    else:
        events = out.pop("events")
        width = max(len(k) for k in out)
        for key, value in out.items():
            print(f"  {key:<{width}}  {value}")
        for e in events:
            print(f"  event  cycle {e.get('cycle')}  t {e.get('t_s')} s  {e.get('name')}: "
                  f"{e.get('old')} -> {e.get('new')}  ({e.get('who')})"
                  + (f"  {e.get('detail') or e['reason']}" if e.get("detail") or e.get("reason")
                     else ""))
    return 0


def cmd_latency(args: argparse.Namespace) -> int:
    from ehss_rt.latency import format_latency, measure

    out = measure(args.rate, args.seconds, args.priority, args.spin_us,
                  dma_latency=not args.no_cpu_dma_latency)
    if args.json:
        _print_json(out)
    else:
        print(format_latency(out))
    return 0


def cmd_model(args: argparse.Namespace) -> int:
    from ehss_rt.plant import format_model_report, model_report

    cfg = load_config(args.config, args.set)
    report = model_report({**cfg["plant"], "_base_dir": cfg["_base_dir"]})
    if args.json:
        _print_json(report)
    else:
        print(format_model_report(report))
    return 0


def cmd_plant_server(args: argparse.Namespace) -> int:
    from ehss_rt.hil import load_server

    cfg = load_config(args.config or _default_hil_config(args.protocol), args.set)
    options = {"host": args.host, "port": args.port, "unit": args.unit,
               "received": args.received, "fault": args.fault}
    return int(load_server(args.protocol)(cfg, options) or 0)


def _default_hil_config(protocol: str) -> str:
    return f"hil-{protocol}.toml"


def cmd_identify(args: argparse.Namespace) -> int:
    from ehss_rt.identify import format_result, identify_plant, parse_bounds

    # An injected test disturbance is a closed-loop scenario, not part of the plant: off on the
    # simulated plant and in a HIL server's plant (a --set can turn it back on).
    sets = ["disturbance.kind=none"] + (
        [f"loop.clock={json.dumps(args.clock)}"] if args.clock else []) + list(args.set)
    cfg = load_config(args.config, sets)
    bounds = parse_bounds(args.bound)
    kwargs: dict[str, Any] = {
        "schedule": args.schedule, "recordings": args.recordings, "out": args.out,
        "prior_file": args.prior, "bounds": bounds, "record_dir": args.record_dir,
        "fit_names": [n.strip() for n in args.fit.split(",") if n.strip()] if args.fit
        else None,
        "holdout": [n.strip() for n in args.holdout.split(",") if n.strip()]
        if args.holdout is not None else None,
        "plot": not args.no_plot,
    }
    if args.recordings or args.dry_run:
        out = identify_plant(cfg, dry_run=args.dry_run, **kwargs)
    else:
        # Refuse a bad schedule or bound before a HIL server even starts.
        identify_plant(cfg, dry_run=True, **kwargs)
        with _hil_server(cfg, ["--set", "disturbance.kind=none"]) as cfg_live:
            out = identify_plant(cfg_live, **kwargs)
    if args.json:
        _print_json(out)
    elif out.get("dry_run"):
        print(out["plan_text"])
    elif out.get("trip"):
        print(f"ehss-rt identify: stopped: {out['trip']['kind']}: {out['trip']['detail']} "
              f"(recordings in {out.get('record_dir')})")
    elif not out.get("valve_safe_confirmed", True):
        print(f"ehss-rt identify: stopped (recordings in {out.get('record_dir')})")
    else:
        print(format_result(out))
    return _exit_code(out.get("valve_safe_confirmed", True), out.get("valve_safe_reason"),
                      out.get("trip"))


def _sweep_common(args: argparse.Namespace) -> None:
    for flag in ("samples", "workers", "batch_size"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise ConfigError(f"--{flag.replace('_', '-')} {value}: must be >= 1")
    if args.scheduler and args.engine != "dask":
        raise ConfigError("--scheduler needs --engine dask")


def _quiet_log() -> None:
    """Trips are what a sweep measures: its table has them; per-run warnings would bury it."""
    import os

    from ehss_rt.log import configure

    configure(os.environ.get("EHSS_RT_LOG", "error"))


def cmd_sweep(args: argparse.Namespace) -> int:
    _sweep_common(args)
    _quiet_log()
    from ehss_rt.sweep import load_spec, run_sweep
    from ehss_rt.sweep.results import format_summary

    spec = load_spec(args.spec, args.samples)
    out = run_sweep(spec, engine=args.engine, workers=args.workers, batch_size=args.batch_size,
                    scheduler=args.scheduler, out_dir=Path(args.out) if args.out else None,
                    progress=False if args.no_progress else None, plots=not args.no_plots)
    if args.json:
        _print_json(out)
    else:
        print(f"ehss-rt sweep: {spec.path.name}: {out['points']} points "
              f"({out['duration_s']:g} s each) in {out['wall_s']:.1f} s on {out['workers']} "
              f"{out['engine']} workers")
        print(format_summary(out["summary"]))
        for f in out["failed_batches"]:
            print(f"  batch {f['batch']} failed ({len(f['rows'])} points): {f['error']}")
        print(f"  results: {out['out_dir']}")
    return 1 if out["failed_batches"] else 0


def cmd_tune(args: argparse.Namespace) -> int:
    _sweep_common(args)
    _quiet_log()
    from ehss_rt.sweep import load_spec
    from ehss_rt.sweep.tune import format_tune, tune

    spec = load_spec(args.spec, args.samples)
    out = tune(spec, engine=args.engine, workers=args.workers, scheduler=args.scheduler,
               out_dir=Path(args.out) if args.out else None, maxiter=args.maxiter,
               popsize=args.popsize, holdout=args.holdout,
               progress=False if args.no_progress else None, plots=not args.no_plots)
    if args.json:
        _print_json(out)
    else:
        print(format_tune(out))
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from ehss_rt import compare

    if args.paper:
        if args.recordings or args.plot:
            raise ConfigError("compare --paper runs its own two runs: give no recordings or "
                              "--plot")
        _quiet_log()
        out = compare.paper_table2(args.config, args.set)
        text = compare.format_table2
    else:
        if not args.recordings:
            raise ConfigError("compare: give one or more recordings, or --paper table2")
        if args.config or args.set:
            raise ConfigError("compare: --config and --set go with --paper")
        for rec in args.recordings:
            if not Path(rec).is_file():
                raise ConfigError(f"recording not found: {rec}")
        try:
            out = compare.compare(args.recordings, args.plot)
        except ValueError as exc:  # not a recording, or one without a live cycle
            raise ConfigError(str(exc).splitlines()[0]) from None
        text = compare.format_compare
    if args.json:
        _print_json(out)
    else:
        print(text(out))
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    from ehss_rt.doctor import Host, doctor, format_doctor

    cfg = load_config(args.config, args.set)
    if not Path(args.root).is_dir():
        raise ConfigError(f"--root: no such directory: {args.root}")
    # A HIL config's endpoints exist once its plant server runs: check them against it.
    with _hil_server(cfg) as cfg_live:
        out = doctor(cfg_live, Host(args.root), latency_s=args.latency_s)
    try:
        if args.json:
            _print_json(out)
        else:
            print(format_doctor(out))
    except BrokenPipeError:  # `doctor | head` still exits with the verdict
        _reader_left()
    return 0 if out["ok"] else 1


def cmd_faults(args: argparse.Namespace) -> int:
    import os

    from ehss_rt.faults import format_matrix, run_matrix
    from ehss_rt.log import configure

    # Every row trips on purpose: the table says so; the per-trip warnings would only bury it.
    configure(os.environ.get("EHSS_RT_LOG", "error"))

    rows = run_matrix([p.strip() for p in args.paths.split(",") if p.strip()])
    if args.json:
        _print_json(rows)
    else:
        print(format_matrix(rows))
    return 0 if all(r["pass"] for r in rows) else 1


def _reader_left() -> None:
    """stdout's reader is gone: send the rest (and the exit's flush) to /dev/null."""
    import os

    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    if words and words[0] in ("run", "dry-run", "faults", "identify"):
        # First thing: from here on a SIGTERM or Ctrl-C is an operator stop, counted and acted
        # on by the loop (at once if it came before the loop started), never a kill mid-way.
        from ehss_rt.runner import install_stop_handlers

        install_stop_handlers()
    try:
        args = build_parser().parse_args(argv)
        if args.command == "run":
            return cmd_run(args)
        if args.command == "dry-run":
            return cmd_run(args, dry_run=True)
        if args.command == "report":
            return cmd_report(args)
        if args.command == "latency":
            return cmd_latency(args)
        if args.command == "model":
            return cmd_model(args)
        if args.command == "plant-server":
            return cmd_plant_server(args)
        if args.command == "faults":
            return cmd_faults(args)
        if args.command == "identify":
            return cmd_identify(args)
        if args.command == "sweep":
            return cmd_sweep(args)
        if args.command == "tune":
            return cmd_tune(args)
        if args.command == "compare":
            return cmd_compare(args)
        if args.command == "doctor":
            return cmd_doctor(args)
    except ConfigError as exc:
        print(f"ehss-rt: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    # `ehss-rt ... | head`: the reader left; not an error of ours. Before `except Exception`,
    # which would catch it first and re-raise it.
    except BrokenPipeError:
        _reader_left()
        return 0
    except Exception as exc:
        from ehss_rt.runner import DriverSetupError

        if not isinstance(exc, DriverSetupError):
            raise
        # The traceback is in the log (logged where it was caught); one line here.
        print(f"ehss-rt: error: {exc} (not a config error; the traceback is in the log above)",
              file=sys.stderr)
        return EXIT_DRIVER_ERROR
    except KeyboardInterrupt:
        return 130
    return EXIT_CONFIG


if __name__ == "__main__":
    sys.exit(main())
