"""One command limit: the tightest of safety.u_max_v and the valve driver's limit_v (and of
the two slew limits) is the one the law's anti-windup and the supervisor use."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ehss_rt.config import ConfigError, load_config
from ehss_rt.core.recorder import read_recording
from ehss_rt.runner import command_limit

CONFIG = Path(__file__).resolve().parents[2] / "config"


@pytest.mark.parametrize(("sets", "u_max", "u_from", "slew", "slew_from"), [
    ([], 10.0, "safety.u_max_v", 0.0, ""),
    (["valve.limit_v=5"], 5.0, "valve.limit_v", 0.0, ""),
    (["valve.limit_v=5", "safety.u_max_v=3"], 3.0, "safety.u_max_v", 0.0, ""),
    (["safety.slew_v_per_s=100", "valve.slew_v_per_s=50"], 10.0, "safety.u_max_v", 50.0,
     "valve.slew_v_per_s"),
    (["valve.slew_v_per_s=50", "safety.slew_v_per_s=20"], 10.0, "safety.u_max_v", 20.0,
     "safety.slew_v_per_s"),
])
def test_the_tightest_key_sets_the_limit(sets: list[str], u_max: float, u_from: str,
                                         slew: float, slew_from: str) -> None:
    limit = command_limit(load_config("hil-modbus-tcp.toml", sets))
    assert (limit.u_max_v, limit.u_max_from) == (u_max, u_from)
    assert (limit.slew_v_per_s, limit.slew_from) == (slew, slew_from)


def test_sim_valve_has_only_the_supervisors_limit() -> None:
    limit = command_limit(load_config(None, ["safety.u_max_v=4"]))
    assert limit.u_max_v == 4.0 and limit.u_max_from == "safety.u_max_v"


def test_law_and_supervisor_use_the_valves_limit_over_modbus(cli, tmp_path: Path) -> None:
    """valve.limit_v = 5 V under a gain that asks for ~30 V (k1 sqrt(0.1 m) with k1 = 100):
    the law's own output is limited at 5 V (its anti-windup works against the clamp the valve
    really has), and the valve never receives more than 5 V."""
    rx = tmp_path / "received.csv"
    rec = tmp_path / "r.ehrec"
    proc = cli("run", str(CONFIG / "hil-modbus-tcp.toml"), "--duration", "2", "--json",
               "--no-plot", "--record", str(rec), "--controller", "sta",
               "--set", "controller.sta.k1=100", "--set", "valve.limit_v=5",
               "--set", f'hil.args=["--received", "{rx}"]',
               "--set", "loop.overrun_max_consecutive=1000000",
               "--set", "loop.overrun_max_total=1000000", timeout=120.0)
    assert proc.returncode in (0, 3), proc.stderr  # a limit trip still shows the clamp
    header, data = read_recording(rec)
    cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
    assert header["command_limit"]["u_max_v"] == 5.0
    live = np.isfinite(cols["reference_m"])
    assert np.max(np.abs(cols["u_cmd_v"][live])) == pytest.approx(5.0)  # it did saturate
    assert np.max(np.abs(cols["u_out_v"])) <= 5.0
    lsb = 20.0 / 65535 * 1.01  # the analog output's resolution
    received = [float(line.split(",")[1]) for line in rx.read_text().splitlines()]
    assert max(abs(v) for v in received) <= 5.0 + lsb


def test_true_velocity_on_a_position_only_sensor_is_refused(cli) -> None:
    with pytest.raises(ConfigError, match="controller.ntsm.velocity"):
        load_config("hil-modbus-tcp.toml", ["controller.kind=ntsm",
                                            "controller.ntsm.velocity=true"])
    proc = cli("run", str(CONFIG / "rig-modbus.toml"), "--controller", "ntsm",
               "--set", "controller.ntsm.velocity=true")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "controller.ntsm.velocity" in lines[0], proc.stderr
    # the simulated plant reports its velocity: allowed there
    load_config(None, ["controller.kind=ntsm", "controller.ntsm.velocity=true"])
