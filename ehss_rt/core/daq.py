"""Auxiliary analog channels: the rig's pressures, oil temperature, spool monitor, any named
input, declared per rig in ``[[sensor.aux]]`` and appended to the run's signal table.

One entry per channel (docs/daq.md)::

    [[sensor.aux]]
    name = "p1_pa"            # a known name, or any name ending in a unit suffix (_pa, _c ...)
    address = 2               # transport mapping (Modbus: register on the sensor's unit)
    format = "int16"
    input = "current"         # current (4-20 mA) | voltage (0-10 V) | counts
    raw_lo = 0                # raw code at 4 mA / 0 V / the first calibration point
    raw_hi = 27648            # raw code at 20 mA / 10 V / the second one
    value_lo = 0.0            # engineering value at raw_lo (Pa here)
    value_hi = 250e5          # engineering value at raw_hi
    on_fault = "trip"         # trip | warn | ignore (ignore needs a reason)

A driver that carries auxiliary channels owns an :class:`AuxBank` built from the config,
hands each channel its raw reading (:meth:`AuxChannel.take_raw`, or ``take_value`` for the
simulated plant) or a fault, and calls :meth:`AuxBank.finish` at the end of ``read()``; the
bank's ``values`` list (preallocated, updated in place) is what the recorder appends after the
loop's fixed columns (``ehss_rt.core.recorder.Recorder(extra_values=...)``), so the record call
is the same with or without channels. The supervisor reads each channel's health and value.
"""

from __future__ import annotations

import math
import re
from typing import Any

from ehss_rt.core.signals import COLUMNS, UNITS, Signal
from ehss_rt.drivers.base import FAULT, OK, STALE
from ehss_rt.schema import ConfigError, Key

# Known channels: name -> what it is (the unit follows from the name's suffix).
KNOWN = {
    "p1_pa": "cap-side chamber pressure p1",
    "p2_pa": "rod-side chamber pressure p2",
    "ps_pa": "supply pressure p_s",
    "pr_pa": "return (tank) pressure",
    "oil_temp_c": "oil temperature",
    "spool_v": "valve spool position, the DHZO's monitor output",
}
# A user's channel: lower-case words ending in one of these unit suffixes.
SUFFIX_UNITS = {"pa": "Pa", "c": "degC", "v": "V", "ma": "mA", "m": "m", "mps": "m/s",
                "n": "N", "pct": "%", "hz": "Hz", "lpm": "L/min"}
NAME_RE = re.compile(r"^[a-z][a-z0-9]*(?:_[a-z0-9]+)*_(" + "|".join(SUFFIX_UNITS) + r")$")
INPUTS = ("current", "voltage", "counts")
POLICIES = ("trip", "warn", "ignore")
# NAMUR NE43 for a 4-20 mA loop: at or below 3.6 mA, or at or above 21 mA, is a failure
# signal (a broken wire reads ~0 mA, a short > 21 mA); 3.8..20.5 mA is a measurement.
NE43_FAULT_LOW_MA = 3.6
NE43_FAULT_HIGH_MA = 21.0
# The computed signals, present when p1 and p2 are.
FORCE = Signal("force_n", "N", "computed", "cylinder force p1 A1 - p2 A2 (areas from the "
               "plant file)")
LOAD_PRESSURE = Signal("load_pressure_pa", "Pa", "computed", "load pressure p1 - p2")
STATUS = Signal("aux_status", "", "status", "auxiliary channels' health, 2 bits each in "
                "channel order: 0 OK, 1 STALE, 2 FAULT")

