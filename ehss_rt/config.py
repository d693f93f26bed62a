"""Run configuration: a typed schema, TOML loading, ``--set`` overrides and validation.

Every key the controller reads is declared here (or, for a driver's own options, in the
driver class's ``OPTIONS``), with its type, unit and range. Loading merges, in order: the
schema defaults, the TOML file, then ``--set section.key=value`` overrides. Anything wrong
raises :class:`ConfigError` with one line that names the key; the CLI prints that line and
exits with code 2.
"""

from __future__ import annotations

import copy
import difflib
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ehss_rt.resources import config_path
from ehss_rt.schema import ConfigError, Key

DEFAULT_CONFIG = "bench-sim.toml"

# Sensors whose samples carry the load velocity (only the simulated plant knows it).
VELOCITY_SENSORS = ("sim",)


Schema = dict[str, "Key | Schema"]


def _pos(doc: str, default: float, unit: str = "", **kw: Any) -> Key:
    return Key(float, default, doc, unit, min=0.0, min_exclusive=True, **kw)


LOOP = {
    "rate_hz": Key(float, 1000.0, "control rate", "Hz", min=1.0, max=20000.0),
    "clock": Key(str, "real", "real: sleep to absolute deadlines; virtual: as fast as possible",
                 choices=("real", "virtual")),
    "duration_s": _pos("run length", 30.0, "s", max=86400.0),
    "spin_us": Key(float, 150.0, "sleep until this long before the deadline, then spin", "us",
                   min=0.0, max=5000.0),
    "priority": Key(int, 80, "SCHED_FIFO priority (0 = do not ask)", min=0, max=99),
    "cpu": Key(int, -1, "CPU to pin the loop to (-1 = do not pin)", min=-1, max=1023),
    "mlockall": Key(bool, True, "lock the process's memory (avoid page faults)"),
    "gc_freeze": Key(bool, True, "gc.freeze() + gc.disable() for the run"),
    "cpu_dma_latency": Key(bool, True, "hold /dev/cpu_dma_latency at 0 for the run (no deep "
                           "C-states: the CPU wakes for the deadline without exit latency)"),
    "overrun_startup_cycles": Key(int, 20, "overruns ignored during the first N cycles", min=0),
    "overrun_max_consecutive": Key(int, 5, "consecutive overruns that end the run", min=1),
    "overrun_max_total": Key(int, 200, "overruns in a run that end it", min=1),
    "status_hz": Key(float, 2.0, "status line rate (0 = none)", "Hz", min=0.0, max=20.0),
}

PLANT = {
    "model": Key(str, "full", "full 7-state model or the interval model (Eq. 23)",
                 choices=("full", "interval")),
    "front_end": Key(str, "amplifier", "amplifier: DHZO current loop; coil: Eq. 8 (paper)",
                     choices=("amplifier", "coil")),
    "force": Key(str, "two_solenoid", "solenoid force: two_solenoid, sign(i) i^2 (a 4/3 "
                 "valve); paper: i^2 as Eq. 9 (one way)", choices=("two_solenoid", "paper")),
    "pressure_dynamics": Key(str, "chambers", "full model: chambers, Eq. 13/14 per chamber; "
                             "paper: Eq. 17/22d as printed (two sign slips)",
                             choices=("chambers", "paper")),
    "parameters": Key(str, "plant-paper.toml", "physical parameters file"),
    "substeps": Key(int, 4, "RK4 substeps per control period", min=1, max=1000),
    "initial_position_m": Key(float, 0.05, "load position at start", "m", min=0.0, max=0.3),
    "initial_p2_fraction": Key(float, 0.5, "p2 at start as a fraction of p_s", min=0.0, max=1.0),
    # Absent: the parameter file's i_fs and tau (an identified plant file carries its own).
    "i_fs_a": Key(float, None, "amplifier full-scale coil current at 10 V (default: the "
                  "parameter file's i_fs)", "A", min=0.0, min_exclusive=True, max=5.0,
                  optional=True),
    "tau_s": Key(float, None, "amplifier current-loop lag (default: the parameter file's tau)",
                 "s", min=0.0, min_exclusive=True, max=1.0, optional=True),
    "coefficients": Key(str, "mid", "interval model a_i: mid | random | corner:xxxxxx"),
    "seed": Key(int, 0, "seed for coefficients = random"),
    # One point of a sweep, or a what-if: replace entries of the parameter file, or
    # interval-model coefficients, without writing a new file.
    "params": {name: Key(float, None, "override of the parameter file's value", optional=True,
                         min=0.0, min_exclusive=True)
               for name in ("N", "R1", "R2", "R", "i_rated", "m_s", "b", "k", "x_s_max", "bore",
                            "rod", "stroke", "m_l", "b_l", "p_s", "beta", "c_d", "rho", "omega",
                            "v_i", "v_f", "v_p1", "v_p2", "i_fs", "tau")}
    | {"f_c": Key(float, None, "Coulomb friction of the load (not the paper's; 0 = none)", "N",
                  optional=True, min=0.0),
       "u_db": Key(float, None, "valve dead band at its input (not the paper's; 0 = none)", "V",
                   optional=True, min=0.0, max=9.99)},
    "a": {f"a{k}": Key(float, None, "interval-model coefficient (replaces the box's pick)",
                       optional=True) for k in range(1, 11)},
}

