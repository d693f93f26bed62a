"""I/O drivers, looked up by name. Modules are imported only when their driver is used, so an
unused driver's dependency (python-can, pyserial, pymodbus) is never imported."""

from __future__ import annotations

import importlib
from typing import Any

SENSORS: dict[str, str] = {
    "sim": "ehss_rt.drivers.sim:SimPlant",
    "can": "ehss_rt.drivers.can_position:CanPositionSensor",
    "serial": "ehss_rt.drivers.serial_adc:SerialAdcSensor",
    "modbus": "ehss_rt.drivers.modbus_io:ModbusPositionSensor",
}

VALVES: dict[str, str] = {
    "sim": "ehss_rt.drivers.sim:SimPlant",
    "atos_dhzo": "ehss_rt.drivers.atos_dhzo:AtosDhzoValve",
}


def load(role: str, name: str) -> Any:
    """The driver class registered as ``name`` for ``role`` ("sensor" or "valve")."""
    table = SENSORS if role == "sensor" else VALVES
    module_name, _, class_name = table[name].partition(":")
    return getattr(importlib.import_module(module_name), class_name)