ENTRY: dict[str, Key] = {
    "name": Key(str, "", "channel name: p1_pa, p2_pa, ps_pa, pr_pa, oil_temp_c, spool_v, or "
                "any name ending in a unit suffix"),
    "table": Key(str, "input", "Modbus: register table", choices=("input", "holding")),
    "address": Key(int, 0, "Modbus: 0-based register on the sensor's unit", min=0,
                   max=65535),
    "format": Key(str, "int16", "Modbus: register format",
                  choices=("int16", "uint16", "int32", "uint32", "float32")),
    "word_order": Key(str, "big", "32-bit formats: big = high word first",
                      choices=("big", "little")),
    "input": Key(str, "counts", "what the raw value is: a 4-20 mA current, a 0-10 V voltage, "
                 "or counts", choices=INPUTS),
    "raw_lo": Key(float, 0.0, "raw code at 4 mA / 0 V / the first calibration point"),
    "raw_hi": Key(float, 1.0, "raw code at 20 mA / 10 V / the second calibration point"),
    "value_lo": Key(float, 0.0, "engineering value at raw_lo"),
    "value_hi": Key(float, 1.0, "engineering value at raw_hi"),
    "ne43": Key(bool, None, "NAMUR NE43 limits (current inputs; default: on for them)",
                optional=True),
    "burnout_codes": Key(list, [], "raw values that mean a broken wire"),
    "on_fault": Key(str, None, "what a FAULT (or STALE for safety.stale_cycles) does: trip, "
                    "warn or ignore (default: trip for a pressure a limit watches, else warn)",
                    choices=POLICIES, optional=True),
    "reason": Key(str, "", "why on_fault = 'ignore' (required then; in the recording)"),
    "pressure_max_pa": Key(float, None, "over-pressure trip for this channel (default: "
                           "safety.pressure_max_pa)", "Pa", min=0.0, min_exclusive=True,
                           optional=True),
    "sim_value": Key(float, None, "simulated plant: the value of a channel it has no state "
                     "for (oil_temp_c: 40, pr_pa: 0)", optional=True),
    "sim_drift_per_s": Key(float, 0.0, "simulated plant: drift of sim_value per second"),
}
MAX_CHANNELS = 24  # the health word's 2 bits each stay exact in a float64
SIM_DEFAULTS = {"oil_temp_c": 40.0, "pr_pa": 0.0}


def unit_of_name(name: str) -> str:
    return SUFFIX_UNITS[name.rsplit("_", 1)[1]]


def is_pressure(name: str) -> bool:
    return name.endswith("_pa")


def parse_entries(cfg: dict[str, Any]) -> list[dict[str, Any]]:
    """``sensor.aux`` validated and completed (policies resolved); ConfigError otherwise.

    Transport checks (overlapping registers) are the driver's, which knows its map."""
    from ehss_rt.config import _validate  # the one schema walker

    given = cfg["sensor"].get("aux", [])
    out: list[dict[str, Any]] = []
    reserved = set(COLUMNS) | {FORCE.name, LOAD_PRESSURE.name, STATUS.name}
    seen: set[str] = set()
    pressure_max = cfg["safety"].get("pressure_max_pa")
    if len(given) > MAX_CHANNELS:
        raise ConfigError(f"sensor.aux: {len(given)} channels, at most {MAX_CHANNELS}")
    for i, raw in enumerate(given):
        where = f"sensor.aux[{i}]"
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: expected a table ([[sensor.aux]])")
        e = _validate(ENTRY, raw, where)
        name = e["name"]
        where = f"sensor.aux {name!r}" if name else where
        if not name:
            raise ConfigError(f"{where}: a name is required")
        if name not in KNOWN and not NAME_RE.match(name):
            raise ConfigError(f"{where}: unknown name: use one of {', '.join(KNOWN)} or a "
                              f"lower-case name ending in a unit suffix "
                              f"(_{', _'.join(SUFFIX_UNITS)})")
        if name in reserved:
            raise ConfigError(f"{where}: the name is taken by a signal of the loop")
        if name in seen:
            raise ConfigError(f"{where}: duplicate channel")
        seen.add(name)
        if e["raw_lo"] == e["raw_hi"]:
            raise ConfigError(f"{where}: raw_lo = raw_hi: the scaling needs two raw values")
        if e["value_lo"] == e["value_hi"]:
            raise ConfigError(f"{where}: value_lo = value_hi: the scaling maps the whole range "
                              f"to one value")
        if e["ne43"] is None:
            e["ne43"] = e["input"] == "current"
        elif e["ne43"] and e["input"] != "current":
            raise ConfigError(f"{where}: ne43 applies to 4-20 mA current inputs, not to "
                              f"input = {e['input']!r}")
        codes = e["burnout_codes"]
        if not all(isinstance(c, int | float) and not isinstance(c, bool) for c in codes):
            raise ConfigError(f"{where}: burnout_codes: expected a list of numbers")
        if e["pressure_max_pa"] is not None and not is_pressure(name):
            raise ConfigError(f"{where}: pressure_max_pa on a channel that is not a pressure")
        if is_pressure(name) and e["pressure_max_pa"] is None:
            e["pressure_max_pa"] = pressure_max
        if e["on_fault"] is None:
            watched = is_pressure(name) and e["pressure_max_pa"] is not None
            watched = watched or (name == "oil_temp_c" and (
                cfg["safety"].get("oil_temp_max_c") is not None))
            e["on_fault"] = "trip" if watched else "warn"
        if e["on_fault"] == "ignore" and not e["reason"].strip():
            raise ConfigError(f"{where}: on_fault = 'ignore' needs a reason")
        if e["sim_value"] is None:
            e["sim_value"] = SIM_DEFAULTS.get(name)
        # Unset optional keys left out: the entry is plain TOML again (the console saves
        # the config), and validates to itself.
        out.append({k: v for k, v in e.items() if v is not None})
    return out