DISTURBANCE = {
    "kind": Key(str, "sine", "input-channel disturbance added to the valve command (simulation)",
                choices=("none", "sine")),
    "amplitude_v": Key(float, 0.1, "disturbance amplitude", "V", min=0.0, max=10.0),
    "frequency_hz": Key(float, 2.0, "disturbance frequency (paper: 4 pi rad/s)", "Hz", min=0.0),
}

REFERENCE = {
    "kind": Key(str, "step", "reference generator",
                choices=("step", "pulse", "ramp", "sine", "csv")),
    "relative": Key(bool, True, "add the reference to the position measured at start"),
    "offset_m": Key(float, 0.0, "reference offset", "m"),
    "amplitude_m": Key(float, 0.1, "step / pulse / sine amplitude", "m"),
    "start_s": Key(float, 0.0, "time of the step (or start of the profile)", "s", min=0.0),
    "period_s": _pos("pulse / sine period", 10.0, "s"),
    "width_pct": Key(float, 20.0, "pulse width", "%", min=0.0, max=100.0),
    "rate_mps": Key(float, 0.01, "ramp rate", "m/s"),
    "file": Key(str, "", "CSV profile: columns t_s, position_m (linear interpolation)"),
}

SAFETY = {
    "u_max_v": _pos("command clamp; the run uses the smaller of this and valve.limit_v, for "
                    "the supervisor and the law's anti-windup", 10.0, "V", max=10.0),
    "position_min_m": Key(float, 0.005, "soft limit, low", "m", min=0.0, max=0.3),
    "position_max_m": Key(float, 0.295, "soft limit, high", "m", min=0.0, max=0.3),
    "velocity_max_mps": Key(float, 0.5, "load speed limit (0 = off)", "m/s", min=0.0),
    "slew_v_per_s": Key(float, 0.0, "command slew limit (0 = off); the run uses the tighter "
                        "of this and valve.slew_v_per_s", "V/s", min=0.0),
    "stale_cycles": Key(int, 5, "cycles without a new sample that trip", min=1),
    "frozen_cycles": Key(int, 0, "cycles of an unchanged value that trip (0 = off)", min=0),
    "startup_healthy_cycles": Key(int, 10, "healthy samples needed before enable", min=1),
    "startup_ramp_s": Key(float, 0.05, "command ramp-in after enable", "s", min=0.0, max=10.0),
    "stop_ramp_s": Key(float, 0.5, "command ramp-out on an operator stop", "s", min=0.0,
                       max=10.0),
    "tail_s": Key(float, 0.5, "recording goes on this long after a trip", "s", min=0.0,
                  max=60.0),
    "pressure_max_pa": Key(float, None, "over-pressure trip on every pressure channel of "
                           "sensor.aux (a channel's own pressure_max_pa replaces it)", "Pa",
                           min=0.0, min_exclusive=True, optional=True),
    "oil_temp_warn_c": Key(float, None, "oil temperature (sensor.aux oil_temp_c) that warns",
                           "degC", optional=True),
    "oil_temp_max_c": Key(float, None, "oil temperature that trips", "degC", optional=True),
}

