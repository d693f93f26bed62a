"""Identification on the simulated plant (virtual clock), parameters moved inside the box, the
sensor quantised and noisy like a transmitter: the fit must recover the truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from identify_helpers import TRANSMITTER, check_recovered, run_cli, write_perturbed

from ehss_rt.core.recorder import read_recording
from ehss_rt.core.safety import TRIPPED
from ehss_rt.plant import load_params

# A corner of a +-50 % box around the shipped values (the fit's own box is x10 either way).
CORNER = {"beta": 1.5, "omega": 0.5, "b_l": 1.5, "i_fs": 1.5, "tau": 0.5}
INSIDE = {"beta": 0.8, "omega": 1.2, "b_l": 0.7, "i_fs": 0.9, "tau": 1.3}


@pytest.fixture(scope="module")
def corner(tmp_path_factory: pytest.TempPathFactory):

    d = tmp_path_factory.mktemp("corner")
    truth = write_perturbed(d / "truth.toml", CORNER)
    proc = run_cli("identify", "--clock", "virtual", "--json", "--out", "id.toml",
                   "--record-dir", "rec", "--set", "plant.parameters=truth.toml",
                   "--prior", "plant-paper.toml", *TRANSMITTER, cwd=d, check=True,
                   timeout=400)
    return d, truth, json.loads(proc.stdout), proc.stderr


def test_corner_parameters_recovered_within_5_percent(corner) -> None:
    _, truth, out, _ = corner
    check_recovered(out, truth)


def test_held_out_tests_predicted_below_5_percent(corner) -> None:
    out = corner[2]
    held = {k: v for k, v in out["fit"].items() if v["used"] == "holdout"}
    assert len(held) >= 2
    for name, f in held.items():
        assert f["nrmse"] < 0.05, (name, f)
    assert all(f["nrmse"] < 0.05 for f in out["fit"].values())


def test_progress_and_figures_reported(corner) -> None:
    _, _, out, stderr = corner
    assert "test 1/9" in stderr and "fit:" in stderr  # progress while it runs
    assert out["tests_wall_s"] > 0 and out["fit_wall_s"] > 0
    assert out["total_wall_s"] >= out["fit_wall_s"]
    assert Path(corner[0] / "id.png").stat().st_size > 10_000
    report = json.loads((corner[0] / "id.json").read_text())
    assert report["parameters"]["beta"]["value"] == out["parameters"]["beta"]["value"]


def test_plant_file_says_where_each_value_came_from(corner) -> None:
    d, truth, out, _ = corner
    text = (d / "id.toml").read_text()
    loaded = load_params(str(d / "id.toml")).as_dict()
    assert set(out["parameters"]) == set(loaded)
    for name, value in loaded.items():
        line = next(ln for ln in text.splitlines() if ln.startswith(f"{name} ="))
        if name == "i_fs":  # only i_fs^2 omega is identifiable: i_fs kept, omega fitted
            assert "not identifiable" in line and "value kept" in line
            assert value == load_params().i_fs
        elif name in ("beta", "omega", "b_l", "tau"):
            assert "fitted" in line and "+-" in line
            assert value == pytest.approx(out["parameters"][name]["value"])
        else:
            assert "carried over from plant-paper.toml" in line
            assert value == truth[name]


def test_no_test_left_the_band_nor_tripped(corner) -> None:
    d = corner[0]
    recs = sorted((d / "rec").glob("*.ehrec"))
    assert len(recs) == 9
    for rec in recs:
        header, data = read_recording(rec)
        cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
        assert not np.any(cols["state"] == TRIPPED)
        # from the rest on (the return starts wherever the load was): the stop band is the
        # middle third, and the coast after the stop rule stays inside it too
        test = (cols["state"] == 1) & (cols["s"] >= 1)
        assert 0.1 < cols["position_m"][test].min() and cols["position_m"][test].max() < 0.2
        assert cols["u_applied_v"][-1] == 0.0


def test_model_and_bench_run_on_the_identified_plant(corner) -> None:

    d = corner[0]
    model = run_cli("model", "--set", "plant.parameters=id.toml", cwd=d, check=True)
    assert "a1" in model.stdout and "a10" in model.stdout and "id.toml" in model.stdout
    settle = {}
    for name in ("truth.toml", "id.toml"):
        proc = run_cli("run", "--clock", "virtual", "--json", "--no-plot", "--set",
                       f"plant.parameters={name}", cwd=d, check=True)
        settle[name] = json.loads(proc.stdout)["settling_time_s"]
    assert settle["truth.toml"] is not None
    assert abs(settle["id.toml"] / settle["truth.toml"] - 1.0) < 0.10, settle


def test_inside_the_box_from_recordings_offline(tmp_path: Path) -> None:
    """A second known set: the short schedule run on the plant, then `--from` fits its
    recordings without running anything."""

    from ehss_rt.config import load_config
    from ehss_rt.identify.schedule import load_schedule
    from ehss_rt.identify.session import run_schedule

    truth = write_perturbed(tmp_path / "truth.toml", INSIDE)
    cfg = load_config(None, ["loop.clock=virtual", "disturbance.kind=none",
                             f"plant.parameters={tmp_path / 'truth.toml'}",
                             *[a for a in TRANSMITTER if a != "--set"]])
    sched = load_schedule(str(Path(__file__).with_name("hil-short.toml")), 0.3, cfg["safety"])
    runs = run_schedule(cfg, sched, load_params(), tmp_path / "rec")
    assert [r.trip for r in runs] == [None] * 5
    recs = [r.recording for r in runs]
    off = run_cli("identify", "--from", *recs, "--json", "--out", "b.toml", "--no-plot",
                  cwd=tmp_path, check=True, timeout=400)
    out = json.loads(off.stdout)
    assert out["source"] == "recordings" and "tests_wall_s" not in out
    check_recovered(out, truth)
    assert out["fit"]["step+2"]["used"] == "holdout" and out["fit"]["step+2"]["nrmse"] < 0.05


def _speed_per_volt(params_file: Path, u_v: float = 1.5) -> float:
    """An independent open-loop test of b0's definition: the load's speed after 1 s at +-u_v
    from mid-stroke, per volt, averaged over both signs (the plant stepped directly)."""
    from ehss_rt.plant import FullPlant

    params = load_params(str(params_file))
    gains = []
    for sign in (1.0, -1.0):
        plant = FullPlant(params, initial_position_m=0.15, i_fs_a=params.i_fs,
                          tau_s=params.tau)
        for _ in range(1000):
            plant.step(sign * u_v, 1e-3)
        gains.append(plant.velocity_mps / (sign * u_v))
    return 0.5 * sum(gains)


def test_b0_from_the_identified_plant_file(corner) -> None:
    """controller.do.b0 = "from-plant-file" takes the identified file's gain (the report's
    b0), which is the true plant's to within the fit's few per cent; the shipped
    reconstruction is not an identified file and is refused, on the bench and on hardware."""
    d, _, out, _ = corner
    proc = run_cli("run", "--clock", "virtual", "--json", "--no-plot", "--set",
                   "loop.duration_s=2", "--set", "controller.do.b0=from-plant-file",
                   "--set", "plant.parameters=id.toml", cwd=d, check=True)
    header, _ = read_recording(d / json.loads(proc.stdout)["recording"])
    b0 = header["controller_resolved"]["do"]["b0"]
    assert b0 == pytest.approx(out["b0_mps_per_v"], rel=1e-9)
    assert b0 == pytest.approx(_speed_per_volt(d / "truth.toml"), rel=0.05)
    for config in ("bench-sim.toml", "rig-modbus.toml"):
        bad = run_cli("dry-run", config, "--set", "controller.do.b0=from-plant-file",
                      cwd=d, timeout=60)
        assert bad.returncode == 2, bad.stderr
        (line,) = bad.stderr.strip().splitlines()
        assert "not written by `ehss-rt identify`" in line


def test_a_valve_dead_band_and_coulomb_friction_are_identified(tmp_path: Path) -> None:
    """The optional dead band and Coulomb friction (not in the paper's model) fitted beside the
    rest, from a prior file that predates the keys (they are appended to the plant file,
    fitted). With friction each test starts creeping off a force imbalance of its own."""
    truth = write_perturbed(tmp_path / "truth.toml", INSIDE)
    text = (tmp_path / "truth.toml").read_text()
    text = text.replace("\nu_db = 0.0 ", "\nu_db = 0.25 ").replace("\nf_c = 0.0 ", "\nf_c = 120.0 ")
    (tmp_path / "truth.toml").write_text(text)
    truth.update(u_db=0.25, f_c=120.0)
    old = "\n".join(ln for ln in load_text_of_shipped().splitlines()
                    if not ln.startswith(("f_c =", "u_db =")))
    (tmp_path / "old.toml").write_text(old + "\n")
    sched = Path(__file__).with_name("hil-short.toml")
    proc = run_cli("identify", "--clock", "virtual", "--schedule", str(sched), "--json",
                   "--out", "id.toml", "--no-plot", "--set", "plant.parameters=truth.toml",
                   "--prior", "old.toml", "--fit", "beta,omega,b_l,i_fs,tau,u_db,f_c",
                   *TRANSMITTER, cwd=tmp_path, check=True)
    out = json.loads(proc.stdout)
    params = out["parameters"]
    for name in ("beta", "b_l", "tau", "u_db", "f_c"):
        assert abs(params[name]["value"] / truth[name] - 1.0) < 0.05, (name, params[name])
    flow = out["combinations"]["i_fs^2*omega"]["value"]
    assert abs(flow / (truth["i_fs"] ** 2 * truth["omega"]) - 1.0) < 0.05
    assert out["fit"]["step+2"]["used"] == "holdout" and out["fit"]["step+2"]["nrmse"] < 0.05
    written = (tmp_path / "id.toml").read_text().splitlines()
    for name in ("u_db", "f_c"):
        line = next(ln for ln in written if ln.startswith(f"{name} ="))
        assert "fitted" in line
        assert getattr(load_params(str(tmp_path / "id.toml")), name) == pytest.approx(
            params[name]["value"])


def load_text_of_shipped() -> str:
    from ehss_rt.resources import config_path

    return config_path("plant-paper.toml").read_text()