def signals(entries: list[dict[str, Any]]) -> tuple[Signal, ...]:
    """The run's extra signals, in the order of :attr:`AuxBank.values`."""
    if not entries:
        return ()
    out = [Signal(e["name"], unit_of_name(e["name"]), "measured",
                  KNOWN.get(e["name"], "auxiliary input"), live=True) for e in entries]
    names = {e["name"] for e in entries}
    if {"p1_pa", "p2_pa"} <= names:
        out += [FORCE, LOAD_PRESSURE]
    out.append(STATUS)
    return tuple(out)


def run_columns(entries: list[dict[str, Any]]) -> tuple[tuple[str, ...], dict[str, str]]:
    """The recording's columns and units for a run with these channels."""
    extra = signals(entries)
    return COLUMNS + tuple(s.name for s in extra), {**UNITS, **{s.name: s.unit for s in extra}}


class AuxChannel:
    """One channel: its scaling, checks, newest value and health (as a position sample's:
    ``status``, ``reason``, ``stamp_ns``, ``age_ns``)."""

    __slots__ = ("name", "unit", "entry", "index", "value", "status", "reason", "stamp_ns",
                 "age_ns", "gain", "offset", "raw_min", "raw_max", "burnout", "policy",
                 "pressure_max", "stale", "r_low", "r_high")

    def __init__(self, entry: dict[str, Any], index: int) -> None:
        self.name: str = entry["name"]
        self.unit = unit_of_name(self.name)
        self.entry = entry
        self.index = index
        self.value = math.nan
        self.status = STALE
        self.reason = "no value yet"
        self.stamp_ns = 0
        self.age_ns = 0
        lo, hi = entry["raw_lo"], entry["raw_hi"]
        self.gain = (entry["value_hi"] - entry["value_lo"]) / (hi - lo)
        self.offset = entry["value_lo"] - self.gain * lo
        self.raw_min, self.raw_max = -math.inf, math.inf
        if entry["ne43"]:  # raw codes of the NE43 failure currents, 4..20 mA = lo..hi
            per_ma = (hi - lo) / 16.0
            a = lo + (NE43_FAULT_LOW_MA - 4.0) * per_ma
            b = lo + (NE43_FAULT_HIGH_MA - 4.0) * per_ma
            self.raw_min, self.raw_max = min(a, b), max(a, b)
        self.burnout = frozenset(entry["burnout_codes"])
        self.policy: str = entry["on_fault"]
        pmax = entry.get("pressure_max_pa")
        self.pressure_max = math.inf if pmax is None else pmax
        self.stale = 0  # the supervisor's count of cycles without a fresh value
        # Reasons built once: a faulty channel allocates nothing per cycle.
        self.r_low = f"NE43: below {NE43_FAULT_LOW_MA} mA (broken wire)"
        self.r_high = f"NE43: at or above {NE43_FAULT_HIGH_MA} mA (short circuit)"

    def to_raw(self, value: float) -> float:
        """The raw code of an engineering value (the HIL servers' side)."""
        return (value - self.offset) / self.gain

    def take_raw(self, raw: float, stamp_ns: int, age_ns: int) -> None:
        """A raw reading taken at ``stamp_ns``: checked (burnout, NE43), scaled."""
        self.stamp_ns = stamp_ns
        self.age_ns = age_ns
        if raw in self.burnout:
            self.fail("burnout code (open circuit or sensor fault)")
            return
        if not raw > self.raw_min:  # NaN fails too
            self.fail(self.r_low)
            return
        if raw >= self.raw_max:
            self.fail(self.r_high)
            return
        self.value = self.offset + self.gain * raw
        self.status = OK
        self.reason = ""

    def take_value(self, value: float, stamp_ns: int) -> None:
        """An engineering value straight from the simulated plant."""
        self.value = value
        self.stamp_ns = stamp_ns
        self.age_ns = 0
        self.status = OK
        self.reason = ""

    def fail(self, reason: str) -> None:
        """No valid value this cycle: NaN recorded, the reason kept."""
        self.value = math.nan
        self.status = FAULT
        self.reason = reason