RECORD = {
    "enabled": Key(bool, True, "record every cycle"),
    "path": Key(str, "", "recording file ('' = runs/<timestamp>-<controller>.ehrec)"),
    "plot": Key(bool, True, "write a PNG beside the recording at the end"),
}

DRIVER = {
    "driver": Key(str, "sim", "driver name (drivers.SENSORS / drivers.VALVES)"),
}

AUX = Key(list, [], "auxiliary analog channels, one [[sensor.aux]] table each "
          "(ehss_rt/core/daq.py, docs/daq.md)")
# The drivers that carry them (serial ADC and CAN: not yet).
AUX_DRIVERS = ("sim", "modbus")

HIL = {
    "server": Key(str, "", "plant server to start as a child process ('' = none)",
                  choices=("", "modbus-tcp", "modbus-rtu", "serial", "can")),
    "args": Key(list, [], "extra arguments for ehss-rt plant-server"),
    "ready_timeout_s": _pos("how long to wait for the server to answer", 10.0, "s"),
}


#: ``controller.do.b0``'s word for "the input gain of the identified plant file configured as
#: plant.parameters" (ehss_rt.runner resolves it; docs/identification.md).
B0_FROM_PLANT_FILE = "from-plant-file"


@dataclass(frozen=True)
class _GainOrWord(Key):
    """A positive number, absent, or one word (``B0_FROM_PLANT_FILE``)."""

    word: str = ""

    def check(self, dotted: str, value: Any) -> Any:
        if isinstance(value, str):
            if value == self.word:
                return value
            raise ConfigError(f"{dotted}: {value!r} is neither a number nor {self.word!r}")
        return super().check(dotted, value)


# Keys of [controller] whose allowed values are narrower than their default's type says.
CONTROLLER_KEYS: dict[str, Key] = {
    "do.b0": _GainOrWord(float, None, "the DO's nominal input gain; absent: from the configured "
                         f"plant model (simulation and HIL only); {B0_FROM_PLANT_FILE!r}: from "
                         "plant.parameters, a file `ehss-rt identify` wrote", "m/s/V",
                         min=0.0, min_exclusive=True, optional=True, word=B0_FROM_PLANT_FILE),
    "kind": Key(str, "sta_do", "control law", choices=("sta", "sta_do", "ntsm", "pid")),
    "preset": Key(str, "simulation", "gain preset: Section 6 or Section 8 of the paper",
                  choices=("simulation", "experiment")),
    "sta.discretization": Key(str, "euler", "euler (the paper's) or implicit",
                              choices=("euler", "implicit")),
    "differentiator.discretization": Key(str, "euler", "euler or implicit",
                                         choices=("euler", "implicit")),
    "do.form": Key(str, "practical", "practical (b0, low-pass) or paper (Eq. 39/41/42)",
                   choices=("practical", "paper")),
    "ntsm.velocity": Key(str, "differentiator", "e' from the differentiator, or the true "
                         "velocity (simulation only)", choices=("differentiator", "true")),
}


def controller_schema() -> Schema:
    from ehss_rt.control import CONTROLLER_DEFAULTS

    return _schema_from_defaults(CONTROLLER_DEFAULTS, "controller")


