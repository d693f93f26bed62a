"""The driver table: names resolve lazily; an unused driver's library is never imported."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import pytest

from ehss_rt import drivers
from ehss_rt.schema import Key

PROBE = """
import sys
from ehss_rt.config import load_config
from ehss_rt.runner import make_drivers
cfg = load_config({config!r})
make_drivers(cfg)
print(sorted(m for m in ("can", "serial", "pymodbus") if m in sys.modules))
"""


@pytest.mark.parametrize(("config", "allowed"), [
    ("bench-sim.toml", set()),
    ("hil-modbus-tcp.toml", {"pymodbus"}),
    ("rig-modbus.toml", {"pymodbus"}),
    ("hil-serial.toml", {"serial"}),
    ("hil-can.toml", {"can", "serial"}),  # python-can's slcan interface uses pyserial
])
def test_building_a_configs_drivers_imports_only_their_libraries(config: str, allowed: set):
    out = subprocess.run([sys.executable, "-c", PROBE.format(config=config)],
                         capture_output=True, text=True, check=True, timeout=60).stdout
    imported = set(eval(out.strip().splitlines()[-1]))  # a printed list of names
    assert imported <= allowed, imported


def _leaves(schema: dict, prefix: str = "") -> Iterator[tuple[str, object]]:
    for key, value in schema.items():
        if isinstance(value, dict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def test_every_registered_driver_resolves_to_a_class_with_a_valid_options_schema():
    for role, table in (("sensor", drivers.SENSORS), ("valve", drivers.VALVES)):
        for name in table:
            cls = drivers.load(role, name)
            # Declared by the class itself or a parent that sets it: no silent {} fallback.
            options = cls.OPTIONS
            assert isinstance(options, dict), (role, name)
            for dotted, key in _leaves(options):
                assert isinstance(key, Key), (role, name, dotted)
                assert dotted != "driver", (role, name)  # would shadow the generic key
                if key.default is None and not key.optional:
                    continue  # a required key: the config must give it
                # every default passes its own key's check (type, range, choices)
                assert key.check(f"{role}.{dotted}", key.default) == key.default, (
                    role, name, dotted)
