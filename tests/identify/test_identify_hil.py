"""Identification through a Modbus TCP HIL server against a perturbed plant: the whole path
(driver timing, sample ages, the I/O module's 16-bit quantisation) between the tests and the
fit. Real time, about 20 s of tests."""

from __future__ import annotations

import json
from pathlib import Path

from identify_helpers import check_recovered, run_cli, write_perturbed

PERTURBED = {"beta": 1.3, "omega": 0.8, "b_l": 1.4, "i_fs": 1.1, "tau": 1.5}


def test_modbus_tcp_hil_recovers_the_servers_plant(tmp_path: Path) -> None:
    truth = write_perturbed(tmp_path / "truth.toml", PERTURBED)
    server_args = json.dumps(["--set", f"plant.parameters={tmp_path / 'truth.toml'}",
                              "--set", "plant.initial_position_m=0.15"])
    sched = Path(__file__).with_name("hil-short.toml")
    # The velocity limit is live but wider: when this shared VM pauses both processes for
    # ~100 ms, the server's plant catches up and the next sample jumps (seen: 1.6 m/s).
    proc = run_cli("identify", "hil-modbus-tcp.toml", "--schedule", str(sched), "--json",
                   "--out", "hil.toml", "--no-plot", "--set", f"hil.args={server_args}",
                   "--set", "safety.velocity_max_mps=2.0", cwd=tmp_path, check=True,
                   timeout=400)
    out = json.loads(proc.stdout)
    # The 5 %, as on the simulated plant: with each sample's time and its command's
    # arrival taken from the recorded I/O timing, 8 runs landed within 1 % (one with both
    # cores loaded); docs/identification.md.
    check_recovered(out, truth)
    assert out["fit"]["step+2"]["used"] == "holdout" and out["fit"]["step+2"]["nrmse"] < 0.05
    assert all(r["trip"] is None for r in out["runs"])