def _schema_from_defaults(defaults: Mapping[str, Any], where: str) -> Schema:
    schema: Schema = {}
    for name, value in defaults.items():
        dotted = f"{where}.{name}".removeprefix("controller.")
        if dotted in CONTROLLER_KEYS and where.startswith("controller"):
            schema[name] = CONTROLLER_KEYS[dotted]
        elif isinstance(value, Key):
            schema[name] = value
        elif isinstance(value, Mapping):
            schema[name] = _schema_from_defaults(value, f"{where}.{name}")
        elif value is None:
            schema[name] = Key(float, None, optional=True, min=0.0)
        elif isinstance(value, bool):
            schema[name] = Key(bool, value)
        elif isinstance(value, int):
            schema[name] = Key(int, value)
        elif isinstance(value, float):
            schema[name] = Key(float, value, min=0.0)
        elif isinstance(value, str):
            schema[name] = Key(str, value)
        else:
            raise TypeError(f"{where}.{name}: no schema for {value!r}")
    return schema


def base_schema() -> Schema:
    return {
        "loop": LOOP,
        "plant": PLANT,
        "disturbance": DISTURBANCE,
        "reference": REFERENCE,
        "controller": controller_schema(),
        "safety": SAFETY,
        "record": RECORD,
        "sensor": DRIVER,
        "valve": DRIVER,
        "hil": HIL,
    }


def _driver_schema(role: str, name: str) -> Schema:
    from ehss_rt import drivers

    table = drivers.SENSORS if role == "sensor" else drivers.VALVES
    if name not in table:
        raise ConfigError(f"{role}.driver: unknown driver {name!r}{_suggest(name, table)}"
                          f" (known: {', '.join(sorted(table))})")
    cls = drivers.load(role, name)
    extra = {"aux": AUX} if role == "sensor" else {}
    return {**DRIVER, **extra, **getattr(cls, "OPTIONS", {})}