class AuxBank:
    """The run's auxiliary channels and the values the recorder appends, in place."""

    def __init__(self, entries: list[dict[str, Any]], area_a_m2: float = math.nan,
                 area_b_m2: float = math.nan) -> None:
        self.entries = entries
        self.channels = [AuxChannel(e, i) for i, e in enumerate(entries)]
        self.by_name = {ch.name: ch for ch in self.channels}
        self.signals = signals(entries)
        self.p1 = self.by_name.get("p1_pa")
        self.p2 = self.by_name.get("p2_pa")
        self.computed = self.p1 is not None and self.p2 is not None
        self.area_a_m2, self.area_b_m2 = area_a_m2, area_b_m2
        self.oil_temp = self.by_name.get("oil_temp_c")
        self.pressures = [ch for ch in self.channels if is_pressure(ch.name)]
        # channels, [force, load pressure], status word: filled by finish()
        self.values: list[float] = [math.nan] * len(self.signals)
        self._n = len(self.channels)

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> AuxBank | None:
        entries = cfg["sensor"].get("aux") or []
        if not entries:
            return None
        from ehss_rt.plant import load_params

        base = cfg.get("_base_dir") or None
        params = load_params(cfg["plant"]["parameters"], base)
        return cls(entries, params.A_a, params.A_b)

    def fail_all(self, reason: str) -> None:
        for ch in self.channels:
            ch.fail(reason)

    def finish(self) -> None:
        """Copy the channels' values into ``values``, compute force and load pressure, pack
        the health word. Called at the end of the sensor's read()."""
        values, n = self.values, self._n
        word = 0
        for i, ch in enumerate(self.channels):
            values[i] = ch.value
            word |= ch.status << (2 * i)
        if self.computed:
            p1, p2 = self.p1.value, self.p2.value  # type: ignore[union-attr]
            values[n] = p1 * self.area_a_m2 - p2 * self.area_b_m2
            values[n + 1] = p1 - p2
        values[-1] = float(word)


def plant_value(sim: Any, entry: dict[str, Any]) -> float:
    """A channel's value on the simulated plant (``drivers.sim.PlantSimulator``): the plant's
    own states read as they are, never changed. NaN for a state this plant model lacks
    (the interval model has no chamber pressures)."""
    name = entry["name"]
    plant = sim.plant
    if name == "p1_pa":
        return float(getattr(plant, "p1", math.nan))
    if name == "p2_pa":
        return float(getattr(plant, "p2", math.nan))
    if name == "ps_pa":
        return float(plant.params.p_s)
    if name == "spool_v":  # the DHZO's monitor: +-10 V over the spool's +-x_s_max
        return 10.0 * plant.x_s / plant.params.x_s_max
    value = entry.get("sim_value")
    if value is None:
        return math.nan
    return value + entry["sim_drift_per_s"] * sim.t_s
