"""A driver setting that cannot work is the user's config error: one line on stderr and exit
code 2 before anything moves, never exit 9 (which means a driver failed for another reason)."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize(("config", "override", "says"), [
    # the enable byte inside the 2-byte reference of the same RPDO (CiA 401 mapping clash)
    ("rig-can.toml", "valve.can.enable_byte=0", "enable_byte overlaps"),
    # a 4-byte position at byte 6 runs past the 8 data bytes of a classic CAN frame
    ("rig-can.toml", "sensor.byte_offset=6", "exceeds the 8 data bytes"),
])
def test_a_driver_setting_that_cannot_work_is_exit_2_with_one_line(cli, config, override, says):
    proc = cli("dry-run", config, "--set", override, "--duration", "1")
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and says in lines[0], proc.stderr