def _suggest(word: str, known: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(known), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def _validate(schema: Schema, given: Mapping[str, Any], where: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in given:
        if name not in schema:
            dotted = f"{where}.{name}" if where else name
            known = [f"{where}.{k}" if where else k for k in schema]
            raise ConfigError(f"unknown key {dotted!r}{_suggest(dotted, known)}")
    for name, spec in schema.items():
        dotted = f"{where}.{name}" if where else name
        if isinstance(spec, Key):
            value = given.get(name, copy.deepcopy(spec.default))
            out[name] = spec.check(dotted, value)
        else:
            sub = given.get(name, {})
            if not isinstance(sub, Mapping):
                raise ConfigError(f"{dotted}: expected a table, got {sub!r}")
            out[name] = _validate(spec, sub, dotted)
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """``section.key=value`` -> (["section", "key"], value); the value is read as TOML.

    A word TOML does not read is the string itself (``controller.kind=sta``); one it reads as
    another type (``true``, ``1``) is turned back into its text for a string-typed key by
    :func:`load_config`, which knows the schema."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    dotted, raw = text.split("=", 1)
    parts = dotted.strip().split(".")
    if len(parts) < 2 or not all(p.strip() for p in parts):
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word is a string: --set controller.kind=sta
    return [p.strip() for p in parts], value


def _apply(tree: dict[str, Any], parts: list[str], value: Any) -> None:
    node = tree
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {'.'.join(parts)}: {part!r} is not a table")
        node = child
    node[parts[-1]] = value


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None


def resolve_path(name: str | Path | None) -> Path:
    try:
        return config_path(name or DEFAULT_CONFIG)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {name}") from None


def load_config(name: str | Path | None = None, overrides: Iterable[str] = ()) -> dict[str, Any]:
    """Load, override and validate a run configuration; returns plain nested dicts.

    The result also carries ``_source`` (the file read) and ``_base_dir`` (where names in it,
    such as ``plant.parameters``, are resolved first).
    """
    path = resolve_path(name)
    raw = read_toml(path)
    texts: list[tuple[list[str], str]] = []
    for text in overrides:
        parts, value = parse_override(text)
        _apply(raw, parts, value)
        if not isinstance(value, str):
            texts.append((parts, text.split("=", 1)[1].strip()))
    if texts:  # a bare word for a string-typed key is that word: ntsm.velocity=true
        schema = _schema_for(raw)
        for parts, word in texts:
            key = _key_at(schema, parts)
            if key is not None and key.type is str:
                _apply(raw, parts, word)
    return validate(raw, source=path)


def _key_at(schema: Schema, parts: list[str]) -> Key | None:
    node: Any = schema
    for part in parts:
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node if isinstance(node, Key) else None


def _schema_for(raw: Mapping[str, Any]) -> Schema:
    """The schema of a run: the base sections plus the named drivers' own options."""
    schema = base_schema()
    for role in ("sensor", "valve"):
        section = raw.get(role, {})
        if not isinstance(section, Mapping):
            raise ConfigError(f"{role}: expected a table")
        name = DRIVER["driver"].check(f"{role}.driver", section.get("driver", "sim"))
        schema[role] = _driver_schema(role, name)
    return schema


def validate(raw: Mapping[str, Any], source: Path | None = None) -> dict[str, Any]:
    cfg = _validate(_schema_for(raw), raw, "")
    cfg["_source"] = str(source) if source else ""
    cfg["_base_dir"] = str(source.parent) if source else ""
    _cross_checks(cfg)
    return cfg


def _cross_checks(cfg: dict[str, Any]) -> None:
    safety = cfg["safety"]
    if safety["position_min_m"] >= safety["position_max_m"]:
        raise ConfigError("safety.position_min_m must be below safety.position_max_m")
    coeff = cfg["plant"]["coefficients"]
    if coeff not in ("mid", "random") and not (
        coeff.startswith("corner:") and len(coeff) == 13 and set(coeff[7:]) <= {"l", "h"}
    ):
        raise ConfigError(
            f"plant.coefficients: {coeff!r} is not mid, random or corner:xxxxxx (x = l or h)"
        )
    try:
        base = Path(cfg["_base_dir"]) if cfg.get("_base_dir") else None
        config_path(cfg["plant"]["parameters"], base)
    except FileNotFoundError:
        raise ConfigError(f"plant.parameters: file not found: {cfg['plant']['parameters']}"
                          ) from None
    plant = cfg["plant"]
    if plant["i_fs_a"] is None or plant["tau_s"] is None:
        from ehss_rt.plant import load_params

        try:
            params = load_params(plant["parameters"], base)
        except ValueError as exc:
            raise ConfigError(f"plant.parameters: {str(exc).splitlines()[0]}") from None
        plant["i_fs_a"] = params.i_fs if plant["i_fs_a"] is None else plant["i_fs_a"]
        plant["tau_s"] = params.tau if plant["tau_s"] is None else plant["tau_s"]
    _aux_checks(cfg)
    ref = cfg["reference"]
    if ref["kind"] == "csv" and not ref["file"]:
        raise ConfigError("reference.file: a CSV profile needs a file")
    ctrl = cfg["controller"]
    sensor = cfg["sensor"]["driver"]
    if (ctrl["kind"] == "ntsm" and ctrl["ntsm"]["velocity"] == "true"
            and sensor not in VELOCITY_SENSORS):
        # Otherwise the law would get NaN, read it as 0 and silently become plain STA.
        raise ConfigError(f"controller.ntsm.velocity: 'true' needs a sensor that reports the "
                          f"load velocity (sensor.driver = 'sim'); {sensor!r} reports position "
                          "only: use 'differentiator'")


def _aux_checks(cfg: dict[str, Any]) -> None:
    from ehss_rt.core.daq import parse_entries

    sensor = cfg["sensor"]
    sensor["aux"] = parse_entries(cfg)
    if sensor["aux"] and sensor["driver"] not in AUX_DRIVERS:
        raise ConfigError(f"sensor.aux: not carried by sensor.driver = {sensor['driver']!r} "
                          f"yet (only {', '.join(AUX_DRIVERS)})")
    safety = cfg["safety"]
    warn, top = safety["oil_temp_warn_c"], safety["oil_temp_max_c"]
    if warn is not None and top is not None and warn >= top:
        raise ConfigError("safety.oil_temp_warn_c must be below safety.oil_temp_max_c")


def public(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The config without its bookkeeping entries (for headers and JSON)."""
    return {k: v for k, v in cfg.items() if not k.startswith("_")}
